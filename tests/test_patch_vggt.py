"""patch_vggt / unpatch_vggt on the reference VGGT."""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from compat import CHECKPOINT_ON_META
from conftest import KEYS, hook_count, make_images, make_model, rel, run  # noqa: F401  (shared helpers)
from reference_vggt import Attention, tiny_vggt

from flash_descriptor_attn import DescriptorAttention, num_keyframes, select_keyframes
from patch_vggt import is_patched, patch_vggt, unpatch_vggt

# -- outputs -------------------------------------------------------------------------------------


@pytest.mark.parametrize("B", [1, 2])
@pytest.mark.parametrize("S", [1, 2, 7])
@pytest.mark.parametrize("hw", [(3, 4), (5, 7)])
def test_shapes_match_dense(B, S, hw):
    model = make_model()
    images = make_images(B, S, *hw)
    dense = run(model, images)
    patch_vggt(model, ratio=4, keyframe_every=3)
    out = run(model, images)
    for key in KEYS:
        assert out[key].shape == dense[key].shape
        assert torch.isfinite(out[key]).all()
    if S > 1:  # compression is real: outputs differ from dense
        assert rel(out["depth"], dense["depth"]) > 1e-4  # 3e-3 to 1e-2: far above rounding


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
@pytest.mark.parametrize(
    "flags", [dict(), dict(special_tokens=False, first_frame=False, keyframes=False), dict(keyframes=True)]
)
@pytest.mark.quick
def test_ratio_one_equals_unpatched(dtype, tol, flags):
    model = make_model(dtype=dtype)
    images = make_images(2, 5, 3, 5, dtype=dtype)
    dense = run(model, images)
    patch_vggt(model, ratio=1, keyframe_every=1, **flags)
    out = run(model, images)
    for key in KEYS:
        assert rel(out[key], dense[key]) <= tol, key


def test_fused_and_math_paths_agree():
    images = make_images(1, 4, 3, 5, dtype=torch.float64)
    fused = patch_vggt(make_model(dtype=torch.float64), ratio=2, keyframe_every=2)
    math_ = patch_vggt(make_model(dtype=torch.float64, fused_attn=False), ratio=2, keyframe_every=2)
    a, b = run(fused, images), run(math_, images)
    for key in KEYS:
        assert rel(a[key], b[key]) <= 1e-10


def record_kv_lengths(monkeypatch):
    seen = []
    sdpa = F.scaled_dot_product_attention

    def spy(q, k, v, *args, **kwargs):
        seen.append((q.shape[-2], k.shape[-2]))
        return sdpa(q, k, v, *args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", spy)
    return seen


@pytest.mark.parametrize("r", [2, 4])
@pytest.mark.parametrize("flags", [dict(), dict(special_tokens=False), dict(first_frame=False), dict(keyframes=False)])
def test_kv_count_in_model(monkeypatch, r, flags):
    S, h, w, psi, every = 7, 5, 7, 5, 3
    model = patch_vggt(make_model(depth=2), ratio=r, keyframe_every=every, **flags)
    seen = record_kv_lengths(monkeypatch)
    run(model, make_images(1, S, h, w))
    k = num_keyframes(S, every) if flags.get("keyframes", True) else 0
    special = psi if flags.get("special_tokens", True) else 0
    expect = S * (special + (h // r) * (w // r)) + (int(flags.get("first_frame", True)) + k) * h * w
    glob = [kv for q, kv in seen if q == S * (psi + h * w)]
    assert glob == [expect, expect]  # both global layers


@pytest.mark.parametrize("encoder", ["conv", "vit"])
def test_keyframes_from_encoder_tokens_shared_by_layers(encoder):
    model = patch_vggt(make_model(depth=3, patch_embed=encoder), ratio=4, keyframe_every=2)
    agg = model.aggregator
    got, tokens = [], []
    agg.patch_embed.register_forward_hook(
        lambda m, a, out: tokens.append(out["x_norm_patchtokens"] if isinstance(out, dict) else out)
    )
    for block in agg.global_blocks:
        block.attn.register_forward_pre_hook(lambda m, a, kw: got.append(kw["keyframes"]), with_kwargs=True)
    B, S = 2, 6
    run(model, make_images(B, S))
    expect = select_keyframes(tokens[0].reshape(B, S, -1, tokens[0].shape[-1]).mean(2), num_keyframes(S, 2))
    assert len(got) == 3 and all(g is got[0] for g in got)
    assert torch.equal(got[0], expect)


def test_batch_elements_are_independent():
    model = patch_vggt(make_model(), ratio=4, keyframe_every=2)
    images = torch.cat([make_images(1, 5, seed=1), make_images(1, 5, seed=2)])
    both = run(model, images)
    for b in range(2):
        alone = run(model, images[b : b + 1])
        for key in KEYS:
            assert rel(both[key][b : b + 1], alone[key]) <= 1e-5


def test_four_dim_input_and_aggregator_target():
    model = make_model()
    images = make_images(1, 3)
    patch_vggt(model.aggregator, ratio=2)
    assert is_patched(model)
    a = run(model, images[0])
    b = run(model, images)
    for key in KEYS:
        assert torch.equal(a[key], b[key])


# -- state dict, patch / unpatch ------------------------------------------------------------------


def test_state_dict_identical():
    model = make_model()
    before = model.state_dict()
    patch_vggt(model)
    after = model.state_dict()
    assert list(before) == list(after)
    for key in before:
        assert after[key] is before[key] or (
            torch.equal(after[key], before[key]) and after[key].data_ptr() == before[key].data_ptr()
        )
    for block in model.aggregator.global_blocks:
        assert isinstance(block.attn, DescriptorAttention)
    for block in model.aggregator.frame_blocks:
        assert isinstance(block.attn, Attention)


def test_parameters_are_shared_not_copied():
    model = make_model()
    params = {id(p) for p in model.parameters()}
    originals = [b.attn for b in model.aggregator.global_blocks]
    patch_vggt(model)
    assert {id(p) for p in model.parameters()} == params
    for block, orig in zip(model.aggregator.global_blocks, originals):
        assert block.attn.qkv is orig.qkv and block.attn.proj is orig.proj and block.attn.rope is orig.rope


@pytest.mark.quick
def test_strict_loading_both_ways():
    images = make_images(1, 4)
    dense = make_model(seed=0)
    dense_out = run(dense, images)
    patched = patch_vggt(make_model(seed=5), ratio=4)
    patched.load_state_dict(dense.state_dict(), strict=True)
    reference = patch_vggt(copy.deepcopy(dense), ratio=4)
    for key in KEYS:
        assert torch.equal(run(patched, images)[key], run(reference, images)[key])
    plain = make_model(seed=7)
    plain.load_state_dict(patched.state_dict(), strict=True)
    for key in KEYS:
        assert torch.equal(run(plain, images)[key], dense_out[key])


def test_patch_twice_is_patch_once():
    images = make_images(1, 5)
    once = patch_vggt(make_model(), ratio=4, keyframe_every=2)
    hooks = hook_count(once)
    twice = patch_vggt(patch_vggt(make_model(), ratio=4, keyframe_every=2), ratio=4, keyframe_every=2)
    assert hook_count(twice) == hooks
    for block in twice.aggregator.global_blocks:
        assert isinstance(block.attn, DescriptorAttention) and not isinstance(block.attn.qkv, DescriptorAttention)
    a, b = run(once, images), run(twice, images)
    for key in KEYS:
        assert torch.equal(a[key], b[key])


def test_patch_again_reconfigures():
    images = make_images(1, 5)
    model = patch_vggt(make_model(), ratio=4)
    patch_vggt(model, ratio=2, keyframe_every=2, first_frame=False)
    fresh = patch_vggt(make_model(), ratio=2, keyframe_every=2, first_frame=False)
    assert all(b.attn.ratio == 2 and not b.attn.first_frame for b in model.aggregator.global_blocks)
    a, b = run(model, images), run(fresh, images)
    for key in KEYS:
        assert torch.equal(a[key], b[key])


@pytest.mark.quick
def test_unpatch_restores_outputs_bit_for_bit():
    images = make_images(2, 5)
    model = make_model()
    originals = [b.attn for b in model.aggregator.global_blocks]
    hooks = hook_count(model)
    dense = run(model, images)
    patch_vggt(model, ratio=4, keyframe_every=2)
    run(model, images)
    unpatch_vggt(model)
    assert not is_patched(model) and hook_count(model) == hooks
    assert all(b.attn is o for b, o in zip(model.aggregator.global_blocks, originals))
    out = run(model, images)
    for key in KEYS:
        assert torch.equal(out[key], dense[key])
    assert unpatch_vggt(model) is model  # no-op when not patched


def test_deepcopy_of_patched_model_is_independent():
    images = make_images(1, 4)
    model = patch_vggt(make_model(), ratio=4, keyframe_every=2)
    expect = run(model, images)
    clone = copy.deepcopy(model)
    for key in KEYS:
        assert torch.equal(run(clone, images)[key], expect[key])
    unpatch_vggt(clone)
    assert is_patched(model) and not is_patched(clone)
    for key in KEYS:
        assert torch.equal(run(model, images)[key], expect[key])
    assert hook_count(clone) == hook_count(make_model())


# -- training ------------------------------------------------------------------------------------


def loss_of(model, images):
    out = model(images)
    return sum(out[k].float().mean() for k in KEYS)


def global_grads(model):
    return [p.grad.clone() for p in model.aggregator.global_blocks.parameters() if p.grad is not None]


def test_train_step_with_checkpointing_updates_global_blocks(monkeypatch):
    model = patch_vggt(make_model(), ratio=4, keyframe_every=2).train()
    calls = []
    checkpoint = torch.utils.checkpoint.checkpoint

    def counting(fn, *args, **kwargs):
        calls.append(kwargs.get("use_reentrant"))
        return checkpoint(fn, *args, **kwargs)

    monkeypatch.setattr(torch.utils.checkpoint, "checkpoint", counting)
    before = [p.detach().clone() for p in model.aggregator.global_blocks.parameters()]
    opt = torch.optim.SGD(model.aggregator.parameters(), lr=0.1)
    loss_of(model, make_images(1, 5)).backward()
    assert calls and all(c is False for c in calls)
    opt.step()
    after = list(model.aggregator.global_blocks.parameters())
    changed = [not torch.equal(a, b) for a, b in zip(after, before)]
    assert sum(changed) >= len(changed) // 2
    attn_params = [p for b in model.aggregator.global_blocks for p in (b.attn.qkv.weight, b.attn.proj.weight)]
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in attn_params)


def test_checkpoint_recomputation_sees_its_own_forward(monkeypatch):
    """Two forwards with different S before one backward: gradients match a plain run."""
    images_a, images_b = make_images(1, 5, seed=3), make_images(1, 3, 4, 3, seed=4)
    model = patch_vggt(make_model(dtype=torch.float64), ratio=4, keyframe_every=2).train()
    loss_a = loss_of(model, images_a.double())
    loss_b = loss_of(model, images_b.double())
    (loss_a + 0 * loss_b).backward()
    interleaved = global_grads(model)
    model.zero_grad()
    monkeypatch.setattr(torch.utils.checkpoint, "checkpoint", lambda fn, *a, use_reentrant=None, **k: fn(*a, **k))
    loss_of(model, images_a.double()).backward()
    plain = global_grads(model)
    assert len(plain) == len(interleaved) > 0
    for a, b in zip(interleaved, plain):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


# -- meta device -----------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["eval", "train"])
def test_meta_device_forward(mode):
    """Train mode checkpoints every block where torch can checkpoint on meta (not 2.3.1: there the
    train-mode forward runs without gradients, so without checkpointing)."""
    with torch.device("meta"):
        model = tiny_vggt(depth=2).train(mode == "train")
    patch_vggt(model, ratio=4, keyframe_every=2)
    with torch.set_grad_enabled(mode == "train" and CHECKPOINT_ON_META):
        out = model(torch.empty(2, 6, 3, 70, 98, device="meta"))
    assert out["depth"].device.type == "meta" and out["depth"].shape == (2, 6, 70, 98, 1)
    assert out["pose_enc"].shape == (2, 6, 9)


# -- bad input ----------------------------------------------------------------------------------------


def test_bad_targets():
    with pytest.raises(ValueError, match="aggregator"):
        patch_vggt(torch.nn.Linear(2, 2))
    with pytest.raises(TypeError, match="nn.Module"):
        patch_vggt("vggt")
    model = make_model()
    model.aggregator.global_blocks = torch.nn.ModuleList()
    with pytest.raises(ValueError, match="global_blocks"):
        patch_vggt(model)


@pytest.mark.quick
def test_bad_options_leave_model_unchanged():
    model = make_model()
    images = make_images(1, 3)
    expect = run(model, images)
    hooks = hook_count(model)
    for bad, err in [
        (dict(ratio=0), ValueError),
        (dict(ratio=1.5), TypeError),
        (dict(keyframe_every=0), ValueError),
        (dict(colour="red"), TypeError),
    ]:
        with pytest.raises(err):
            patch_vggt(model, **bad)
        assert not is_patched(model) and hook_count(model) == hooks
    patch_vggt(model, ratio=2)
    with pytest.raises(ValueError):
        patch_vggt(model, ratio=-2)
    assert all(b.attn.ratio == 2 for b in model.aggregator.global_blocks)
    unpatch_vggt(model)
    for key in KEYS:
        assert torch.equal(run(model, images)[key], expect[key])


def test_half_broken_model_is_not_touched():
    model = make_model(depth=3)
    model.aggregator.global_blocks[2].attn = torch.nn.Identity()
    originals = [b.attn for b in model.aggregator.global_blocks]
    with pytest.raises(TypeError, match="Attention"):
        patch_vggt(model)
    assert [b.attn for b in model.aggregator.global_blocks] == originals and not is_patched(model)


def test_bad_images():
    model = patch_vggt(make_model())
    with pytest.raises(ValueError, match="multiples of patch_size"):
        model(torch.rand(1, 2, 3, 40, 56))
    with pytest.raises(ValueError):
        model.aggregator(torch.rand(2, 3, 42, 56))
    run(model, make_images(1, 2))  # still works afterwards


def test_wrapped_models_are_looked_through():
    images = make_images(1, 4)
    expect = run(patch_vggt(make_model(), ratio=2, keyframe_every=2), images)

    class Wrapper(torch.nn.Module):  # any wrapper holding the model as .module, as DDP does
        def __init__(self, module):
            super().__init__()
            self.module = module

        def forward(self, *args, **kwargs):
            return self.module(*args, **kwargs)

    for wrap in (torch.nn.DataParallel, Wrapper):
        wrapped = wrap(make_model())
        assert patch_vggt(wrapped, ratio=2, keyframe_every=2) is wrapped
        assert is_patched(wrapped) and is_patched(wrapped.module)
        out = run(wrapped, images)
        for key in KEYS:
            assert torch.equal(out[key], expect[key])
        unpatch_vggt(wrapped)
        assert not is_patched(wrapped.module)


def test_compiled_model_is_rejected_with_what_to_pass():
    compiled = torch.compile(make_model())
    with pytest.raises(TypeError, match="before compiling"):
        patch_vggt(compiled)
    assert not is_patched(compiled._orig_mod)


@pytest.mark.parametrize("shape", [(0, 2, 3, 42, 56), (1, 0, 3, 42, 56)])
def test_empty_batch_or_sequence_is_a_value_error(shape):
    model = patch_vggt(make_model())
    with pytest.raises(ValueError, match="at least one"):
        model.aggregator(torch.rand(*shape))
    run(model, make_images(1, 2))  # still works afterwards
