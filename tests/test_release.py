"""Reproducing the official FlashVGGT release: resize modes, layer selection, frame-local layers,
keyframe selection, presets, checkpoint loading -- against the independent statement of the
release semantics in release_reference.py."""

from __future__ import annotations

import copy

import pytest
import torch
from conftest import HEADS, KEYS, PSI, C, hook_count, make_attention, make_images, make_inputs, make_model, rel, run
from release_reference import ReleaseGlobalAttention, reference_vggt

from flash_descriptor_attn import DescriptorAttention, FrameLayout, num_keyframes
from patch_vggt import PRESETS, load_checkpoint, patch_vggt, resolve_options, stream_vggt, unpatch_vggt

F64 = dict(rtol=1e-10, atol=1e-10)


def assert_outputs_close(a, b, tol):
    for key in KEYS:
        assert rel(a[key], b[key]) <= tol, (key, rel(a[key], b[key]))


class Picks:
    """A keyframe_selector that returns fixed picks and records how it was called."""

    def __init__(self, picks):
        self.picks, self.calls = torch.tensor(picks), []

    def __call__(self, features, k):
        self.calls.append((tuple(features.shape), k))
        return self.picks[:, :k]


# -- the module, one layer --------------------------------------------------------------------------


@pytest.mark.parametrize("resize", ["nearest", "bilinear", "area"])
@pytest.mark.parametrize("S,h,w,r", [(4, 6, 7, 3), (3, 5, 8, 2), (2, 2, 3, 4)])
def test_resize_modes_match_the_independent_reference(resize, S, h, w, r):
    x, pos, layout = make_inputs(2, S, h, w, torch.float64)
    attn = make_attention(h, w, torch.float64)
    keyframes = torch.tensor([[S - 1], [1]])
    da = DescriptorAttention.from_attention(attn, ratio=r, resize=resize)
    ref = ReleaseGlobalAttention(attn, S, h, w, PSI, ratio=r, resize=resize, keyframes=keyframes)
    with torch.no_grad():
        torch.testing.assert_close(da(x, pos, layout=layout, keyframes=keyframes), ref(x, pos), **F64)


def test_nearest_selects_the_tokens_interpolate_selects():
    x, pos, layout = make_inputs(1, 2, 7, 9)
    da = DescriptorAttention(C, HEADS, ratio=3, resize="nearest", keyframes=False, first_frame=False)
    units, upos = da.frame_units(x, pos, layout)
    grid = x.view(1, 2, PSI + 63, C)[:, :, PSI:].reshape(2, 7, 9, C).permute(0, 3, 1, 2)
    expect = torch.nn.functional.interpolate(grid, size=(2, 3), mode="nearest").permute(0, 2, 3, 1).reshape(1, 2, 6, C)
    assert torch.equal(units[:, :, PSI:], expect)  # bit for bit: nearest selects, it does not blend
    gpos = pos.view(1, 2, PSI + 63, 2)[:, :, PSI:].reshape(2, 7, 9, 2).permute(0, 3, 1, 2).float()
    epos = torch.nn.functional.interpolate(gpos, size=(2, 3), mode="nearest").permute(0, 2, 3, 1).reshape(1, 2, 6, 2)
    assert torch.equal(upos[:, :, PSI:], epos.long())


@pytest.mark.parametrize("mode", ["frame", "dense"])
def test_frame_and_dense_modes_match_the_reference(mode):
    x, pos, layout = make_inputs(2, 3, 4, 5, torch.float64)
    attn = make_attention(4, 5, torch.float64)
    da = DescriptorAttention.from_attention(attn, mode=mode)
    ref = ReleaseGlobalAttention(attn, 3, 4, 5, PSI, kind=mode)
    with torch.no_grad():
        torch.testing.assert_close(da(x, pos, layout=layout), ref(x, pos), **F64)
        if mode == "frame":  # exactly VGGT's frame attention: the original module on (B*S, P, C)
            frames = attn(x.view(6, -1, C), pos=pos.reshape(6, -1, 2)).view_as(x)
            assert torch.equal(da(x, pos, layout=layout), frames)
        else:
            assert torch.equal(da(x, pos, layout=layout), attn(x, pos=pos))


def test_kv_length_per_mode():
    layout = FrameLayout(1000, 28, 37, 5)
    assert DescriptorAttention(C, HEADS, mode="frame").kv_length(layout) == 5 + 28 * 37
    assert DescriptorAttention(C, HEADS, mode="dense").kv_length(layout) == 1000 * (5 + 28 * 37)
    release = DescriptorAttention(C, HEADS, ratio=3, resize="nearest", min_keyframes=2)
    assert release.kv_length(layout) == 1000 * (5 + 9 * 12) + (1 + 5) * 28 * 37
    assert release.kv_length(FrameLayout(399, 28, 37, 5)) == 399 * (5 + 9 * 12) + 28 * 37  # S // 200 = 1: no keyframes


def test_min_keyframes_is_the_release_count():
    assert [num_keyframes(S, 200, 2) for S in (199, 200, 399, 400, 1000)] == [0, 0, 0, 2, 5]
    assert [num_keyframes(S, 200) for S in (199, 200, 399, 400, 1000)] == [0, 1, 1, 2, 5]
    assert num_keyframes(4, 1, 2) == 3  # never more than S - 1


# -- whole models: layer selection, frame-local layers, presets ------------------------------------------


@pytest.mark.quick
def test_release_preset_equals_the_release_on_every_output():
    """The release preset on a 24-layer model, keyframes injected: every output, float64."""
    model = make_model(depth=24, dtype=torch.float64)
    S, h, w = 6, 6, 7
    images = make_images(2, S, h, w, dtype=torch.float64)
    picks = Picks([[2, 4, 5], [1, 3, 5]])
    # keyframe_every=2 so that keyframes appear with 6 frames: S // 2 = 3 clusters >= 2
    patch_vggt(model, preset="release", keyframe_every=2, keyframe_selector=picks)
    got = run(model, images)
    assert picks.calls == [((2, S, C), 3)]
    ref = reference_vggt(
        unpatch_vggt(model),
        S,
        h,
        w,
        layers=range(9, 20),
        other="frame",
        ratio=3,
        resize="nearest",
        keyframes=picks.picks,
    )
    assert_outputs_close(got, run(ref, images), 1e-10)


def test_release_preset_uses_no_keyframes_with_a_single_cluster():
    model = make_model(depth=24, dtype=torch.float64)
    images = make_images(1, 3, 6, 6, dtype=torch.float64)
    picks = Picks([[1]])
    patch_vggt(model, preset="release", keyframe_every=2, keyframe_selector=picks)  # S // 2 = 1: none
    got = run(model, images)
    assert picks.calls == []
    ref = reference_vggt(unpatch_vggt(model), 3, 6, 6, layers=range(9, 20), other="frame", ratio=3, resize="nearest")
    assert_outputs_close(got, run(ref, images), 1e-10)


@pytest.mark.parametrize("other", ["dense", "frame"])
@pytest.mark.parametrize("resize", ["bilinear", "nearest"])
def test_layer_selection_matches_the_reference(other, resize):
    model = make_model(depth=4, dtype=torch.float64)
    S, h, w, layers = 5, 5, 6, (1, 3)
    images = make_images(1, S, h, w, dtype=torch.float64)
    picks = Picks([[2, 4]])
    patch_vggt(
        model, ratio=2, resize=resize, layers=layers, other_layers=other, keyframe_every=2, keyframe_selector=picks
    )
    assert [b.attn.mode for b in model.aggregator.global_blocks] == [other, "descriptor", other, "descriptor"]
    got = run(model, images)
    ref = reference_vggt(
        unpatch_vggt(model), S, h, w, layers=layers, other=other, ratio=2, resize=resize, keyframes=picks.picks
    )
    assert_outputs_close(got, run(ref, images), 1e-10)


class FrameAttention(torch.nn.Module):
    """A global block's own attention, run the way a frame block runs: (B*S, P, C)."""

    def __init__(self, attn, S):
        super().__init__()
        self.attn, self.S = attn, S

    def forward(self, x, pos=None):
        B, N, C = x.shape
        return self.attn(x.reshape(B * self.S, N // self.S, C), pos=pos.reshape(B * self.S, N // self.S, 2)).reshape(
            B, N, C
        )


def test_ratio_one_with_frame_local_others_is_dense_plus_frame_attention():
    model = make_model(depth=4, dtype=torch.float64)
    images = make_images(2, 4, 3, 4, dtype=torch.float64)
    layers = (0, 2)
    handmade = copy.deepcopy(model)
    for i, block in enumerate(handmade.aggregator.global_blocks):
        if i not in layers:
            block.attn = FrameAttention(block.attn, 4)
    patch_vggt(model, ratio=1, layers=layers, other_layers="frame")
    assert_outputs_close(run(model, images), run(handmade, images), 1e-10)


def test_unselected_dense_layers_are_vggt_bit_for_bit():
    model = make_model(depth=2)
    images = make_images(1, 4)
    dense = run(model, images)
    patch_vggt(model, layers=())  # no descriptor layer: every global block stays dense
    out = run(model, images)
    for key in KEYS:
        assert torch.equal(out[key], dense[key])


# -- streaming with layer selection ---------------------------------------------------------------------


def test_release_stream_equals_its_training_mode_and_the_reference():
    model = make_model(depth=24)
    S, h, w = 7, 6, 6
    images = make_images(1, S, h, w)
    streamed = stream_vggt(model, images, preset="release-stream", chunk_size=3)
    patch_vggt(model, preset="release-stream", chunk_size=3)
    trained = run(model, images)
    unpatch_vggt(model)
    assert_outputs_close(streamed, trained, 1e-5)
    ref = reference_vggt(
        model, S, h, w, layers=range(9, 20), other="frame", ratio=3, resize="nearest", chunk=3, retain=1
    )
    assert_outputs_close(streamed, run(ref, images), 1e-5)
    # memory only in the 11 descriptor layers: frame 0's patches + every frame's unit (no dropping)
    assert (
        streamed.cache_bytes == 11 * (h * w + S * (PSI + 2 * 2)) * (32 + 2 * 2) * 4
    )  # tokens store: C floats + (y, x) int64


@pytest.mark.parametrize("other", ["frame", "dense"])
def test_streaming_with_layers_equals_the_training_mode(other):
    model = make_model(depth=3)
    images = make_images(2, 7, 3, 5)
    opts = dict(ratio=2, resize="area", layers=(1,), other_layers=other)
    streamed = stream_vggt(model, images, chunk_size=3, retain_every=2, **opts)
    patch_vggt(model, chunk_size=3, retain_every=2, **opts)
    assert_outputs_close(streamed, run(model, images), 1e-5)


# -- keyframe_selector ------------------------------------------------------------------------------------


def test_keyframe_selector_is_used_and_checked():
    model = make_model(depth=2)
    images = make_images(2, 6)
    expect = run(model, images)
    for bad, match in [
        ([[1, 2]], r"\(B, k\)"),
        ([[0, 2], [1, 3]], r"\[1, S\)"),
        ([[2, 2], [1, 3]], "distinct"),
        ([[1, 6], [1, 3]], r"\[1, S\)"),
        ([[1.0, 2.0], [1.0, 3.0]], "long"),
        ([[1], [2]], r"\(2, 2\)"),
    ]:
        patch_vggt(model, ratio=2, keyframe_every=3, keyframe_selector=lambda f, k, bad=bad: torch.tensor(bad))
        with pytest.raises(ValueError, match=match):
            run(model, images)
    unpatch_vggt(model)
    for key in KEYS:
        assert torch.equal(run(model, images)[key], expect[key])
    picks = Picks([[4, 2], [1, 5]])
    patch_vggt(model, ratio=2, keyframe_every=3, keyframe_selector=picks)
    seen = []
    model.aggregator.global_blocks[0].attn.register_forward_pre_hook(
        lambda m, a, kw: seen.append(kw["keyframes"]), with_kwargs=True
    )
    run(model, images)
    assert picks.calls == [((2, 6, 32), 2)] and torch.equal(seen[0], picks.picks)
    with pytest.raises(TypeError, match="callable"):
        patch_vggt(model, keyframe_selector="kmeans")


# -- presets ------------------------------------------------------------------------------------------------


@pytest.mark.quick
def test_presets_resolve_and_explicit_options_override():
    assert set(PRESETS) == {"paper", "release", "release-stream"}
    opts, modes = resolve_options("release", {}, 24)
    assert (opts["ratio"], opts["resize"], opts["min_keyframes"], opts["keyframe_every"]) == (3, "nearest", 2, 200)
    assert modes == ["frame"] * 9 + ["descriptor"] * 11 + ["frame"] * 4
    opts, _ = resolve_options("release-stream", {}, 24)
    assert (opts["chunk_size"], opts["retain_every"], opts["keyframes"]) == (10, 1, False)
    opts, modes = resolve_options(None, {}, 2)
    assert opts == {**resolve_options("paper", {}, 2)[0]} and modes == ["descriptor"] * 2 and opts["ratio"] == 4
    opts, modes = resolve_options("release", {"ratio": 2, "layers": [0]}, 3)
    assert opts["ratio"] == 2 and opts["resize"] == "nearest" and modes == ["descriptor", "frame", "frame"]

    model = make_model(depth=24)
    patch_vggt(model, preset="release", ratio=2)
    attn = model.aggregator.global_blocks[10].attn
    assert (attn.ratio, attn.resize, attn.mode) == (2, "nearest", "descriptor")
    assert "preset='release'" in repr(attn) and "mode='frame'" in repr(model.aggregator.global_blocks[0].attn)
    patch_vggt(model)  # patching again: the paper, every layer
    assert all(b.attn.mode == "descriptor" and b.attn.ratio == 4 for b in model.aggregator.global_blocks)
    assert "preset='paper'" in repr(model.aggregator.global_blocks[0].attn)


def test_bad_presets_and_layers_leave_the_model_unchanged():
    model = make_model(depth=2)
    hooks = hook_count(model)
    for kwargs, err, match in [
        (dict(preset="official"), ValueError, "paper"),
        (dict(preset="release"), ValueError, "24-layer"),
        (dict(layers=[2]), ValueError, r"\[0, 2\)"),
        (dict(layers=[0, 0]), ValueError, "distinct"),
        (dict(layers="01"), TypeError, "iterable"),
        (dict(other_layers="local"), ValueError, "other_layers"),
        (dict(resize="cubic"), ValueError, "resize"),
        (dict(min_keyframes=0), ValueError, "min_keyframes"),
        (dict(mode="frame"), TypeError, "unknown"),
    ]:
        with pytest.raises(err, match=match):
            patch_vggt(model, **kwargs)
        assert hook_count(model) == hooks and not hasattr(model.aggregator, "_flash_descriptor_state")
    patch_vggt(model, preset="release", layers=[1])  # a 2-layer model with layers given is fine
    assert [b.attn.mode for b in model.aggregator.global_blocks] == ["frame", "descriptor"]
    with pytest.raises(ValueError, match="paper"):
        stream_vggt(model, make_images(1, 3), preset="nope")


# -- loading the release's checkpoints -------------------------------------------------------------------


def release_state_dict(model):
    """What flashvggt.pt holds: aggregator, camera head and depth head, no point or track head."""
    return {
        k: v.clone()
        for k, v in model.state_dict().items()
        if k.split(".")[0] in ("aggregator", "camera_head", "depth_head")
    }


@pytest.mark.parametrize("wrap", ["model", "state_dict", None, "file"])
def test_load_checkpoint_reports_the_heads_it_left_alone(wrap, tmp_path):
    source, target = make_model(seed=1), make_model(seed=2)
    state = release_state_dict(source)
    point_before = {k: v.clone() for k, v in target.state_dict().items() if k.startswith("point_head")}
    checkpoint = state if wrap in (None, "file") else {wrap: state, "epoch": 3}
    if wrap == "file":
        torch.save({"model": state}, tmp_path / "flashvggt.pt")
        checkpoint = str(tmp_path / "flashvggt.pt")
    kept = load_checkpoint(patch_vggt(target, preset="paper"), checkpoint)
    assert kept == ["point_head"]
    after = target.state_dict()
    assert all(torch.equal(after[k], v) for k, v in state.items())
    assert all(torch.equal(after[k], v) for k, v in point_before.items())


@pytest.mark.quick
def test_load_checkpoint_raises_on_a_checkpoint_that_does_not_fit():
    target = make_model(seed=2)
    before = {k: v.clone() for k, v in target.state_dict().items()}
    state = release_state_dict(make_model(seed=1))
    for bad, match in [
        ({**state, "aggregator.extra.weight": torch.zeros(1)}, "unexpected"),
        ({**state, "camera_head.pose_branch.bias": torch.zeros(3)}, "shape"),
        ({"model": {"x": 1}}, "no state dict"),
    ]:
        with pytest.raises(ValueError, match=match):
            load_checkpoint(target, {"model": bad} if "model" not in bad else bad)
        after = target.state_dict()
        assert all(torch.equal(after[k], v) for k, v in before.items())  # nothing loaded
    with pytest.raises(TypeError, match="path or a state dict"):
        load_checkpoint(target, 3)


@pytest.mark.parametrize(
    "case",
    [
        "shallower model",
        "one layer of a head",
        "one parameter of the aggregator",
        "a top-level parameter of an aggregator",
    ],
)
def test_load_checkpoint_refuses_a_checkpoint_that_leaves_out_part_of_a_module(case):
    """Whole top-level modules may be absent (the release has no point head); part of one never is."""
    target = make_model(seed=2, depth=4)
    if case == "shallower model":  # a depth-3 model's checkpoint: block 3 would keep its old weights
        state = make_model(seed=1, depth=3).state_dict()
    elif case == "a top-level parameter of an aggregator":  # loaded into the aggregator: camera_token is no module
        state = {k: v for k, v in make_model(seed=1, depth=4).aggregator.state_dict().items() if k != "camera_token"}
        target = target.aggregator
    else:
        state = dict(make_model(seed=1, depth=4).state_dict())
        prefix = "camera_head.trunk.0." if case == "one layer of a head" else "aggregator.camera_token"
        state = {k: v for k, v in state.items() if not k.startswith(prefix)}
    before = {k: v.clone() for k, v in target.state_dict().items()}
    with pytest.raises(ValueError, match="leaves out .* of modules it holds.*another depth or width"):
        load_checkpoint(target, state)
    after = target.state_dict()
    assert all(torch.equal(after[k], v) for k, v in before.items())  # nothing written


# -- sync-free: meta device and fullgraph compile for every new option ------------------------------------

NEW_OPTIONS = [
    dict(resize="nearest"),
    dict(resize="area"),
    dict(mode="frame"),
    dict(mode="dense"),
    dict(min_keyframes=2, keyframe_every=2),
    dict(keyframe_selector=Picks([[1, 2], [2, 3]]), keyframe_every=2),
]


@pytest.mark.parametrize(
    "options",
    NEW_OPTIONS,
    ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items() if k != "keyframe_selector") or "selector",
)
def test_new_options_compile_fullgraph_and_run_on_meta(options):
    x, pos, layout = make_inputs(2, 5, 4, 6)
    da = DescriptorAttention.from_attention(make_attention(4, 6), ratio=2, **options)
    compiled = torch.compile(da, fullgraph=True, backend="eager")
    with torch.no_grad():
        torch.testing.assert_close(compiled(x, pos, layout=layout), da(x, pos, layout=layout))
    with torch.device("meta"):
        from reference_vggt import RotaryPositionEmbedding2D

        meta = DescriptorAttention(
            C,
            HEADS,
            qk_norm=True,
            rope=RotaryPositionEmbedding2D(),
            ratio=2,
            **{k: v for k, v in options.items() if k != "keyframe_selector"},
        )
        out = meta(
            torch.empty(2, 5 * (PSI + 24), C), torch.zeros(2, 5 * (PSI + 24), 2, dtype=torch.long), layout=layout
        )
    assert out.is_meta and out.shape == (2, 5 * (PSI + 24), C)


def test_release_preset_compiles_with_inductor():
    x, pos, layout = make_inputs(1, 6, 6, 6)
    da = DescriptorAttention.from_attention(
        make_attention(6, 6), ratio=3, resize="nearest", keyframe_every=2, min_keyframes=2
    )
    compiled = torch.compile(da, fullgraph=True)
    with torch.no_grad():
        torch.testing.assert_close(compiled(x, pos, layout=layout), da(x, pos, layout=layout), rtol=1e-5, atol=1e-5)


def test_release_preset_model_runs_on_meta():
    from reference_vggt import tiny_vggt

    with torch.device("meta"):
        model = tiny_vggt(depth=24).eval()
    patch_vggt(model, preset="release", keyframe_every=2)
    out = model(torch.empty(1, 6, 3, 56, 70, device="meta"))
    assert out["depth"].is_meta and out["pose_enc"].shape == (1, 6, 9)
