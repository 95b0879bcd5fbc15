"""The chunked modes share one engine: frames_per_chunk and infer_vggt run the same chunked global layer, and the rope
reaches the blocks as an argument (a RopeMap made once a forward), so that a compiled chunked model calls the rope
no more often, and breaks its graph no more often, than the unchunked one, even with a rope that reads its positions
on the host (as upstream's does). And the buffers infer_vggt keeps in host memory come from the caller's allocator."""

from __future__ import annotations

import pytest
import torch
from compat import DYNAMO_BUILDS_DATACLASSES
from conftest import assert_close, make_images, make_model, run
from reference_vggt import RotaryPositionEmbedding2D

import patch_vggt as library
from flash_descriptor_attn import DescriptorAttention, FrameLayout, RopeMap
from patch_vggt import get_aggregator, infer_vggt, patch_vggt, stream_vggt


class HostSizedRope(RotaryPositionEmbedding2D):
    """Reads the largest position on the host at every call, as upstream's rope does to size its table: a graph break
    under torch.compile for each call."""

    calls = 0

    def forward(self, tokens, positions):
        type(self).calls += 1
        if int(positions.max()) < 0:
            raise ValueError("negative positions")
        return super().forward(tokens, positions)


def with_host_sized_rope(model):
    agg = get_aggregator(model)
    agg.rope = HostSizedRope(frequency=agg.rope.base_frequency)
    for block in [*agg.frame_blocks, *agg.global_blocks]:
        block.attn.rope = agg.rope
    return model


def rope_calls(model, images) -> int:
    HostSizedRope.calls = 0
    run(model, images)
    return HostSizedRope.calls


# -- one chunked global layer -----------------------------------------------------------------------------------


def test_frames_per_chunk_and_infer_vggt_run_the_same_chunked_global_layer(monkeypatch):
    callers = []
    original = library._global_chunks

    def counted(call, *args):
        callers.append(call)
        yield from original(call, *args)

    monkeypatch.setattr(library, "_global_chunks", counted)
    model = make_model()
    images = make_images(1, 7)
    ref = run(model, images)
    assert not callers  # unchunked: the layer whole
    for mode in library.INTERMEDIATES:
        callers.clear()
        assert_close(infer_vggt(model, images, frames_per_chunk=3, intermediates=mode), ref)
        assert len(callers) >= len(get_aggregator(model).global_blocks), mode
    patch_vggt(model, ratio=1, frames_per_chunk=3)  # ratio 1: dense attention, queries in chunks
    callers.clear()
    assert_close(run(model, images), ref)
    assert len(callers) == len(get_aggregator(model).global_blocks)


# -- the rope map as an argument -------------------------------------------------------------------------------


@pytest.mark.parametrize("options", [dict(ratio=2, keyframe_every=3), dict(preset="release", layers=(1,))])
def test_the_chunked_modes_call_the_rope_once_a_forward_for_queries(options):
    """Eager: the map is the rope's one call for every query chunk of every layer (frame blocks too); a key/value
    set's positions are not one frame's, so its keys take one call of the rope a layer."""
    model = with_host_sized_rope(make_model(depth=2))
    images = make_images(1, 8)
    patch_vggt(model, **options)
    whole = rope_calls(model, images)
    ref = run(model, images)
    patch_vggt(model, **options, frames_per_chunk=2)
    assert rope_calls(model, images) <= whole
    assert_close(run(model, images), ref)
    assert rope_calls(model, images) <= 1 + 2  # before: per chunk, 2 per attention, and per piece of keys


@pytest.mark.skipif(
    not DYNAMO_BUILDS_DATACLASSES,
    reason="this torch's dynamo cannot build the layout (a dataclass) in a compiled region",
)
def test_a_compiled_chunked_model_breaks_its_graph_no_more_than_the_unchunked_one():
    """Before: the map was off under compile, so each chunk's rope synced (42 breaks against 19 on upstream VGGT)."""

    def graph_breaks(model, images) -> int:
        torch._dynamo.reset()
        with torch.no_grad():
            return torch._dynamo.explain(model)(images).graph_break_count

    images = make_images(1, 6)
    model = with_host_sized_rope(make_model())
    patch_vggt(model, ratio=2, keyframe_every=2)
    patched = graph_breaks(model, images)  # (no more than dense's: test_the_patch_adds_no_graph_break)
    patch_vggt(model, ratio=2, keyframe_every=2, frames_per_chunk=2)
    chunked = graph_breaks(model, images)
    assert 0 < chunked <= patched, (patched, chunked)  # (0: the rope's host read would not be seen)


def test_the_rope_map_is_an_argument_checked_by_the_attention():
    torch.manual_seed(0)
    rope = RotaryPositionEmbedding2D(frequency=100.0)
    attn = DescriptorAttention(16, num_heads=2, rope=rope, ratio=2).eval()
    layout = FrameLayout(3, 2, 3, 1)
    P = layout.tokens_per_frame
    grid = torch.stack(torch.meshgrid(torch.arange(2), torch.arange(3), indexing="ij"), -1).reshape(6, 2) + 1
    frame = torch.cat([torch.zeros(1, 2, dtype=torch.long), grid])  # (P, 2)
    pos = frame.repeat(3, 1)[None]
    x = torch.randn(1, 3 * P, 16)
    with torch.no_grad():
        ref = attn(x, pos, layout=layout)
        torch.testing.assert_close(attn(x, pos, layout=layout, rope_map=RopeMap(rope, frame)), ref)
        with pytest.raises(ValueError, match="this attention's rope"):
            attn(x, pos, layout=layout, rope_map=RopeMap(RotaryPositionEmbedding2D(), frame))
        with pytest.raises(ValueError, match="positions a frame"):
            attn(x, pos, layout=layout, rope_map=RopeMap(rope, frame[1:]))
        with pytest.raises(TypeError, match="RopeMap"):
            attn(x, pos, layout=layout, rope_map=frame)


def test_a_block_with_its_own_rope_gets_no_map_and_stays_exact(monkeypatch):
    model = make_model()
    images = make_images(1, 6)
    agg = get_aggregator(model)
    agg.global_blocks[1].attn.rope = RotaryPositionEmbedding2D(frequency=50.0)  # not the aggregator's
    ref = run(patch_vggt(model, ratio=2), images)
    made = []
    original = RopeMap.__init__

    def init(self, *args):
        made.append(1)
        original(self, *args)

    monkeypatch.setattr(RopeMap, "__init__", init)
    patch_vggt(model, ratio=2, frames_per_chunk=2)
    assert_close(run(model, images), ref)
    assert not made


# -- the caller's host buffers -------------------------------------------------------------------------------------


def test_infer_vggt_keeps_its_host_buffers_in_the_callers_allocator():
    model = make_model()
    images = make_images(1, 5)
    made = []

    def allocator(shape, dtype):
        made.append((shape, dtype))
        return torch.empty(shape, dtype=dtype)

    ref = infer_vggt(model, images, frames_per_chunk=2, intermediates="cpu")
    got = infer_vggt(model, images, frames_per_chunk=2, intermediates="cpu", host_allocator=allocator)
    assert made and all(dtype == torch.float32 for _, dtype in made)
    assert_close(got, {k: v for k, v in ref.items() if k != "pose_enc_list" and k != "images"}, tol=0)


@pytest.mark.parametrize(
    "allocator, error, match",
    [
        ("pinned", TypeError, "host_allocator must be None or a function"),
        (lambda shape, dtype: torch.empty(shape[1:], dtype=dtype), ValueError, "that shape and dtype"),
        (lambda shape, dtype: torch.empty(shape, dtype=torch.float64), ValueError, "that shape and dtype"),
        (lambda shape, dtype: None, ValueError, "got NoneType"),
    ],
)
def test_a_wrong_host_allocator_is_refused(allocator, error, match):
    model = make_model()
    images = make_images(1, 4)
    with pytest.raises(error, match=match):
        infer_vggt(model, images, frames_per_chunk=2, intermediates="cpu", host_allocator=allocator)
    if error is TypeError:
        with pytest.raises(error, match=match):
            stream_vggt(model, images, chunk_size=2, host_allocator=allocator)


# -- what a review of the above found ---------------------------------------------------------------------------


def test_a_hook_on_the_rope_turns_the_map_off():
    """The map calls the rope once, on a basis: a hook on the rope (here one that is not linear) would see that call
    and not the tokens'. Before: 0.26 off."""
    images = make_images(2, 5)
    outputs = []
    for chunk in (None, 3):
        model = patch_vggt(make_model(), ratio=2, frames_per_chunk=chunk)
        get_aggregator(model).rope.register_forward_hook(lambda module, args, out: out.tanh())
        outputs.append(run(model, images))
    assert_close(outputs[1], outputs[0])


def test_a_rope_map_of_other_positions_is_refused_on_the_cpu():
    torch.manual_seed(0)
    rope = RotaryPositionEmbedding2D(frequency=100.0)
    attn = DescriptorAttention(16, num_heads=2, rope=rope, ratio=2).eval()
    layout = FrameLayout(3, 2, 3, 1)
    grid = torch.stack(torch.meshgrid(torch.arange(2), torch.arange(3), indexing="ij"), -1).reshape(6, 2) + 1
    frame = torch.cat([torch.zeros(1, 2, dtype=torch.long), grid])  # (P, 2)
    pos = frame.repeat(3, 1)[None]
    x = torch.randn(1, 3 * frame.shape[0], 16)
    with torch.no_grad(), pytest.raises(ValueError, match="not the map's positions"):
        attn(x, pos, layout=layout, rope_map=RopeMap(rope, frame.flip(0)))
    other = pos.clone()
    other[0, 7:14] = other[0, 7:14].flip(0)  # the second frame's positions in another order
    with torch.no_grad(), pytest.raises(ValueError, match="not the map's positions"):
        attn(x, other, layout=layout, rope_map=RopeMap(rope, frame))
    rope_map = RopeMap(rope, frame)
    q = torch.randn(1, 2, 2 * frame.shape[0], 8)
    with pytest.raises(ValueError, match="not the map's positions"):
        rope_map(q, other[:, 7:21])


def test_the_rope_map_keeps_the_tokens_dtype_and_inference_apart():
    rope = RotaryPositionEmbedding2D(frequency=100.0)
    frame = torch.tensor([[0, 0], [1, 1], [1, 2], [2, 1], [2, 2]])
    rope_map = RopeMap(rope, frame)
    q = torch.randn(1, 2, 10, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        rotated = rope_map.rotate(q)
    assert rotated.dtype == torch.float32
    torch.testing.assert_close(rotated, rope(q, frame.repeat(2, 1)[None]))
    with torch.inference_mode():
        rope_map.rotate(q)
    q.requires_grad_(True)
    rope_map.rotate(q).sum().backward()  # (not the inference-mode map)
    assert q.grad is not None


@pytest.mark.parametrize(
    "make, match",
    [
        ("same", "an earlier buffer of this call holds"),
        ("expanded", "contiguous"),
    ],
)
def test_host_buffers_must_be_contiguous_and_their_own(make, match):
    pool = {}

    def allocator(shape, dtype):
        if make == "expanded":
            return torch.empty(shape[-1:], dtype=dtype).expand(shape)
        return pool.setdefault((shape, dtype), torch.empty(shape, dtype=dtype))  # one buffer per shape: shared

    with pytest.raises(ValueError, match=match):
        infer_vggt(make_model(), make_images(1, 5), frames_per_chunk=2, intermediates="cpu", host_allocator=allocator)


def test_infer_vggt_keeps_a_hooks_in_place_edit_of_the_positions_for_every_batch_item():
    """A frame block's forward hook adding 1 to its positions in place: model(images) keeps the edit for every later
    block. Before: with B = 2 each chunk's positions were a copy, and the edit was lost (0.24 off)."""
    model = make_model()

    def shift(module, args, kwargs, out):
        kwargs["pos"].add_(1)

    get_aggregator(model).frame_blocks[0].register_forward_hook(shift, with_kwargs=True)
    images = make_images(2, 5)
    ref = run(model, images)
    for mode in ("device", "cpu"):
        assert_close(infer_vggt(model, images, frames_per_chunk=2, intermediates=mode), ref)
    with pytest.warns(UserWarning, match="run twice"):
        infer_vggt(model, images, frames_per_chunk=2, intermediates="recompute")
