"""The patch composes with the PyTorch training stack: PEFT LoRA and other wrapped projections,
torch's checkpoint wrappers, re-entrant checkpointing, train/eval, interrupts, NaN frames,
checkpoints saved by wrapped models, torch.compile'd models."""

from __future__ import annotations

import copy
import functools

import pytest
import torch
from conftest import KEYS, grad_error, make_images, make_model, rel, run
from reference_vggt import Block
from torch import nn

from flash_descriptor_attn import DescriptorAttention, FrameLayout, select_keyframes
from patch_vggt import get_aggregator, is_patched, load_checkpoint, patch_vggt, stream_vggt, unpatch_vggt

LAYOUT_ERROR = "needs layout"


def rel_all(a, b):
    return max(rel(a[k], b[k]) for k in KEYS)


def close(a, b, tol=1e-5):
    """Relative to the norm (exact zeros compare equal)."""
    return bool((a - b).norm() <= tol * b.norm() + 1e-12)


def with_lora(model, seed=3):
    """PEFT LoRA on every qkv (adapters initialised non-zero, so they change the outputs)."""
    peft = pytest.importorskip("peft")
    torch.manual_seed(seed)
    config = peft.LoraConfig(target_modules=["qkv"], r=4, lora_alpha=8, init_lora_weights=False)
    return peft.inject_adapter_in_model(config, model)


def global_adapter_grads(model):
    agg = get_aggregator(model)
    grads = {n: p.grad for n, p in agg.global_blocks.named_parameters() if "lora" in n}
    assert grads, "no LoRA parameters in the global blocks"
    return grads


def train_grads(model, images):
    model.train()
    out = model(images)
    (out["depth"].sum() + out["pose_enc"].sum()).backward()
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


# -- projections are called as modules ------------------------------------------------------------


@pytest.mark.parametrize("order", ["lora then patch", "patch then lora"])
def test_peft_lora_at_ratio_one_equals_the_dense_lora_model_with_gradients(order):
    images = make_images(1, 4)
    dense = with_lora(make_model())
    expect = run(dense, images)
    model = make_model()
    model = (
        patch_vggt(with_lora(model), ratio=1) if order == "lora then patch" else with_lora(patch_vggt(model, ratio=1))
    )
    assert rel_all(run(model, images), expect) <= 1e-6
    # every global adapter gets a gradient, equal to the dense LoRA model's
    got, ref = train_grads(model, images), train_grads(dense, images)
    grads = global_adapter_grads(model)
    assert all(g is not None and g.abs().sum() > 0 for g in grads.values())
    assert got.keys() == ref.keys()
    assert grad_error(got, ref) <= 1e-5
    # unpatching keeps the adapters: the model is the dense LoRA model again
    unpatch_vggt(model.eval())
    assert "lora" in type(get_aggregator(model).global_blocks[0].attn.qkv).__module__
    assert rel_all(run(model, images), expect) <= 1e-6


def test_peft_lora_with_compression_trains_the_adapters():
    images = make_images(1, 5)
    model = patch_vggt(with_lora(make_model()), ratio=2, keyframe_every=2)
    train_grads(model, images)
    assert all(g is not None and g.abs().sum() > 0 for g in global_adapter_grads(model).values())


class ScaledLinear(nn.Linear):
    """A Linear subclass with its own forward (as quantised / FP8 / instrumented layers have)."""

    def forward(self, x):
        return super().forward(x) * 1.5 + 0.25


class Projection(nn.Module):
    """Not a Linear at all: a module that says its in/out features."""

    def __init__(self, linear):
        super().__init__()
        self.inner, self.in_features, self.out_features = linear, linear.in_features, linear.out_features

    def forward(self, x):
        return torch.tanh(self.inner(x))


@pytest.mark.parametrize(
    "swap",
    [
        lambda lin: ScaledLinear(lin.in_features, lin.out_features),
        Projection,
    ],
    ids=["linear-subclass", "other-module"],
)
def test_any_qkv_module_takes_part_as_in_dense_attention(swap):
    images = make_images(2, 3)
    dense = make_model()
    for block in dense.aggregator.global_blocks:
        block.attn.qkv = swap(block.attn.qkv)
    expect = run(dense, images)
    model = patch_vggt(copy.deepcopy(dense), ratio=1)
    assert rel_all(run(model, images), expect) <= 1e-6
    compressed = patch_vggt(copy.deepcopy(dense), ratio=2)
    assert rel_all(run(compressed, images), expect) > 1e-4  # compression still applies


def test_a_qkv_that_is_not_c_to_3c_is_refused_and_the_model_left_alone():
    model = make_model()
    model.aggregator.global_blocks[0].attn.qkv = nn.Linear(32, 64)
    before = copy.deepcopy(model.state_dict())
    with pytest.raises(TypeError, match="C to 3C"):
        patch_vggt(model)
    assert not is_patched(model)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_a_hooked_or_pruned_linear_qkv_is_called_not_sliced():
    """An nn.Linear with hooks (pruning, old-style weight_norm, a user's hook) is called as a module."""
    import torch.nn.utils.prune as prune

    images = make_images(1, 3)
    dense = make_model()
    calls = []
    for block in dense.aggregator.global_blocks:
        prune.l1_unstructured(block.attn.qkv, "weight", amount=0.5)
        block.attn.qkv.register_forward_hook(lambda m, args, out: calls.append(out.shape))
    expect = run(dense, images)
    dense_calls, calls[:] = len(calls), []
    model = patch_vggt(copy.deepcopy(dense), ratio=1)
    with torch.no_grad():
        for block in model.aggregator.global_blocks:
            block.attn.qkv.weight_orig.mul_(1.1)  # the weight is recomputed from this by the pre-hook
    for block in dense.aggregator.global_blocks:
        with torch.no_grad():
            block.attn.qkv.weight_orig.mul_(1.1)
    assert rel_all(run(model, images), run(dense, images)) <= 1e-6
    assert rel_all(run(dense, images), expect) > 1e-4  # the change mattered
    assert calls and dense_calls


def test_backward_and_state_dict_hooks_on_the_original_attention_are_kept():
    model = make_model().train()
    images = make_images(1, 3)
    original = model.aggregator.global_blocks[0].attn
    fired = []
    original.register_full_backward_hook(lambda m, gin, gout: fired.append("backward"))
    original._register_state_dict_hook(
        lambda m, state, prefix, local: state.__setitem__(prefix + "extra", torch.zeros(1))
    )
    keys = set(model.state_dict())
    patch_vggt(model, ratio=2)
    assert set(model.state_dict()) == keys
    model(images)["depth"].sum().backward()
    assert "backward" in fired
    fired.clear()
    wrapper = model.aggregator.global_blocks[1].attn
    wrapper.register_full_backward_hook(lambda m, gin, gout: fired.append("later"))
    unpatch_vggt(model)
    model(images)["depth"].sum().backward()
    assert fired.count("later") == 1 and "backward" in fired  # both stay on the originals


def test_a_hook_replacing_pos_before_the_attention_is_used():
    """The layout reaches the attention as an argument: a pre-hook that replaces `pos` (here by an
    equal copy, and by zeros) takes effect as in dense attention."""
    model = patch_vggt(make_model(), ratio=2)
    images = make_images(1, 2)
    expect = run(model, images)
    attn = model.aggregator.global_blocks[0].attn
    handle = attn.register_forward_pre_hook(
        lambda m, args, kwargs: (args, {**kwargs, "pos": kwargs["pos"].clone()}), with_kwargs=True, prepend=True
    )
    assert rel_all(run(model, images), expect) == 0
    handle.remove()
    handle = attn.register_forward_pre_hook(
        lambda m, args, kwargs: (args, {**kwargs, "pos": torch.zeros_like(kwargs["pos"])}), with_kwargs=True
    )
    assert rel_all(run(model, images), expect) > 1e-4  # no rotation at all: another output
    handle.remove()


def test_a_peft_model_is_looked_through():
    peft = pytest.importorskip("peft")
    images = make_images(1, 3)
    expect = run(patch_vggt(make_model(), ratio=2), images)
    wrapped = peft.PeftModel(make_model(), peft.LoraConfig(target_modules=["qkv"], r=4))  # adapters start at zero
    patch_vggt(wrapped, ratio=2)
    assert is_patched(wrapped) and rel_all(run(wrapped, images), expect) <= 1e-6
    unpatch_vggt(wrapped)
    assert not is_patched(wrapped)


def test_hooks_on_the_original_attention_fire_while_patched_and_stay_after():
    model = make_model()
    images = make_images(1, 3)
    original = model.aggregator.global_blocks[0].attn
    seen = []
    handle = original.register_forward_hook(lambda m, args, out: seen.append((args[0].shape, out.shape)))
    run(model, images)
    dense_calls = list(seen)
    patch_vggt(model, ratio=2)
    seen.clear()
    run(model, images)
    assert seen == dense_calls  # the same (input, output) shapes, once per forward
    later = []
    model.aggregator.global_blocks[0].attn.register_forward_pre_hook(lambda m, args: later.append(1))
    unpatch_vggt(model)
    seen.clear()
    run(model, images)
    assert seen == dense_calls and later == [1]  # a hook added while patched stays on the original
    handle.remove()
    seen.clear()
    patch_vggt(model)
    run(model, images)
    assert seen == []  # removed through the handle: gone from the patched module too


# -- checkpoint wrappers and re-entrant checkpointing --------------------------------------------------


def wrap_blocks(model, reentrant=False):
    from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import (
        CheckpointImpl,
        apply_activation_checkpointing,
        checkpoint_wrapper,
    )

    impl = CheckpointImpl.REENTRANT if reentrant else CheckpointImpl.NO_REENTRANT
    apply_activation_checkpointing(
        model,
        checkpoint_wrapper_fn=functools.partial(checkpoint_wrapper, checkpoint_impl=impl),
        check_fn=lambda m: isinstance(m, Block),
    )
    assert type(model.aggregator.global_blocks[0]).__name__ == "CheckpointWrapper"
    return model


@pytest.mark.parametrize("order", ["wrap then patch", "patch then wrap"])
def test_checkpoint_wrappers_in_either_order(order):
    images = make_images(1, 5)
    expect = run(patch_vggt(make_model(), ratio=2, keyframe_every=2), images)
    model = make_model()
    if order == "wrap then patch":
        patch_vggt(wrap_blocks(model), ratio=2, keyframe_every=2)
    else:
        wrap_blocks(patch_vggt(model, ratio=2, keyframe_every=2))
    assert is_patched(model)
    assert rel_all(run(model, images), expect) <= 1e-6
    unpatch_vggt(model)
    assert rel_all(run(model, images), run(make_model(), images)) <= 1e-6  # dense again


@pytest.mark.parametrize("reentrant", [False, True])
def test_wrapped_blocks_train_with_the_gradients_of_unwrapped_ones(reentrant):
    images = make_images(1, 5)
    ref = train_grads(patch_vggt(make_model(), ratio=2, keyframe_every=2), images)
    model = patch_vggt(wrap_blocks(make_model(), reentrant), ratio=2, keyframe_every=2)
    model.aggregator.use_reentrant = reentrant
    got = {name.replace("._checkpoint_wrapped_module", ""): g for name, g in train_grads(model, images).items()}
    assert got.keys() == ref.keys() and len(ref) > 0
    assert grad_error(got, ref) <= 1e-5


@pytest.mark.quick
def test_reentrant_checkpointing_gives_the_non_reentrant_gradients():
    images = make_images(1, 5)
    x0 = images.clone().requires_grad_(True)
    x1 = images.clone().requires_grad_(True)
    a = patch_vggt(make_model(), ratio=2, keyframe_every=2)
    b = patch_vggt(make_model(), ratio=2, keyframe_every=2)
    b.aggregator.use_reentrant = True
    ga, gb = train_grads(a, x0), train_grads(b, x1)
    assert ga.keys() == gb.keys() and len(ga) > 0
    assert grad_error(gb, ga) <= 1e-5
    assert close(x1.grad, x0.grad)


def test_a_users_reentrant_checkpoint_of_the_whole_aggregator():
    """checkpoint(model.aggregator, images, use_reentrant=True): recomputed in backward, where the
    forward's context is gone and the inputs are detached copies (its blocks checkpoint too)."""
    images = make_images(1, 4).requires_grad_(True)  # re-entrant checkpointing needs an input that requires grad

    def grads(checkpointed):
        model = patch_vggt(make_model(), ratio=2, keyframe_every=2).train()
        agg = model.aggregator
        last = lambda x: agg(x)[0][-1]  # noqa: E731  (re-entrant checkpointing tracks tensor outputs only)
        out = torch.utils.checkpoint.checkpoint(last, images, use_reentrant=True) if checkpointed else last(images)
        out.sum().backward()
        return [p.grad.clone() for p in agg.global_blocks.parameters()]

    expect, got = grads(False), grads(True)
    assert len(got) == len(expect) > 0
    assert grad_error(got, expect) <= 1e-5


# -- no state outlives its call ------------------------------------------------------------------------


def direct_call(model):
    attn = model.aggregator.global_blocks[0].attn
    layout = FrameLayout(3, 3, 4, model.aggregator.patch_start_idx)
    x = torch.randn(1, layout.frames * layout.tokens_per_frame, attn.dim)
    pos = torch.zeros(1, x.shape[1], 2, dtype=torch.long)
    return attn, x, pos


def assert_no_layout_left(model):
    attn, x, pos = direct_call(model)
    with pytest.raises(ValueError, match=LAYOUT_ERROR):
        attn(x, pos)
    with pytest.raises(ValueError, match=LAYOUT_ERROR):
        attn(x, pos=pos)


def test_no_layout_after_a_forward_a_backward_or_an_error():
    model = patch_vggt(make_model(), ratio=2).train()
    images = make_images(1, 3)
    model(images)["depth"].sum().backward()  # recomputation ran the blocks again, in backward
    assert_no_layout_left(model)
    model.eval()
    run(model, images)
    assert_no_layout_left(model)
    with pytest.raises(ValueError):
        model(images[:, :, :, :40])  # not a multiple of the patch size
    assert_no_layout_left(model)


@pytest.mark.parametrize("where", ["norm1", "attn", "mlp", "patch_embed", "block"])
@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_no_layout_after_an_interrupt_inside_a_forward(where, error):
    model = patch_vggt(make_model(), ratio=2, keyframe_every=2).eval()
    images = make_images(1, 3)
    expect = run(model, images)
    block = model.aggregator.global_blocks[1]
    target = {
        "norm1": block.norm1,
        "attn": block.attn,
        "mlp": block.mlp,
        "patch_embed": model.aggregator.patch_embed,
        "block": block,
    }[where]

    def interrupt(*args):
        raise error("stop")

    handle = target.register_forward_pre_hook(interrupt)
    with pytest.raises(error):
        run(model, images)
    handle.remove()
    assert_no_layout_left(model)
    assert rel_all(run(model, images), expect) == 0  # the next forward is not disturbed


def test_no_layout_for_a_direct_block_call_after_an_interrupt():
    model = patch_vggt(make_model(), ratio=2).eval()
    block = model.aggregator.global_blocks[1]
    handle = block.mlp.register_forward_pre_hook(lambda *args: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        run(model, make_images(1, 3))
    except KeyboardInterrupt:
        pass  # handled: the interrupted forward's frames are gone
    handle.remove()
    attn, x, pos = direct_call(model)
    with pytest.raises(ValueError, match=LAYOUT_ERROR):
        block(x, pos)  # the interrupted forward's layout is not picked up
    run(model, make_images(1, 2))  # a forward in between restores nothing stale either
    with pytest.raises(ValueError, match=LAYOUT_ERROR):
        block(x, pos)


def test_train_and_eval_follow_the_model_across_unpatch():
    model = make_model().train()
    patch_vggt(model, ratio=2)
    model.eval()
    unpatch_vggt(model)
    assert not any(m.training for m in model.modules())
    patch_vggt(model)
    model.train()
    unpatch_vggt(model)
    assert all(m.training for m in model.modules())


# -- keyframes are total ------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_keyframes_on_non_finite_features_are_valid_distinct_and_deterministic(bad):
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(2, 9, 6, generator=g)
    feats[0, 3] = bad
    feats[1, :, 2] = bad  # every frame of item 1
    feats[0, 5, 1] = bad
    picks = select_keyframes(feats, 4)
    assert picks.shape == (2, 4)
    for row in picks.tolist():
        assert len(set(row)) == 4 and all(1 <= i < 9 for i in row)
    assert torch.equal(picks, select_keyframes(feats.clone(), 4))


def test_a_nan_frame_with_keyframes_propagates_like_dense():
    images = make_images(2, 6)
    bad = images.clone()
    bad[0, 2] = float("nan")
    dense = run(make_model(), bad)
    model = patch_vggt(make_model(), ratio=2, keyframe_every=2)
    out = run(model, bad)
    clean_item = run(model, images[1:])
    for key in KEYS:
        assert torch.isnan(out[key][0]).any() == torch.isnan(dense[key][0]).any()
        torch.testing.assert_close(out[key][1:], clean_item[key])  # the other batch item is untouched


def test_explicit_keyframes_get_the_selector_checks():
    attn = DescriptorAttention(32, 4, ratio=2)
    layout = FrameLayout(4, 3, 4, 5)
    x = torch.randn(1, 4 * layout.tokens_per_frame, 32)
    for bad, match in (
        (torch.tensor([[0, 2]]), r"\[1, 4\)"),
        (torch.tensor([[2, 2]]), "distinct"),
        (torch.tensor([[1, 4]]), r"\[1, 4\)"),
    ):
        with pytest.raises(ValueError, match=match):
            attn(x, layout=layout, keyframes=bad)
    assert attn(x, layout=layout, keyframes=torch.tensor([[1, 3]])).shape == x.shape


# -- checkpoints saved by wrapped models ---------------------------------------------------------------


@pytest.mark.parametrize("prefix", ["module.", "_orig_mod.", "model.", "module._orig_mod."])
def test_load_checkpoint_strips_a_wrappers_prefix_and_says_so(prefix, tmp_path):
    source, target = make_model(seed=5), make_model(seed=6)
    state = {prefix + k: v for k, v in source.state_dict().items()}
    path = tmp_path / "ddp.pt"
    torch.save({"epoch": 3, "model": {"state_dict": state}}, path)  # nested two deep
    with pytest.warns(UserWarning, match=repr(prefix)):
        kept = load_checkpoint(target, path)
    assert kept == []
    for k, v in source.state_dict().items():
        assert torch.equal(target.state_dict()[k], v)


def test_load_checkpoint_reads_averaged_models_and_plain_entries():
    source, target = make_model(seed=5), make_model(seed=6)
    averaged = torch.optim.swa_utils.AveragedModel(source)
    state = {"state_dict": {**averaged.state_dict(), "version": 2}}  # module.* + n_averaged, and a plain entry
    with pytest.warns(UserWarning, match="n_averaged"):
        assert load_checkpoint(target, state) == []
    for k, v in source.state_dict().items():
        assert torch.equal(target.state_dict()[k], v)


def test_load_checkpoint_checks_every_tensor_before_writing_any(tmp_path):
    source, target = make_model(seed=5), make_model(seed=6)
    before = copy.deepcopy(target.state_dict())
    for spoil in (
        lambda t: t.to(torch.complex64),
        lambda t: t.to(torch.int64),
        lambda t: torch.empty_like(t, device="meta"),
    ):
        state = dict(source.state_dict())
        last = sorted(k for k, v in state.items() if v.is_floating_point())[
            -1
        ]  # near the end: earlier tensors would be written first
        state[last] = spoil(state[last])
        with pytest.raises(ValueError, match="cannot be copied"):
            load_checkpoint(target, state)
        assert all(torch.equal(before[k], v) for k, v in target.state_dict().items())


def test_load_checkpoint_on_empty_or_foreign_files(tmp_path):
    model = make_model()
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty"):
        load_checkpoint(model, empty)
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    with pytest.raises(ValueError, match="cannot read"):
        load_checkpoint(model, text)
    with pytest.raises(ValueError, match="does not exist"):
        load_checkpoint(model, tmp_path / "missing.pt")
    objects = tmp_path / "objects.pt"
    torch.save({"model": model.state_dict(), "config": Block}, objects)  # a class: not weights-only
    with pytest.raises(ValueError, match="weights_only=False"):
        load_checkpoint(model, objects)
    assert load_checkpoint(model, objects, weights_only=False) == []
    with pytest.raises(ValueError, match="no state dict"):
        load_checkpoint(model, {"epoch": 3})


# -- torch.compile'd models ----------------------------------------------------------------------------


def test_a_model_patched_then_compiled_is_inspected_unpatched_streamed_and_loaded():
    images = make_images(1, 3)
    model = patch_vggt(make_model(), ratio=2)
    compiled = torch.compile(model, backend="eager")
    assert is_patched(compiled)
    out = stream_vggt(compiled, images, chunk_size=2)
    assert out["depth"].shape[:2] == (1, 3)
    assert load_checkpoint(compiled, make_model(seed=4).state_dict()) == []
    with pytest.raises(TypeError, match="patch the model before compiling"):
        patch_vggt(compiled, ratio=3)
    unpatch_vggt(compiled)
    assert not is_patched(compiled)
    dense = make_model(seed=4)
    with torch.no_grad():
        got = compiled(images)
    assert rel_all(got, run(dense, images)) <= 1e-5


def test_process_group_none_is_refused():
    with pytest.raises(ValueError, match="group.WORLD"):
        patch_vggt(make_model(), process_group=None)
