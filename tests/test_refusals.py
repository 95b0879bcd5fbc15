"""What the patch cannot honour is refused, the same way at every entry point: subclass forwards, images that are not
RGB floating point, chunks of mixed dtype, options of num_keyframes, a plain attention swapped into a patched block."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from conftest import make_images, make_model, run
from reference_vggt import Aggregator, Attention, Block

from flash_descriptor_attn import num_keyframes
from patch_vggt import get_aggregator, infer_vggt, is_patched, patch_vggt, stream_vggt

# -- a subclass's forward ------------------------------------------------------------------------------


class LoggingAggregator(Aggregator):
    def forward(self, images):
        tokens, psi = super().forward(images)
        return [None if t is None else 2 * t for t in tokens], psi


class ScaledBlock(Block):
    def forward(self, x, pos=None):
        return 0.5 * super().forward(x, pos=pos)


def with_subclass(model, part):
    agg = get_aggregator(model)
    if part == "aggregator":
        agg.__class__ = LoggingAggregator
    else:
        agg.global_blocks[1].__class__ = ScaledBlock
    return model


@pytest.mark.parametrize("part", ["aggregator", "block"])
def test_a_subclass_forward_is_refused_everywhere_before_any_change(part):
    """Before: skipped silently once patched (0.92 and 0.41 off the subclass's own output at r = 1)."""
    model = with_subclass(make_model(), part)
    images = make_images(1, 4)
    before = run(model, images)
    with pytest.raises(ValueError, match="overrides (Aggregator|Block).forward"):
        patch_vggt(model, ratio=1)
    assert not is_patched(model)
    assert all(torch.equal(v, before[k]) for k, v in run(model, images).items())
    with pytest.raises(ValueError, match="overrides"):
        infer_vggt(model, images, frames_per_chunk=2)
    with pytest.raises(ValueError, match="overrides"):
        stream_vggt(model, images, chunk_size=2)


class HalvedGlobal(Aggregator):
    def _process_global_attention(self, tokens, B, S, P, C, global_idx, pos=None):
        tokens, index, kept = super()._process_global_attention(tokens, B, S, P, C, global_idx, pos)
        return tokens * 0.5, index, [t * 0.5 for t in kept]


class DoubledAttention(Attention):
    def forward(self, x, pos=None):
        return 2 * super().forward(x, pos=pos)


@pytest.mark.parametrize("change", ["aggregator helper", "attention", "instance forward", "instance block forward"])
def test_what_the_loop_would_skip_is_refused_by_every_entry_point(change):
    """An aggregator's _process_global_attention, an attention's forward, a forward set on the instance: the loop runs
    upstream's computation instead, so each is refused (before: 0.49, 0.75 off, or a raw TypeError in streams)."""
    model = make_model()
    agg = get_aggregator(model)
    if change == "aggregator helper":
        agg.__class__ = HalvedGlobal
    elif change == "attention":
        agg.global_blocks[0].attn.__class__ = DoubledAttention
    elif change == "instance forward":
        agg.forward = agg.forward
    else:
        agg.global_blocks[1].forward = agg.global_blocks[1].forward
    images = make_images(1, 4)
    for call in (
        lambda: patch_vggt(model, ratio=1),
        lambda: infer_vggt(model, images, frames_per_chunk=2),
        lambda: stream_vggt(model, images, chunk_size=2),
    ):
        with pytest.raises(ValueError, match="overrides|set on the instance"):
            call()
    assert not is_patched(model)


def test_a_subclass_that_only_names_its_base_forward_is_patched():
    model = make_model()
    get_aggregator(model).global_blocks[0].__class__ = type("Same", (Block,), {"forward": Block.forward})
    patch_vggt(model)
    run(model, make_images(1, 3))


def test_a_model_subclass_forward_is_refused_by_stream_and_infer():
    """stream_vggt and infer_vggt run the heads as VGGT.forward does: a subclass's own forward would be skipped."""
    model = make_model()
    model.__class__ = type("MyVGGT", (type(model),), {"forward": lambda self, images, query_points=None: {}})
    with pytest.raises(ValueError, match="MyVGGT, whose forward overrides VGGT.forward"):
        infer_vggt(model, make_images(1, 3))
    with pytest.raises(ValueError, match="overrides"):
        stream_vggt(model, make_images(1, 3))


def test_subclasses_without_a_forward_of_their_own_are_patched():
    model = make_model()
    agg = get_aggregator(model)
    agg.__class__ = type("Named", (Aggregator,), {})
    agg.global_blocks[0].__class__ = type("NamedBlock", (Block,), {})
    images = make_images(1, 3)
    dense = run(model, images)
    patch_vggt(model, ratio=1)
    assert all(torch.allclose(v, dense[k], atol=1e-6) for k, v in run(model, images).items())


# -- images ----------------------------------------------------------------------------------------------


def entry_points(model):
    """Each way in: the patched model, the drop-in chunked one, infer_vggt, stream_vggt (a tensor, an iterable)."""
    patched = patch_vggt(copy.deepcopy(model))
    chunked = patch_vggt(copy.deepcopy(model), frames_per_chunk=2)
    return {
        "patched": lambda images: patched(images),
        "frames_per_chunk": lambda images: chunked(images),
        "infer_vggt": lambda images: infer_vggt(model, images, frames_per_chunk=2),
        "stream_vggt": lambda images: stream_vggt(model, images, chunk_size=2),
        "stream_vggt chunks": lambda images: stream_vggt(model, list(images.split(2, dim=1)), chunk_size=2),
    }


@pytest.mark.parametrize(
    "bad, message",
    [
        (lambda x: x[:, :, :1], "must be RGB: 3 channels .* got 1"),
        (lambda x: torch.cat([x, x[:, :, :1]], dim=2), "must be RGB: 3 channels .* got 4"),
        (lambda x: (255 * x).to(torch.uint8), r"floating point RGB in \[0, 1\], got torch.uint8"),
        (lambda x: x[..., :40, :], "multiples of patch_size=14"),
    ],
)
def test_bad_images_get_one_message_at_every_entry_point_before_any_work(bad, message):
    """Before: one channel ran through the patched model and streams, four gave a broadcasting error, uint8 ran in
    streams; now one check, one message (`each chunk` for an iterable's chunks)."""
    model = make_model()
    images = bad(make_images(1, 4))
    for call in entry_points(model).values():
        with pytest.raises(ValueError, match=message):
            call(images)


@pytest.mark.parametrize("second", [lambda x: x.double(), lambda x: x.to("meta")])
def test_stream_chunks_of_mixed_dtype_or_device_are_refused_with_one_message(second):
    model = make_model()
    chunks = [make_images(1, 2), second(make_images(1, 2))]
    with pytest.raises(ValueError, match="first chunk's .* dtype and device"):
        stream_vggt(model, chunks, chunk_size=2)


# -- small API edges ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, error, message",
    [
        ((10, 0), ValueError, "keyframe_every must be >= 1"),
        ((0, 1, 0), ValueError, "min_keyframes must be >= 1"),
        ((-1, 5), ValueError, "frames must be >= 0"),
        ((10.0, 5), TypeError, "frames must be an int"),
        ((10, True), TypeError, "keyframe_every must be an int"),
    ],
)
def test_num_keyframes_checks_its_arguments(args, error, message):
    """Before: num_keyframes(10, 0) raised ZeroDivisionError and num_keyframes(0, 1, 0) returned -1."""
    with pytest.raises(error, match=message):
        num_keyframes(*args)
    assert num_keyframes(0, 1) == 0 and num_keyframes(400, 200, 2) == 2 and num_keyframes(1, 1) == 0
    assert num_keyframes(np.int64(5), np.int32(2)) == 2  # other libraries' integers


def test_a_plain_attention_swapped_into_a_patched_block_names_the_fix():
    """Before: "unexpected keyword argument 'layout'" from the swapped-in attention."""
    model = patch_vggt(make_model())
    block = get_aggregator(model).global_blocks[0]
    old = block.attn
    block.attn = Attention(old.dim, old.num_heads, rope=old.rope)
    with pytest.raises(TypeError, match=r"call patch_vggt\(model, ...\) again"):
        run(model, make_images(1, 3))
    patch_vggt(model)  # adopts it
    run(model, make_images(1, 3))
