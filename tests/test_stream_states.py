"""A stream's state: a damaged one is refused from its own record, one handed out is the caller's own, and a result is
plain data (saved, it is its outputs, loadable with weights_only=True)."""

from __future__ import annotations

import copy
import io

import pytest
import torch

from patch_vggt import stream_vggt
from conftest import KEYS, make_images, make_model, rel

OPTS = dict(chunk_size=3, retain_every=2, ratio=2)  # 42x56 frames: units of 5 + 2 = 7 tokens, frame 0's 12 patches
SPLIT = 10  # the state after three chunks and one pending frame


def layer(state, i=1):
    return state["memory"][i]


def cut(state):
    tensors = layer(state)["tensors"]
    layer(state)["tensors"] = [t[:, :-2] if t.dim() == 3 else t[:, :, :-2] for t in tensors]


def shift_all(state):
    layer(state)["tensors"][1].add_(1)


def shift_last(state):
    layer(state)["tensors"][1][:, -3:].add_(1)


def one_more_eviction(state):
    layer(state)["evictions"] += 1


def one_more_chunk(state):
    state["chunks"] += 1


def fewer_frames_seen(state):
    for memory in state["memory"]:
        if memory is not None:
            memory["frames"] -= 3


@pytest.mark.parametrize("budget", [None, 30])  # 30: binding from the second chunk
@pytest.mark.parametrize("store", ["tokens", "kv"])
@pytest.mark.parametrize("damage", [cut, shift_all, shift_last, one_more_eviction, one_more_chunk, fewer_frames_seen])
def test_a_damaged_state_is_refused_and_the_undamaged_one_resumes_exactly(damage, store, budget):
    """Before: tokens cut from one layer's memory, or its positions shifted, resumed 4e-4 off the whole stream."""
    if store == "kv" and damage in (shift_all, shift_last):
        pytest.skip("a kv memory holds rotated keys, no positions")
    model, images = make_model(), make_images(1, 14)
    opts = dict(OPTS, store=store, memory_budget=budget)
    whole = stream_vggt(model, images, **opts)
    state = stream_vggt(model, images[:, :SPLIT], **opts).state
    if budget is not None:
        assert layer(state)["evictions"] > 0
    damaged = copy.deepcopy(state)
    damage(damaged)
    with pytest.raises(ValueError, match="damaged state|memory has seen"):
        stream_vggt(model, images[:, SPLIT:], resume=damaged, **opts)
    rest = stream_vggt(model, images[:, SPLIT:], resume=state, **opts)
    assert torch.equal(rest["depth"], whole["depth"][:, SPLIT:]) and torch.equal(rest["pose_enc"], whole["pose_enc"])


def test_a_state_taken_in_on_chunk_is_the_callers_own():
    """Before: in-place edits of pred.state's tensors inside on_chunk changed the later chunks (0.4 off)."""
    model, images = make_model(), make_images(1, 9)
    whole = stream_vggt(model, images, **OPTS)
    states = []

    def scribble(i, pred):
        state = pred.state
        states.append(state)
        for memory in state["memory"]:
            for t in memory["tensors"] if memory is not None else ():
                if t.is_floating_point():
                    t.mul_(0.5)
        state["cameras"]["first"].mul_(0.5)

    out = stream_vggt(model, images, on_chunk=scribble, **OPTS)
    assert all(torch.equal(out[k], whole[k]) for k in KEYS)
    assert len(states) == 3 and states[0]["frames"] == 3


def test_a_result_saves_as_its_outputs_and_loads_with_weights_only():
    """Before: torch.save of a result pickled the stream behind its state (model, block copies, memory): 6.2 MB for
    0.3 MB of outputs, and torch.load(weights_only=True) refused it."""
    model, images = make_model(), make_images(1, 9)
    out = stream_vggt(model, images, **OPTS)
    buffer = io.BytesIO()
    torch.save(out, buffer)
    outputs = sum(v.numel() * v.element_size() for v in out.values() if isinstance(v, torch.Tensor))
    assert buffer.tell() < 1.1 * outputs + 50_000
    buffer.seek(0)
    back = torch.load(buffer, weights_only=True)
    assert set(back) == set(out) and all(torch.equal(back[k], out[k]) for k in KEYS)
    state = out.state  # the state is plain data, saved on its own
    assert isinstance(state, dict) and state["frames"] == 9
    assert rel(copy.deepcopy(out)["depth"], out["depth"]) == 0
