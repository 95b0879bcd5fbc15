"""examples/finetune.py: distillation fine-tuning of a patched reference VGGT, in one process and under torchrun."""

from __future__ import annotations

import csv
import importlib.util
import os
import subprocess
import sys
import zlib

import numpy as np
import pytest
import torch
from reference_vggt import tiny_vggt

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "examples", "finetune.py")
DIST_ENV = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")

# small and quick: 56 px frames (4 x 4 patches), 2-4 frames, a fixed pool of 2 clips per rank
FAST = [
    "--model",
    "tiny",
    "--image-size",
    "56",
    "--min-frames",
    "2",
    "--max-frames",
    "4",
    "--batch-size",
    "2",
    "--clips",
    "2",
    "--lr",
    "1e-3",
    "--warmup",
    "3",
    "--eval-every",
    "0",
    "--log-every",
    "5",
    "--seed",
    "0",
]


def load_finetune():
    spec = importlib.util.spec_from_file_location("finetune_example", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def plain_model_loads(path: str) -> int:
    """Load a saved state dict into a plain, unpatched reference VGGT with strict=True; returns its size."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    model = tiny_vggt(img_size=56, init_values=1.0)
    model.load_state_dict(state, strict=True)
    assert set(state) == set(model.state_dict())
    return len(state)


@pytest.mark.quick
def test_loss_falls_and_checkpoint_loads_into_plain_vggt(tmp_path, monkeypatch, capsys):
    for name in DIST_ENV:
        monkeypatch.delenv(name, raising=False)
    out, curve = tmp_path / "student.pt", tmp_path / "curve.csv"
    ft = load_finetune()
    result = ft.main(FAST + ["--steps", "30", "--out", str(out), "--curve", str(curve)])

    losses = [row["loss"] for row in result["curve"]]
    assert len(losses) == 30 and all(np.isfinite(losses))
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last < 0.7 * first, f"distillation loss did not fall: first 5 steps {first:.5f}, last 5 {last:.5f}"

    with open(curve) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 30 and {"step", "frames", "loss", "lr", "elapsed"} <= set(rows[0])
    frames = [int(r["frames"]) for r in rows]
    assert min(frames) >= 2 and max(frames) <= 4
    lrs = [float(r["lr"]) for r in rows]
    assert lrs[0] < lrs[2] == pytest.approx(1e-3) and lrs[-1] < 0.05 * 1e-3  # warm-up, then cosine decay

    assert plain_model_loads(out) > 0
    assert "strict=True" in capsys.readouterr().out


def test_only_the_aggregator_trains():
    ft = load_finetune()
    args = ft.parse_args(["--image-size", "56"])
    model = ft.make_student(ft.build_model(args), args)
    trainable = {id(p) for p in ft.freeze_all_but_aggregator(model)}
    agg = model.aggregator
    assert trainable == {id(p) for p in agg.parameters()} - {id(p) for p in agg.patch_embed.parameters()}
    assert model.training and agg.training  # the aggregator checkpoints its blocks in train mode
    assert not agg.patch_embed.training and not model.depth_head.training


def _png(img: np.ndarray, filters) -> bytes:
    """A PNG (8-bit RGB) whose rows use the given filter types, to check the example's decoder."""
    h, w, c = img.shape
    x = img.astype(np.int32).reshape(h, w * c)
    rows, prev = [], np.zeros(w * c, np.int32)
    for y in range(h):
        f, line = filters[y % len(filters)], x[y]
        left = np.concatenate([np.zeros(c, np.int32), line[:-c]])
        ul = np.concatenate([np.zeros(c, np.int32), prev[:-c]])
        if f == 0:
            pred = np.zeros_like(line)
        elif f == 1:
            pred = left
        elif f == 2:
            pred = prev
        elif f == 3:
            pred = (left + prev) // 2
        else:
            p = left + prev - ul
            pa, pb, pc = abs(p - left), abs(p - prev), abs(p - ul)
            pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prev, ul))
        rows.append(bytes([f]) + ((line - pred) % 256).astype(np.uint8).tobytes())
        prev = line

    def chunk(kind: bytes, body: bytes) -> bytes:
        return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")

    head = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", head)
        + chunk(b"IDAT", zlib.compress(b"".join(rows)))
        + chunk(b"IEND", b"")
    )


def test_image_readers(tmp_path):
    ft = load_finetune()
    img = np.random.default_rng(0).integers(0, 256, (9, 7, 3), dtype=np.uint8)
    (tmp_path / "a.png").write_bytes(_png(img, [0, 1, 2, 3, 4]))
    (tmp_path / "b.ppm").write_bytes(b"P6\n# comment\n7 9\n255\n" + img.tobytes())
    np.save(tmp_path / "c.npy", img)
    import _images  # examples/_images.py, the readers finetune.py shares with the other examples (on the path now)

    np.testing.assert_array_equal(_images.read_png(str(tmp_path / "a.png")), img)
    np.testing.assert_array_equal(_images.read_pnm(str(tmp_path / "b.ppm")), img)
    frames = ft.load_frames(ft.parse_args(["--images", str(tmp_path)]), 28)
    assert frames.shape == (3, 3, 28, 28) and 0 <= frames.min() and frames.max() <= 1
    torch.testing.assert_close(frames[0], frames[1])
    torch.testing.assert_close(frames[0], frames[2])


def test_trains_on_a_directory_of_frames(tmp_path, monkeypatch):
    for name in DIST_ENV:
        monkeypatch.delenv(name, raising=False)
    rng = np.random.default_rng(1)
    for i in range(5):
        np.save(tmp_path / f"frame_{i:02d}.npy", rng.integers(0, 256, (60, 80, 3), dtype=np.uint8))
    ft = load_finetune()
    i = FAST.index("--clips")
    argv = FAST[:i] + FAST[i + 2 :]  # fresh windows every step
    result = ft.main(
        argv + ["--images", str(tmp_path), "--max-frames", "8", "--steps", "3", "--out", str(tmp_path / "s.pt")]
    )
    assert result["steps"] == 3 and all(row["frames"] <= 5 for row in result["curve"])  # capped at the 5 frames
    assert plain_model_loads(tmp_path / "s.pt") > 0


def test_torchrun_two_processes_gloo(tmp_path):
    out = tmp_path / "ddp.pt"
    env = {k: v for k, v in os.environ.items() if k not in DIST_ENV}
    env["OMP_NUM_THREADS"] = "1"
    # --standalone: torchrun binds its own rendezvous port (no free port picked here and raced for)
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        SCRIPT,
        *FAST,
        "--steps",
        "6",
        "--out",
        str(out),
        "--curve",
        str(tmp_path / "curve.csv"),
    ]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-4000:]
    assert "world_size=2" in proc.stdout and proc.stdout.count("world_size=") == 1  # rank 0 logs alone
    assert "identical on all 2 ranks" in proc.stdout  # DDP kept the replicas in step
    assert "strict=True" in proc.stdout
    assert plain_model_loads(out) > 0


def test_causal_stage_trains_with_the_streaming_equivalent_mode(tmp_path, monkeypatch):
    for name in DIST_ENV:
        monkeypatch.delenv(name, raising=False)
    ft = load_finetune()
    out = tmp_path / "causal.pt"
    result = ft.main(
        FAST + ["--stage", "causal", "--chunk-size", "2", "--retain-every", "1", "--steps", "20", "--out", str(out)]
    )
    losses = [row["loss"] for row in result["curve"]]
    assert np.mean(losses[-5:]) < np.mean(losses[:5])
    assert plain_model_loads(out) > 0


def test_a_warmup_longer_than_the_run_is_said_in_one_line(capsys):
    ft = load_finetune()
    assert ft.warmup_warning(30, 30, 3e-4) is None and ft.warmup_warning(300, 30, 3e-4) is None
    assert ft.warmup_warning(10, 30, 3e-4) == (
        "warning: --warmup 30 is longer than --steps 10: the learning rate "
        "only reaches 1.00e-04 of --lr 3.00e-04 and never decays; pass --warmup "
        "10 or less"
    )
    ft.parse_args(["--steps", "10"])  # the default --warmup 30
    err = capsys.readouterr().err
    assert err.startswith("warning: --warmup 30 is longer than --steps 10") and len(err.strip().splitlines()) == 1
    ft.parse_args(["--steps", "10", "--warmup", "10"])
    assert capsys.readouterr().err == ""


@pytest.mark.quick
def test_the_loss_summary_compares_steps_that_do_not_overlap():
    ft = load_finetune()
    curve = [dict(loss=v) for v in (4.0, 2.0)]
    assert ft.loss_summary(curve) == ("training loss: first step 4.00000 -> last step 2.00000 (50.0 % lower)", 4.0, 2.0)
    line, first, last = ft.loss_summary([dict(loss=float(v)) for v in range(7, 0, -1)])  # 7 steps: 3 against 3
    assert line.startswith("training loss: mean of first 3 steps 6.00000 -> mean of last 3 steps 2.00000")
    assert (first, last) == (6, 2)
    assert ft.loss_summary([dict(loss=float(v)) for v in range(20)])[1:] == (2.0, 17.0)  # 5 against 5
    one = "training loss after its one step: 0.50000 (nothing to compare it with)"
    assert ft.loss_summary([dict(loss=0.5)]) == (one, 0.5, 0.5)


def test_a_folder_of_one_frame_is_refused_before_any_work(tmp_path, capsys):
    np.save(tmp_path / "only.npy", np.zeros((28, 28, 3), np.uint8))
    ft = load_finetune()
    with pytest.raises(SystemExit) as exit:
        ft.parse_args(["--images", str(tmp_path)])
    err = capsys.readouterr().err
    assert exit.value.code == 2 and "holds 1 frame (only.npy): training needs at least 2" in err
    assert "Traceback" not in err


def test_two_steps_train_and_summarise_as_two(tmp_path, monkeypatch, capsys):
    for name in DIST_ENV:
        monkeypatch.delenv(name, raising=False)
    result = load_finetune().main(FAST + ["--steps", "2", "--out", str(tmp_path / "s.pt")])
    out = capsys.readouterr().out
    assert result["steps"] == 2 and "training loss: first step" in out and "first 5 steps" not in out
    assert result["first"] == result["curve"][0]["loss"] and result["last"] == result["curve"][1]["loss"]
