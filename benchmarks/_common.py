"""Shared bits of the benchmark scripts: import paths, model configurations, machine description.

Not part of the library. The scripts import the project from the repository root and the
reference VGGT (random weights, upstream's module tree) from tests/reference_vggt.py.
"""

from __future__ import annotations

import hashlib
import os
import platform
import subprocess
import sys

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
    from reference_vggt import VGGT

    if device is None:
        return VGGT(**config).eval()
    with __import__("torch").device(device):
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
        info["git_head"] = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10
        ).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        info["git_head"] = "unknown"
    for name in ("flash_descriptor_attn.py", "patch_vggt.py"):
        try:
            with open(os.path.join(REPO_ROOT, name), "rb") as f:
                local = f.read()
            head = subprocess.run(["git", "show", f"HEAD:{name}"], cwd=REPO_ROOT, capture_output=True, timeout=10).stdout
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
