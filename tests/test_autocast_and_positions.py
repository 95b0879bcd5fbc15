"""Every entry point under autocast (how VGGT runs on a GPU), and the chunked modes with positions
that differ per frame."""

from __future__ import annotations

import copy

import pytest
import torch
from compat import cpu_bf16_attention
from conftest import KEYS, make_images, make_model, rel, run

from patch_vggt import get_aggregator, infer_vggt, patch_vggt, stream_vggt

STREAM = dict(chunk_size=3, retain_every=2, ratio=2)  # the streaming-equivalent mode: the same, keyframes off


def autocast(dtype):
    return torch.autocast("cpu", dtype=dtype)


def under(dtype, fn):
    with torch.no_grad(), autocast(dtype), cpu_bf16_attention():
        out = fn()
    return {k: out[k].float() for k in KEYS}


def worst(got: dict, ref: dict) -> float:
    return max(rel(got[k], ref[k]) for k in KEYS)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_every_entry_point_runs_under_autocast_and_equals_its_own_reference_within_the_dtype_rounding(dtype):
    """Judged as flash-attention judges a fast path: a chunked or streamed result under autocast is as close to its
    unchunked (streaming-equivalent) result under the same autocast as rounding in that dtype puts the unchunked result
    from float32. Before: stream_vggt raised on its second chunk ("the memory holds torch.float32 tokens")."""
    model, images = make_model(), make_images(1, 8)
    paper = patch_vggt(copy.deepcopy(model), ratio=2, keyframe_every=3)
    one = under(dtype, lambda: paper(images))
    rounding = worst(one, run(paper, images))  # the unchunked result's own distance from float32
    assert 0 < rounding < 0.1
    chunked = patch_vggt(copy.deepcopy(model), ratio=2, keyframe_every=3, frames_per_chunk=3)
    exact = run(paper, images)
    for got in (
        under(dtype, lambda: chunked(images)),
        under(dtype, lambda: infer_vggt(paper, images, frames_per_chunk=3)),
    ):
        # two roundings in one dtype differ by up to twice either's distance from float32, and are as accurate
        assert worst(got, one) <= 2 * rounding
        assert worst(got, exact) <= 1.5 * rounding

    equivalent = patch_vggt(copy.deepcopy(model), keyframes=False, **STREAM)
    reference = under(dtype, lambda: equivalent(images))
    rounding = worst(reference, run(equivalent, images))
    for store in ("tokens", "kv"):
        streamed = under(dtype, lambda store=store: stream_vggt(model, images, store=store, **STREAM))
        assert worst(streamed, reference) <= 2 * rounding, store
        with torch.no_grad(), autocast(dtype), cpu_bf16_attention():  # resumed: one chunk and a pending frame, the rest
            first = stream_vggt(model, images[:, :4], store=store, **STREAM)
            rest = stream_vggt(model, images[:, 4:], store=store, resume=first.state, **STREAM)
        assert rel(rest["depth"].float(), streamed["depth"][:, 4:]) <= 2 * rounding, store


def test_a_memory_restored_from_a_narrower_dtype_is_refused():
    """A bfloat16 model's state resumed by a float32 model: its memory cannot hold the chunk's tokens exactly."""
    model, images = make_model(), make_images(1, 6)
    with cpu_bf16_attention():
        narrow = stream_vggt(make_model(dtype=torch.bfloat16), images[:, :3].to(torch.bfloat16), **STREAM).state
    with pytest.raises(ValueError, match="torch.bfloat16"):
        stream_vggt(model, images[:, 3:], resume=narrow, **STREAM)


# -- positions that differ per frame ---------------------------------------------------------------------


def per_frame_positions(model):
    """The model's position getter, each frame's grid shifted by its index modulo 3: positions differ per frame."""
    agg = get_aggregator(model)
    grid = agg.position_getter
    agg.position_getter = lambda n, h, w, device: (
        grid(n, h, w, device) + (torch.arange(n, device=device) % 3)[:, None, None]
    )
    return model


@pytest.mark.parametrize("patched", [False, True])
def test_chunked_modes_are_exact_with_positions_that_differ_per_frame(patched):
    """Before: frames_per_chunk and infer_vggt (even unpatched) gave every frame frame 0's positions, 0.3 off."""
    model = per_frame_positions(make_model())
    if patched:
        patch_vggt(model, ratio=2, keyframe_every=3)
    images = make_images(1, 7)
    ref = run(model, images)
    for mode in ("device", "recompute"):
        assert worst(infer_vggt(model, images, frames_per_chunk=3, intermediates=mode), ref) < 1e-5, mode
    if patched:
        patch_vggt(model, ratio=2, keyframe_every=3, frames_per_chunk=3)
        assert worst(run(model, images), ref) < 1e-5


def test_a_hook_that_changes_positions_in_place_is_seen_by_the_chunked_mode():
    """A global block's pre-hook adding 1 to pos in place: the rope map made from the positions before it is stale, so
    the rope runs on what the hook left (before: 0.35 off), with autograd's version counter and in inference mode."""
    model = patch_vggt(make_model(), ratio=2)

    def shift(module, args, kwargs):
        kwargs["pos"].add_(1)

    get_aggregator(model).global_blocks[0].register_forward_pre_hook(shift, with_kwargs=True)
    images = make_images(1, 7)
    ref = run(model, images)
    patch_vggt(model, ratio=2, frames_per_chunk=3)
    assert worst(run(model, images), ref) < 1e-5
    with torch.inference_mode():  # no version counter: any block hook turns the map off
        out = model(images)
    assert worst(out, ref) < 1e-5


def test_chunked_modes_keep_the_rope_map_for_positions_alike_per_frame(monkeypatch):
    """The fallback costs nothing where positions are alike: the model's rope is still called once per forward on a
    basis, not per chunk (a getter that materialises its grid, as upstream's does, is compared once)."""
    import patch_vggt as library

    made = []
    original = library.RopeMap.__init__
    monkeypatch.setattr(library.RopeMap, "__init__", lambda self, *a: (made.append(1), original(self, *a))[1])
    model = patch_vggt(make_model(), ratio=2, frames_per_chunk=3)
    agg = get_aggregator(model)
    grid = agg.position_getter
    agg.position_getter = lambda n, h, w, device: grid(n, h, w, device).clone()  # materialised: compared
    run(model, make_images(1, 7))
    assert made  # the map was made
    made.clear()
    per_frame_positions(model)
    run(model, make_images(1, 7))
    assert not made  # positions differ: no map, the rope per chunk


def test_a_stream_refuses_positions_that_differ_per_frame():
    model = per_frame_positions(make_model())
    with pytest.raises(ValueError, match="same positions"):
        stream_vggt(model, make_images(1, 6), **STREAM)


def test_infer_vggt_is_exact_with_a_frame_block_hook_that_changes_positions_in_place():
    """Before: every chunk took the first rows of the positions, so the hook shifted them once per chunk (0.17 off)."""
    model = make_model()

    def shift(module, args, kwargs):
        kwargs["pos"].add_(1)

    get_aggregator(model).frame_blocks[1].register_forward_pre_hook(shift, with_kwargs=True)
    images = make_images(1, 6)
    ref = run(model, images)
    for mode in ("device", "cpu"):
        assert worst(infer_vggt(model, images, frames_per_chunk=2, intermediates=mode), ref) < 1e-5, mode
    with pytest.warns(UserWarning, match="run twice"):
        infer_vggt(model, images, frames_per_chunk=2, intermediates="recompute")
