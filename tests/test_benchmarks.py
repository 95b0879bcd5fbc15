"""Smoke tests of the benchmark scripts (benchmarks/): they run, and their output is well formed.

No timing is asserted. The two scripts run in subprocesses started together (their start-up,
mostly importing torch, overlaps); the error paths of gpu.py are checked in-process.
"""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import io
import json
import math
import os
import statistics
import subprocess
import sys

import pytest
import torch
from compat import CPU_BF16_SDPA, FAKE_CUDA, cpu_bf16_attention

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, "benchmarks")

# the smoke run's precision: gpu.py's default, bf16, where torch runs bf16 attention on this CPU
# under this ATEN_CPU_CAPABILITY (see compat.CPU_BF16_SDPA), else fp32
PRECISION = "bf16" if CPU_BF16_SDPA else "fp32"

EXPECTED_KEYS = {
    "bench",
    "status",
    "model",
    "variant",
    "frames",
    "height",
    "width",
    "tokens",
    "kv_len",
    "device",
    "device_name",
    "precision",
    "dtype",
    "threads",
    "time_ms",
    "time_ms_all",
    "repeats",
    "warmup",
    "weights_bytes",
    "max_memory_allocated_bytes",
    "max_memory_reserved_bytes",
    "torch",
    "pinned_host_peak_bytes",
    "sdpa_pinned",
}


@pytest.fixture(scope="module")
def scripts(tmp_path_factory):
    """Start `gpu.py --device cpu --tiny` and `flops.py --tiny --frames 8` side by side."""
    csv_path = str(tmp_path_factory.mktemp("flops") / "flops.csv")
    env = dict(os.environ, OMP_NUM_THREADS="1")  # a loaded 2-core machine: one thread is faster and steadier
    cmds = {
        "gpu": [
            sys.executable,
            os.path.join(BENCH, "gpu.py"),
            "--device",
            "cpu",
            "--tiny",
            "--threads",
            "1",
            "--precision",
            PRECISION,
            "--warmup-frames",  # a short warm-up (test_gpu_check_runs_a_warm_up_... checks what it runs)
            "5",
        ],
        "flops": [sys.executable, os.path.join(BENCH, "flops.py"), "--tiny", "--frames", "8", "--csv", csv_path],
    }
    procs = {
        k: subprocess.Popen(c, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for k, c in cmds.items()
    }
    results = {}
    try:
        for k, p in procs.items():
            out, err = p.communicate(timeout=900)
            results[k] = (p.returncode, out, err)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    results["flops_csv"] = csv_path
    return results


def _load_gpu_module():
    spec = importlib.util.spec_from_file_location("benchmarks_gpu", os.path.join(BENCH, "gpu.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run_gpu_main(argv):
    """gpu.main(argv) in this process: (return code, parsed stdout lines). Restores torch's threads."""
    gpu = _load_gpu_module()
    threads = torch.get_num_threads()
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()), cpu_bf16_attention():
            rc = gpu.main(argv)
    finally:
        torch.set_num_threads(threads)
    return rc, [json.loads(line) for line in out.getvalue().splitlines() if line.strip()]


def test_gpu_smoke_mode_prints_one_json_line_per_measurement(scripts):
    rc, out, err = scripts["gpu"]
    assert rc == 0, err
    lines = [line for line in out.splitlines() if line.strip()]
    records = [json.loads(line) for line in lines]  # every stdout line is JSON
    variants = (
        "dense",
        "patched",
        "release",
        "release-stream",
        "drop-in",
        "infer-device",
        "infer-cpu",
        "infer-recompute",
    )
    assert len(records) == 2 * len(variants)
    assert {(r["variant"], r["frames"]) for r in records} == {(v, s) for v in variants for s in (2, 4)}
    for r in records:
        assert EXPECTED_KEYS <= r.keys(), EXPECTED_KEYS - r.keys()
        assert r["status"] == "ok"
        assert r["bench"] == "vggt_forward" and r["model"] == "tiny" and r["device"] == "cpu"
        assert (
            r["dtype"] == {"bf16": "bfloat16", "fp32": "float32"}[PRECISION]
            and r["precision"] == PRECISION
            and r["threads"] == 1
        )
        # the format of the timings, never their size (a duration depends on the machine's load)
        assert r["repeats"] == len(r["time_ms_all"]) >= 1
        assert all(isinstance(t, float) and math.isfinite(t) for t in r["time_ms_all"])
        assert r["time_ms"] == pytest.approx(statistics.median(r["time_ms_all"]), rel=1e-9)
        assert r["max_memory_allocated_bytes"] is None  # no CUDA allocator on CPU
        assert r["weights_bytes"] > 0
        if r["variant"] == "dense":
            assert r["kv_len"] == r["tokens"]
        else:
            assert 0 < r["kv_len"] < r["tokens"]


def test_flops_script_counts_patched_below_dense(scripts):
    rc, out, err = scripts["flops"]
    assert rc == 0, err
    assert "FLOPs" in out
    with open(scripts["flops_csv"]) as f:
        (row,) = list(csv.DictReader(f))
    assert int(row["frames"]) == 8
    dense, patched = int(row["dense_flops"]), int(row["patched_flops"])
    assert 0 < patched < dense
    assert float(row["ratio_dense_patched"]) == pytest.approx(dense / patched)
    for name in ("dense", "patched", "release"):
        # the counted encoder + frame + global blocks equal the closed form, and the parts add up
        parts = ("encoder", "frame_blocks", "global_proj", "global_attn", "global_mlp")
        counted = sum(int(row[f"{name}_{p}"]) for p in parts)
        assert counted == pytest.approx(float(row[f"{name}_analytic"]), rel=1e-9)
        total = counted + sum(int(row[f"{name}_{p}"]) for p in ("heads", "aggregator_other", "other"))
        assert total == int(row[f"{name}_flops"])
        assert int(row[f"{name}_peak_bytes"]) > int(row[f"{name}_weights_bytes"]) > 0
    assert int(row["patched_global_attn"]) < int(row["dense_global_attn"])
    # the release's global attention: its descriptor layers plus its frame-local layers, nothing dense
    assert int(row["release_global_attn"]) == int(row["release_global_attn_descriptor"]) + int(
        row["release_global_attn_frame"]
    )
    assert int(row["release_global_attn_frame"]) > 0 and int(row["release_global_attn_dense"]) == 0
    assert int(row["patched_kv_len"]) < int(row["dense_kv_len"])
    assert int(row["patched_global_attn_working_set_bytes"]) < int(row["dense_global_attn_working_set_bytes"])


def test_gpu_reports_out_of_memory_and_skips_that_variant_at_larger_frames():
    rc, records = _run_gpu_main(
        [
            "--device",
            "cpu",
            "--tiny",
            "--threads",
            "1",
            "--frames",
            "2",
            "4",
            "--warmup",
            "0",
            "--warmup-frames",
            "5",
            "--repeats",
            "1",
            "--fail-at",
            "dense:2",
        ]
    )
    assert rc == 0
    status = {(r["variant"], r["frames"]): r["status"] for r in records}
    assert status == {
        ("dense", 2): "oom",
        ("dense", 4): "skipped",
        **{
            (v, s): "ok"
            for v in ("patched", "release", "release-stream", "drop-in", "infer-device", "infer-cpu", "infer-recompute")
            for s in (2, 4)
        },
    }
    oom = next(r for r in records if r["status"] == "oom")
    assert "out of memory" in oom["error"] and oom["time_ms"] is None
    for r in records:
        assert EXPECTED_KEYS <= r.keys()


def test_gpu_check_runs_a_warm_up_with_chunks_and_keyframes_and_writes_one_json(tmp_path, monkeypatch):
    """--check on CPU: the check forward of each variant at the warm-up size (sync debugging and the SDPA pin are
    CUDA's), its RoPE calls, and every record in --out; the warm-up size runs chunking and k-means."""
    import flash_descriptor_attn

    chosen = []
    original = flash_descriptor_attn.select_keyframes
    monkeypatch.setattr(
        flash_descriptor_attn,
        "select_keyframes",
        lambda f, k, *a, **kw: (chosen.append(f.shape[1]), original(f, k, *a, **kw))[1],
    )
    out = tmp_path / "gpu.json"
    rc, records = _run_gpu_main(
        [
            "--device",
            "cpu",
            "--tiny",
            "--threads",
            "1",
            "--frames",
            "2",
            "--warmup",
            "0",
            "--repeats",
            "1",
            "--chunk",
            "2",
            "--keyframe-every",
            "2",
            "--check",
            "--out",
            str(out),
            "--precision",
            "fp32",
        ]
    )
    assert rc == 0
    assert json.loads(out.read_text()) == records and len(records) == 9
    assert records[0]["variant"] == "bad keyframe" and records[0]["keyframe_check"] == "ok"
    for r in records[1:]:
        assert r["sync_check"] == "ok" and r["check_frames"] == 5 and r["sdpa_pinned"] is False
        assert r["rope_calls"] > 0 and r["pinned_host_peak_bytes"] is None  # (no CUDA: no page-locked memory)
    assert 5 in chosen  # k-means ran at the warm-up size (2 * chunk + 1 frames, 2 keyframes)


def test_gpu_meta_estimate_is_the_shared_count():
    """gpu.py --meta-estimate gives, per variant, benchmarks/_memory.py's count of that very call
    (weights and input included), which on real CPU tensors is the same number of bytes."""
    gpu = _load_gpu_module()
    import _common
    import _memory

    args = gpu.parse_args(["--device", "cpu", "--tiny", "--chunk", "2"])
    cfg = _common.TINY
    for variant in ("dense", "patched", "drop-in", "infer-recompute"):
        estimate = gpu.meta_estimate(cfg, variant, 5, 112, 112, args)
        torch.manual_seed(0)
        model = _common.build_vggt(cfg, "cpu").to(torch.bfloat16)
        images = torch.rand(1, 5, 3, 112, 112).to(torch.bfloat16)
        if variant in _common.CHUNKED:
            real = _memory.count_variant(model, images, variant, chunk=2)["total"]
        else:
            _common.apply_variant(model, variant)
            real = _memory.peak_memory(model, images)["total"]
        assert estimate == real, variant


@pytest.mark.skipif(not FAKE_CUDA, reason="this torch cannot make fake CUDA tensors without a GPU (torch 2.3.1)")
def test_gpu_counts_the_host_tensors_of_infer_cpu_on_emulated_cuda():
    """gpu.py's count of page-locked host memory, on emulated CUDA (the library's CUDA path on fake tensors):
    infer-cpu's host tensors are the layer outputs the heads read, frame and global halves of every frame; the
    others make none."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    gpu = _load_gpu_module()
    import _common

    host = {}
    with FakeTensorMode():
        model = _common.build_vggt(_common.TINY, "cuda")
        images = torch.empty(1, 6, 3, 112, 112, device="cuda")
        for variant in ("patched", "infer-device", "infer-cpu"):
            _common.apply_variant(model, variant, chunk=2)
            with torch.no_grad():
                host[variant] = gpu.host_tensor_bytes(
                    lambda variant=variant: _common.run_variant(model, variant, images, 2)
                )
    agg = model.aggregator
    tokens = 6 * (int(agg.patch_start_idx) + 8 * 8)  # 6 frames of an 8 x 8 grid
    layer = tokens * 2 * _common.TINY["embed_dim"] * 4  # frame and global halves, float32
    assert host == {"patched": 0, "infer-device": 0, "infer-cpu": len(agg.cached_layer_indices) * layer}


def test_memory_script_meta_count_equals_the_real_count_and_chunks_lower_the_peak():
    """benchmarks/memory.py on the tiny model: meta and real CPU tensors give the same bytes for
    every variant; with chunks of 2 at 9 frames, recompute and cpu hold less than the whole
    forward, drop-in no more."""
    if BENCH not in sys.path:
        sys.path.insert(0, BENCH)
    import memory

    meta = memory.sweep([9], tiny=True, chunk=2, device="meta", log=lambda *a: None)[0]
    real = memory.sweep([9], tiny=True, chunk=2, device="cpu", log=lambda *a: None)[0]
    for variant in memory.VARIANTS:
        assert meta[f"{variant}_peak_bytes"] == real[f"{variant}_peak_bytes"] > 0, variant
        assert meta[f"{variant}_outputs_bytes"] == real[f"{variant}_outputs_bytes"] > 0, variant
    assert meta["infer-cpu_host_bytes"] > 0 and meta["infer-device_host_bytes"] == 0
    whole = meta["patched_peak_bytes"]
    assert meta["drop-in_peak_bytes"] <= whole
    assert meta["infer-recompute_peak_bytes"] < whole and meta["infer-cpu_peak_bytes"] < whole
    assert meta["infer-cpu_peak_bytes"] < meta["infer-device_peak_bytes"]


def test_gpu_skips_measurements_beyond_the_time_budget():
    rc, records = _run_gpu_main(
        ["--device", "cpu", "--tiny", "--threads", "1", "--budget", "0", "--warmup-frames", "5"]
    )
    assert rc == 0
    assert len(records) == 16 and all(r["status"] == "skipped" and "budget" in r["reason"] for r in records)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message given when CUDA is missing")
def test_gpu_without_cuda_says_so_as_json():
    rc, records = _run_gpu_main(["--tiny"])
    assert rc == 2
    (r,) = records
    assert r["status"] == "error" and "CUDA is not available" in r["error"]


@pytest.mark.parametrize(
    "argv",
    [
        ["--frames", "0"],
        ["--height", "100"],
        ["--repeats", "0"],
        ["--budget", "-1"],
        ["--device", "cpu", "--threads", "0"],
        ["--precision", "fp8"],
        ["--fail-at", "dense"],
    ],
)
def test_gpu_rejects_bad_arguments(argv):
    gpu = _load_gpu_module()
    with contextlib.redirect_stderr(io.StringIO()), pytest.raises(SystemExit) as exc:
        gpu.parse_args(argv)
    assert exc.value.code == 2


def test_gpu_rejects_unknown_devices():
    rc, records = _run_gpu_main(["--device", "nonsense", "--tiny"])
    assert rc == 2 and records[0]["status"] == "error" and "nonsense" in records[0]["error"]


def test_seqpar_counts_equal_the_closed_form():
    """benchmarks/seqpar.py: the bytes counted on the collectives (gloo, 2 and 3 processes) equal
    the closed form used for the VGGT-1B-size table; it exits non-zero otherwise."""
    cmd = [
        sys.executable,
        os.path.join(BENCH, "seqpar.py"),
        "--only",
        "bytes",
        "--no-memory",
        "--frames",
        "200",
        "--ranks",
        "2",
    ]
    out = subprocess.run(
        cmd, cwd=ROOT, capture_output=True, text=True, timeout=900, env=dict(os.environ, OMP_NUM_THREADS="1")
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "counted == closed form in 20 of 20 cases" in out.stdout
    row = next(line for line in out.stdout.splitlines() if line.startswith("| 200 | 2 |"))
    assert float(row.split("|")[6].strip().rstrip("x")) > 10  # the dense baseline moves far more


def test_stream_memory_endless_mode_is_flat_with_a_budget(tmp_path):
    """--endless: one stream without and one with a budget; the budget's memory stops growing."""
    out = tmp_path / "endless.csv"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    run = subprocess.run(
        [
            sys.executable,
            os.path.join(BENCH, "stream_memory.py"),
            "--endless",
            "40",
            "--budget",
            "200",
            "--csv",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    rows = list(csv.DictReader(open(out)))
    free = [r for r in rows if r["budget"] == "none"]
    bound = [r for r in rows if r["budget"] == "200"]
    assert [int(r["frames"]) for r in free] == [int(r["frames"]) for r in bound] == list(range(4, 41, 4))
    tokens = [int(r["memory_tokens"]) for r in free]
    assert tokens == [64 + 21 * f for f in range(4, 41, 4)]  # 8x8 grid, ratio 2: 64 patches, units of 5 + 16
    assert [int(r["memory_tokens"]) for r in bound] == [min(200, t) for t in tokens]
    assert len({r["cache_bytes"] for r in bound[2:]}) == 1 and int(free[-1]["cache_bytes"]) > int(
        bound[-1]["cache_bytes"]
    )
    assert "ms/chunk, budget none" in run.stdout and "ms/chunk, budget 200" in run.stdout


def _accuracy_module():
    spec = importlib.util.spec_from_file_location("accuracy_bench", os.path.join(BENCH, "accuracy.py"))
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, BENCH)
    spec.loader.exec_module(module)
    return module


def test_accuracy_scenes_carry_depth_only_across_views():
    """A random-dot plane's first frame is the same image at every depth and slant (its texture is painted in that
    camera's pixels); a later frame is the first shifted by the disparity f * baseline / d; the depth maps unproject to
    points on the plane."""
    import numpy as np

    A = _accuracy_module()
    near = A.render_sequence(0, 5, 3, plane=(2.24, [0.0, 0.0, 1.0]))  # disparity 112 * 0.16 / 2.24 = 8 px per frame
    far = A.render_sequence(0, 5, 3, plane=(2.9, [0.3, -0.2, np.sqrt(1 - 0.13)]))
    drawn = A.render_sequence(0, 5, 3)
    assert near["images"].shape == (3, 3, A.H, A.W) and 0 <= near["images"].min() and near["images"].max() <= 1
    assert np.array_equal(near["images"][0], far["images"][0]) and np.array_equal(near["images"][0], drawn["images"][0])
    assert not np.allclose(near["images"][1], far["images"][1], atol=0.05)  # the other views differ
    assert np.abs(near["images"][1][:, :, : A.W - 8] - near["images"][0][:, :, 8:]).max() < 1e-6
    assert np.abs(near["images"][2][:, :, : A.W - 16] - near["images"][0][:, :, 16:]).max() < 1e-6
    for seq in (near, far, drawn):
        v, u = np.meshgrid(np.arange(A.H), np.arange(A.W), indexing="ij")
        rays = np.stack([(u - A.W / 2) / A.FOCAL, (v - A.H / 2) / A.FOCAL, np.ones(u.shape)], -1)
        points = seq["centres"][:, None, None] + seq["depth"][..., None] * rays
        assert np.abs(points @ seq["normal"] - seq["offset"]).max() < 1e-9
        assert A.DEPTHS[0] * 0.5 < seq["depth"].min() and seq["depth"].max() < A.DEPTHS[1] * 2


def test_accuracy_recovered_fraction():
    A = _accuracy_module()
    rows = [
        dict(variant="dense", mode="trained", abs_rel=0.05),
        dict(variant="v", mode="zero-shot", abs_rel=0.25),
        dict(variant="v", mode="ft-aggregator", abs_rel=0.10),
        dict(variant="v", mode="ft-lora", abs_rel=0.30),
        dict(variant="same", mode="zero-shot", abs_rel=0.05),
        dict(variant="same", mode="ft-aggregator", abs_rel=0.06),
        dict(variant="better", mode="zero-shot", abs_rel=0.04),
        dict(variant="better", mode="ft-aggregator", abs_rel=0.03),
    ]
    out = {r["variant"]: r for r in A.recovered(rows)}
    assert out["v"]["gap"] == pytest.approx(0.20)
    assert out["v"]["ft-aggregator recovered"] == pytest.approx(0.75)
    assert out["v"]["ft-lora recovered"] == pytest.approx(-0.25)  # a fine-tune that made it worse says so
    assert out["same"]["ft-aggregator recovered"] is None  # no gap: nothing to recover
    assert out["better"]["gap"] == pytest.approx(-0.01) and out["better"]["ft-aggregator recovered"] is None


def test_accuracy_fine_tune_depends_on_its_seed_alone():
    """A variant's fine-tune repeats whatever ran before it (the LoRA initialisation and the batches come from its
    seed), so that a run of some variants gives the rows of the full run."""
    pytest.importorskip("peft")
    A = _accuracy_module()
    scenes = []
    for i in range(2):
        seq = A.render_sequence(0, i)
        scenes.append(dict(images=torch.from_numpy(seq["images"]), depth=torch.from_numpy(seq["depth"])))
    torch.manual_seed(0)
    teacher = A.tiny_vggt(**A.MODEL).eval().requires_grad_(False)
    runs = []
    for noise in (1, 5):
        torch.rand(noise)  # the global generator elsewhere
        _, curve = A.fine_tune(teacher, A.VARIANTS["paper r=4"], scenes, scenes[:1], 2, 7, lora=True, every=1)
        runs.append([c["abs_rel"] for c in curve])
    assert runs[0] == runs[1] and runs[0][0] != runs[0][-1]


def test_accuracy_script_trains_evaluates_and_writes_its_table(tmp_path):
    run = subprocess.run(
        [
            sys.executable,
            os.path.join(BENCH, "accuracy.py"),
            "--train-scenes",
            "3",
            "--test-scenes",
            "1",
            "--steps",
            "2",
            "--finetune-steps",
            "2",
            "--curve-every",
            "1",
            "--variants",
            "no global attention,paper r=4,release-stream",
            "--no-lora",
            "--threads",
            "1",
            "--work",
            str(tmp_path / "work"),
            "--out",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    with open(tmp_path / "out" / "accuracy.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["variant"], r["mode"]) for r in rows] == [
        ("untrained", "initial"),
        ("dense", "trained"),
        ("no global attention", "zero-shot"),
        ("no global attention", "ft-aggregator"),
        ("paper r=4", "zero-shot"),
        ("paper r=4", "ft-aggregator"),
        ("release-stream", "zero-shot"),
        ("release-stream", "ft-aggregator"),
    ]
    assert all(math.isfinite(float(r[k])) for r in rows for k in ("abs_rel", "tau_1_25", "abs_rel_median_scaled"))
    with open(tmp_path / "out" / "accuracy_curves.csv") as f:
        curves = list(csv.DictReader(f))
    assert [int(c["step"]) for c in curves if c["variant"] == "paper r=4"] == [0, 1, 2]
    first = next(c for c in curves if c["variant"] == "paper r=4")  # step 0 is the zero-shot model
    assert float(first["abs_rel"]) == pytest.approx(float(rows[4]["abs_rel"]), rel=1e-9)
    record = json.loads((tmp_path / "out" / "accuracy.json").read_text())
    assert record["seed"] == 0 and record["train_seconds"] > 0 and len(record["rows"]) == 8
    assert [r["variant"] for r in record["recovered"]] == ["no global attention", "paper r=4", "release-stream"]
    saved = sorted(os.listdir(tmp_path / "work"))  # the trained weights and their record, reused by a second run
    assert len(saved) == 2 and saved[0].startswith("accuracy_dense_") and saved[1] == saved[0] + ".json"
