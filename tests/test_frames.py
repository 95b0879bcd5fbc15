"""The examples' frames: every reader gives RGB or one ValueError naming the file; natural order; upstream's sizing
(crop and pad, mixed shapes padded with white, never stretched); progress lines with an estimate."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "examples"))

import _images  # noqa: E402
import _progress  # noqa: E402
from reconstruct import batch_size_of, depth_names, frame_size, preprocess, resized_size  # noqa: E402


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)


def png_bytes(img: np.ndarray, ctype: int, depth: int = 8, palette: bytes | None = None) -> bytes:
    """A PNG of img (H, W, C) (uint8, or uint16 for depth 16), filter 0 on every row, written here."""
    h, w = img.shape[:2]
    data = img.astype(">u2").view(np.uint8) if depth == 16 else img.astype(np.uint8)
    rows = data.reshape(h, -1)
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rows], axis=1).tobytes()
    head = struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, 0)
    plte = _chunk(b"PLTE", palette) if palette is not None else b""
    body = _chunk(b"IHDR", head) + plte + _chunk(b"IDAT", zlib.compress(raw)) + _chunk(b"IEND", b"")
    return b"\x89PNG\r\n\x1a\n" + body


def readers():
    """The numpy reader always; Pillow's too where it is installed."""
    pillow = _images._pillow()
    return [None] + ([pillow] if pillow is not None else [])


@pytest.fixture
def each_reader(monkeypatch):
    def use(pillow):
        monkeypatch.setattr(_images, "_pillow", lambda: pillow)

    return use


@pytest.mark.quick
def test_grey_and_alpha_pngs_come_out_rgb_with_three_channels(tmp_path, each_reader):
    g = np.random.default_rng(0)
    grey_alpha = g.integers(0, 256, (5, 7, 2), dtype=np.uint8)
    rgba = g.integers(0, 256, (5, 7, 4), dtype=np.uint8)
    grey16 = g.integers(0, 65536, (5, 7, 1)).astype(np.uint16)
    (tmp_path / "la.png").write_bytes(png_bytes(grey_alpha, ctype=4))
    (tmp_path / "rgba.png").write_bytes(png_bytes(rgba, ctype=6))
    (tmp_path / "grey16.png").write_bytes(png_bytes(grey16, ctype=0, depth=16))
    want = {
        "la.png": np.repeat(grey_alpha[..., :1], 3, axis=2),
        "rgba.png": rgba[..., :3],
        "grey16.png": np.repeat((grey16 >> 8).astype(np.uint8), 3, axis=2),
    }
    for pillow in readers():
        each_reader(pillow)
        for name, expected in want.items():
            got = _images.read_image(str(tmp_path / name))
            assert got.shape == (5, 7, 3) and got.dtype == np.uint8, (pillow, name, got.shape)
            assert np.array_equal(got, expected), (pillow, name)


def broken_files(folder) -> dict:
    """name -> bytes of files that are not readable images: truncated, corrupt, a bad palette index, a bad header."""
    img = np.random.default_rng(1).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    good = png_bytes(img, ctype=2)
    idat = good.index(b"IDAT")
    corrupt = bytearray(good)
    corrupt[idat + 12 : idat + 20] = b"\xff" * 8  # inside the zlib stream
    palette = png_bytes(np.array([[[0], [1], [5]]], np.uint8), ctype=3, palette=bytes(range(6)))  # 2 colours, index 5
    files = {
        "truncated.png": good[: len(good) // 2],
        "corrupt.png": bytes(corrupt),
        "palette.png": palette,
        "header.png": good[:20],
        "short.ppm": b"P6\n4 4\n255\n" + bytes(10),
        "bad.npy": b"\x93NUMPY garbage",
    }
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return files


@pytest.mark.quick
def test_a_broken_file_is_one_value_error_naming_it(tmp_path, each_reader):
    files = broken_files(tmp_path)
    for pillow in readers():
        each_reader(pillow)
        for name in files:
            path = str(tmp_path / name)
            with pytest.raises(ValueError) as err:
                _images.read_image(path)
            assert str(err.value).startswith(path) and "\n" not in str(err.value), (pillow, name, str(err.value))
    each_reader(None)
    with pytest.raises(ValueError, match="palette index 5 in a palette of 2 colours"):
        _images.read_image(str(tmp_path / "palette.png"))


def test_the_examples_say_error_in_one_line_for_a_broken_frame(tmp_path):
    files = broken_files(tmp_path)
    scripts = {name: os.path.join(ROOT, "examples", f"{name}.py") for name in ("reconstruct", "evaluate")}
    procs = []
    for name in ("truncated.png", "corrupt.png", "palette.png"):
        folder = tmp_path / name.replace(".", "_")
        folder.mkdir()
        (folder / "a.png").write_bytes(png_bytes(np.zeros((20, 30, 3), np.uint8), ctype=2))
        (folder / "b.png").write_bytes(files[name])
        for script in scripts.values():
            cmd = [sys.executable, script, "--images", str(folder), "--width", "28", "--out", str(tmp_path / "out")]
            procs.append((name, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
    for name, proc in procs:
        out, err = proc.communicate(timeout=600)
        lines = err.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), (name, err[-2000:])
        assert "b.png" in lines[0] and "Traceback" not in err, (name, err)


@pytest.mark.quick
def test_npy_frames_uint16_scaled_as_16_bit_floats_in_0_1_and_nothing_else(tmp_path):
    values = np.array([[0, 255, 256, 32768], [65535, 1000, 40000, 511]], np.uint16)
    np.save(tmp_path / "u16.npy", values)
    got = _images.read_image(str(tmp_path / "u16.npy"))
    assert got.shape == (2, 4, 3) and np.array_equal(got[..., 0], [[0, 0, 1, 128], [255, 3, 156, 1]])
    png16 = tmp_path / "same.png"
    png16.write_bytes(png_bytes(values[..., None], ctype=0, depth=16))
    assert np.array_equal(_images.read_image(str(png16)), got)  # the PNG's 16 bits read the same way
    np.save(tmp_path / "f.npy", np.array([[0.0, 0.5, 1.0]], np.float32))
    assert np.array_equal(_images.read_image(str(tmp_path / "f.npy"))[0, :, 1], [0, 128, 255])
    np.save(tmp_path / "rgba.npy", np.arange(2 * 2 * 4, dtype=np.uint8).reshape(2, 2, 4))
    assert np.array_equal(_images.read_image(str(tmp_path / "rgba.npy")), np.arange(16).reshape(2, 2, 4)[..., :3])
    bad = {
        "f255.npy": (np.full((2, 2), 200.0), "must lie in [0, 1], got values 200..200"),
        "nan.npy": (np.array([[0.5, np.nan]]), "must lie in [0, 1]"),
        "i64.npy": (np.zeros((2, 2), np.int64), "must be uint8, uint16 or float in [0, 1], got int64"),
        "chw.npy": (np.zeros((3, 4, 5), np.uint8), "1 to 4 channels, got shape (3, 4, 5)"),
    }
    for name, (array, message) in bad.items():
        np.save(tmp_path / name, array)
        with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")):
            _images.read_image(str(tmp_path / name))


@pytest.mark.quick
def test_frames_are_read_in_natural_order(tmp_path):
    for i in range(12):
        np.save(tmp_path / f"f{i}.npy", np.full((2, 2, 3), i, np.uint8))
    (tmp_path / "notes.txt").write_text("not a frame")
    names = _images.image_names(str(tmp_path))
    assert names == [f"f{i}.npy" for i in range(12)]
    frames, read = _images.read_frames(str(tmp_path))
    assert read == names and [int(f[0, 0, 0]) for f in frames] == list(range(12))
    assert sorted(["a10", "a2", "a01", "a1", "b", "a"], key=_images.natural_key) == ["a", "a01", "a1", "a2", "a10", "b"]
    assert depth_names(["f10.jpg", "f2.png"]) == ["f10.png", "f2.png"]
    assert depth_names(["a.png", "a.npy"]) == ["a.png.png", "a.npy.png"]  # one stem, two files: the whole names


@pytest.mark.quick
def test_sizes_follow_upstreams_crop_and_pad():
    # crop: 518 wide, the height by the aspect ratio to a multiple of 14, centre-cropped to 518 when taller
    assert resized_size(480, 640, 518, "crop") == (392, 518) and frame_size(480, 640, 518, "crop") == (392, 518)
    assert resized_size(640, 480, 518, "crop") == (686, 518) and frame_size(640, 480, 518, "crop") == (518, 518)
    # pad: the longer side 518, the other to a multiple of 14, then a white 518 square
    assert resized_size(640, 480, 518, "pad") == (518, 392) and frame_size(640, 480, 518, "pad") == (518, 518)
    assert resized_size(480, 640, 518, "pad") == (392, 518)
    assert batch_size_of([(480, 640), (300, 640)], 518, "crop") == (392, 518)
    assert resized_size(1, 1000, 56, "crop") == (14, 56)  # never below one patch


@pytest.mark.quick
def test_preprocess_crops_or_pads_with_white_and_never_stretches():
    black = [np.zeros((60, 80, 3), np.uint8), np.zeros((30, 80, 3), np.uint8), np.zeros((80, 60, 3), np.uint8)]
    crop = preprocess(black, 56, "crop")  # 56x42, 56x28 -> 14 + 7 white rows above and below, 56x70 cropped to 56
    assert crop.shape == (3, 3, 56, 56)
    expected = torch.ones(3, 3, 56, 56)
    expected[0, :, 7:49] = 0
    expected[1, :, 14:42] = 0
    expected[2] = 0
    assert torch.equal(crop, expected)
    pad = preprocess(black, 56, "pad")  # each a white square: 56x42 centred; 56x28; portrait 42 wide
    expected = torch.ones(3, 3, 56, 56)
    expected[0, :, 7:49] = 0
    expected[1, :, 14:42] = 0
    expected[2, :, :, 7:49] = 0
    assert torch.equal(pad, expected)
    same = preprocess(black[:1], 56, "crop")  # one size: no padding at all
    assert same.shape == (1, 3, 42, 56) and same.max() == 0
    with pytest.raises(ValueError, match="mode must be one of crop, pad, got 'stretch'"):
        preprocess(black, 56, "stretch")


@pytest.mark.quick
def test_progress_lines_say_the_time_so_far_and_left(capsys):
    p = _progress.Progress(4, "chunk", start=10.0, bar=False)
    assert p.line(0, now=10.0) == "0 of 4 chunks, 0.0 s so far"  # nothing done: no estimate yet
    assert p.line(1, now=12.0) == "1 of 4 chunks, 2.0 s so far, about 6.0 s left"
    assert p.line(4, now=18.0) == "4 of 4 chunks, 8.0 s so far"
    q = _progress.Progress(3, "chunk", start=0.0, after_first=True, bar=False)  # the first step came after set-up work
    q.step(1, "chunk 0", now=100.0)
    assert q.line(2, now=110.0) == "2 of 3 chunks, 1 min 50 s so far, about 10.0 s left"
    assert capsys.readouterr().out == "  chunk 0 (1 of 3 chunks, 1 min 40 s so far)\n"
    assert _progress.seconds(3725) == "1 h 02 min"


@pytest.mark.quick
def test_progress_of_many_units_prints_about_the_lines_asked_for(capsys):
    p = _progress.Progress(95, "frame", start=0.0, lines=10, bar=False)
    for done in range(1, 96):
        p.step(done, now=float(done))
    printed = capsys.readouterr().out.splitlines()
    assert [int(line.split()[0]) for line in printed] == [10, 20, 30, 40, 50, 60, 70, 80, 90, 95]
    assert printed[0] == "  10 of 95 frames, 10.0 s so far, about 1 min 25 s left" and printed[-1].endswith("so far")
    reader = __import__("reconstruct").reading_progress()
    for done in range(1, 4):
        reader(done, 3)  # a few frames: nothing said
    assert capsys.readouterr().out == ""


def test_progress_is_a_tqdm_bar_when_asked_and_tqdm_is_there(capsys):
    pytest.importorskip("tqdm")
    p = _progress.Progress(2, "variant", bar=True)
    p.step(1, "dense")
    p.step(2, "paper")
    p.close()
    out, err = capsys.readouterr()
    assert out == "" and "2/2" in err


def test_reconstruct_keeps_each_frame_under_its_own_name(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(11):
        _images.write_png(str(frames / f"f{i}.png"), np.full((30, 40, 3), 20 * i, np.uint8))
    run = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "examples", "reconstruct.py"),
            "--images",
            str(frames),
            "--out",
            str(tmp_path / "out"),
            "--width",
            "28",
            "--run",
            "stream",
            "--chunk-size",
            "4",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    record = json.loads((tmp_path / "out" / "cameras.json").read_text())
    assert [f["image"] for f in record["frames"]] == [f"f{i}.png" for i in range(11)]
    assert [f["depth"] for f in record["frames"]] == [f"depth/f{i}.png" for i in range(11)]
    assert sorted(os.listdir(tmp_path / "out" / "depth")) == sorted(f"f{i}.png" for i in range(11))
    assert "chunk 1: frames up to 8 of 11 (2 of 3 chunks," in run.stdout and "left)" in run.stdout
