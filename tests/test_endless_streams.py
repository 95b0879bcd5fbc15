"""Endless streams: stream_vggt's memory budget, online camera poses and resume from a state."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
from conftest import KEYS, make_attention, make_images, make_inputs, make_model, rel

from flash_descriptor_attn import DescriptorAttention, DescriptorCache, FrameLayout
from patch_vggt import POSE_WINDOW, stream_vggt

OPTS = dict(chunk_size=3, retain_every=1, ratio=2)  # 42x56 frames: a 3x4 grid, units of 5 + 1*2 = 7 tokens
ANCHOR, UNIT = 12, 7
FLOOR = ANCHOR + 3 * UNIT  # the memory after one chunk of 3 frames


def collect(model, images, **kw):
    seen = []
    out = stream_vggt(model, images, on_chunk=lambda i, pred: seen.append((i, pred)), **{**OPTS, **kw})
    return out, seen


def saved(state):
    """The state through torch.save / torch.load(weights_only=True): what survives a restart."""
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


def attended(monkeypatch):
    """Keys each attention call sees, recorded per call."""
    lengths = []
    original = DescriptorAttention.attend

    def attend(self, q, k, v, *args, **kwargs):
        lengths.append(k.shape[2])
        return original(self, q, k, v, *args, **kwargs)

    monkeypatch.setattr(DescriptorAttention, "attend", attend)
    return lengths


# -- the memory budget --------------------------------------------------------------------------------


@pytest.mark.parametrize("store", ["tokens", "kv"])
def test_budget_bounds_every_layer_and_cost_is_flat(store, monkeypatch):
    model = make_model()
    budget = FLOOR + 10
    lengths = attended(monkeypatch)
    out, seen = collect(model, make_images(2, 30), memory_budget=budget, store=store, keep_outputs=False)
    sizes = [pred.memory_tokens for _, pred in seen]
    assert all(len(s) == 2 and max(s) <= budget for s in sizes)
    unbounded = [ANCHOR + UNIT * 3 * (t + 1) for t in range(10)]  # what the memory would hold without a budget
    assert [s[0] for s in sizes] == [min(budget, u) for u in unbounded]
    assert out.memory_tokens == (budget, budget)
    bytes_ = [pred.cache_bytes for _, pred in seen]
    assert len(set(bytes_[2:])) == 1  # flat once the budget binds (from chunk 2 on)
    per_chunk = [lengths[i : i + 2] for i in range(0, len(lengths), 2)]  # 2 global layers a chunk
    assert len(per_chunk) == 10
    # each chunk attends to the memory (<= budget) and its own 3 frames' units: flat once bound
    assert all(max(c) <= budget + 3 * UNIT for c in per_chunk)
    assert len({tuple(c) for c in per_chunk[3:]}) == 1
    assert out.state["memory"][0]["budget"] == budget


@pytest.mark.parametrize("store", ["tokens", "kv"])
def test_a_budget_that_never_binds_changes_nothing_bit_for_bit(store):
    model = make_model()
    images = make_images(2, 11)
    free, free_seen = collect(model, images, store=store)
    final = max(free.memory_tokens)  # exactly the memory the stream ends with: the tightest budget that never binds
    bound, bound_seen = collect(model, images, store=store, memory_budget=final)
    assert set(bound) == set(free) == {*KEYS, "pose_enc_list"}
    for key in KEYS:
        assert torch.equal(bound[key], free[key]), key
    for (_, a), (_, b) in zip(free_seen, bound_seen):
        for key in a:
            assert torch.equal(a[key], b[key]), key
    assert bound.cache_bytes == free.cache_bytes
    tight = stream_vggt(model, images, store=store, memory_budget=final - 1, **OPTS)  # one token fewer: it binds
    assert tight.memory_tokens == (final - 1, final - 1)  # after the last chunk, which it no longer changes
    last = max(free_seen[-2][1].memory_tokens)  # what the last chunk attended to
    tighter = stream_vggt(model, images, store=store, memory_budget=last - 1, **OPTS)
    assert torch.equal(tighter["depth"][:, :9], free["depth"][:, :9])
    assert rel(tighter["depth"][:, 9:], free["depth"][:, 9:]) > 1e-5  # about 2e-4: far above float32 rounding


@pytest.mark.parametrize("store", ["tokens", "kv"])
def test_eviction_is_deterministic_and_keeps_frame_0(store):
    model = make_model()
    images = make_images(2, 15)
    budget = FLOOR + 5
    runs = [stream_vggt(model, images, memory_budget=budget, store=store, **OPTS) for _ in range(2)]
    for key in KEYS:
        assert torch.equal(runs[0][key], runs[1][key])
    first = stream_vggt(
        model, images[:, :3], store=store, **OPTS
    )  # frame 0's anchor and unit as the first chunk left them
    for layer in range(2):
        kept, anchor = runs[0].state["memory"][layer], first.state["memory"][layer]
        assert kept["protected"] == ANCHOR + UNIT
        for a, b in zip(kept["tensors"], anchor["tensors"]):
            axis = 2 if store == "kv" else 1
            assert torch.equal(a.narrow(axis, 0, ANCHOR + UNIT), b.narrow(axis, 0, ANCHOR + UNIT))
            assert a.shape[axis] == budget


def test_eviction_rule_against_an_independent_computation():
    """DescriptorCache.evict: cosine redundancy to the candidates' mean key, averaged over heads."""
    torch.manual_seed(0)
    B, H, M, D, protected, budget = 2, 3, 20, 8, 4, 11
    keys = torch.randn(B, H, M, D)
    keys[:, :, 9] = keys[:, :, 8] * 3  # a scaled copy: same direction, same redundancy
    cache = DescriptorCache(1, "kv", budget)
    cache.protected = protected
    cache.tensors = [keys.clone(), torch.arange(M, dtype=torch.float32).expand(B, H, M)[..., None].clone()]
    cache.evict(keys)
    k = keys.numpy().astype(np.float64)
    for b in range(B):
        unit = k[b, :, protected:] / np.linalg.norm(k[b, :, protected:], axis=-1, keepdims=True)
        centre = unit.mean(axis=1, keepdims=True)
        centre /= np.linalg.norm(centre, axis=-1, keepdims=True)
        score = (unit * centre).sum(-1).mean(0)  # (M - protected,)
        keep = sorted(np.argsort(score, kind="stable")[: budget - protected] + protected)
        expect = list(range(protected)) + keep
        assert cache.tensors[1][b, 0, :, 0].long().tolist() == expect
        assert torch.equal(cache.tensors[0][b], keys[b][:, expect])
    assert len(cache) == budget


@pytest.mark.quick
def test_budget_smaller_than_one_chunk_raises_before_any_work():
    model = make_model()
    calls = []
    with pytest.raises(ValueError, match=f"memory_budget={FLOOR - 1} .* pass memory_budget >= {FLOOR}"):
        stream_vggt(model, make_images(1, 7), memory_budget=FLOOR - 1, on_chunk=lambda *a: calls.append(a), **OPTS)
    assert calls == []
    assert stream_vggt(model, make_images(1, 7), memory_budget=FLOOR, **OPTS).memory_tokens == (FLOOR, FLOOR)
    # a dense layer keeps every token of its chunk: its floor is 3 whole frames (P = 5 + 12)
    dense = 3 * (5 + 12)
    with pytest.raises(ValueError, match=f"global layer 1's .* >= {dense}"):
        stream_vggt(model, make_images(1, 7), memory_budget=dense - 1, layers=[0], other_layers="dense", **OPTS)
    out = stream_vggt(model, make_images(1, 7), memory_budget=dense, layers=[0], other_layers="dense", **OPTS)
    assert out.memory_tokens == (min(dense, ANCHOR + 7 * UNIT), dense)


def test_cache_budget_low_level():
    attn = make_attention(3, 4)
    x, pos, layout = make_inputs(1, 3, 3, 4)
    attn = DescriptorAttention.from_attention(attn, ratio=2)
    floor = DescriptorCache.smallest_budget(attn, layout, 3, 1)
    assert floor == FLOOR
    with pytest.raises(ValueError, match="smaller than the first chunk's memory"):
        attn(x, pos, layout=layout, cache=DescriptorCache(1, budget=floor - 1))
    cache = DescriptorCache(1, budget=floor)
    for _ in range(3):
        attn(x, pos, layout=layout, cache=cache)
        assert len(cache) == floor
    again = DescriptorCache.from_state(saved(cache.state()))
    assert again.state().keys() == cache.state().keys() and len(again) == floor and again.frames == 9
    with pytest.raises(ValueError, match="DescriptorCache state"):
        DescriptorCache.from_state({"store": "kv"})
    with pytest.raises(TypeError, match="budget"):
        DescriptorCache(1, budget=2.5)


def test_budgeted_stream_runs_on_the_meta_device():
    model = make_model().to("meta")
    out = stream_vggt(model, torch.empty(1, 12, 3, 42, 56, device="meta"), memory_budget=FLOOR, **OPTS)
    assert out["depth"].shape == (1, 12, 42, 56, 1) and out.memory_tokens == (FLOOR, FLOOR)
    assert out["pose_enc"].device.type == "meta"


# -- online camera poses --------------------------------------------------------------------------------


@pytest.mark.parametrize("budget", [None, FLOOR + 4])
def test_online_poses_do_not_depend_on_later_frames(budget):
    model = make_model()
    a = make_images(2, 12, seed=1)
    b = torch.cat([a[:, :6], make_images(2, 6, seed=2)], dim=1)  # the same first 6 frames, other later ones
    _, seen_a = collect(model, a, memory_budget=budget)
    _, seen_b = collect(model, b, memory_budget=budget)
    poses_a = [pred["pose_enc"] for _, pred in seen_a]
    poses_b = [pred["pose_enc"] for _, pred in seen_b]
    assert all(p.shape == (2, 3, 9) for p in poses_a)
    for i in (0, 1):  # chunks 0 and 1 hold frames 0..5
        assert torch.equal(poses_a[i], poses_b[i])
    assert rel(poses_a[2], poses_b[2]) > 1e-2  # about 1.2


def test_online_pose_is_the_camera_head_over_the_frames_so_far():
    """Without a window, chunk t's pose is what a stream ending with chunk t gives its last frames."""
    model = make_model()
    images = make_images(1, 9)
    out, seen = collect(model, images)
    for t, (_, pred) in enumerate(seen):
        upto = stream_vggt(model, images[:, : 3 * (t + 1)], **OPTS)["pose_enc"]
        assert rel(pred["pose_enc"], upto[:, 3 * t :]) <= 1e-6
    assert out["pose_enc"].shape == (1, 9, 9)  # the whole stream's: the camera head over every frame
    assert rel(seen[-1][1]["pose_enc"], out["pose_enc"][:, 6:]) <= 1e-6  # the last chunk saw every frame too
    assert rel(seen[0][1]["pose_enc"], out["pose_enc"][:, :3]) > 1e-4  # an early chunk did not (about 5e-3)


@pytest.mark.parametrize(
    "window, budget, expect", [(None, None, None), (2, None, 2), (None, FLOOR, POSE_WINDOW), (0, FLOOR, 0)]
)
def test_pose_window_bounds_what_the_camera_head_sees(window, budget, expect):
    model = make_model()
    frames = []
    handle = model.camera_head.register_forward_pre_hook(lambda m, args: frames.append(args[0][-1].shape[1]))
    try:
        stream_vggt(model, make_images(1, 14), pose_window=window, memory_budget=budget, keep_outputs=False, **OPTS)
    finally:
        handle.remove()
    online = frames[:5]  # one call per chunk; then, where every frame is kept, the final head over all
    starts = [0, 3, 6, 9, 12]
    assert online == [
        s + min(3, 14 - s) if s == 0 else 1 + (s - 1 if expect is None else min(expect, s - 1)) + min(3, 14 - s)
        for s in starts
    ]
    assert frames[5:] == ([14] if budget is None else [])


# -- resume ----------------------------------------------------------------------------------------------


def chunks_of(images, sizes):
    start = 0
    for n in sizes:
        yield images[:, start : start + n]
        start += n


@pytest.mark.parametrize("split", [6, 7])  # at a chunk boundary; mid-chunk (the last chunk runs again)
@pytest.mark.parametrize("budget", [None, FLOOR + 3])
@pytest.mark.parametrize("store", ["tokens", "kv"])
@pytest.mark.parametrize("iterable", [False, True])
def test_resume_equals_one_stream(split, budget, store, iterable):
    model = make_model()
    images = make_images(2, 14)
    kw = dict(memory_budget=budget, store=store)
    whole, whole_seen = collect(model, images, **kw)
    first = stream_vggt(model, images[:, :split], **OPTS, **kw)
    rest = images[:, split:]
    rest = chunks_of(rest, [1, 4, 2, 100]) if iterable else rest
    resumed, resumed_seen = collect(model, rest, resume=saved(first.state), **kw)
    assert resumed.start == split
    for key in KEYS:
        if key == "pose_enc":  # every frame of the whole stream
            assert resumed[key].shape == whole[key].shape
            assert (resumed[key] - whole[key]).abs().max() <= 1e-6
        else:  # the new frames
            assert torch.equal(resumed[key], whole[key][:, split:]), key
    # on_chunk continues the stream's chunks: the same indices, frames and outputs (the cut chunk run whole)
    tail = [(i, p) for i, p in whole_seen if i >= split // 3]
    assert [(i, p.start) for i, p in resumed_seen] == [(i, p.start) for i, p in tail]
    for (_, a), (_, b) in zip(resumed_seen, tail):
        for key in a:
            assert torch.equal(a[key], b[key]), key
    assert resumed.memory_tokens == whole.memory_tokens and resumed.cache_bytes == whole.cache_bytes


@pytest.mark.quick
def test_resume_twice_and_from_a_short_first_part():
    model = make_model()
    images = make_images(1, 10)
    whole = stream_vggt(model, images, **OPTS)
    state = None
    for a, b in ((0, 2), (2, 3), (3, 8), (8, 10)):  # first parts shorter than a chunk, then more
        part = stream_vggt(model, images[:, a:b], resume=state, **OPTS)
        done = b if b == 10 else b // 3 * 3  # frames whose chunk is whole (or the stream's own last chunk)
        assert part["depth"].shape[1] == b - a
        assert torch.equal(part["depth"][:, : max(0, done - a)], whole["depth"][:, a : max(a, done)])
        state = saved(part.state)
    assert state["frames"] == 10 and state["chunks"] == 3 and state["pending"].shape[1] == 1
    assert (part["pose_enc"] - whole["pose_enc"]).abs().max() <= 1e-6


def _walk(value):
    if isinstance(value, dict):
        assert all(isinstance(k, str) for k in value)
        for v in value.values():
            yield from _walk(v)
    elif isinstance(value, list):
        for v in value:
            yield from _walk(v)
    else:
        yield value


def test_state_is_plain_data():
    model = make_model()
    out = stream_vggt(model, make_images(1, 7), memory_budget=FLOOR, keep_outputs=False, **OPTS)
    leaves = list(_walk(out.state))
    assert all(v is None or isinstance(v, (torch.Tensor, int, str, bool)) for v in leaves), {type(v) for v in leaves}
    loaded = saved(out.state)
    assert loaded["options"] == out.state["options"] and loaded["frames"] == 7
    assert loaded["cameras"]["every_frame"] is None  # keep_outputs=False with a budget: nothing grows
    assert loaded["cameras"]["recent"].shape[1] == 5  # frames 1..5 (frame 6 is pending)


def test_keep_outputs_false_with_a_budget_keeps_no_growing_state():
    model = make_model()
    out, seen = collect(model, make_images(1, 30), memory_budget=FLOOR, pose_window=4, keep_outputs=False)
    assert dict(out) == {}
    assert out.state["cameras"]["recent"].shape[1] == 4 and out.state["cameras"]["every_frame"] is None
    with pytest.raises(ValueError, match="pass keep_outputs=False"):
        stream_vggt(model, make_images(1, 3), resume=out.state, memory_budget=FLOOR, pose_window=4, **OPTS)
    more = stream_vggt(
        model, make_images(1, 3), resume=out.state, memory_budget=FLOOR, pose_window=4, keep_outputs=False, **OPTS
    )
    assert more.state["frames"] == 33


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(ratio=4), "ratio=2 in the state, 4 in this call"),
        (dict(chunk_size=4), "chunk_size=3 in the state, 4"),
        (dict(retain_every=2), "retain_every"),
        (dict(store="kv"), "store='tokens' in the state, 'kv'"),
        (dict(memory_budget=FLOOR + 1), "memory_budget"),
        (dict(pose_window=3), "pose_window"),
        (dict(preset="release-stream", layers=[1]), "preset='paper' in the state"),
        (dict(layers=[0]), "layers"),
    ],
)
def test_resume_with_other_options_raises(change, message):
    model = make_model()
    state = stream_vggt(model, make_images(1, 6), memory_budget=FLOOR, **OPTS).state
    with pytest.raises(ValueError, match=message):
        stream_vggt(model, make_images(1, 3), resume=state, **{**OPTS, "memory_budget": FLOOR, **change})


def test_resume_with_another_model_or_input_raises():
    model = make_model()
    state = saved(stream_vggt(model, make_images(2, 6), **OPTS).state)
    with pytest.raises(ValueError, match="another model: width=32 in the state, 64 in this call"):
        stream_vggt(make_model(embed_dim=64), make_images(2, 3), resume=state, **OPTS)
    deeper = saved(stream_vggt(make_model(depth=3), make_images(2, 6), **OPTS).state)  # another depth: named as such
    with pytest.raises(ValueError, match="another model: global_layers=3 in the state, 2 in this call"):
        stream_vggt(model, make_images(2, 3), resume=deeper, **OPTS)
    with pytest.raises(
        ValueError, match=r"had \(batch, height, width\) = \(2, 42, 56\), these images have \(2, 56, 56\)"
    ):
        stream_vggt(model, make_images(2, 3, 4, 4), resume=state, **OPTS)
    with pytest.raises(ValueError, match=r"\(2, 42, 56\), these images have \(1, 42, 56\)"):
        stream_vggt(model, make_images(1, 3), resume=state, **OPTS)
    pending = saved(stream_vggt(model, make_images(2, 4), **OPTS).state)  # one frame pending
    with pytest.raises(
        ValueError,
        match=r"had frames \(B, 3, H, W\) = \(2, 3, 42, 56\) torch.float32, these images have \(2, 3, 56, 56\)",
    ):
        stream_vggt(model, make_images(2, 3, 4, 4), resume=pending, **OPTS)
    with pytest.raises(ValueError, match=r"these images have \(1, 3, 42, 56\)"):
        stream_vggt(model, make_images(1, 3), resume=pending, **OPTS)
    with pytest.raises(ValueError, match="format"):
        stream_vggt(model, make_images(2, 3), resume={"frames": 3}, **OPTS)
    with pytest.raises(TypeError, match="resume must be"):
        stream_vggt(model, make_images(2, 3), resume=[state], **OPTS)
    broken = dict(state, memory=state["memory"][:1])
    with pytest.raises(ValueError, match="list of 2 layers"):
        stream_vggt(model, make_images(2, 3), resume=broken, **OPTS)


@pytest.mark.parametrize(
    "kw, error, message",
    [
        (dict(memory_budget=0), ValueError, "memory_budget must be >= 1"),
        (dict(memory_budget=True), TypeError, "memory_budget must be an int"),
        (dict(memory_budget=400.0), TypeError, "memory_budget must be an int"),
        (dict(memory_budget="400"), TypeError, "memory_budget must be an int"),
        (dict(pose_window=-1), ValueError, "pose_window must be >= 0"),
        (dict(pose_window=2.5), TypeError, "pose_window must be an int"),
        (dict(keep_outputs="no"), TypeError, "keep_outputs must be a bool"),
        (dict(on_chunk=3), TypeError, "on_chunk must be None or a callable"),
        (dict(output_device="nowhere"), ValueError, "output_device must be a torch.device"),
    ],
)
def test_bad_arguments(kw, error, message):
    with pytest.raises(error, match=message):
        stream_vggt(make_model(), make_images(1, 3), **{**OPTS, **kw})


def test_budget_floor_formula_matches_the_memory_after_one_chunk():
    """smallest_budget is the first chunk's memory, for several grids, ratios and retain_every."""
    model = make_model()
    for h, w, ratio, p, c in ((3, 4, 2, 1, 3), (4, 4, 4, 2, 5), (2, 3, 1, 1, 2)):
        out = stream_vggt(model, make_images(1, c, h, w), chunk_size=c, retain_every=p, ratio=ratio)
        attn = DescriptorAttention(32, 4, ratio=ratio)
        layout = FrameLayout(c, h, w, 5)
        assert out.memory_tokens[0] == DescriptorCache.smallest_budget(attn, layout, c, p)
        U = attn.unit_length(layout)
        assert DescriptorCache.smallest_budget(attn, layout, c, p) == (h * w if ratio > 1 else 0) + math.ceil(c / p) * U


def _tampered(state, layer_fn=None, **top):
    bad = {**state, **top}
    if layer_fn is not None:
        bad["memory"] = [None if m is None else layer_fn(dict(m, tensors=list(m["tensors"]))) for m in state["memory"]]
    return bad


@pytest.mark.parametrize("store", ["tokens", "kv"])
def test_a_tampered_state_raises_a_clear_error_before_any_work(store):
    """Every part of the state is checked: never a raw torch error, never a silent wrong result."""
    model = make_model()
    kw = dict(OPTS, store=store, memory_budget=FLOOR + 5)
    state = saved(stream_vggt(model, make_images(1, 7), **kw).state)  # 6 frames in the memory, 1 pending
    cut = lambda t: t[:, :, :3] if store == "kv" else t[:, :3]  # noqa: E731
    cases = {
        "second tensor shorter": lambda m: dict(m, tensors=[m["tensors"][0], cut(m["tensors"][1])]),
        "second tensor missing": lambda m: dict(m, tensors=m["tensors"][:1]) if store == "kv" else None,
        "keys of another dtype": lambda m: dict(
            m, tensors=[t.double() if t.is_floating_point() else t for t in m["tensors"]]
        ),
        "integer tokens": lambda m: dict(m, tensors=[m["tensors"][0].long(), *m["tensors"][1:]]),
        "frame 0 unprotected": lambda m: dict(m, protected=0),
        "another batch": lambda m: dict(m, tensors=[t.expand(2, *t.shape[1:]) for t in m["tensors"]]),
    }
    calls = []
    for fn in cases.values():
        if fn(dict(state["memory"][0])) is None:
            continue
        with pytest.raises(ValueError, match="resume|memory"):
            stream_vggt(
                model, make_images(1, 3), resume=_tampered(state, fn), on_chunk=lambda *a: calls.append(a), **kw
            )
    cams = state["cameras"]
    for bad in (
        {"cameras": "garbage"},
        {"cameras": dict(cams, first=cams["first"].double())},
        {"cameras": dict(cams, every_frame=cams["every_frame"][:, :2])},
        {"input": [1, 42, 56]},
        {"pending": state["pending"].double()},
        {"pending": state["pending"].to(torch.uint8)},
        {"pending": state["pending"][:, :, :2]},
    ):
        with pytest.raises(ValueError, match="resume"):
            stream_vggt(model, make_images(1, 3), resume={**state, **bad}, on_chunk=lambda *a: calls.append(a), **kw)
    assert calls == []
    good = stream_vggt(model, make_images(1, 3), resume=state, **kw)  # the untampered state still resumes
    assert good.state["frames"] == 10
    with pytest.raises(ValueError, match="budget=None"):
        DescriptorCache(1).evict(torch.zeros(1, 1, 3, 4))


@pytest.mark.parametrize("budget", [None, FLOOR + 3])
def test_each_chunk_carries_the_state_to_resume_from(budget):
    """A service that checkpoints in on_chunk and dies resumes as if it had never stopped."""
    model = make_model()
    images = make_images(1, 13)
    whole = stream_vggt(model, images, memory_budget=budget, **OPTS)
    checkpoints = {}
    stream_vggt(
        model,
        images[:, :8],
        memory_budget=budget,
        **OPTS,
        on_chunk=lambda i, pred: checkpoints.__setitem__(i, saved(pred.state)),
    )
    assert (
        sorted(checkpoints) == [0, 1, 2] and checkpoints[1]["frames"] == 6 and checkpoints[2]["pending"].shape[1] == 2
    )
    for i, state in checkpoints.items():
        n = state["frames"]
        rest = stream_vggt(model, images[:, n:], memory_budget=budget, resume=state, **OPTS)
        assert torch.equal(rest["depth"], whole["depth"][:, n:]), i
        assert (rest["pose_enc"] - whole["pose_enc"]).abs().max() <= 1e-6


def test_the_default_pose_window_applies_once_the_budget_binds():
    """Past POSE_WINDOW frames a never-binding budget still changes nothing (online poses, the final
    pose_enc with keep_outputs=False); a binding one bounds the camera head's input from then on."""
    model = make_model()
    images = make_images(1, POSE_WINDOW + 10, 2, 2)  # 28x28 frames: cheap
    kw = dict(OPTS, keep_outputs=False)
    free, free_seen = collect(model, images, **kw)
    loose, loose_seen = collect(model, images, memory_budget=10**6, **kw)
    assert set(loose) == set(free) == {"pose_enc", "pose_enc_list"} and torch.equal(loose["pose_enc"], free["pose_enc"])
    for (_, a), (_, b) in zip(free_seen, loose_seen):
        assert torch.equal(a["pose_enc"], b["pose_enc"])
    frames = []
    handle = model.camera_head.register_forward_pre_hook(lambda m, args: frames.append(args[0][-1].shape[1]))
    try:
        tight = stream_vggt(model, images, memory_budget=4 + 3 * (5 + 1) + 6, **kw)  # 2x2 grid: binds after chunk 1
    finally:
        handle.remove()
    assert (
        dict(tight) == {} and max(frames) == 1 + POSE_WINDOW + 3 and frames[-1] == 1 + POSE_WINDOW + 2
    )  # 74 frames: a last chunk of 2
    assert tight.state["cameras"]["every_frame"] is None and tight.state["cameras"]["recent"].shape[1] == POSE_WINDOW
