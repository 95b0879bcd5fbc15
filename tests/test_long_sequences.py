"""Long sequences in bounded memory: patch_vggt(frames_per_chunk=N) and infer_vggt."""

from __future__ import annotations

import copy
import functools
import threading

import pytest
import torch
from compat import CHECKPOINT_ON_META, cpu_bf16_attention
from conftest import KEYS, assert_close, grad_error, make_deep_model, make_images, run
from reference_vggt import tiny_vggt
from torch.utils._python_dispatch import TorchDispatchMode

from flash_descriptor_attn import DescriptorAttention, FrameLayout, KeyValues
from patch_vggt import (
    INTERMEDIATES,
    DescriptorBlock,
    get_aggregator,
    infer_vggt,
    is_patched,
    patch_vggt,
    stream_vggt,
    unpatch_vggt,
)

# (patch_vggt options) for a 3-layer model: None = unpatched (dense)
CONFIGS = {
    "dense": None,
    "paper-keyframes": dict(keyframe_every=3),
    "release": dict(preset="release", layers=(1,)),
    "release-stream": dict(preset="release-stream", layers=(1, 2)),
    "dense-other-layers": dict(layers=(1,), other_layers="dense", keyframe_every=4),
    "ratio-1": dict(ratio=1),
}

make_model = make_deep_model
make_images = functools.partial(make_images, h=4, w=5)  # 56x70 frames


class RowsSeen:
    """The largest number of rows (frames) one call of any frame/global block's MLP saw."""

    def __init__(self, model):
        agg = get_aggregator(model)
        self.most = {"frame": 0, "global": 0}
        self.handles = []
        for kind in ("frame", "global"):
            for block in getattr(agg, f"{kind}_blocks"):
                self.handles.append(block.mlp.register_forward_hook(self.seen(kind)))

    def seen(self, kind):
        def hook(module, args, out):
            x = args[0]
            rows = x.shape[0] if kind == "frame" else x.shape[1] // 25 * x.shape[0]  # P = 5 + 4*5 = 25
            self.most[kind] = max(self.most[kind], rows)

        return hook


# -- drop-in: patch_vggt(frames_per_chunk=N) ------------------------------------------------------------


@pytest.mark.parametrize("name", [n for n in CONFIGS if CONFIGS[n] is not None])
@pytest.mark.parametrize("B", [1, 2])
@pytest.mark.quick
def test_drop_in_equals_the_unchunked_patched_forward(name, B):
    config = CONFIGS[name]
    model = make_model(config)
    images = make_images(B, 11)
    ref = run(model, images)
    patch_vggt(model, **config, frames_per_chunk=4)  # S = 11: chunks of 4, 4, 3
    seen = RowsSeen(model)
    got = run(model, images)
    assert_close(got, ref)
    assert 0 < seen.most["frame"] <= 4 and 0 < seen.most["global"] <= 4 * B  # every block ran in chunks


def test_drop_in_is_a_preset_option_and_keeps_the_state_dict():
    model = make_model()
    keys = list(model.state_dict())
    classes = [type(m) for m in model.modules()]
    patch_vggt(model, preset="paper", frames_per_chunk=3)
    assert list(model.state_dict()) == keys
    assert all(isinstance(b.attn, DescriptorAttention) for b in model.aggregator.global_blocks)
    # the loop hands each block its chunks: no hook, no instance forward anywhere, frame blocks as they were
    assert not any(m._forward_pre_hooks or m._forward_hooks or "forward" in m.__dict__ for m in model.modules())
    assert all(
        type(b) is type(model.aggregator.frame_blocks[0]) and not isinstance(b, DescriptorBlock)
        for b in model.aggregator.frame_blocks
    )
    patch_vggt(model, preset="paper")  # reconfigured without chunks
    patch_vggt(model, frames_per_chunk=3)
    unpatch_vggt(model)
    assert [type(m) for m in model.modules()] == classes
    assert list(model.state_dict()) == keys


@pytest.mark.parametrize(
    "value, error", [(0, ValueError), (-2, ValueError), (True, TypeError), ("4", TypeError), (2.0, TypeError)]
)
def test_drop_in_rejects_bad_chunk_sizes_and_changes_nothing(value, error):
    model = make_model()
    with pytest.raises(error, match="frames_per_chunk"):
        patch_vggt(model, frames_per_chunk=value)
    assert not is_patched(model)
    patch_vggt(model, keyframe_every=3)
    with pytest.raises(error, match="frames_per_chunk"):
        patch_vggt(model, frames_per_chunk=value)
    assert model.aggregator.global_blocks[0].attn.keyframe_every == 3  # the earlier configuration stands


def test_drop_in_needs_blocks_with_norm1():
    model = make_model()
    del model.aggregator.global_blocks[1].norm1
    with pytest.raises(ValueError, match="norm1"):
        patch_vggt(model, frames_per_chunk=2)
    assert not is_patched(model)


@pytest.mark.parametrize("reentrant", [False, True])
def test_drop_in_trains_with_block_checkpointing_like_the_unchunked_model(reentrant):
    """VGGT's training mode checkpoints every block: the chunked block recomputes the same chunks."""
    images = make_images(2, 7)
    grads, losses = [], []
    for chunk in (None, 3):
        model = make_model(dict(keyframe_every=3, frames_per_chunk=chunk)).train()
        model.aggregator.use_reentrant = reentrant
        out = model(images)
        loss = sum(out[k].double().square().mean() for k in KEYS)
        loss.backward()
        losses.append(loss.item())
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    assert abs(losses[0] - losses[1]) <= 1e-6 * abs(losses[0])
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 10
    assert grad_error(grads[1], grads[0]) <= 1e-4


def test_drop_in_threads_keep_their_own_chunks():
    model = make_model(dict(keyframe_every=3, frames_per_chunk=2))
    inputs = [make_images(1, 9, seed=1), make_images(2, 5, seed=2)]
    expected = [run(model, x) for x in inputs]
    results, barrier = [None, None], threading.Barrier(2)

    def work(i):
        barrier.wait()
        for _ in range(3):
            results[i] = run(model, inputs[i])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for got, ref in zip(results, expected):
        assert_close(got, ref, tol=0)


@pytest.mark.parametrize("train", [False, True])
def test_drop_in_runs_on_meta(train):
    with torch.device("meta"):
        model = tiny_vggt(depth=2).train(train)
    patch_vggt(model, keyframe_every=2, frames_per_chunk=2)
    with torch.set_grad_enabled(train and CHECKPOINT_ON_META):
        out = model(torch.empty(2, 5, 3, 56, 70, device="meta"))
    assert out["depth"].device.type == "meta" and out["depth"].shape == (2, 5, 56, 70, 1)


@pytest.mark.parametrize("options", [dict(keyframe_every=3), dict(chunk_size=2)])
def test_a_query_chunk_against_a_key_value_set_compiles_fullgraph(options):
    torch.manual_seed(0)
    attn = DescriptorAttention(32, num_heads=4, qk_norm=True, **options).eval()
    layout, chunk = FrameLayout(7, 4, 5, 5), FrameLayout(3, 4, 5, 5)
    x = torch.randn(1, 7 * 25, 32)
    norm = torch.nn.LayerNorm(32)

    def step(x):
        kv = attn.key_values(x, None, layout, norm=norm, frames_per_chunk=2)
        return attn(norm(x[:, 2 * 25 : 5 * 25]), layout=chunk, key_values=kv, frame_offset=2)

    with torch.no_grad():
        ref = step(x)
        got = torch.compile(step, backend="eager", fullgraph=True)(x)
    assert torch.allclose(got, ref, atol=1e-6)


def test_a_block_called_outside_a_forward_runs_whole():
    model = make_model(dict(frames_per_chunk=2))
    block = model.aggregator.frame_blocks[0]
    x = torch.randn(6, 25, 32)
    pos = torch.randint(0, 5, (6, 25, 2))
    with torch.no_grad():
        unpatched = type(block).forward(block, x, pos)
        assert torch.allclose(block(x, pos=pos), unpatched, atol=1e-6)  # rows in chunks of 2
        assert torch.allclose(block.forward(x, pos), unpatched, atol=1e-6)  # a direct forward call: the same


def test_a_chunked_model_copies_streams_and_unpatches_like_any_patched_model():
    model = make_model(dict(keyframe_every=3, frames_per_chunk=3))
    images = make_images(1, 8)
    ref = run(model, images)
    twin = copy.deepcopy(model)
    assert_close(run(twin, images), ref, tol=0)
    unpatch_vggt(twin)
    assert [type(m) for m in twin.modules()] == [type(m) for m in make_model().modules()] and is_patched(model)
    streamed = stream_vggt(model, images, chunk_size=4)  # the stream's view runs its blocks whole
    assert streamed["depth"].shape == ref["depth"].shape
    with pytest.raises(TypeError, match="frames_per_chunk"):
        stream_vggt(model, images, frames_per_chunk=2)
    assert_close(run(model, images), ref, tol=0)


# -- DescriptorAttention.key_values ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "options", [dict(), dict(resize="nearest", ratio=3), dict(chunk_size=2, retain_every=2), dict(mode="dense")]
)
def test_queries_in_chunks_against_one_key_value_set_equal_one_call(options):
    torch.manual_seed(0)
    attn = DescriptorAttention(32, num_heads=4, qk_norm=True, keyframe_every=3, **options).eval()
    layout = FrameLayout(7, 4, 5, 5)
    x = torch.randn(2, 7 * 25, 32)
    with torch.no_grad():
        ref = attn(x, layout=layout)
        kv = attn.key_values(x, None, layout, frames_per_chunk=3)
        assert isinstance(kv, KeyValues) and kv.k is not None and kv.tokens is None
        parts = []
        for start in range(0, 7, 2):
            stop = min(start + 2, 7)
            chunk = x.view(2, 7, 25, 32)[:, start:stop].reshape(2, -1, 32)
            parts.append(attn(chunk, layout=FrameLayout(stop - start, 4, 5, 5), key_values=kv, frame_offset=start))
    got = torch.cat([p.view(2, -1, 25, 32) for p in parts], dim=1).view_as(ref)
    assert ((got - ref).abs().max() / ref.abs().max()).item() <= 1e-5


def test_key_values_arguments_are_checked():
    attn = DescriptorAttention(32, num_heads=4).eval()
    layout = FrameLayout(4, 4, 5, 5)
    x = torch.randn(1, 100, 32)
    kv = attn.key_values(x, None, layout)
    with pytest.raises(TypeError, match="KeyValues"):
        attn(x, layout=layout, key_values=(kv.k, kv.v))
    with pytest.raises(ValueError, match="frame_offset"):
        attn(x[:, :50], layout=FrameLayout(2, 4, 5, 5), key_values=kv, frame_offset=3)
    with pytest.raises(ValueError, match="projected"):
        attn(x, layout=layout, key_values=attn.key_values(x, None, layout, project=False))
    with pytest.raises(ValueError, match="frame-local"):
        DescriptorAttention(32, num_heads=4, mode="frame").key_values(x, None, layout)


# -- infer_vggt ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["dense", "paper-keyframes", "release", "release-stream"])
@pytest.mark.parametrize("B", [1, 2])
@pytest.mark.parametrize("intermediates", INTERMEDIATES)
def test_infer_vggt_equals_the_model(name, B, intermediates):
    model = make_model(CONFIGS[name])
    images = make_images(B, 11)
    with torch.no_grad():
        full = model(images)
    ref = {k: v for k, v in full.items() if k in KEYS}
    got = infer_vggt(model, images, frames_per_chunk=4, intermediates=intermediates)
    assert list(got) == list(full)  # every key model(images) returns, in its order (pose_enc_list included)
    assert_close(got, ref)
    assert len(got["pose_enc_list"]) == len(full["pose_enc_list"]) and got["pose_enc_list"][-1] is got["pose_enc"]
    assert got["images"] is images


@pytest.mark.quick
def test_infer_vggt_hands_each_chunk_over_and_writes_to_the_output_device():
    model = make_model(CONFIGS["paper-keyframes"])
    images = make_images(1, 10)
    ref = run(model, images)
    seen = []
    got = infer_vggt(
        model,
        images[0],
        frames_per_chunk=4,
        output_device="meta",
        on_chunk=lambda index, p: seen.append((index, {k: v.clone() for k, v in p.items()})),
    )
    assert [i for i, _ in seen] == [0, 1, 2]
    assert (
        all(v.device.type == "meta" for k, v in got.items() if k in KEYS) and got["depth"].shape == ref["depth"].shape
    )
    for (_index, p), (start, stop) in zip(seen, [(0, 4), (4, 8), (8, 10)]):
        assert set(p) == {"depth", "depth_conf", "world_points", "world_points_conf"}
        assert p["depth"].device.type == "meta" and p["depth"].shape[1] == stop - start


def test_infer_vggt_leaves_the_model_as_it_was():
    model = make_model(dict(preset="release", layers=(1,), frames_per_chunk=5))
    state = {k: v.clone() for k, v in model.state_dict().items()}
    attns = [b.attn for b in model.aggregator.global_blocks]
    options = [a.options for a in attns]
    hooks = [len(m._forward_pre_hooks) + len(m._forward_hooks) for m in model.modules()]
    classes = [type(m) for m in model.modules()]
    infer_vggt(model, make_images(1, 7), frames_per_chunk=3, intermediates="recompute")
    assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())
    assert [b.attn for b in model.aggregator.global_blocks] == attns and [a.options for a in attns] == options
    assert [len(m._forward_pre_hooks) + len(m._forward_hooks) for m in model.modules()] == hooks
    assert [type(m) for m in model.modules()] == classes
    unpatched = make_model()
    infer_vggt(unpatched, make_images(1, 5), frames_per_chunk=2)
    assert not is_patched(unpatched)


class Storages(TorchDispatchMode):
    """The shapes of the tensors created under the mode, one entry per storage (views add nothing)."""

    def __init__(self):
        super().__init__()
        self.shapes, self.kept = {}, []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, (tuple, list)) else [out]:
            if isinstance(t, torch.Tensor):
                storage = t.untyped_storage()
                self.kept.append(storage)  # alive until the end: no address is reused
                self.shapes.setdefault(storage._cdata, tuple(t.shape))
        return out


def test_recompute_keeps_no_layer_output_of_the_whole_sequence():
    """(B, S, P, 2C) layer outputs nowhere, and of the sequence's (B, S, P, C) tensors only the
    residual stream; "device" keeps the heads' layers (2 cached layers, frame and global halves)."""
    model = make_model(CONFIGS["paper-keyframes"])
    images = make_images(1, 11)
    for mode, expect in (("device", 1 + 2 * 2), ("cpu", 1 + 2 * 2), ("recompute", 1)):
        with Storages() as seen:
            infer_vggt(model, images, frames_per_chunk=4, intermediates=mode)
        shapes = list(seen.shapes.values())
        assert (1, 11, 25, 64) not in shapes
        assert shapes.count((1, 11, 25, 32)) + shapes.count((11, 1, 25, 32)) == expect, mode


def test_infer_vggt_runs_on_meta_and_under_autocast():
    with torch.device("meta"):
        model = tiny_vggt(depth=2).eval()
    patch_vggt(model, keyframe_every=2)
    out = infer_vggt(model, torch.empty(2, 5, 3, 56, 70, device="meta"), frames_per_chunk=2, intermediates="recompute")
    assert (
        out["depth"].device.type == "meta"
        and out["depth"].shape == (2, 5, 56, 70, 1)
        and out["pose_enc"].shape == (2, 5, 9)
    )
    model = make_model(CONFIGS["paper-keyframes"])
    images = make_images(1, 7)
    with torch.autocast("cpu", dtype=torch.bfloat16), cpu_bf16_attention():
        ref = run(model, images)
        got = infer_vggt(model, images, frames_per_chunk=3)
    assert_close(got, ref, tol=2e-2)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(frames_per_chunk=0), ValueError, "frames_per_chunk"),
        (dict(frames_per_chunk=2.5), TypeError, "frames_per_chunk"),
        (dict(intermediates="gpu"), ValueError, "intermediates"),
        (dict(on_chunk=3), TypeError, "on_chunk"),
        (dict(output_device="nonsense"), ValueError, "output_device"),
        (dict(query_points=torch.zeros(1, 2, 2)), ValueError, "query_points"),
    ],
)
@pytest.mark.quick
def test_infer_vggt_rejects_bad_arguments(kwargs, error, match):
    with pytest.raises(error, match=match):
        infer_vggt(make_model(), make_images(1, 3), **kwargs)


def test_infer_vggt_rejects_bad_inputs():
    model = make_model()
    with pytest.raises(ValueError, match="multiples of patch_size"):
        infer_vggt(model, torch.rand(1, 3, 3, 50, 70))
    with pytest.raises(ValueError, match="images must be"):
        infer_vggt(model, torch.rand(3, 50, 70))
    with pytest.raises(ValueError, match="whole VGGT"):
        infer_vggt(model.aggregator, make_images(1, 3))


# -- found by attacking it -------------------------------------------------------------------------------------


@pytest.mark.parametrize("intermediates", INTERMEDIATES)
def test_infer_vggt_follows_an_aggregator_that_runs_global_blocks_first(intermediates):
    model = make_model(CONFIGS["paper-keyframes"])
    model.aggregator.aa_order = ["global", "frame"]
    images = make_images(1, 5)
    assert_close(infer_vggt(model, images, frames_per_chunk=2, intermediates=intermediates), run(model, images))


def test_a_wrapper_of_a_chunked_forward_keeps_working_and_unpatching_undoes_the_chunks():
    model = make_model(dict(keyframe_every=3))
    images = make_images(1, 6)
    ref = run(model, images)
    patch_vggt(model, keyframe_every=3, frames_per_chunk=2)
    block = model.aggregator.frame_blocks[0]
    inner = block.forward
    calls = []

    def wrapper(*args, **kwargs):  # what accelerate's hooks and similar tools install
        calls.append(1)
        return inner(*args, **kwargs)

    block.forward = wrapper
    assert_close(run(model, images), ref)
    seen = RowsSeen(model)
    unpatch_vggt(model)
    patch_vggt(model, keyframe_every=3)
    assert_close(run(model, images), ref, tol=0)  # the wrapper now runs the block whole
    assert calls and seen.most["frame"] == 6


def test_an_attention_pre_hook_that_changes_its_input_runs_that_block_whole():
    model = make_model(dict(keyframe_every=3))
    shift = torch.linspace(-1, 1, 32)
    model.aggregator.global_blocks[1].attn.register_forward_pre_hook(
        lambda m, a, kw: ((a[0] + shift,) + a[1:], kw), with_kwargs=True
    )
    images = make_images(1, 6)
    ref = run(model, images)
    patch_vggt(model, keyframe_every=3, frames_per_chunk=2)
    with pytest.warns(UserWarning, match="pre-hooks"):
        got = run(model, images)
    assert_close(got, ref)


def test_infer_vggt_keeps_the_hooks_on_the_attentions():
    model = make_model(CONFIGS["release"])
    model.aggregator.global_blocks[1].attn.register_forward_hook(lambda m, a, out: out * 1.5)
    images = make_images(1, 7)
    for mode in INTERMEDIATES:
        assert_close(infer_vggt(model, images, frames_per_chunk=3, intermediates=mode), run(model, images))


def test_key_values_are_checked_against_the_queries():
    torch.manual_seed(0)
    attn = DescriptorAttention(32, num_heads=4).eval()
    layout = FrameLayout(4, 4, 5, 5)
    x = torch.randn(1, 100, 32)
    kv = attn.key_values(x, None, layout)
    with pytest.raises(ValueError, match="height, width, patch_start_idx"):
        attn(torch.randn(1, 2 * 21, 32), layout=FrameLayout(2, 4, 4, 5), key_values=kv)
    streaming = DescriptorAttention(32, num_heads=4, chunk_size=2).eval()
    with pytest.raises(ValueError, match="one-forward"):
        streaming(x, layout=layout, key_values=kv)
    with pytest.raises(ValueError, match="streaming-equivalent"):
        attn(x, layout=layout, key_values=streaming.key_values(x, None, layout))
    with pytest.raises(ValueError, match="frame_offset"):
        attn(x, layout=layout, frame_offset=2)
    with pytest.raises(ValueError, match="x must be"):
        attn.key_values(x[0], None, layout)
    with pytest.raises(ValueError, match="channels"):
        attn.key_values(torch.randn(1, 100, 16), None, layout)
    with pytest.raises(ValueError, match="keyframes"):
        attn.key_values(x, None, layout, keyframes=torch.tensor([[0.5]]))


def test_infer_vggt_checks_the_output_device_first_and_runs_cpu_intermediates_on_meta():
    model = make_model()
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="output_device"):
            infer_vggt(model, make_images(1, 3), output_device="cuda")
    with torch.device("meta"):
        meta = tiny_vggt(depth=2).eval()
    out = infer_vggt(meta, torch.empty(1, 5, 3, 56, 70, device="meta"), frames_per_chunk=2, intermediates="cpu")
    assert out["depth"].shape == (1, 5, 56, 70, 1)
