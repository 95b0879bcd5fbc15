"""examples/evaluate.py: variants against dense VGGT or a ground truth, on tiny frames (the
random-weight reference model)."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import subprocess
import sys
import xml.dom.minidom

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "examples", "evaluate.py")
sys.path.insert(0, os.path.join(ROOT, "examples"))

import _images  # noqa: E402
import metrics  # noqa: E402

_spec = importlib.util.spec_from_file_location(
    "evaluate_example", SCRIPT
)  # ("evaluate" may be another installed package)
evaluate = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(evaluate)

ERRORS = ("ape", "are", "rpe_trans", "rpe_rot", "abs_rel", "acc", "comp", "chamfer")
ACCURACIES = ("rra@5", "rta@5", "rra@15", "rta@15", "rra@30", "rta@30", "auc@30", "tau_1_25", "nc")


def png_frames(folder, n=5):
    """n random 80x60 PNG frames in `folder` (made): 56 wide, they are 56x42 (a 4x3 patch grid)."""
    folder.mkdir()
    g = np.random.default_rng(0)
    for i in range(n):
        _images.write_png(str(folder / f"{i:03d}.png"), (g.random((60, 80, 3)) * 255).astype(np.uint8))
    return folder


def flat(row):
    """Every scalar metric of a metrics.json row, by name."""
    return {
        k: v
        for group in ("pose", "pairs", "depth", "points")
        for k, v in row[group].items()
        if isinstance(v, (int, float)) and k not in ("pairs", "points", "scale")
    }


def run_main(capsys, *args):
    code = evaluate.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.quick
def test_presets_against_dense_write_a_table_metrics_and_a_plot(tmp_path):
    frames = png_frames(tmp_path / "frames")
    out = tmp_path / "eval"
    run = subprocess.run(
        [
            sys.executable,
            SCRIPT,
            "--images",
            str(frames),
            "--presets",
            "dense,paper",
            "--width",
            "56",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert "RANDOM weights" in run.stdout and "5 frames at 56x42" in run.stdout
    assert re.search(r"\[1/2\] dense: running model\(images\) \.\.\. done in [0-9.]+ s", run.stdout)
    assert re.search(r"\[2/2\] paper: running model\(images\) \.\.\. done in [0-9.]+ s", run.stdout)
    assert re.search(r"\n  1 of 2 variants, [0-9.]+ s so far, about [0-9.]+ s left\n", run.stdout)  # an estimate
    assert re.search(r"\n  2 of 2 variants, [0-9.]+ s so far\n", run.stdout)
    header = next(line for line in run.stdout.splitlines() if line.startswith("variant"))
    assert header.split() == [
        "variant",
        "time",
        "s",
        "peak",
        "RSS+",
        "APE",
        "ARE",
        "RPE-t",
        "RPE-r",
        "RRA@30",
        "RTA@30",
        "AUC@30",
        "AbsRel",
        "tau",
        "Acc",
        "Comp",
        "CD",
        "NC",
    ]
    dense_line = next(line for line in run.stdout.splitlines() if line.startswith("dense "))
    assert dense_line.split()[4:] == ["0"] * 4 + ["1"] * 3 + ["0", "1"] + ["0"] * 3 + ["1"]

    record = json.loads((out / "metrics.json").read_text())
    assert record["reference"] == "dense" and list(record["variants"]) == ["dense", "paper"]
    assert record["produced_by"]["presets"] == ["dense", "paper"] and record["produced_by"]["width"] == 56
    dense, paper = (flat(record["variants"][k]) for k in ("dense", "paper"))
    assert set(dense) == set(ERRORS + ACCURACIES)
    assert all(dense[k] == 0.0 for k in ERRORS) and all(dense[k] == 1.0 for k in ACCURACIES), dense  # exactly
    d = record["variants"]["dense"]
    assert set(d["pose"]["ape_per_frame"]) == {0.0} and set(d["depth"]["abs_rel_per_frame"]) == {0.0}
    assert d["memory_kind"] == "peak RSS+" and d["time_s"] > 0 and (d["memory_bytes"] is None or d["memory_bytes"] >= 0)
    assert all(math.isfinite(v) for v in paper.values()) and max(paper[k] for k in ERRORS) > 1e-3, paper
    assert len(record["variants"]["paper"]["pose"]["ape_per_frame"]) == 5

    svg = xml.dom.minidom.parse(str(out / "errors.svg"))
    assert len(svg.getElementsByTagName("polyline")) == 4  # two panels, a line per variant
    texts = [t.firstChild.data for t in svg.getElementsByTagName("text")]
    assert (
        "dense" in texts and "paper" in texts and any("APE" in t for t in texts) and any("Abs Rel" in t for t in texts)
    )
    assert str(out / "metrics.json") in run.stdout and str(out / "errors.svg") in run.stdout


def write_ground_truth(folder, extrinsic, K, values, scale, width, height):
    (folder / "depth").mkdir(parents=True)
    frames = [
        dict(image=f"{i:03d}.png", extrinsic=extrinsic[i].tolist(), intrinsic=K[i].tolist()) for i in range(len(values))
    ]
    (folder / "cameras.json").write_text(
        json.dumps(dict(width=width, height=height, depth_png_scale=scale, frames=frames))
    )
    for i, v in enumerate(values):
        _images.write_png(str(folder / "depth" / f"{i:05d}.png"), v.astype(np.uint16))


def test_ground_truth_metrics_equal_metrics_py_on_the_same_arrays(tmp_path, capsys, monkeypatch):
    from reconstruct import cameras, preprocess
    from reference_vggt import tiny_vggt

    S, H, W = 5, 42, 56
    frames = png_frames(tmp_path / "frames", n=S)
    g = np.random.default_rng(3)
    q = g.normal(size=(S, 4))
    R = cameras(torch.from_numpy(np.concatenate([np.zeros((S, 3)), q, np.ones((S, 2))], 1)), H, W)[0][:, :, :3].numpy()
    extrinsic = np.concatenate([R, g.normal(size=(S, 3, 1))], axis=2)
    K = np.tile(np.array([[50.0, 0, 28], [0, 48.0, 21], [0, 0, 1]]), (S, 1, 1))
    scale = 4.0 / 65535
    values = np.round((1.0 + 3.0 * g.random((S, H, W))) / scale).astype(np.int64)
    values[:, :10, :12] = 0  # no depth there
    write_ground_truth(tmp_path / "gt", extrinsic, K, values, scale, W, H)
    K2 = K.copy()
    K2[:, :2] *= 2  # the same ground truth at twice the size: each pixel 2x2, the intrinsics doubled
    write_ground_truth(tmp_path / "gt2", extrinsic, K2, values.repeat(2, 1).repeat(2, 2), scale, 2 * W, 2 * H)

    # what metrics.py gives on the same arrays: the dense model's outputs, the ground truth through its 16-bit PNGs
    torch.manual_seed(0)
    with torch.no_grad():
        out = tiny_vggt(depth=2, img_size=W).eval()(preprocess(_images.read_frames(str(frames))[0], W)[None])
    E, Kp = (x.numpy() for x in cameras(out["pose_enc"][0].double(), H, W))
    depth = out["depth"][0, ..., 0].float().numpy()  # float32 maps, as evaluate.py keeps them
    gt_depth, valid = (values * scale).astype(np.float32), values > 0
    want = {
        **metrics.pose_metrics(E, extrinsic),
        **metrics.pair_metrics(E, extrinsic),
        **metrics.depth_metrics(depth, gt_depth, valid=valid),
        **metrics.point_metrics(
            metrics.unproject(depth, E, Kp), metrics.unproject(gt_depth, extrinsic, K), valid=valid
        ),
    }

    for gt, pillow in (("gt", True), ("gt2", False)):  # with Pillow at the frames' size; numpy's PNG reader, resized
        if not pillow:
            monkeypatch.setattr(_images, "_pillow", lambda: None)
        code, stdout, err = run_main(
            capsys,
            "--images",
            frames,
            "--presets",
            "dense",
            "--width",
            W,
            "--ground-truth",
            tmp_path / gt,
            "--out",
            tmp_path / f"out_{gt}",
        )
        assert code == 0, err
        assert ("resized to 56x42 (nearest neighbour)" in stdout) == (gt == "gt2")
        record = json.loads((tmp_path / f"out_{gt}" / "metrics.json").read_text())
        assert record["reference"] == str(tmp_path / gt)
        got = flat(record["variants"]["dense"])
        assert set(got) == set(ERRORS + ACCURACIES)
        for k, v in got.items():
            assert v == pytest.approx(want[k], rel=1e-6, abs=1e-9), (gt, k, v, want[k])
        assert got["acc"] > 0 and got["ape"] > 0  # against a ground truth, dense is not exact
    monkeypatch.undo()

    # the wrong frame count: one error line, before any model is built
    write_ground_truth(tmp_path / "gt4", extrinsic[:4], K[:4], values[:4], scale, W, H)
    code, stdout, err = run_main(capsys, "--images", frames, "--width", W, "--ground-truth", tmp_path / "gt4")
    assert code == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, err
    assert "has 4 frames, 5 were read" in err and "RANDOM" not in stdout


def test_ground_truth_depth_maps_are_found_by_the_names_cameras_json_gives(tmp_path, capsys):
    """reconstruct.py writes depth/<frame>.png and records it per frame: frame i's map is the one its entry names (a
    frame without the entry: depth/NNNNN.png); a frame whose image name differs from the frame read is said."""
    S, H, W = 3, 42, 56
    (tmp_path / "gt" / "depth").mkdir(parents=True)
    E = np.tile(np.eye(4)[:3], (S, 1, 1))
    E[:, 0, 3] = np.arange(S)
    K = np.tile(np.array([[50.0, 0, 28], [0, 48.0, 21], [0, 0, 1]]), (S, 1, 1))
    names = ["f2.png", "f10.png", None]  # frame 2 without a "depth" entry: depth/00002.png
    frames = []
    for i, name in enumerate(names):
        values = np.full((H, W), 1000 * (i + 1), np.uint16)
        _images.write_png(str(tmp_path / "gt" / "depth" / (name or f"{i:05d}.png")), values)
        frame = dict(image=f"f{i}.png", extrinsic=E[i].tolist(), intrinsic=K[i].tolist())
        if name is not None:
            frame["depth"] = f"depth/{name}"
        frames.append(frame)
    frames[1]["image"] = "other.png"
    record = dict(width=W, height=H, depth_png_scale=0.001, frames=frames)
    (tmp_path / "gt" / "cameras.json").write_text(json.dumps(record))
    gt = evaluate.read_ground_truth(str(tmp_path / "gt"))
    assert [int(v[0, 0]) for v in gt["values"]] == [1000, 2000, 3000]
    assert gt["images"] == ["f0.png", "other.png", "f2.png"]

    (tmp_path / "frames").mkdir()
    for i in range(S):
        _images.write_png(str(tmp_path / "frames" / f"f{i}.png"), np.full((60, 80, 3), 50 * i, np.uint8))
    code, out, err = run_main(
        capsys,
        "--images",
        tmp_path / "frames",
        "--presets",
        "dense",
        "--width",
        W,
        "--ground-truth",
        tmp_path / "gt",
        "--out",
        tmp_path / "out",
    )
    assert code == 0, err
    assert (
        "note: 1 ground-truth frame(s) name another image than the frame compared with them (frame 1: f1.png, the "
        "ground truth's other.png)" in out
    )
    frames[1]["depth"] = 7
    record = dict(width=W, height=H, depth_png_scale=0.001, frames=frames)
    (tmp_path / "gt" / "cameras.json").write_text(json.dumps(record))
    with pytest.raises(evaluate.UserError, match=r"frames\[1\]\.depth must be a file name, got 7"):
        evaluate.read_ground_truth(str(tmp_path / "gt"))


def test_16_bit_pngs_read_with_and_without_pillow(tmp_path, monkeypatch):
    values = np.random.default_rng(0).integers(0, 65536, (9, 13)).astype(np.uint16)
    _images.write_png(str(tmp_path / "a.png"), values)  # filter 0 on every row
    paths = [tmp_path / "a.png"]
    Image = _images._pillow()
    if Image is not None:  # Pillow's encoder picks its own row filters (Sub, Up, Average, Paeth) on 2-byte pixels
        Image.fromarray(values).save(tmp_path / "b.png")
        paths.append(tmp_path / "b.png")
    for pillow in ([Image] if Image is not None else []) + [None]:
        monkeypatch.setattr(_images, "_pillow", lambda pillow=pillow: pillow)
        for path in paths:
            got = evaluate.read_png16(str(path))
            assert got.shape == (9, 13) and np.array_equal(got, values), (pillow, path)


def test_user_mistakes_are_one_error_line_before_any_model(tmp_path, capsys):
    frames = png_frames(tmp_path / "frames", n=2)
    (tmp_path / "empty").mkdir()
    (tmp_path / "badgt").mkdir()
    (tmp_path / "badgt" / "cameras.json").write_text("{not json")
    cases = [
        (["--images", frames, "--presets", "dense,fast"], "unknown 'fast'"),
        (["--images", frames, "--presets", ","], "no variant"),
        (["--images", tmp_path / "empty"], "no images"),
        (["--images", frames, "--ground-truth", tmp_path / "missing"], "is not a folder"),
        (["--images", frames, "--ground-truth", tmp_path / "empty"], "has no cameras.json"),
        (["--images", frames, "--ground-truth", tmp_path / "badgt"], "is not a cameras.json"),
        (["--images", frames, "--width", 50], "--width must be a positive multiple of 14"),
        (["--images", frames, "--vggt-checkpoint", tmp_path / "missing.pt"], "is not a file"),
    ]
    for args, want in cases:
        code, out, err = run_main(capsys, *args)
        assert code == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, (args, err)
        assert want in err and "Traceback" not in err and "RANDOM" not in out and "frames at" not in out, (args, err)
    assert "dense, paper, release, release-stream" in run_main(capsys, "--images", frames, "--presets", "x")[2]


def test_infer_and_stream_runs_give_finite_metrics(tmp_path, capsys):
    frames = png_frames(tmp_path / "frames", n=3)
    for run, extra in (("infer", ["--frames-per-chunk", "2"]), ("stream", ["--chunk-size", "2"])):
        code, out, err = run_main(
            capsys,
            "--images",
            frames,
            "--presets",
            "paper",
            "--width",
            56,
            "--run",
            run,
            *extra,
            "--out",
            tmp_path / run,
        )
        assert code == 0, err
        assert "[1/2] dense (reference): running model(images)" in out and f"[2/2] paper: running {run}_vggt" in out
        record = json.loads((tmp_path / run / "metrics.json").read_text())
        assert list(record["variants"]) == ["paper"] and record["reference_run"]["time_s"] > 0  # dense: reference only
        assert record["produced_by"]["run"] == run
        values = flat(record["variants"]["paper"])
        assert set(values) == set(ERRORS + ACCURACIES) and all(math.isfinite(v) for v in values.values()), (run, values)
        assert not any(line.startswith("dense ") for line in out.splitlines())


def test_help_is_clean(capsys):
    with pytest.raises(SystemExit) as exit:
        evaluate.parse_args(["--help"])
    text = capsys.readouterr().out
    assert exit.value.code == 0 and "--ground-truth" in text and "metrics.py" in text
    assert "(default: None)" not in text and not re.search(r"\S {4,}--\w", text)
    lines = text.splitlines()
    for i, line in enumerate(lines):  # an option alone on its line has its help on the next
        if re.match(r"^  (--[\w-]+)( \S+)?$", line) and not line.startswith("  --help"):
            assert i + 1 < len(lines) and lines[i + 1].startswith(" " * 10), line
