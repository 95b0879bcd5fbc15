"""The README's quickstart runs as documented (default path, made small)."""

from __future__ import annotations

import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_quickstart_default_path():
    cmd = [sys.executable, os.path.join(ROOT, "examples", "quickstart.py"), "--frames", "5", "--size", "56", "--repeats", "1"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    exact = re.search(r"r=1 vs dense.*?: (.*)", out.stdout).group(1)
    values = [float(v) for v in re.findall(r"[-+0-9.]+e[-+]\d+", exact)]
    assert len(values) == 5 and max(values) <= 1e-5
    compressed = re.search(r"paper \(r=4\) vs dense.*?: (.*)", out.stdout).group(1)
    assert max(float(v) for v in re.findall(r"[-+0-9.]+e[-+]\d+", compressed)) > 1e-6
    kv = re.search(r"dense (\d+), descriptor (\d+)", out.stdout)
    assert int(kv.group(2)) < int(kv.group(1))
    timing = re.search(r"dense [0-9.]+ s, patched [0-9.]+ s -> speed-up ([0-9.]+) \(([0-9.]+)x (faster|slower)\)", out.stdout)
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
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           os.path.join(ROOT, "examples", "multi_gpu.py"), "--frames", "7", "--size", "56", "--dim", "32", "--depth", "2",
           "--check", "--out", str(out)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT, env=env)
    assert run.returncode == 0, (run.stdout[-2000:], run.stderr[-3000:])
    assert "frames 0..3 of 7" in run.stdout and "frames 4..6 of 7" in run.stdout
    diffs = re.search(r"relative difference per output: (.*)", run.stdout).group(1)
    assert max(float(v) for v in re.findall(r"[-+0-9.]+e[-+]\d+", diffs)) <= 1e-5
    import torch

    saved = torch.load(out, weights_only=True)
    assert saved["depth"].shape == (1, 7, 56, 56, 1) and saved["pose_enc"].shape == (1, 7, 9)
