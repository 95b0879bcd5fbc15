"""Sanity tests for the tiny reference VGGT stand-in."""

from __future__ import annotations

import functools

import conftest
import pytest
import torch
from reference_vggt import (
    VGGT,
    Aggregator,
    Attention,
    Block,
    RotaryPositionEmbedding2D,
    default_cached_layer_indices,
    slot_expand,
)

KEYS = {*conftest.KEYS, "images"}
_model = functools.partial(conftest.make_model, init_values=0.01)  # the reference's own layer scales
_images = functools.partial(conftest.make_images, h=3, w=5)  # 42x70 frames
_assert_close = conftest.assert_tensors_close


def _check_shapes(out: dict, B: int, S: int, H: int, W: int) -> None:
    assert set(out) == KEYS | {"pose_enc_list"}  # as upstream: the pose encodings of every refinement iteration too
    assert out["pose_enc_list"][-1] is out["pose_enc"]
    assert out["pose_enc"].shape == (B, S, 9)
    assert out["depth"].shape == (B, S, H, W, 1)
    assert out["depth_conf"].shape == (B, S, H, W)
    assert out["world_points"].shape == (B, S, H, W, 3)
    assert out["world_points_conf"].shape == (B, S, H, W)
    assert out["images"].shape == (B, S, 3, H, W)
    for k in KEYS:
        assert torch.isfinite(out[k]).all(), k
    assert (out["depth"] > 0).all() and (out["depth_conf"] > 1).all() and (out["world_points_conf"] > 1).all()


@pytest.mark.parametrize("B", [1, 2])
@pytest.mark.parametrize("S", [1, 3])
def test_output_shapes_non_square(B, S):
    m = _model()
    with torch.no_grad():
        out = m(_images(B, S))
    _check_shapes(out, B, S, 42, 70)
    agg_list, psi = m.aggregator(_images(B, S))
    assert psi == m.aggregator.patch_start_idx == 5
    assert len(agg_list) == 2 and all(t.shape == (B, S, 5 + 3 * 5, 64) for t in agg_list)


def test_structure_and_attributes():
    m = _model(depth=6)
    agg = m.aggregator
    assert agg.aa_order == ["frame", "global"] and agg.aa_block_size == 1
    assert agg.camera_token.shape == (1, 2, 1, 32) and agg.register_token.shape == (1, 2, 4, 32)
    assert agg.patch_size == 14 and isinstance(agg.rope, RotaryPositionEmbedding2D)
    assert agg.cached_layer_indices == set(default_cached_layer_indices(6)) and 5 in agg.cached_layer_indices
    assert default_cached_layer_indices(24) == [4, 11, 17, 23]
    assert default_cached_layer_indices(3) == [0, 1, 2]
    assert m.track_head is None
    blk = agg.global_blocks[0]
    assert isinstance(blk, Block) and isinstance(blk.attn, Attention)
    assert [n for n, _ in blk.named_children()] == ["norm1", "attn", "ls1", "norm2", "mlp", "ls2"]
    assert [n for n, _ in blk.attn.named_children()] == [
        "qkv",
        "q_norm",
        "k_norm",
        "attn_drop",
        "proj",
        "proj_drop",
        "rope",
    ]
    assert all(b.attn.rope is agg.rope for b in list(agg.frame_blocks) + list(agg.global_blocks))
    assert torch.allclose(blk.ls1.gamma, torch.full((32,), 0.01))
    # rope adds no state; normalisation buffers are non-persistent
    assert not any("rope" in k or "resnet" in k for k in m.state_dict())
    with torch.no_grad():
        m(_images(1, 2))
    uncached = [i for i in range(6) if i not in agg.cached_layer_indices]
    agg_list, _ = agg(_images(1, 2))
    assert all(agg_list[i] is None for i in uncached)


def test_four_d_input():
    m = _model()
    imgs = _images(1, 2)
    with torch.no_grad():
        a = m(imgs[0])
        b = m(imgs)
    _check_shapes(a, 1, 2, 42, 70)
    for k in KEYS:
        _assert_close(a[k], b[k])


def test_vit_patch_embed():
    m = _model(patch_embed="vit", encoder_depth=1)
    captured = {}
    m.aggregator.patch_embed.register_forward_hook(lambda mod, inp, out: captured.update(out=out))
    with torch.no_grad():
        out = m(_images(2, 3))
    _check_shapes(out, 2, 3, 42, 70)
    assert isinstance(captured["out"], dict) and captured["out"]["x_norm_patchtokens"].shape == (6, 15, 32)


def test_camera_slots():
    m = _model()
    imgs = _images(1, 1)
    with torch.no_grad():
        ref = m(imgs)
        m.aggregator.camera_token[:, 1].add_(1.0)
        m.aggregator.register_token[:, 1].add_(1.0)
        same = m(imgs)
        # a direction the model can see: LayerNorm removes a shift shared by every channel, so
        # adding 1.0 to each would change pose_enc by rounding only
        g = torch.Generator().manual_seed(0)
        m.aggregator.camera_token[:, 0].add_(torch.randn(m.aggregator.camera_token[:, 0].shape, generator=g))
        diff = m(imgs)
    for k in KEYS:
        _assert_close(ref[k], same[k])
    change = ((diff["pose_enc"] - ref["pose_enc"]).norm() / ref["pose_enc"].norm()).item()
    assert change > 1e-2, change  # far above rounding (about 1e-7 relative in float32)
    tok = torch.arange(2 * 3 * 4, dtype=torch.float32).view(1, 2, 3, 4)
    e = slot_expand(tok, 2, 3).view(2, 3, 3, 4)
    assert torch.equal(e[:, 0], tok[:, 0].expand(2, 3, 4)) and torch.equal(e[:, 2], tok[:, 1].expand(2, 3, 4))
    assert slot_expand(tok, 2, 1).shape == (2, 3, 4)


def test_frames_interact_through_global_attention():
    m = _model(init_values=1.0)  # layer scales of 1: another frame's change shows well above rounding
    imgs = _images(1, 3)
    imgs2 = imgs.clone()
    imgs2[:, 2] = torch.rand_like(imgs2[:, 2])
    with torch.no_grad():
        a, b = m(imgs), m(imgs2)
    change = ((a["depth"][:, 0] - b["depth"][:, 0]).norm() / a["depth"][:, 0].norm()).item()
    assert change > 1e-4, change  # about 3e-3; float32 rounding is about 1e-7


def test_rope_identity_and_norm():
    rope = RotaryPositionEmbedding2D(100.0)
    rope.table_size = 8
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 4, 10, 16, generator=g)
    zeros = torch.zeros(2, 10, 2, dtype=torch.long)
    _assert_close(rope(x, zeros), x)
    pos = torch.randint(0, 8, (2, 10, 2), generator=g)
    y = rope(x, pos)
    assert y.shape == x.shape and not torch.allclose(y, x)
    _assert_close(y.norm(dim=-1), x.norm(dim=-1))
    # relative: shifting all positions leaves q.k unchanged
    q, k = x, torch.randn(2, 4, 10, 16, generator=g)
    p1 = torch.randint(0, 4, (2, 10, 2), generator=g)
    s1 = rope(q, p1) @ rope(k, p1).transpose(-1, -2)
    s2 = rope(q, p1 + 3) @ rope(k, p1 + 3).transpose(-1, -2)
    _assert_close(s1, s2, atol=1e-5, rtol=1e-5)
    with pytest.raises(TypeError):
        rope(x, pos.float())
    assert rope(x.double(), pos).dtype == torch.float64
    assert len(list(rope.parameters())) == 0 and len(list(rope.buffers())) == 0


@pytest.mark.parametrize("mode", ["eval", "train"])
def test_meta_device_forward(mode):
    """Train mode checkpoints every block where torch can checkpoint on meta (not 2.3.1: there the
    train-mode forward runs without gradients, so without checkpointing)."""
    from compat import CHECKPOINT_ON_META

    with torch.device("meta"):
        m = VGGT().train(mode == "train")
        with torch.set_grad_enabled(mode == "train" and CHECKPOINT_ON_META):
            out = m(torch.empty(1, 2, 3, 56, 56, device="meta"))
    assert out["depth"].is_meta and out["pose_enc"].shape == (1, 2, 9)
    assert out["world_points"].shape == (1, 2, 56, 56, 3)


def test_train_mode_backward_matches_eval():
    m = _model()
    imgs = _images(1, 2)
    with torch.no_grad():
        ref = m(imgs)
    m.train()
    out = m(imgs)
    loss = sum(out[k].float().mean() for k in KEYS - {"images"})
    loss.backward()
    for k in KEYS:
        _assert_close(out[k].detach(), ref[k])
    g = m.aggregator.global_blocks[0].attn.qkv.weight.grad
    assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0
    assert m.aggregator.camera_token.grad is not None


def test_float64():
    m = _model().double()
    with torch.no_grad():
        out = m(_images(1, 2, dtype=torch.float64))
    for k in KEYS:
        assert out[k].dtype == torch.float64, k
    _check_shapes(out, 1, 2, 42, 70)


def test_fused_matches_math_attention():
    m = _model()
    imgs = _images(1, 2)
    with torch.no_grad():
        a = m(imgs)
        for blk in list(m.aggregator.frame_blocks) + list(m.aggregator.global_blocks):
            blk.attn.fused_attn = False
        b = m(imgs)
    for k in KEYS:
        _assert_close(a[k], b[k], atol=1e-5, rtol=1e-4)


def test_errors():
    m = _model()
    with pytest.raises(ValueError):
        m(_images(1, 2), query_points=torch.zeros(1, 4, 2))
    with pytest.raises(ValueError):
        m(torch.rand(1, 2, 3, 40, 70))
    with pytest.raises(ValueError):
        m.aggregator(torch.rand(2, 3, 42, 70))
    with pytest.raises(ValueError):
        Aggregator(embed_dim=32, depth=3, num_heads=4, cached_layer_indices=[0, 1])


def test_compile_fullgraph_aggregator():
    m = _model()
    imgs = _images(1, 2)
    with torch.no_grad():
        ref, _ = m.aggregator(imgs)
        compiled = torch.compile(m.aggregator, backend="eager", fullgraph=True)
        out, _ = compiled(imgs)
    for a, b in zip(ref, out):
        _assert_close(a, b)
