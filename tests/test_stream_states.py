"""A stream's state: a damaged one is refused from its own record, one handed out is the caller's own, and a result is
plain data (saved, it is its outputs, loadable with weights_only=True)."""

from __future__ import annotations

import copy
import io

import pytest
import torch
from compat import cpu_bf16_attention
from conftest import KEYS, make_images, make_model, rel

from patch_vggt import stream_vggt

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


def swap_two_kept(state):
    """Two kept tokens' positions (a special token's and a descriptor's) exchanged, frame 0's left as they were."""
    pos, protected = layer(state)["tensors"][1], layer(state)["protected"]
    other = next(j for j in range(pos.shape[1] - 2, protected - 1, -1) if not torch.equal(pos[:, j], pos[:, -1]))
    last = pos[:, -1].clone()
    pos[:, -1] = pos[:, other]
    pos[:, other] = last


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
@pytest.mark.parametrize(
    "damage", [cut, shift_all, shift_last, swap_two_kept, one_more_eviction, one_more_chunk, fewer_frames_seen]
)
def test_a_damaged_state_is_refused_and_the_undamaged_one_resumes_exactly(damage, store, budget):
    """Before: tokens cut from one layer's memory, or its positions shifted or swapped, resumed up to 4e-4 off the whole
    stream (the positions of kept tokens are checked against the index each token keeps through evictions)."""
    if store == "kv" and damage in (shift_all, shift_last, swap_two_kept):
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


def test_a_state_resumes_only_under_the_autocast_it_ran_with_and_holds_data():
    """Before: a tokens memory made under bf16 autocast resumed in float32 silently (a kv memory
    raised a dtype error)."""
    model, images = make_model(), make_images(1, 6)
    with torch.autocast("cpu", dtype=torch.bfloat16), cpu_bf16_attention():
        state = stream_vggt(model, images[:, :3], **OPTS).state
    with pytest.raises(ValueError, match="autocast='torch.bfloat16' in the state, None in this call"):
        stream_vggt(model, images[:, 3:], resume=state, **OPTS)
    plain = stream_vggt(model, images[:, :3], **OPTS).state
    meta = dict(
        plain,
        pending=None,
        memory=[None if m is None else dict(m, tensors=[t.to("meta") for t in m["tensors"]]) for m in plain["memory"]],
    )
    with pytest.raises(ValueError, match="meta tensors"):
        stream_vggt(model, images[:, 3:], resume=meta, **OPTS)
    for name in ("recent", "every_frame"):
        cams = dict(plain["cameras"], **{name: plain["cameras"][name].double()})
        with pytest.raises(ValueError, match="one floating dtype"):
            stream_vggt(model, images[:, 3:], resume=dict(plain, cameras=cams), **OPTS)


def test_a_chunks_predictions_are_tensors_of_their_own():
    """Saved inside on_chunk, a chunk's predictions hold their outputs only (before: views of the online camera head's
    output over every earlier frame, and of a four-channel head output)."""
    model = make_model()
    sizes = []

    def size(i, pred):
        held = sum(v.untyped_storage().nbytes() for v in pred.values())
        sizes.append((held, sum(v.numel() * v.element_size() for v in pred.values())))

    stream_vggt(model, make_images(1, 12), on_chunk=size, **OPTS)
    assert all(held == own for held, own in sizes)
