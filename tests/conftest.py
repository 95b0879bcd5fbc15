"""Pytest configuration: make `tests/` and the repository root importable."""

from __future__ import annotations

import os
import sys

_TESTS_DIR = os.path.dirname(os.path.abspath(__file__))
_REPO_ROOT = os.path.dirname(_TESTS_DIR)
for _p in (_TESTS_DIR, _REPO_ROOT):
    if _p not in sys.path:
        sys.path.insert(0, _p)


import pytest  # noqa: E402
import torch  # noqa: E402
from reference_vggt import Attention, RotaryPositionEmbedding2D, tiny_vggt  # noqa: E402

from flash_descriptor_attn import FrameLayout  # noqa: E402
from patch_vggt import get_aggregator, patch_vggt  # noqa: E402

# -- shared helpers (imported by the test modules: `from conftest import ...`) ---------------------------

KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


def make_model(seed=0, dtype=torch.float32, **kw):
    torch.manual_seed(seed)
    kw.setdefault("init_values", 1.0)  # global attention matters to the outputs
    return tiny_vggt(**kw).to(dtype).eval()


def make_images(B, S, h=3, w=4, dtype=torch.float32, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, S, 3, 14 * h, 14 * w, generator=g, dtype=dtype)


def run(model, images):
    with torch.no_grad():
        return {k: v for k, v in model(images).items() if k in KEYS}


def make_deep_model(config=None, seed=0, **kw):
    """The 3-layer reference VGGT with a ViT encoder that returns layers 0 and 2 (as upstream
    returns only its cached layers), patched with `config` (None: left dense)."""
    torch.manual_seed(seed)
    kw.setdefault("init_values", 1.0)  # global attention matters to the outputs
    model = tiny_vggt(depth=3, cached_layer_indices=[0, 2], patch_embed="vit", **kw).eval()
    if config is not None:
        patch_vggt(model, **config)
    return model


def assert_close(got, ref, tol=1e-5):
    """Every output of `ref` in `got`, of its shape, within `tol` of the output's largest value."""
    assert set(got) >= set(ref)
    for k in ref:
        assert got[k].shape == ref[k].shape, k
        err = ((got[k] - ref[k]).abs().max() / ref[k].abs().max().clamp_min(1e-12)).item()
        assert err <= tol, (k, err)


def assert_tensors_close(a, b, atol=1e-6, rtol=1e-5):
    """Same shape and dtype, and allclose (plain allclose: torch.testing.assert_close imports DTensor, about 1 s)."""
    assert a.shape == b.shape and a.dtype == b.dtype, (a.shape, b.shape, a.dtype, b.dtype)
    assert torch.allclose(a, b, atol=atol, rtol=rtol), (a - b).abs().max()


def rel(a, b):
    return ((a - b).norm() / b.norm().clamp_min(1e-30)).item()


def grad_error(got, ref) -> float:
    """The worst gradient error over parameters, each relative to its own gradient's norm or, for
    gradients that are zero up to rounding (the key norms' biases: softmax ignores a shift shared
    by all keys), to 1e-6 of the whole model's gradient norm: never to a tensor's own rounding
    noise. got, ref: dicts name -> gradient (or lists in the same order); None counts as zero."""
    names = list(ref) if isinstance(ref, dict) else range(len(ref))
    if isinstance(ref, dict):
        assert set(got) == set(ref), sorted(set(got) ^ set(ref))
    pairs = [(got[n], ref[n]) for n in names]
    pairs = [
        (torch.zeros_like(r) if g is None else g, torch.zeros_like(g) if r is None else r)
        for g, r in pairs
        if g is not None or r is not None
    ]
    total = torch.cat([r.detach().double().flatten() for _, r in pairs]).norm()
    return max(
        ((g.double() - r.double()).norm() / torch.maximum(r.double().norm(), 1e-6 * total)).item() for g, r in pairs
    )


def hook_count(model):
    mods = [get_aggregator(model), get_aggregator(model).patch_embed]
    mods += list(get_aggregator(model).global_blocks) + [b.attn for b in get_aggregator(model).global_blocks]
    return sum(len(m._forward_pre_hooks) + len(m._forward_hooks) for m in mods)


C, HEADS, PSI = 32, 4, 5


def make_inputs(B, S, h, w, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    P = PSI + h * w
    x = torch.randn(B, S * P, C, generator=g, dtype=dtype)
    rows, cols = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    grid = torch.stack([rows, cols], -1).reshape(h * w, 2) + 1
    frame = torch.cat([torch.zeros(PSI, 2, dtype=torch.long), grid])  # special tokens at (0, 0)
    pos = frame.repeat(S, 1)[None].expand(B, -1, -1).contiguous()
    return x, pos, FrameLayout(S, h, w, PSI)


def make_attention(h, w, dtype=torch.float32, fused=True, seed=0):
    torch.manual_seed(seed)
    rope = RotaryPositionEmbedding2D(frequency=100.0)
    rope.table_size = max(h, w) + 1
    attn = Attention(C, HEADS, qkv_bias=True, proj_bias=True, qk_norm=True, fused_attn=fused, rope=rope)
    with torch.no_grad():  # non-trivial norms so that a mix-up of q/k norms shows
        for p in attn.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return attn.to(dtype).eval()


# -- fixtures -------------------------------------------------------------------------------------------


@pytest.fixture(autouse=True)
def _fresh_compile_caches():
    """Each test compiles its own modules: forget earlier tests' compiled code (torch.compile
    recompiles a function only so many times per process before it gives up)."""
    yield
    dynamo = sys.modules.get("torch._dynamo")
    if dynamo is not None:
        dynamo.reset()
