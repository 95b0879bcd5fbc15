"""stream_vggt (chunk-recursive inference) and the streaming-equivalent training mode."""

from __future__ import annotations

import pytest
import torch
from conftest import KEYS, hook_count, make_images, make_model, rel, run

from flash_descriptor_attn import DescriptorAttention
from patch_vggt import is_patched, patch_vggt, stream_vggt, unpatch_vggt


def full_forward(model, images, **opts):
    patch_vggt(model, **opts)
    try:
        return run(model, images)
    finally:
        unpatch_vggt(model)


@pytest.mark.parametrize("B", [1, 2])
@pytest.mark.parametrize("p", [1, 2])
@pytest.mark.parametrize("c", [1, 3])
@pytest.mark.quick
def test_training_mode_equals_streaming(c, p, B):
    model = make_model(depth=3)
    images = make_images(B, 7, 3, 5)  # S = 7: not a multiple of 3
    full = full_forward(model, images, ratio=4, chunk_size=c, retain_every=p)
    streamed = stream_vggt(model, images, chunk_size=c, retain_every=p, ratio=4)
    assert set(streamed) == {*KEYS, "pose_enc_list"}
    for key in KEYS:
        assert streamed[key].shape == full[key].shape
        assert rel(streamed[key], full[key]) <= 1e-5, key


@pytest.mark.parametrize("store", ["kv", "tokens"])
@pytest.mark.quick
def test_each_cache_store_gives_the_streaming_equivalent_forward(store):
    """Each store, against an independent path: the one-forward training mode with the same c and p."""
    model = make_model()
    images = make_images(1, 8)
    expect = full_forward(model, images, ratio=4, chunk_size=3, retain_every=2)
    got = stream_vggt(model, images, chunk_size=3, retain_every=2, ratio=4, store=store)
    for key in KEYS:
        assert rel(got[key], expect[key]) <= 1e-5, key


def test_chunking_really_restricts_attention():
    model = make_model()
    images = make_images(1, 6)
    causal = stream_vggt(model, images, chunk_size=1, retain_every=1)
    chunked = stream_vggt(model, images, chunk_size=3, retain_every=2)
    whole = full_forward(model, images, ratio=4, keyframes=False)
    assert rel(causal["depth"], chunked["depth"]) > 1e-4  # about 4e-3
    assert rel(causal["depth"], whole["depth"]) > 1e-4  # about 7e-3
    # frame 0 sees the same keys in every mode (its chunk starts the sequence), with c = 1
    assert rel(causal["depth"][:, :1], stream_vggt(model, images[:, :1], chunk_size=1)["depth"]) <= 1e-5


def test_one_chunk_is_the_whole_sequence():
    model = make_model()
    images = make_images(2, 5)
    one = stream_vggt(model, images, chunk_size=5, ratio=4)
    whole = full_forward(model, images, ratio=4, keyframes=False)
    for key in KEYS:
        assert rel(one[key], whole[key]) <= 1e-5
    dense = run(model, images)
    exact = stream_vggt(model, images, chunk_size=5, ratio=1)
    for key in KEYS:
        assert rel(exact[key], dense[key]) <= 1e-5


def test_later_chunks_get_the_other_frames_slot():
    """A later chunk's first frame takes the other-frames camera/register slot, as in one forward:
    with the two slots far apart, the stream still equals the streaming-equivalent forward."""
    model = make_model()
    images = make_images(1, 4)
    before = stream_vggt(model, images, chunk_size=2, retain_every=1)
    with torch.no_grad():
        agg = model.aggregator
        agg.camera_token[:, 0] = agg.camera_token[:, 1] + 3 * torch.randn(
            agg.camera_token[:, 1].shape, generator=torch.Generator().manual_seed(0)
        )
    full = full_forward(model, images, ratio=4, chunk_size=2, retain_every=1)
    got = stream_vggt(model, images, chunk_size=2, retain_every=1)
    for key in KEYS:
        assert rel(got[key], full[key]) <= 1e-5, key
    assert rel(got["depth"][:, :1], before["depth"][:, :1]) > 1e-3  # slot 0 (frame 0's) matters


@pytest.mark.quick
def test_iterable_of_chunks_equals_tensor():
    model = make_model()
    images = make_images(2, 7)
    expect = stream_vggt(model, images, chunk_size=3, retain_every=2)
    frames = [images[:, i : i + 1] for i in range(7)]
    uneven = [images[:, :2], images[:, 2:6], images[:, 6:]]
    for source in (iter(frames), uneven, (c for c in images.split(3, dim=1))):
        got = stream_vggt(model, source, chunk_size=3, retain_every=2)
        for key in KEYS:
            assert torch.equal(got[key], expect[key]), key
    single = stream_vggt(model, images[0], chunk_size=3, retain_every=2)  # (S, 3, H, W)
    assert single["depth"].shape[0] == 1


def test_on_chunk_receives_outputs_as_they_exist():
    model = make_model()
    images = make_images(1, 7)
    seen = []
    out = stream_vggt(model, images, chunk_size=3, on_chunk=lambda i, pred: seen.append((i, pred)), output_device="cpu")
    assert [i for i, _ in seen] == [0, 1, 2]
    assert [pred["depth"].shape[1] for _, pred in seen] == [3, 3, 1]
    assert [pred["pose_enc"].shape for _, pred in seen] == [(1, 3, 9), (1, 3, 9), (1, 1, 9)]
    assert [pred.start for _, pred in seen] == [0, 3, 6]
    assert torch.equal(torch.cat([pred["world_points"] for _, pred in seen], dim=1), out["world_points"])
    sizes = [pred.cache_bytes for _, pred in seen]
    assert sizes == sorted(sizes) and sizes[-1] == out.cache_bytes > 0


@pytest.mark.parametrize("store", ["kv", "tokens"])
def test_cache_size(store):
    C, depth, h, w, psi, S, c, p, r = 32, 2, 4, 8, 5, 9, 3, 2, 4
    model = make_model(depth=depth)
    out = stream_vggt(model, make_images(1, S, h, w), chunk_size=c, retain_every=p, ratio=r, store=store)
    retained = sum(len(range(0, min(c, S - t), p)) for t in range(0, S, c))  # frames 0, p, ... of each chunk
    tokens = h * w + retained * (psi + (h // r) * (w // r))
    per_token = 2 * C if store == "kv" else C + 2 * 2  # kv: keys + values; tokens: C + int64 (y, x)
    assert out.cache_bytes == depth * tokens * per_token * 4


def test_streamvggt_style_cache_is_larger():
    model = make_model()
    images = make_images(1, 8, 4, 8)
    ours = stream_vggt(model, images, chunk_size=2, retain_every=2, ratio=4).cache_bytes
    every_token = stream_vggt(model, images, chunk_size=2, retain_every=1, ratio=1).cache_bytes
    assert every_token > 4 * ours


# -- the model afterwards ---------------------------------------------------------------------------


def snapshot(model):
    return {k: v.clone() for k, v in model.state_dict().items()}


def assert_same_state(model, snap):
    state = model.state_dict()
    assert list(state) == list(snap)
    for key, value in snap.items():
        assert state[key].dtype == value.dtype and torch.equal(state[key], value), key


def test_state_dict_unchanged_and_model_restored():
    model = make_model()
    snap, hooks = snapshot(model), hook_count(model)
    originals = [b.attn for b in model.aggregator.global_blocks]
    stream_vggt(model, make_images(1, 5), chunk_size=2)
    assert_same_state(model, snap)
    assert not is_patched(model) and hook_count(model) == hooks
    assert [b.attn for b in model.aggregator.global_blocks] == originals

    patch_vggt(model, ratio=2, keyframe_every=3)
    hooks = hook_count(model)
    stream_vggt(model, make_images(1, 5), chunk_size=2)
    assert_same_state(model, snap)
    assert is_patched(model) and hook_count(model) == hooks
    assert all(
        b.attn.ratio == 2 and b.attn.keyframes and b.attn.keyframe_every == 3 for b in model.aggregator.global_blocks
    )


def test_failure_mid_stream_leaves_model_as_it_was():
    model = patch_vggt(make_model(), ratio=2, keyframe_every=3)
    snap, hooks = snapshot(model), hook_count(model)
    frame_hooks = sum(len(b._forward_pre_hooks) for b in model.aggregator.frame_blocks)
    images = make_images(1, 6)
    expect = run(model, images)

    def fail(index, predictions):
        if index == 1:
            raise RuntimeError("consumer failed")

    with pytest.raises(RuntimeError, match="consumer failed"):
        stream_vggt(model, images, chunk_size=2, on_chunk=fail)
    bad = [make_images(1, 2), make_images(1, 2, 4, 4)]
    with pytest.raises(ValueError, match="first chunk"):
        stream_vggt(model, bad, chunk_size=2)
    assert_same_state(model, snap)
    assert is_patched(model) and hook_count(model) == hooks
    assert sum(len(b._forward_pre_hooks) for b in model.aggregator.frame_blocks) == frame_hooks
    for key in KEYS:
        assert torch.equal(run(model, images)[key], expect[key])


def test_bad_stream_input():
    model = make_model()
    images = make_images(1, 3)
    hooks = hook_count(model)
    for kwargs in (
        dict(chunk_size=0),
        dict(retain_every=0),
        dict(query_points=torch.zeros(1, 4, 2)),
        dict(ratio=0),
        dict(store="disk"),
    ):
        with pytest.raises(ValueError):
            stream_vggt(model, images, **kwargs)
    with pytest.raises(ValueError, match="whole VGGT"):
        stream_vggt(model.aggregator, images)
    with pytest.raises(ValueError, match="shape"):
        stream_vggt(model, torch.rand(3, 42, 56))
    with pytest.raises(TypeError):
        stream_vggt(model, images, keyframes=True)
    with pytest.raises(TypeError, match="each chunk must be a .* tensor, got ndarray"):
        stream_vggt(model, [images[0].numpy()])
    with pytest.raises(ValueError, match="each chunk must be a .* tensor, got"):
        stream_vggt(model, [torch.rand(42, 56)])
    assert not is_patched(model) and hook_count(model) == hooks


# -- the streaming-equivalent training mode ------------------------------------------------------------


def test_training_mode_is_trainable():
    model = patch_vggt(make_model(), ratio=4, chunk_size=1, retain_every=1).train()
    out = model(make_images(1, 4))
    sum(out[k].mean() for k in KEYS).backward()
    for block in model.aggregator.global_blocks:
        assert block.attn.qkv.weight.grad is not None and block.attn.qkv.weight.grad.abs().sum() > 0
    assert all(b.attn.chunk_size == 1 for b in model.aggregator.global_blocks)
    assert "chunk_size=1" in repr(model.aggregator.global_blocks[0].attn)


def test_training_mode_uses_one_attention_call_per_chunk(monkeypatch):
    import torch.nn.functional as F

    calls = []
    sdpa = F.scaled_dot_product_attention
    monkeypatch.setattr(
        F,
        "scaled_dot_product_attention",
        lambda q, k, v, **kw: calls.append((q.shape[-2], k.shape[-2])) or sdpa(q, k, v, **kw),
    )
    model = patch_vggt(make_model(depth=1), ratio=4, chunk_size=3, retain_every=2)
    S, h, w, psi = 7, 3, 4, 5
    run(model, make_images(1, S, h, w))
    U = psi + (h // 4 or 1) * (w // 4)
    P = psi + h * w
    glob = [(q, k) for q, k in calls if q % P == 0 and k != P]  # not frame attention, not the camera trunk
    # chunks of frames [0..2], [3..5], [6]: keys = anchor + retained earlier units + own units
    assert glob == [(3 * P, h * w + 3 * U), (3 * P, h * w + 2 * U + 3 * U), (1 * P, h * w + 4 * U + U)]


def test_meta_device_training_mode():
    """In train mode with checkpointing where torch can checkpoint on meta (not 2.3.1: there
    without gradients, so without checkpointing)."""
    from compat import CHECKPOINT_ON_META
    from reference_vggt import tiny_vggt

    with torch.device("meta"):
        model = tiny_vggt().train()
    patch_vggt(model, chunk_size=2, retain_every=1)
    with torch.set_grad_enabled(CHECKPOINT_ON_META):
        out = model(torch.empty(1, 5, 3, 56, 70, device="meta"))
    assert out["depth"].shape == (1, 5, 56, 70, 1)


def test_chunked_attention_compiles():
    from conftest import make_attention, make_inputs

    x, pos, layout = make_inputs(1, 5, 4, 4)
    da = DescriptorAttention.from_attention(make_attention(4, 4), ratio=2, chunk_size=2, retain_every=1)
    compiled = torch.compile(da, fullgraph=True, backend="eager")
    with torch.no_grad():
        torch.testing.assert_close(compiled(x, pos, layout=layout), da(x, pos, layout=layout))


def test_keep_outputs_false_hands_outputs_to_on_chunk_only():
    model = make_model()
    images = make_images(1, 5)
    seen = []
    out = stream_vggt(model, images, chunk_size=2, keep_outputs=False, on_chunk=lambda i, pred: seen.append(pred))
    full = stream_vggt(model, images, chunk_size=2)
    assert set(out) == {"pose_enc", "pose_enc_list"} and torch.equal(out["pose_enc"], full["pose_enc"])
    assert torch.equal(torch.cat([p["depth"] for p in seen], dim=1), full["depth"])


def test_earlier_chunks_layer_outputs_are_freed():
    """Only the memory (and a copy of the camera tokens) outlives a chunk, not its layer outputs."""
    import gc
    import weakref

    model = make_model(depth=2)
    refs, alive = [], []
    model.aggregator.register_forward_hook(
        lambda m, a, out: refs.append([weakref.ref(t) for t in out[0] if t is not None])
    )

    def check(index, predictions):
        gc.collect()
        alive.append(sum(r() is not None for chunk in refs[:index] for r in chunk))

    stream_vggt(model, make_images(1, 6), chunk_size=2, on_chunk=check)
    assert alive == [0, 0, 0]


# -- outputs are their own tensors ------------------------------------------------------------------------


def storages(tensors):
    return [t.untyped_storage()._cdata for t in tensors]


@pytest.mark.parametrize("source", ["tensor", "iterable"])
def test_stream_outputs_never_alias_what_on_chunk_gets(source):
    """An on_chunk that changes its predictions in place (a viewer clamping depth) leaves the result alone."""
    model = make_model()
    images = make_images(1, 6)
    frames = images if source == "tensor" else [images[:, i : i + 2] for i in range(0, 6, 2)]
    clean = stream_vggt(model, frames, chunk_size=2)
    seen = []

    def clamp(index, pred):
        seen.append(pred)
        pred["depth"].clamp_(max=0.0)

    out = stream_vggt(model, frames, chunk_size=2, on_chunk=clamp)
    for key in KEYS:
        assert torch.equal(out[key], clean[key]), key
    tensors = [out[k] for k in KEYS] + list(out["pose_enc_list"][:-1])
    assert len(set(storages(tensors))) == len(tensors)  # no output aliases another
    assert not set(storages(tensors)) & set(storages(p[k] for p in seen for k in p))


def test_infer_outputs_never_alias_what_on_chunk_gets():
    from patch_vggt import infer_vggt

    model = patch_vggt(make_model(), ratio=2)
    images = make_images(1, 6)
    clean = infer_vggt(model, images, frames_per_chunk=2)
    seen = []
    out = infer_vggt(
        model, images, frames_per_chunk=2, on_chunk=lambda i, p: (seen.append(p), p["depth"].clamp_(max=0.0))
    )
    for key in KEYS:
        assert torch.equal(out[key], clean[key]), key
    tensors = [out[k] for k in KEYS]
    assert len(set(storages(tensors))) == len(tensors)
    assert not set(storages(tensors)) & set(storages(p[k] for p in seen for k in p))
