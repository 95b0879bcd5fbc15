"""What the first GPU run needs, checked on CPU and on emulated CUDA: kept stream chunks hold only what they show, the
copies' order, the chunked modes' rope through its per-position map, the resize as a matmul, float32 keyframe
features, and the counts of benchmarks/launches.py."""

from __future__ import annotations

import functools
import importlib.util
import os
import types

import pytest
import torch
from compat import FAKE_CUDA, cpu_bf16_attention
from conftest import assert_close, make_images, make_model, run

from flash_descriptor_attn import DescriptorAttention, FrameLayout, RopeMap
from patch_vggt import _Copies, _positions, infer_vggt, patch_vggt, stream_vggt

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")


def held(obj) -> dict:
    """storage -> bytes of every tensor reachable from obj through containers, partials, bound methods and instance
    attributes (not through functions' globals or modules)."""
    stack, seen, found = [obj], set(), {}
    while stack:
        o = stack.pop()
        if id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(o, torch.Tensor):
            found[o.untyped_storage()._cdata] = o.untyped_storage().nbytes()
            continue
        if isinstance(o, (types.FunctionType, types.BuiltinFunctionType, types.ModuleType, type, torch.nn.Module)):
            continue
        if isinstance(o, dict):
            stack.extend(o.values())
        elif isinstance(o, (list, tuple, set, frozenset)):
            stack.extend(o)
        elif isinstance(o, functools.partial):
            stack.extend([o.func, *o.args, *o.keywords.values()])
        elif isinstance(o, types.MethodType):
            stack.append(o.__self__)
        if hasattr(o, "__dict__"):
            stack.append(vars(o))
    return found


# -- kept stream chunks ---------------------------------------------------------------------------------


def test_kept_chunk_predictions_of_a_long_budgeted_stream_hold_their_outputs_only():
    model = make_model()
    opts = dict(chunk_size=3, retain_every=1, ratio=2, memory_budget=40)
    kept, states = [], []
    out = stream_vggt(
        model,
        make_images(1, 60),
        keep_outputs=False,
        on_chunk=lambda i, p: (kept.append(p), states.append(p.state)),
        **opts,
    )
    outputs = sum(v.untyped_storage().nbytes() for p in kept for v in p.values())
    state = sum(held(out.state).values())
    assert len(kept) == 20 and state > 0
    assert sum(held(kept).values()) <= outputs + state  # before: every chunk's memory, 20 states
    assert sum(held(kept).values()) == outputs
    assert states[5]["frames"] == 18  # taken inside on_chunk, a state is the user's to keep
    with pytest.raises(ValueError, match="only while on_chunk runs"):
        _ = kept[0].state
    assert out.state["frames"] == 60


def test_stream_predictions_given_to_on_chunk_are_its_own_copies_on_the_output_device():
    model = make_model()
    images = make_images(1, 7)
    seen = {}
    out = stream_vggt(model, images, chunk_size=3, on_chunk=lambda i, p: seen.__setitem__(i, p), output_device="cpu")
    assert sorted(seen) == [0, 1, 2] and seen[0]["depth"].device.type == "cpu"
    whole = torch.cat([seen[i]["depth"] for i in range(3)], dim=1)
    assert torch.equal(whole, out["depth"]) and whole.untyped_storage()._cdata != out["depth"].untyped_storage()._cdata


# -- the copies' order (the CUDA side stream's, on CPU) -----------------------------------------------------


def test_copies_issue_the_next_chunk_before_handing_out_this_one():
    copies, calls = _Copies(torch.device("cpu")), []
    chunks = [(0, 2), (2, 4), (4, 5)]
    got = []
    for _bound, value in zip(chunks, copies.ahead(lambda a, b: (calls.append((a, b)), torch.arange(a, b))[1], chunks)):
        got.append(value.tolist())
        assert calls[: len(got) + 1] == chunks[: len(got) + 1]  # the next chunk's load issued already
    assert got == [[0, 1], [2, 3], [4]] and calls == chunks


@pytest.mark.parametrize("intermediates", ["device", "cpu", "recompute"])
def test_infer_equals_the_model_and_gives_on_chunk_its_own_copies(intermediates):
    model = patch_vggt(make_model(), keyframe_every=3)
    images = make_images(1, 7)
    seen = {}
    out = infer_vggt(
        model,
        images,
        frames_per_chunk=3,
        intermediates=intermediates,
        output_device="cpu",
        on_chunk=lambda i, p: seen.__setitem__(i, p),
    )
    assert_close(out, run(model, images))
    depth = torch.cat([seen[i]["depth"] for i in sorted(seen)], dim=1)
    assert torch.equal(depth, out["depth"]) and depth.untyped_storage()._cdata != out["depth"].untyped_storage()._cdata


# -- the rope's per-position map, the resize as a matmul, float32 features ------------------------------------


def test_the_rope_map_is_the_models_rope_and_calls_it_once():
    model = make_model()
    agg = model.aggregator
    layout = FrameLayout(6, 3, 4, int(agg.patch_start_idx))
    pos, _ = _positions(agg, 6, layout, torch.device("cpu"))  # (6, P, 2), alike per frame
    calls = []
    agg.rope.register_forward_pre_hook(lambda *a: calls.append(1))
    rope_map = RopeMap(agg.rope, pos[0])
    torch.manual_seed(0)
    for rows in (pos[1:4], pos.view(1, -1, 2), pos.view(2, -1, 2)):  # whole frames: the map
        q = torch.randn(rows.shape[0], 4, rows.shape[1], 8, dtype=torch.float64)
        torch.testing.assert_close(rope_map(q, rows), agg.rope(q, rows), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(rope_map.rotate(q), agg.rope(q, rows), rtol=1e-12, atol=1e-12)
    assert len(calls) == 1 + 2 * 3  # the basis once, then the references
    rows = torch.tensor([0, 7, 3, 16])  # groups of tokens at these of a frame's positions (a key set's units)
    q = torch.randn(2, 4, 3 * len(rows), 8, dtype=torch.float64)
    at = pos[0][rows].repeat(3, 1)[None].expand(2, -1, -1)
    torch.testing.assert_close(rope_map.rotate(q, rows), agg.rope(q, at), rtol=1e-12, atol=1e-12)
    calls.clear()
    with pytest.raises(ValueError, match="whole frames"):  # not whole frames: refused, never a wrong rotation
        rope_map.rotate(torch.randn(1, 4, pos.shape[1] + 1, 8))
    with pytest.raises(ValueError, match=r"\(P, 2\)"):
        RopeMap(agg.rope, pos)


def test_the_resize_is_the_matmul_of_torchs_resize():
    torch.manual_seed(0)
    layout = FrameLayout(3, 7, 5, 5)
    patches = torch.randn(2, 3, 35, 16, dtype=torch.float64)
    grid = patches.reshape(6, 7, 5, 16).permute(0, 3, 1, 2)
    for resize, expected in (
        ("bilinear", torch.nn.functional.interpolate(grid, size=(2, 1), mode="bilinear", align_corners=False)),
        ("area", torch.nn.functional.adaptive_avg_pool2d(grid, (2, 1))),
    ):
        attn = DescriptorAttention(16, num_heads=2, ratio=3, resize=resize)
        nearest, weights = attn.resize_weights(layout, dtype=torch.float64)
        got = attn.descriptors(patches, layout, nearest, weights)
        torch.testing.assert_close(got, expected.permute(0, 2, 3, 1).reshape(2, 3, 2, 16), rtol=1e-12, atol=1e-12)


def test_keyframe_features_are_float32_for_a_bf16_model():
    dtypes = []

    def selector(features, k):
        dtypes.append(features.dtype)
        return torch.arange(1, k + 1).expand(features.shape[0], k)

    for chunk in (None, 2):  # the loop's features, and key_values' per-chunk features
        dtypes.clear()
        model = patch_vggt(
            make_model(dtype=torch.bfloat16), keyframe_every=2, keyframe_selector=selector, frames_per_chunk=chunk
        )
        with cpu_bf16_attention():
            run(model, make_images(1, 5, dtype=torch.bfloat16))
        assert dtypes and all(d == torch.float32 for d in dtypes), dtypes


# -- launches, RoPE calls, transfers and host reads on emulated CUDA ------------------------------------------


def _launches():
    spec = importlib.util.spec_from_file_location("benchmarks_launches", os.path.join(BENCH, "launches.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.skipif(not FAKE_CUDA, reason="this torch cannot make fake CUDA tensors without a GPU (torch 2.3.1)")
def test_chunked_modes_on_emulated_cuda_read_nothing_on_the_host_and_call_the_rope_once_per_forward():
    """32 chunks, as S = 1000 in chunks of 32. Before: drop-in 15.6x the patched launches, infer 18.2x; RoPE calls
    25x (202 against 8). Now the rope's work is one call a forward (plus the key/value projections) and each chunk
    launches its blocks' kernels only (benchmarks/RESULTS.md has the VGGT-1B-sized counts)."""
    launches = _launches()
    rows = {r["variant"]: r for r in launches.count_all(launches.VARIANTS, 64, tiny=True, chunk=2)}
    assert all(r["host_reads"] == "none" for r in rows.values()), {v: r["host_reads"] for v, r in rows.items()}
    assert all(r["blocking_transfers"] == 0 for r in rows.values())
    assert rows["infer-cpu"]["async_transfers"] > 0  # the 'cpu' intermediates, both ways
    patched = rows["patched"]
    for variant, bound in (("drop-in", 5), ("infer-device", 8), ("infer-cpu", 8)):
        assert rows[variant]["launches"] <= bound * patched["launches"], (
            variant,
            rows[variant]["launches"],
            patched["launches"],
        )
        assert rows[variant]["rope_calls"] <= 2 * patched["rope_calls"], variant
