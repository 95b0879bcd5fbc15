"""The README's quickstart runs as documented (default path, made small)."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
needs_export_and_onnx = pytest.mark.skipif(
    not hasattr(torch.compiler, "is_exporting")
    or not all(importlib.util.find_spec(m) for m in ("onnx", "onnxruntime", "onnxscript")),
    reason="examples/export.py needs the newest torch's export and onnx, onnxruntime, onnxscript",
)


def test_quickstart_default_path():
    cmd = [
        sys.executable,
        os.path.join(ROOT, "examples", "quickstart.py"),
        "--frames",
        "5",
        "--size",
        "56",
        "--repeats",
        "1",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    exact = re.search(r"r=1 vs dense.*?: (.*)", out.stdout).group(1)
    values = [float(v) for v in re.findall(r"[-+0-9.]+e[-+]\d+", exact)]
    assert len(values) == 5 and max(values) <= 1e-5
    compressed = re.search(r"paper \(r=4\) vs dense.*?: (.*)", out.stdout).group(1)
    assert max(float(v) for v in re.findall(r"[-+0-9.]+e[-+]\d+", compressed)) > 1e-6
    kv = re.search(r"dense (\d+), descriptor (\d+)", out.stdout)
    assert int(kv.group(2)) < int(kv.group(1))
    timing = re.search(
        r"dense [0-9.]+ s, patched [0-9.]+ s -> speed-up ([0-9.]+) \(([0-9.]+)x (faster|slower)\)", out.stdout
    )
    assert timing, out.stdout
    # the words follow the speed-up the script printed (not timings re-read from rounded figures)
    assert timing.group(3) == ("faster" if float(timing.group(1)) >= 1 else "slower")


def test_quickstart_verdict_follows_the_printed_speedup():
    """Decided on the rounded speed-up it prints: equal-looking times never contradict the words."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("quickstart", os.path.join(ROOT, "examples", "quickstart.py"))
    quickstart = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(quickstart)
    assert quickstart.verdict(0.0124, 0.0126) == "speed-up 0.98 (1.02x slower)"
    assert quickstart.verdict(0.0120, 0.01204) == "speed-up 1.00 (1.00x faster)"  # rounds to 1.00: not "slower"
    assert quickstart.verdict(0.030, 0.010) == "speed-up 3.00 (3.00x faster)"
    assert quickstart.verdict(0.010, 0.025) == "speed-up 0.40 (2.50x slower)"


def test_multi_gpu_example_under_torchrun_on_cpu(tmp_path):
    """torchrun --nproc_per_node=2 examples/multi_gpu.py (gloo): rank 0 saves every frame's outputs,
    equal to one process on the whole sequence."""
    out = tmp_path / "outputs.pt"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        os.path.join(ROOT, "examples", "multi_gpu.py"),
        "--frames",
        "7",
        "--size",
        "56",
        "--dim",
        "32",
        "--depth",
        "2",
        "--check",
        "--out",
        str(out),
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT, env=env)
    assert run.returncode == 0, (run.stdout[-2000:], run.stderr[-3000:])
    assert "frames 0..3 of 7" in run.stdout and "frames 4..6 of 7" in run.stdout
    diffs = re.search(r"relative difference per output: (.*)", run.stdout).group(1)
    assert max(float(v) for v in re.findall(r"[-+0-9.]+e[-+]\d+", diffs)) <= 1e-5
    import torch

    saved = torch.load(out, weights_only=True)
    assert saved["depth"].shape == (1, 7, 56, 56, 1) and saved["pose_enc"].shape == (1, 7, 9)


EXAMPLES = ("quickstart", "finetune", "multi_gpu", "reconstruct", "evaluate")


def test_every_example_has_a_clean_help():
    """--help exits 0, shows each default once, leaves no option unexplained and joins no lines."""
    procs = {
        name: subprocess.Popen(
            [sys.executable, os.path.join(ROOT, "examples", f"{name}.py"), "--help"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name in EXAMPLES
    }  # side by side
    for name, proc in procs.items():
        text, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, (name, err[-2000:])
        assert "(default: None)" not in text and not re.search(r"default[^()]*\)\s*\(default", text), name
        assert not re.search(r"\S {4,}--\w", text), name  # no two lines of a command joined into one
        lines = text.splitlines()
        for i, line in enumerate(lines):  # an option alone on its line has its help on the next
            m = re.match(r"^  (--[\w-]+)( \S+)?$", line)
            if m and m.group(1) != "--help":
                assert i + 1 < len(lines) and lines[i + 1].startswith(" " * 10), (name, line)


def png_frames(folder, n=5):
    """n random 80x60 PNG frames in `folder` (made), written by the examples' own PNG writer."""
    sys.path.insert(0, os.path.join(ROOT, "examples"))
    import numpy as np
    from _images import write_png

    folder.mkdir()
    g = np.random.default_rng(0)
    for i in range(n):
        write_png(str(folder / f"{i:03d}.png"), (g.random((60, 80, 3)) * 255).astype(np.uint8))
    return folder


@pytest.mark.quick
def test_reconstruct_writes_a_point_cloud_cameras_and_depth_maps(tmp_path):
    import numpy as np

    frames = png_frames(tmp_path / "frames")
    from _images import read_png  # examples/ is on the path now

    out = tmp_path / "scene"
    run = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "examples", "reconstruct.py"),
            "--images",
            str(frames),
            "--out",
            str(out),
            "--width",
            "112",
            "--frames-per-chunk",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert "RANDOM weights" in run.stdout and "chunk 2: frames up to 5 of 5 (3 of 3 chunks" in run.stdout
    progress = r"chunk 1: frames up to 4 of 5 \(2 of 3 chunks, [0-9.]+ s so far, about [0-9.]+ s left\)"
    assert re.search(progress, run.stdout)
    ply = (out / "points.ply").read_bytes()
    header, body = ply.split(b"end_header\n", 1)
    count = int(re.search(rb"element vertex (\d+)", header).group(1))
    assert count > 0 and len(body) == count * 15  # 3 float32 + 3 uint8 a point
    assert b"property uchar red" in header
    import json

    cams = json.loads((out / "cameras.json").read_text())
    assert (cams["width"], cams["height"]) == (112, 84) and len(cams["frames"]) == 5
    extrinsic = np.array(cams["frames"][0]["extrinsic"])
    assert extrinsic.shape == (3, 4) and np.allclose(extrinsic[:, :3] @ extrinsic[:, :3].T, np.eye(3), atol=1e-6)
    depths = sorted(os.listdir(out / "depth"))
    assert depths == [f"{i:03d}.png" for i in range(5)]  # each under its frame's name, as cameras.json says
    assert [f["depth"] for f in cams["frames"]] == [f"depth/{i:03d}.png" for i in range(5)]
    assert read_png(str(out / "depth" / depths[0])).shape == (84, 112, 1)


def test_reconstruct_runs_a_plain_forward(tmp_path):
    """--run forward keeps the model's tensors (its pose_enc_list, a list, is left out) and writes the same files."""
    frames = png_frames(tmp_path / "frames")
    out = tmp_path / "scene"
    run = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "examples", "reconstruct.py"),
            "--images",
            str(frames),
            "--out",
            str(out),
            "--width",
            "56",
            "--run",
            "forward",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert (out / "points.ply").exists() and len(os.listdir(out / "depth")) == 5


def test_reconstruct_streams_under_a_memory_budget(tmp_path):
    frames = png_frames(tmp_path / "frames")
    cmd = [
        sys.executable,
        os.path.join(ROOT, "examples", "reconstruct.py"),
        "--images",
        str(frames),
        "--width",
        "112",
        "--run",
        "stream",
        "--chunk-size",
        "2",
    ]
    # 112x84: an 8x6 grid, r = 4: units of 5 + 2 tokens; a chunk of 2 keeps one frame: 48 + 7 = 55 tokens at least
    runs = {
        budget: subprocess.Popen(
            cmd + ["--out", str(tmp_path / str(budget)), "--memory-budget", str(budget)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for budget in (55, 54)
    }
    out, err = runs[55].communicate(timeout=600)  # the floor itself: the script's early check agrees with stream_vggt's
    assert runs[55].returncode == 0, err[-3000:]
    assert "chunk 2: frames up to 5 of 5" in out and (tmp_path / "55" / "points.ply").exists()
    out, err = runs[54].communicate(timeout=600)  # refused before any frame is decoded: one error line
    refusal = (
        "error: --memory-budget 54 is below one chunk's memory at 112x84 "
        "(55 tokens: frame 0's anchor and the units a chunk of 2 frames retains); "
        "pass --memory-budget 55 or more"
    )
    assert runs[54].returncode == 2 and err.strip() == refusal and out == ""


@pytest.mark.quick
def test_reconstruct_unprojects_depth_through_the_cameras():
    """Each unprojected pixel, projected again with the camera (K (R x + t)), lands on that pixel at that depth."""
    sys.path.insert(0, os.path.join(ROOT, "examples"))
    import math

    import torch
    from reconstruct import cameras, unproject

    angle = 0.3
    q = torch.tensor(
        [0.0, math.sin(angle / 2), 0.0, math.cos(angle / 2)], dtype=torch.float64
    )  # about y, real part last
    pose = torch.cat(
        [torch.tensor([0.1, -0.2, 0.5], dtype=torch.float64), q, torch.tensor([1.0, 1.2], dtype=torch.float64)]
    )[None]
    extrinsic, K = cameras(pose, 8, 10)
    R, t = extrinsic[0, :, :3], extrinsic[0, :, 3]
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(
        R[[0, 2]][:, [0, 2]],
        torch.tensor([[math.cos(angle), math.sin(angle)], [-math.sin(angle), math.cos(angle)]], dtype=torch.float64),
        atol=1e-12,
    )
    depth = 1.0 + torch.rand(1, 8, 10, dtype=torch.float64)
    points = unproject(depth, extrinsic, K)[0]  # (8, 10, 3)
    cam = points.reshape(-1, 3) @ R.T + t  # camera frame
    pixels = cam @ K[0].T
    uv = pixels[:, :2] / pixels[:, 2:]
    v, u = torch.meshgrid(torch.arange(8, dtype=torch.float64), torch.arange(10, dtype=torch.float64), indexing="ij")
    assert torch.allclose(uv, torch.stack([u, v], dim=-1).reshape(-1, 2), atol=1e-9)
    assert torch.allclose(cam[:, 2], depth.reshape(-1), atol=1e-12)


# -- reading frames: one reader for every example ------------------------------------------------------------


def _png(path, img, filters):
    """A PNG of img (H, W, C) uint8 with the given filter type per row (the PNG spec's filters, encoded here)."""
    import struct
    import zlib

    import numpy as np

    h, w, c = img.shape
    x, rows = img.astype(np.int32), []
    for y in range(h):
        line = x[y].reshape(-1)
        a = np.concatenate([np.zeros(c, np.int32), line[:-c]])
        b = x[y - 1].reshape(-1) if y else np.zeros_like(line)
        ul = np.concatenate([np.zeros(c, np.int32), b[:-c]])
        p = a + b - ul
        paeth = np.where(
            (abs(p - a) <= abs(p - b)) & (abs(p - a) <= abs(p - ul)), a, np.where(abs(p - b) <= abs(p - ul), b, ul)
        )
        pred = [0 * line, a, b, (a + b) // 2, paeth][filters[y]]
        rows.append(bytes([filters[y]]) + ((line - pred) % 256).astype(np.uint8).tobytes())

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    head = struct.pack(">IIBBBBB", w, h, 8, {1: 0, 3: 2, 4: 6}[c], 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", head)
        + chunk(b"IDAT", zlib.compress(b"".join(rows)))
        + chunk(b"IEND", b"")
    )


def test_the_numpy_png_reader_undoes_every_filter_whole_rows_or_diagonals_at_a_time(tmp_path):
    import numpy as np

    sys.path.insert(0, os.path.join(ROOT, "examples"))
    from _images import read_png

    g = np.random.default_rng(0)
    for c in (1, 3, 4):
        img = g.integers(0, 256, (23, 17, c), dtype=np.uint8)
        for filters in ([0] * 23, [1] * 23, [2] * 23, [3] * 23, [4] * 23, list(g.integers(0, 5, 23)), [2] * 22 + [1]):
            _png(tmp_path / "f.png", img, filters)
            assert np.array_equal(read_png(str(tmp_path / "f.png")), img), (c, filters)


@pytest.mark.quick
def test_read_image_gives_a_writable_rgb_array_with_or_without_pillow(tmp_path, monkeypatch):
    import numpy as np

    sys.path.insert(0, os.path.join(ROOT, "examples"))
    import _images

    img = np.random.default_rng(1).integers(0, 256, (9, 7, 3), dtype=np.uint8)
    _png(tmp_path / "a.png", img, [4] * 9)
    readers = [None] + ([_images._pillow()] if _images._pillow() is not None else [])
    for pillow in readers:
        monkeypatch.setattr(_images, "_pillow", lambda pillow=pillow: pillow)
        got = _images.read_image(str(tmp_path / "a.png"))
        assert got.flags.writeable and got.dtype == np.uint8 and np.array_equal(got, img)
    monkeypatch.setattr(_images, "_pillow", lambda: None)
    (tmp_path / "b.jpg").write_bytes(b"not read")
    try:
        _images.image_names(str(tmp_path))
    except ValueError as err:
        assert "needs Pillow (pip install pillow)" in str(err)
    else:
        raise AssertionError("a JPEG without Pillow must be refused before reading")


def test_a_video_reads_with_pyav_or_opencv(tmp_path):
    import pytest

    av = pytest.importorskip("av")
    import numpy as np

    sys.path.insert(0, os.path.join(ROOT, "examples"))
    from _images import read_frames

    path = str(tmp_path / "clip.mp4")
    with av.open(path, "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for i in range(6):
            frame = av.VideoFrame.from_ndarray(np.full((48, 64, 3), 40 * i, np.uint8), format="rgb24")
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    frames, names = read_frames(video=path, every=2)
    assert len(frames) == 3 and frames[0].shape == (48, 64, 3) and names == ["frame00000", "frame00002", "frame00004"]


def test_user_errors_are_one_line_before_any_work(tmp_path):
    frames = png_frames(tmp_path / "frames", n=2)
    bad = tmp_path / "model.pt"
    import torch

    torch.save({"aggregator.camera_token": torch.zeros(1, 2, 1, 64)}, bad)  # another model's checkpoint
    script = os.path.join(ROOT, "examples", "reconstruct.py")
    cases = [
        (["--images", str(tmp_path)], "no images"),
        (["--images", str(frames), "--vggt-checkpoint", str(bad)], "is not VGGT-1B's model.pt"),
        (["--images", str(frames), "--vggt-checkpoint", str(tmp_path / "missing.pt")], "is not a file"),
        (["--images", str(frames), "--flashvggt-checkpoint", str(bad)], "goes with --vggt-checkpoint"),
        (["--video", str(tmp_path / "missing.mp4")], ""),
    ]
    procs = [
        (
            args,
            want,
            subprocess.Popen(
                [sys.executable, script, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            ),
        )
        for args, want in cases
    ]
    for args, want, proc in procs:
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, (args, err)
        assert want in err and "Traceback" not in err and "frames at" not in out, (args, err)
    finetune = os.path.join(ROOT, "examples", "finetune.py")
    for args, want in (
        (["--preset", "release"], "is for VGGT-1B's 24 layers"),
        (["--vggt-checkpoint", str(bad)], "is not VGGT-1B's model.pt"),
        (["--images", str(tmp_path)], "no images"),
    ):
        run = subprocess.run([sys.executable, finetune, *args], capture_output=True, text=True, timeout=600)
        assert run.returncode == 2 and want in run.stderr and "Traceback" not in run.stderr, (args, run.stderr)


def test_cameras_json_records_what_produced_it(tmp_path):
    import json

    frames = png_frames(tmp_path / "frames", n=3)
    run = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "examples", "reconstruct.py"),
            "--images",
            str(frames),
            "--out",
            str(tmp_path / "scene"),
            "--width",
            "56",
            "--run",
            "stream",
            "--chunk-size",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    made = json.loads((tmp_path / "scene" / "cameras.json").read_text())["produced_by"]
    assert made["preset"] == "paper" and made["run"] == "stream" and made["chunk_size"] == 2 and made["width"] == 56
    assert made["memory_budget"] is None and made["frames_per_chunk"] is None and made["source"] == str(frames)


@needs_export_and_onnx
def test_the_export_command(tmp_path):
    out = tmp_path / "model.onnx"
    cmd = [sys.executable, os.path.join(ROOT, "examples", "export.py"), "--frames", "2..8", "--keyframe-every", "3"]
    cmd += ["--layers", "2", "--width", "56", "--height", "42", "--repeats", "1", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert out.is_file() and "checker passed; one graph" in done.stdout
    keyframes = [int(k) for k in re.findall(r"S =\s+\d+ \(k = (\d+)\)", done.stdout)]
    assert len(keyframes) >= 3 and 0 in keyframes and max(keyframes) > 0  # both sides of a keyframe boundary
    assert "onnxruntime" in done.stdout and "largest difference" in done.stdout
