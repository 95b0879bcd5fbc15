"""What the benchmark scripts share: import paths, model configurations, the variants and how each
runs, the CSV files, interleaved timing, the FLOP count, the paper's figures, the machine description.

Not part of the library. The scripts import the project from the repository root and the
reference VGGT (random weights, upstream's module tree) from tests/reference_vggt.py. A script
imports this module and benchmarks/_memory.py, never another script. torch and the library are
imported by the functions that use them, so that a script that only reads a CSV starts without them.
"""

from __future__ import annotations

import csv
import gc
import hashlib
import math
import os
import platform
import statistics
import subprocess
import sys
import time

BENCH_DIR = os.path.dirname(os.path.abspath(__file__))
REPO_ROOT = os.path.dirname(BENCH_DIR)
for _p in (REPO_ROOT, os.path.join(REPO_ROOT, "tests")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

# VGGT-1B-sized reference model: C=1024, 24 frame + 24 global blocks, 16 heads, patch 14, and a
# ViT-L-sized encoder (24 blocks of width 1024) as patch_embed. Heads are the reference's (small).
VGGT_1B = dict(img_size=518, patch_size=14, embed_dim=1024, depth=24, num_heads=16, patch_embed="vit", encoder_depth=24)
VGGT_1B_IMAGE = (392, 518)  # H, W -> 28 x 37 patch grid

# A tiny model with the same structure, for smoke tests (runs in milliseconds on CPU).
TINY = dict(img_size=112, patch_size=14, embed_dim=64, depth=2, num_heads=4, patch_embed="vit", encoder_depth=1)
TINY_IMAGE = (112, 112)  # 8 x 8 patch grid


def build_vggt(config: dict, device=None):
    """The reference VGGT with random weights, built on `device` (e.g. "meta"), in eval mode."""
    import torch
    from reference_vggt import VGGT

    if device is None:
        return VGGT(**config).eval()
    with torch.device(device):
        return VGGT(**config).eval()


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return platform.processor() or "unknown"


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:12]


def code_version() -> dict:
    """Git HEAD and, for the two library files, whether the working copy differs from HEAD.

    Read-only: `git rev-parse` and `git show`, never `git status` (which may write the index)."""
    info = {}
    try:
        info["git_head"] = (
            subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10
            ).stdout.strip()
            or "unknown"
        )
    except (OSError, subprocess.SubprocessError):
        info["git_head"] = "unknown"
    for name in ("flash_descriptor_attn.py", "patch_vggt.py"):
        try:
            with open(os.path.join(REPO_ROOT, name), "rb") as f:
                local = f.read()
            head = subprocess.run(
                ["git", "show", f"HEAD:{name}"], cwd=REPO_ROOT, capture_output=True, timeout=10
            ).stdout
            info[name] = _sha(local) + ("" if head == local else " (modified vs HEAD)")
        except (OSError, subprocess.SubprocessError):
            info[name] = "unknown"
    return info


def describe_machine() -> dict:
    import torch

    return dict(
        cpu=cpu_model(),
        cores=os.cpu_count(),
        torch=torch.__version__,
        threads=torch.get_num_threads(),
        python=platform.python_version(),
        **code_version(),
    )


def preset_options(preset: str, depth: int) -> dict:
    """patch_vggt options for a preset on a model with `depth` global blocks: the release presets'
    layers 9..19 are those of a 24-layer VGGT, so another depth (the tiny smoke tests) gets the
    same fraction of its layers."""
    if preset == "paper" or depth == 24:
        return dict(preset=preset)
    return dict(preset=preset, layers=range(round(9 * depth / 24), round(20 * depth / 24)))


def kv_length(frames: int, height: int, width: int, patch_start_idx: int = 5, *, unit: bool = False, **options) -> int:
    """DescriptorAttention.kv_length (or, with unit=True, unit_length) for these options: the one
    formula of the key/value count, on a meta-device attention (nothing allocated)."""
    import torch

    from flash_descriptor_attn import DescriptorAttention, FrameLayout

    with torch.device("meta"):
        attn = DescriptorAttention(8, num_heads=1, **options)
    layout = FrameLayout(frames, height, width, patch_start_idx)
    return attn.unit_length(layout) if unit else attn.kv_length(layout)


def pyplot():
    """matplotlib.pyplot on the Agg backend, or None (with a note on stderr) when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed (pip install matplotlib): no plot", file=sys.stderr)
        return None
    return plt


# -- the variants ------------------------------------------------------------------------------------------------

# Every way of running the model that a benchmark measures; a script measures a subset (`variants`).
#   dense            model(images), unpatched
#   patched          model(images), patched with the given options (default: the paper's)
#   release          model(images), patched with the release preset (flashvggt.pt)
#   release-stream   stream_vggt(model, images) with the release-stream preset (flashvggt_stream.pt), unpatched model
#   drop-in          model(images), patched with the given options and frames_per_chunk=chunk
#   infer-device, infer-cpu, infer-recompute
#                    infer_vggt(model, images, frames_per_chunk=chunk, intermediates=...), model patched as `patched`
#   stream           stream_vggt(model, images) with the paper's options, unpatched model
#   stream-budget    the same with memory_budget=...
VARIANTS = (
    "dense",
    "patched",
    "release",
    "release-stream",
    "drop-in",
    "infer-device",
    "infer-cpu",
    "infer-recompute",
    "stream",
    "stream-budget",
)
CHUNKED = ("drop-in", "infer-device", "infer-cpu", "infer-recompute")  # the given options, frames in chunks


def variants(*names: str) -> tuple[str, ...]:
    """The named variants, in the order of VARIANTS."""
    unknown = [name for name in names if name not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}; expected some of {VARIANTS}")
    return tuple(name for name in VARIANTS if name in names)


def apply_variant(model, variant: str, options: dict | None = None, chunk: int = 32):
    """Patch `model` in place as `variant` needs it (see VARIANTS); the streams run on the unpatched model.
    options: patch_vggt's options of patched, drop-in and infer-* (default: the paper's)."""
    from patch_vggt import patch_vggt, unpatch_vggt

    unpatch_vggt(model)
    if variant == "release":
        patch_vggt(model, **preset_options("release", len(model.aggregator.global_blocks)))
    elif variant == "patched" or variant in CHUNKED:
        chunked = dict(frames_per_chunk=chunk) if variant == "drop-in" else {}
        patch_vggt(model, **(options or {}), **chunked)
    return model


def run_variant(model, variant: str, images, chunk: int = 32, memory_budget: int | None = None, host_allocator=None):
    """One forward of `variant` on a model that apply_variant prepared: what the call returns. host_allocator: passed
    to infer_vggt and stream_vggt (the buffers they keep in host memory)."""
    from patch_vggt import infer_vggt, stream_vggt

    if variant.startswith("infer-"):
        intermediates = variant.split("-", 1)[1]
        return infer_vggt(
            model, images, frames_per_chunk=chunk, intermediates=intermediates, host_allocator=host_allocator
        )
    streams = {
        "release-stream": preset_options("release-stream", len(model.aggregator.global_blocks)),
        "stream": {},
        "stream-budget": dict(memory_budget=memory_budget),
    }
    if variant in streams:
        return stream_vggt(model, images, host_allocator=host_allocator, **streams[variant])
    return model(images)


class RopeCalls:
    """Counts the calls of a model's rotary embeddings (upstream's reads int(positions.max()) on the host at each: a
    sync on a GPU) through a global module pre-hook, so that the modules themselves carry no hook (a hook on the rope
    turns the chunked modes' rope map off). `count` is the calls so far; `remove()` ends the counting."""

    def __init__(self, model):
        import torch

        self.ropes = {id(m) for m in model.modules() if type(m).__name__ == "RotaryPositionEmbedding2D"}
        self.count = 0
        self.handle = torch.nn.modules.module.register_module_forward_pre_hook(self._seen)

    def _seen(self, module, args):
        if id(module) in self.ropes:
            self.count += 1

    def remove(self):
        self.handle.remove()


# -- CSV files ---------------------------------------------------------------------------------------------------


def write_csv(path: str, rows: list[dict], columns: list | None = None) -> None:
    """rows as a CSV file, its folder made where missing. columns: by default every key of the rows, in the order in
    which the keys first appear."""
    if columns is None:
        columns = []
        for row in rows:
            columns += [key for key in row if key not in columns]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)


def _number(value: str):
    """A CSV cell as an int, a float, None (empty or "None") or the string itself."""
    if value in ("", "None"):
        return None
    try:
        return int(value)
    except ValueError:
        pass
    try:
        return float(value)
    except ValueError:
        return value


def read_csv(path: str) -> list[dict]:
    """The rows of a CSV file that write_csv wrote, numbers as numbers, empty cells as None."""
    with open(path, newline="") as f:
        return [{key: _number(value) for key, value in row.items()} for row in csv.DictReader(f)]


# -- timing ------------------------------------------------------------------------------------------------------


def interleaved(fns: dict, repeats: int, min_time: float, warmup: int = 1, max_repeats: int = 200) -> dict:
    """Median wall time (s) of each callable over rounds that call every callable once, in order."""
    gc.collect()
    first = {}
    for name, fn in fns.items():
        for _ in range(warmup):
            t = time.perf_counter()
            fn()
            first[name] = time.perf_counter() - t
    slowest = max(first.values()) if first else 0.0
    n = max(repeats, min(max_repeats, math.ceil(min_time / max(slowest, 1e-6))))
    times = {name: [] for name in fns}
    for _ in range(n):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return {name: dict(median=statistics.median(ts), min=min(ts), repeats=len(ts)) for name, ts in times.items()}


# -- FLOPs -------------------------------------------------------------------------------------------------------

PF = 1e15

# supplementary table tab:resources of the FlashVGGT paper (392x518 presumably; 1,000 images)
PAPER_FRAMES = (200, 400, 600, 800, 1000, 1200)
PAPER_PFLOPS_VGGT = dict(zip(PAPER_FRAMES, (4.24, 16.92, 38.04, 67.61, 105.61, None)))
PAPER_PFLOPS_FLASH = dict(zip(PAPER_FRAMES, (0.29, 1.10, 2.43, 4.30, 6.70, 9.62)))
PAPER_MEM_VGGT = dict(zip(PAPER_FRAMES, (18.50, 30.98, 43.45, 55.93, 68.40, None)))
PAPER_MEM_FLASH = dict(zip(PAPER_FRAMES, (16.97, 27.92, 38.83, 49.76, 60.68, 71.61)))


def count_flops(model, images) -> tuple[int, dict]:
    """Total FLOPs of one forward and FlopCounterMode's per-module {op: flops} table."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    # torch < 2.4 attributes FLOPs to modules only when it is given them; later versions always do
    old = tuple(int(v) for v in torch.__version__.split("+")[0].split(".")[:2]) < (2, 4)
    counter = FlopCounterMode(model, display=False) if old else FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        if old:
            _unhook_qkv(model)
        model(images)
    return counter.get_total_flops(), counter.get_flop_counts()


def _unhook_qkv(model) -> None:
    """torch < 2.4's FlopCounterMode(model) puts module hooks on every submodule. A hooked qkv is
    called as a module by DescriptorAttention (hooks may change its weight, as pruning does), not
    sliced by rows as a plain nn.Linear is: the counter would count a projection the library does
    not run. Remove the counter's hooks from the global attentions' qkv (nobody else hooks them here);
    their FLOPs count towards the attention anyway."""
    for block in model.aggregator.global_blocks:
        qkv = block.attn.qkv
        for hooks in (qkv._forward_pre_hooks, qkv._forward_hooks):
            hooks.clear()


def plot_flops(ax, rows: list[dict], paper: bool = True) -> None:
    """PFLOPs per forward against frames from flops.py's rows: dense, the paper and release presets, the paper's."""
    S = [r["frames"] for r in rows]
    ax.plot(S, [r["dense_flops"] / PF for r in rows], "o-", color="tab:red", label="dense VGGT (counted)")
    ax.plot(S, [r["patched_flops"] / PF for r in rows], "o-", color="tab:blue", label="paper preset, r=4 (counted)")
    if all(r.get("release_flops") for r in rows):
        ax.plot(S, [r["release_flops"] / PF for r in rows], "o-", color="tab:green", label="release preset (counted)")
    if paper:
        ps = [s for s in PAPER_FRAMES if PAPER_PFLOPS_VGGT[s] is not None]
        ax.plot(ps, [PAPER_PFLOPS_VGGT[s] for s in ps], "x", color="tab:red", markersize=9, mew=2, label="paper: VGGT")
        ax.plot(
            PAPER_FRAMES,
            [PAPER_PFLOPS_FLASH[s] for s in PAPER_FRAMES],
            "x",
            color="tab:blue",
            markersize=9,
            mew=2,
            label="paper: FlashVGGT",
        )
    ax.set_yscale("log")
    ax.set_xlabel("frames S (392x518)")
    ax.set_ylabel("PFLOPs per forward")
    ax.set_title("FLOPs, VGGT-1B-sized reference model")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
