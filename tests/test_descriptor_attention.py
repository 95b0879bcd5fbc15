"""DescriptorAttention and select_keyframes, checked against independent computations."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from conftest import HEADS, PSI, C, make_attention, make_inputs  # noqa: F401  (shared helpers)
from reference_vggt import Attention, RotaryPositionEmbedding2D  # noqa: F401

from flash_descriptor_attn import DescriptorAttention, FrameLayout, num_keyframes, select_keyframes


def reference_descriptor_attention(attn, x, pos, layout, r, keyframes, special=True, first=True):
    """An independent, frame-by-frame implementation of the semantics in the README."""
    B, N, _ = x.shape
    S, h, w, psi = layout.frames, layout.height, layout.width, layout.patch_start_idx
    hd, wd = max(1, h // r), max(1, w // r)
    outs = []
    for b in range(B):
        toks, poss = [], []
        for s in range(S):
            fr = x[b, s * (psi + h * w) : (s + 1) * (psi + h * w)]
            fp = pos[b, s * (psi + h * w) : (s + 1) * (psi + h * w)]
            g = fr[psi:].T.reshape(1, C, h, w).to(torch.promote_types(x.dtype, torch.float32))
            d = F.interpolate(g, size=(hd, wd), mode="bilinear", align_corners=False).to(x.dtype)
            gp = fp[psi:].T.reshape(1, 2, h, w).float()
            dp = F.interpolate(gp, size=(hd, wd), mode="nearest").long()
            if special:
                toks.append(fr[:psi])
                poss.append(fp[:psi])
            toks.append(d.reshape(C, -1).T)
            poss.append(dp.reshape(2, -1).T)
        anchors = ([0] if first else []) + [int(i) for i in keyframes[b]]
        for s in anchors:
            toks.append(x[b, s * (psi + h * w) + psi : (s + 1) * (psi + h * w)])
            poss.append(pos[b, s * (psi + h * w) + psi : (s + 1) * (psi + h * w)])
        kv, kvp = torch.cat(toks)[None], torch.cat(poss)[None]
        qkv = attn.qkv(x[b : b + 1])
        q = qkv[..., :C].view(1, N, HEADS, -1).transpose(1, 2)
        kvp_ = attn.qkv(kv)[..., C:].view(1, -1, 2, HEADS, C // HEADS).permute(2, 0, 3, 1, 4)
        k, v = kvp_[0], kvp_[1]
        q, k = attn.rope(attn.q_norm(q), pos[b : b + 1]), attn.rope(attn.k_norm(k), kvp)
        a = ((q @ k.transpose(-1, -2)) * attn.scale).softmax(-1) @ v
        outs.append(attn.proj(a.transpose(1, 2).reshape(1, N, C)))
    return torch.cat(outs)


def dense(attn, x, pos):
    return attn(x, pos=pos)


# -- ratio 1 is dense attention ------------------------------------------------------------------


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("flags", [(True, True, True), (False, False, False), (True, False, True)])
def test_ratio_one_equals_dense(dtype, tol, fused, flags):
    x, pos, layout = make_inputs(2, 3, 4, 5, dtype)
    attn = make_attention(4, 5, dtype, fused)
    special, first, kf = flags
    da = DescriptorAttention.from_attention(
        attn, ratio=1, keyframe_every=1, special_tokens=special, first_frame=first, keyframes=kf
    )
    with torch.no_grad():
        ref = dense(attn, x, pos)
        out = da(x, pos, layout=layout)
    assert ((out - ref).norm() / ref.norm()).item() <= tol


# -- the key/value set ---------------------------------------------------------------------------


@pytest.mark.parametrize("S,h,w,r", [(1, 4, 4, 4), (3, 5, 7, 4), (7, 3, 9, 2), (2, 2, 3, 4), (4, 6, 6, 3)])
@pytest.mark.parametrize(
    "special,first,kf", [(True, True, True), (False, True, True), (True, False, True), (True, True, False)]
)
def test_kv_count(S, h, w, r, special, first, kf):
    x, pos, layout = make_inputs(1, S, h, w)
    da = DescriptorAttention(
        C, HEADS, ratio=r, keyframe_every=2, special_tokens=special, first_frame=first, keyframes=kf
    )
    k = num_keyframes(S, 2) if kf else 0
    expect = S * ((PSI if special else 0) + (h // r or 1) * (w // r or 1)) + (int(first) + k) * h * w
    kv, kv_pos = da.key_values(x, pos, layout, project=False)[:2]
    assert kv.shape == (1, expect, C) and kv_pos.shape == (1, expect, 2)
    assert da.kv_length(layout) == expect
    assert kv_pos.dtype == pos.dtype


@pytest.mark.quick
def test_kv_count_formula_default_flags():
    # S*(psi + floor(h/r)*floor(w/r)) + (1 + k)*h*w, k = S // keyframe_every
    layout = FrameLayout(1000, 37, 28, 5)
    da = DescriptorAttention(C, HEADS)
    assert da.kv_length(layout) == 1000 * (5 + 9 * 7) + (1 + 5) * 37 * 28


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("S,h,w,r", [(3, 5, 7, 4), (4, 4, 4, 2), (2, 1, 3, 4)])
@pytest.mark.quick
def test_matches_independent_reference(fused, S, h, w, r):
    x, pos, layout = make_inputs(2, S, h, w, torch.float64)
    attn = make_attention(h, w, torch.float64, fused)
    keyframes = torch.tensor([[S - 1], [1]]) if S > 1 else torch.zeros(2, 0, dtype=torch.long)
    da = DescriptorAttention.from_attention(attn, ratio=r)
    with torch.no_grad():
        out = da(x, pos, layout=layout, keyframes=keyframes)
        ref = reference_descriptor_attention(attn, x, pos, layout, r, keyframes)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


def test_flags_off_match_reference():
    x, pos, layout = make_inputs(1, 3, 4, 4, torch.float64)
    attn = make_attention(4, 4, torch.float64)
    da = DescriptorAttention.from_attention(attn, ratio=2, special_tokens=False, first_frame=False, keyframes=False)
    with torch.no_grad():
        out = da(x, pos, layout=layout)
        ref = reference_descriptor_attention(
            attn, x, pos, layout, 2, torch.zeros(1, 0, dtype=torch.long), special=False, first=False
        )
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


def test_keyframes_chosen_from_x_when_not_given():
    x, pos, layout = make_inputs(2, 6, 4, 4)
    attn = make_attention(4, 4)
    da = DescriptorAttention.from_attention(attn, ratio=2, keyframe_every=2)
    P = PSI + 16
    means = x.view(2, 6, P, C)[:, :, PSI:].mean(2)
    chosen = select_keyframes(means, num_keyframes(6, 2))
    with torch.no_grad():
        torch.testing.assert_close(da(x, pos, layout=layout), da(x, pos, layout=layout, keyframes=chosen))


def test_bf16_descriptors_interpolated_in_float32():
    x, pos, layout = make_inputs(1, 2, 5, 6, torch.bfloat16)
    da = DescriptorAttention(C, HEADS, ratio=4).to(torch.bfloat16)
    kv = da.key_values(x, pos, layout, project=False).tokens
    grid = x.view(1, 2, PSI + 30, C)[:, :, PSI:].reshape(2, 5, 6, C).permute(0, 3, 1, 2)
    expect = F.interpolate(grid.float(), size=(1, 1), mode="bilinear", align_corners=False).to(torch.bfloat16)
    assert kv.dtype == torch.bfloat16
    assert torch.equal(kv[0, PSI], expect[0, :, 0, 0])


# -- module plumbing ------------------------------------------------------------------------------


def test_from_attention_shares_parameters_and_state_dict():
    attn = make_attention(4, 4)
    da = DescriptorAttention.from_attention(attn, ratio=4)
    for (n1, p1), (n2, p2) in zip(attn.named_parameters(), da.named_parameters()):
        assert n1 == n2 and p1 is p2
    assert list(attn.state_dict()) == list(da.state_dict())
    assert da.rope is attn.rope
    fresh = DescriptorAttention(C, HEADS, qk_norm=True, rope=attn.rope)
    assert list(fresh.state_dict()) == list(attn.state_dict())
    fresh.load_state_dict(attn.state_dict(), strict=True)


def test_extra_repr_shows_options():
    da = DescriptorAttention(C, HEADS, ratio=3, keyframe_every=50, first_frame=False)
    text = repr(da)
    assert "ratio=3" in text and "keyframe_every=50" in text and "first_frame=False" in text


def test_gradcheck():
    x, pos, layout = make_inputs(1, 3, 3, 4, torch.float64)
    x = x[:, :, :8].clone().requires_grad_(True)
    rope = RotaryPositionEmbedding2D(frequency=100.0)
    rope.table_size = 5
    da = DescriptorAttention(8, 2, qk_norm=True, rope=rope, ratio=2, keyframe_every=2).double()
    kf = torch.tensor([[2]])
    assert torch.autograd.gradcheck(lambda t: da(t, pos, layout=layout, keyframes=kf), (x,), eps=1e-6, atol=1e-5)


def test_dropout_only_in_training():
    x, pos, layout = make_inputs(1, 2, 4, 4)
    attn = make_attention(4, 4)
    attn.attn_drop.p = 0.5
    da = DescriptorAttention.from_attention(attn, ratio=2).eval()
    with torch.no_grad():
        assert torch.equal(da(x, pos, layout=layout), da(x, pos, layout=layout))
        da.train()
        torch.manual_seed(1)
        a = da(x, pos, layout=layout)
        torch.manual_seed(2)
        b = da(x, pos, layout=layout)
    assert not torch.equal(a, b)


def test_meta_device():
    with torch.device("meta"):
        rope = RotaryPositionEmbedding2D(frequency=100.0)
        rope.table_size = 8
        da = DescriptorAttention(C, HEADS, qk_norm=True, rope=rope, ratio=4, keyframe_every=2)
        x = torch.empty(2, 6 * (PSI + 35), C)
        pos = torch.zeros(2, 6 * (PSI + 35), 2, dtype=torch.long)
    out = da(x, pos, layout=FrameLayout(6, 5, 7, PSI))
    assert out.device.type == "meta" and out.shape == x.shape


def test_compile_fullgraph():
    x, pos, layout = make_inputs(2, 4, 4, 6)
    attn = make_attention(4, 6)
    da = DescriptorAttention.from_attention(attn, ratio=2, keyframe_every=2)
    compiled = torch.compile(da, fullgraph=True, backend="eager")
    with torch.no_grad():
        torch.testing.assert_close(compiled(x, pos, layout=layout), da(x, pos, layout=layout))


# -- keyframes ------------------------------------------------------------------------------------


def test_keyframes_deterministic_distinct_never_zero():
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(3, 40, 16, generator=g)
    a = select_keyframes(feats, 7)
    b = select_keyframes(feats.clone(), 7)
    assert torch.equal(a, b) and a.shape == (3, 7) and a.dtype == torch.long
    for row in a:
        assert len(set(row.tolist())) == 7 and row.min() >= 1 and row.max() <= 39


def test_keyframes_do_not_touch_global_rng():
    feats = torch.randn(1, 20, 4)
    state = torch.get_rng_state()
    select_keyframes(feats, 3)
    assert torch.equal(state, torch.get_rng_state())


def test_keyframes_distinct_when_frames_identical():
    feats = torch.ones(2, 10, 8)
    kf = select_keyframes(feats, 9)
    assert all(sorted(r.tolist()) == list(range(1, 10)) for r in kf)
    kf = select_keyframes(feats, 4)
    assert all(len(set(r.tolist())) == 4 and 0 not in r.tolist() for r in kf)


@pytest.mark.parametrize("k", [1, 3, 5])
def test_keyframes_one_per_well_separated_cluster(k):
    g = torch.Generator().manual_seed(k)
    centres = 20 * torch.randn(k, 16, generator=g)
    per = 6
    labels = torch.arange(k).repeat_interleave(per)
    perm = torch.randperm(k * per, generator=g)
    labels = torch.cat([torch.tensor([0]), labels[perm]])  # frame 0 belongs to cluster 0 too
    feats = (centres[labels] + 0.3 * torch.randn(len(labels), 16, generator=g))[None]
    kf = select_keyframes(feats, k)[0]
    assert sorted(labels[kf].tolist()) == list(range(k))
    # each is its cluster's member nearest the cluster's mean (over candidate frames 1..S-1)
    for i in kf.tolist():
        members = [j for j in range(1, len(labels)) if labels[j] == labels[i]]
        mean = feats[0, members].mean(0)
        dists = {j: (feats[0, j] - mean).norm().item() for j in members}
        assert i == min(dists, key=dists.get)


def test_num_keyframes():
    assert num_keyframes(1000, 200) == 5
    assert num_keyframes(199, 200) == 0
    assert num_keyframes(1, 1) == 0
    assert num_keyframes(5, 1) == 4


def test_keyframes_zero():
    assert select_keyframes(torch.randn(2, 5, 3), 0).shape == (2, 0)


# -- bad input ------------------------------------------------------------------------------------


@pytest.mark.quick
def test_bad_constructor_options():
    with pytest.raises(ValueError, match="ratio"):
        DescriptorAttention(C, HEADS, ratio=0)
    with pytest.raises(TypeError, match="ratio"):
        DescriptorAttention(C, HEADS, ratio=2.5)
    with pytest.raises(ValueError, match="keyframe_every"):
        DescriptorAttention(C, HEADS, keyframe_every=0)
    with pytest.raises(TypeError, match="first_frame"):
        DescriptorAttention(C, HEADS, first_frame="yes")
    with pytest.raises(ValueError, match="divisible"):
        DescriptorAttention(30, 4)
    da = DescriptorAttention(C, HEADS, ratio=2)
    with pytest.raises(ValueError, match="ratio"):
        da.configure(ratio=-1)
    assert da.ratio == 2
    with pytest.raises(TypeError, match="unknown"):
        DescriptorAttention.from_attention(make_attention(2, 2), ratoi=2)
    with pytest.raises(TypeError, match="Attention"):
        DescriptorAttention.from_attention(torch.nn.Linear(3, 3))


def test_bad_layouts():
    with pytest.raises(ValueError, match="frames"):
        FrameLayout(0, 2, 2, 5)
    with pytest.raises(TypeError, match="height"):
        FrameLayout(1, 2.0, 2, 5)
    x, pos, layout = make_inputs(1, 3, 4, 4)
    da = DescriptorAttention.from_attention(make_attention(4, 4))
    with pytest.raises(ValueError, match="N="):
        da(x, pos, layout=FrameLayout(3, 4, 5, PSI))
    with pytest.raises(ValueError, match="N="):
        da(x[:, :-1], pos[:, :-1], layout=layout)
    with pytest.raises(ValueError, match="layout"):
        da(x, pos)
    with pytest.raises(TypeError, match="FrameLayout"):
        da(x, pos, layout=(3, 4, 4, PSI))
    with pytest.raises(ValueError, match="channels"):
        da(torch.randn(1, x.shape[1], C + 1), pos, layout=layout)


def test_bad_positions_and_keyframes():
    x, pos, layout = make_inputs(2, 3, 4, 4)
    da = DescriptorAttention.from_attention(make_attention(4, 4))
    with pytest.raises(ValueError, match="pos must have shape"):
        da(x, pos[:, :, :1], layout=layout)
    with pytest.raises(ValueError, match="integer"):
        da(x, pos.float(), layout=layout)
    with pytest.raises(ValueError, match="pos must be given"):
        da(x, None, layout=layout)
    with pytest.raises(ValueError, match=r"\[1, 3\)"):  # frame 0 is an anchor already: never a keyframe
        da(x, pos, layout=layout, keyframes=torch.tensor([[1], [3]]))
    with pytest.raises(ValueError, match=r"\[1, 3\)"):
        da(x, pos, layout=layout, keyframes=torch.tensor([[-1], [1]]))
    with pytest.raises(ValueError, match=r"\[1, 3\)"):
        da(x, pos, layout=layout, keyframes=torch.tensor([[0], [1]]))
    with pytest.raises(ValueError, match=r"\(B, k\)"):
        da(x, pos, layout=layout, keyframes=torch.tensor([1, 2]))
    with pytest.raises(ValueError, match="long"):
        da(x, pos, layout=layout, keyframes=torch.tensor([[1.0], [2.0]]))


def test_bad_select_keyframes_input():
    with pytest.raises(ValueError, match="S - 1"):
        select_keyframes(torch.randn(1, 4, 3), 4)
    with pytest.raises(ValueError, match=r"\(B, S, C\)"):
        select_keyframes(torch.randn(4, 3), 1)
    with pytest.raises(TypeError, match="floating"):
        select_keyframes(torch.ones(1, 4, 3, dtype=torch.long), 1)


def test_compile_fullgraph_inductor():
    """The default backend (inductor) with keyframes chosen inside the compiled graph."""
    x, pos, layout = make_inputs(2, 4, 4, 6)
    attn = make_attention(4, 6)
    da = DescriptorAttention.from_attention(attn, ratio=2, keyframe_every=2)
    compiled = torch.compile(da, fullgraph=True)
    with torch.no_grad():
        torch.testing.assert_close(compiled(x, pos, layout=layout), da(x, pos, layout=layout), rtol=1e-5, atol=1e-5)


# -- keyframes decided by the data, not by rounding ---------------------------------------------------


def tie_inputs(seed, B=2):
    """S = 4 frames: frame 0 and three candidates, two of them mirror images about a point, so
    that a 2-member cluster's centre is exactly equidistant from both (an exact tie)."""
    g = torch.Generator().manual_seed(seed)
    centre, offset, far = (
        torch.randn(B, 1, 16, generator=g),
        torch.randn(B, 1, 16, generator=g),
        10 * torch.randn(B, 1, 16, generator=g),
    )
    return torch.cat([torch.randn(B, 1, 16, generator=g), centre + offset, centre - offset, centre + far], dim=1)


@pytest.mark.parametrize("seed", range(10))
def test_keyframe_ties_resolve_by_frame_index(seed):
    feats = tie_inputs(seed)
    picks = select_keyframes(feats, 2)
    for variant in (
        feats * (1 + 1e-7),
        feats * 1e3,
        feats * 1e-3,
        feats.double(),
        feats.double() * (1 + 1e-9),
        feats + 5.0,
    ):
        assert torch.equal(select_keyframes(variant, 2), picks)
    # the mirrored pair (frames 1 and 2) forms one cluster; its tie goes to the lower frame, 1
    assert picks.tolist() == [[1, 3]] * feats.shape[0]


def test_keyframes_scale_and_precision_invariant_on_random_inputs():
    g = torch.Generator().manual_seed(0)
    for i in range(50):
        S, k = [(4, 2), (9, 3), (30, 4), (64, 7)][i % 4]
        feats = torch.randn(2, S, 24, generator=g)
        picks = select_keyframes(feats, k)
        for variant in (feats * (1 + 1e-7), feats * 37.0, feats.double()):
            assert torch.equal(select_keyframes(variant, k), picks), i


def test_keyframes_compiled_equal_eager():
    compiled = torch.compile(select_keyframes, fullgraph=True)
    g = torch.Generator().manual_seed(1)
    for i in range(6):
        feats = tie_inputs(i) if i % 2 else torch.randn(2, 12, 8, generator=g)
        k = 2 if i % 2 else 4
        assert torch.equal(compiled(feats, k), select_keyframes(feats, k))


@pytest.mark.parametrize("backend", ["eager", "inductor"])
def test_out_of_range_keyframes_fail_under_compile(backend):
    """Under torch.compile values are not checked (that would sync): the per-batch-item gather fails instead."""
    x, pos, layout = make_inputs(2, 3, 4, 4)
    da = DescriptorAttention.from_attention(make_attention(4, 4), ratio=2)
    compiled = torch.compile(da, fullgraph=True, backend=backend)
    for bad in ([[3], [1]], [[-1], [1]], [[1], [5]]):
        with pytest.raises((RuntimeError, IndexError)):
            with torch.no_grad():
                compiled(x, pos, layout=layout, keyframes=torch.tensor(bad))
