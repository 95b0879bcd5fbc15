"""The layout travels as an argument: copies and pickles run their own weights, saved-tensor hooks
and backward hooks train, streams keep the model's hooks, compiling adds no graph break, and an
aggregator the loop does not recognise is refused before anything changes."""

from __future__ import annotations

import copy
import io
import pickle

import pytest
import torch
from compat import DYNAMO_BUILDS_DATACLASSES
from conftest import KEYS, grad_error, make_images, make_model, rel, run

from flash_descriptor_attn import DescriptorAttention, FrameLayout
from patch_vggt import DescriptorBlock, get_aggregator, is_patched, patch_vggt, stream_vggt, unpatch_vggt

OPTIONS = {
    "paper": dict(ratio=2, keyframe_every=2),
    "release": dict(preset="release", layers=(1,)),
    "release-stream": dict(preset="release-stream", layers=(0, 1)),
    "frames_per_chunk": dict(ratio=2, keyframe_every=2, frames_per_chunk=2),
    "dense-other-layers": dict(layers=(0,), other_layers="dense"),
}


def perturbed(model):
    """The same model with other weights in its global attentions."""
    with torch.no_grad():
        for block in get_aggregator(model).global_blocks:
            block.attn.qkv.weight.mul_(1.5)
    return model


def pickled(model):
    return pickle.loads(pickle.dumps(model))


def saved(model):
    buffer = io.BytesIO()
    torch.save(model, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=False)  # a whole module: code, from a file of our own


@pytest.mark.parametrize("copier", [copy.deepcopy, pickled, saved], ids=["deepcopy", "pickle", "torch.save"])
@pytest.mark.parametrize("name", list(OPTIONS))
def test_a_copy_is_a_patched_model_that_runs_its_own_weights(name, copier):
    images = make_images(1, 5)
    model = patch_vggt(make_model(), **OPTIONS[name])
    expect = run(model, images)
    twin = copier(model)
    assert is_patched(twin) and all(isinstance(b.attn, DescriptorAttention) for b in twin.aggregator.global_blocks)
    assert [b.attn.options for b in twin.aggregator.global_blocks] == [
        b.attn.options for b in model.aggregator.global_blocks
    ]
    got = run(twin, images)
    for key in KEYS:
        assert torch.equal(got[key], expect[key]), key
    # the copy's weights are its own: changed, they change the copy only, exactly as in a model patched with them
    perturbed(twin)
    reference = patch_vggt(perturbed(make_model()), **OPTIONS[name])
    changed = run(twin, images)
    assert rel(changed["depth"], expect["depth"]) > 1e-4 and all(
        torch.equal(run(model, images)[k], expect[k]) for k in KEYS
    )
    for key in KEYS:
        assert torch.equal(changed[key], run(reference, images)[key]), key
    # a block called directly, with its layout: the copy's weights too
    layout = FrameLayout(3, 3, 4, get_aggregator(twin).patch_start_idx)
    x = torch.randn(1, 3 * layout.tokens_per_frame, 32)
    pos = torch.zeros(1, x.shape[1], 2, dtype=torch.long)
    with torch.no_grad():
        block, ref_block = twin.aggregator.global_blocks[1], reference.aggregator.global_blocks[1]
        assert torch.equal(block(x, pos, layout=layout), ref_block(x, pos, layout=layout))
    unpatch_vggt(twin)
    assert [type(m) for m in twin.modules()] == [type(m) for m in make_model().modules()]


def test_a_block_called_without_its_layout_asks_for_one():
    model = patch_vggt(make_model(), ratio=2)
    block = model.aggregator.global_blocks[0]
    x = torch.randn(1, 2 * 17, 32)
    with pytest.raises(ValueError, match="needs layout"):
        block(x, torch.zeros(1, 34, 2, dtype=torch.long))


# -- training: saved-tensor hooks and backward hooks ----------------------------------------------------------


def train_grads(model, images):
    model.train()
    model.zero_grad()
    out = model(images)
    sum(out[k].double().square().mean() for k in KEYS).backward()
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


class Cloning(torch.autograd.graph.saved_tensors_hooks):
    """A pack/unpack pair that copies every saved tensor (as offloading does)."""

    def __init__(self):
        super().__init__(lambda t: t.clone(), lambda t: t.clone())


def offloaded(model):
    from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import offload_wrapper

    model.aggregator = offload_wrapper(model.aggregator)
    return model


SAVED_TENSOR_HOOKS = {
    "save_on_cpu": lambda model: torch.autograd.graph.save_on_cpu(),
    "cloning pack/unpack": lambda model: Cloning(),
    "offload_wrapper": None,  # the aggregator wrapped instead
}


@pytest.mark.parametrize("reentrant", [False, True])
@pytest.mark.parametrize("name", list(SAVED_TENSOR_HOOKS))
def test_saved_tensor_hooks_train_like_the_plain_backward(name, reentrant):
    images = make_images(1, 5)
    expect = train_grads(patch_vggt(make_model(), ratio=2, keyframe_every=2), images)
    model = patch_vggt(make_model(), ratio=2, keyframe_every=2)
    model.aggregator.use_reentrant = reentrant
    if name == "offload_wrapper":
        get_aggregator(model).use_reentrant = reentrant
        offloaded(model)
        got = train_grads(model, images)
        got = {n.replace("._checkpoint_wrapped_module", ""): g for n, g in got.items()}
    else:
        with SAVED_TENSOR_HOOKS[name](model):
            got = train_grads(model, images)
    assert grad_error(got, expect) <= 1e-6


@pytest.mark.parametrize("reentrant", [False, True])
@pytest.mark.parametrize("where", ["global block", "attention", "aggregator"])
def test_full_backward_hooks_train_like_the_plain_backward(where, reentrant):
    images = make_images(1, 5)
    expect = train_grads(patch_vggt(make_model(), ratio=2, keyframe_every=2), images)
    fired = {}
    for patched in (False, True):
        model = patch_vggt(make_model(), ratio=2, keyframe_every=2) if patched else make_model()
        model.aggregator.use_reentrant = reentrant
        target = {
            "global block": model.aggregator.global_blocks[1],
            "attention": model.aggregator.global_blocks[1].attn,
            "aggregator": model.aggregator,
        }[where]
        calls = fired.setdefault(patched, [])
        target.register_full_backward_hook(lambda m, grad_in, grad_out, calls=calls: calls.append(len(grad_out)))
        got = train_grads(model, images)
    assert grad_error(got, expect) <= 1e-6
    assert fired[True] == fired[False]  # as often as on dense VGGT (never for the aggregator: its output is a list)
    assert fired[True] or where == "aggregator"


# -- streams use the model's hooks ----------------------------------------------------------------------------


def test_a_stream_calls_the_hooks_on_the_models_attentions_and_blocks():
    model = make_model()
    images = make_images(1, 6)
    plain = stream_vggt(model, images, chunk_size=2)
    calls = {"attention": 0, "block": 0}
    halve = model.aggregator.global_blocks[1].attn.register_forward_hook(
        lambda m, args, out: calls.__setitem__("attention", calls["attention"] + 1) or out * 0.5
    )
    count = model.aggregator.global_blocks[0].register_forward_hook(
        lambda m, args, out: calls.__setitem__("block", calls["block"] + 1)
    )
    hooked = stream_vggt(model, images, chunk_size=2)
    assert calls == {"attention": 3, "block": 3}  # once a chunk
    assert rel(hooked["depth"], plain["depth"]) > 1e-3  # the hook's change took effect
    # the same hook in the one-forward streaming-equivalent mode gives the same outputs
    patch_vggt(model, chunk_size=2, retain_every=5, keyframes=False)
    full = run(model, images)
    for key in KEYS:
        assert rel(hooked[key], full[key]) <= 1e-5, key
    halve.remove(), count.remove()


# -- compiling ------------------------------------------------------------------------------------------------


def graph_breaks(model, images) -> int:
    torch._dynamo.reset()
    with torch.no_grad():
        return torch._dynamo.explain(model)(images).graph_break_count


@pytest.mark.skipif(
    not DYNAMO_BUILDS_DATACLASSES,
    reason="this torch's dynamo cannot build the layout (a dataclass) in a compiled region",
)
@pytest.mark.parametrize(
    "options",
    [dict(ratio=2, keyframe_every=2), dict(ratio=2, keyframe_every=2, frames_per_chunk=2)],
    ids=["patched", "frames_per_chunk"],
)
def test_the_patch_adds_no_graph_break(options):
    images = make_images(1, 4)
    dense = graph_breaks(make_model(), images)
    assert graph_breaks(patch_vggt(make_model(), **options), images) <= dense


def test_keyframe_attention_compiles_whole_across_frame_counts():
    """fullgraph=True, dynamic=True: the frame count stays symbolic (no F.one_hot(.., S)); the
    number of keyframes, a Python int, recompiles only when it changes."""
    from conftest import make_attention, make_inputs

    attn = DescriptorAttention.from_attention(make_attention(3, 4), ratio=2, keyframe_every=3).eval()
    compiled = torch.compile(attn, backend="eager", fullgraph=True, dynamic=True)
    with torch.no_grad():
        for S in range(4, 13):  # 9 frame counts, 4 keyframe counts
            x, pos, layout = make_inputs(1, S, 3, 4)
            torch.testing.assert_close(compiled(x, pos, layout=layout), attn(x, pos, layout=layout))


# -- what the loop needs is checked before anything changes ---------------------------------------------------


@pytest.mark.parametrize(
    "remove, match",
    [
        ("_resnet_mean", "_resnet_mean"),
        ("position_getter", "position_getter"),
        ("ls1", "ls1"),
        ("camera_token", "camera_token"),
    ],
)
def test_an_aggregator_the_loop_does_not_recognise_is_refused_and_left_alone(remove, match):
    model = make_model()
    agg = model.aggregator
    if remove == "ls1":
        del agg.global_blocks[1].ls1
    else:
        delattr(agg, remove)
    classes = [type(m) for m in model.modules()]
    with pytest.raises(ValueError, match=match):
        patch_vggt(model)
    assert not is_patched(model) and [type(m) for m in model.modules()] == classes
    assert not any(isinstance(b, DescriptorBlock) for b in agg.global_blocks)


def replicate_on_cpu(network, scale: float):
    """What torch.nn.parallel.replicate makes for a second device, on the CPU: a replica of every
    module (`_replicate_for_data_parallel`) holding copies of the parameters, here scaled."""
    replicas = {m: m._replicate_for_data_parallel() for m in network.modules()}
    for module, replica in replicas.items():
        for name, child in module._modules.items():
            replica._modules[name] = None if child is None else replicas[child]
        for name, p in module._parameters.items():
            if p is not None:
                replica._parameters[name] = p.detach() * scale
    return replicas[network]


@pytest.mark.parametrize("name", ["paper", "frames_per_chunk", "release"])
def test_a_data_parallel_replica_runs_its_own_weights(name):
    images = make_images(1, 5)
    model = patch_vggt(make_model(), **OPTIONS[name])
    expect = run(model, images)
    replica = replicate_on_cpu(model, 1.01)
    reference = make_model()
    with torch.no_grad():
        for p in reference.parameters():
            p.mul_(1.01)
    reference = run(patch_vggt(reference, **OPTIONS[name]), images)
    got = run(replica, images)
    assert rel(got["depth"], expect["depth"]) > 1e-4  # the replica's weights, not the original's
    for key in KEYS:
        assert rel(got[key], reference[key]) <= 1e-5, key


def test_another_librarys_changes_are_refused_clearly_and_change_nothing():
    """A forward set on the instance (accelerate's hooks do that) cannot be driven by the loop: refused
    at patch time. A class swapped after patching (a parametrization, FSDP2) cannot be unpatched:
    refused, the model still patched and working; swapped before patching, it patches and unpatches."""
    import functools

    import torch.nn.utils.parametrize as parametrize

    class Same(torch.nn.Module):
        def forward(self, t):
            return t

    images = make_images(1, 4)
    model = make_model()
    model.aggregator.forward = functools.partial(type(model.aggregator).forward, model.aggregator)
    with pytest.raises(ValueError, match="forward of its own set on the instance"):
        patch_vggt(model)
    assert not is_patched(model) and type(model.aggregator).__name__ == "Aggregator"
    model = patch_vggt(make_model(), ratio=2)
    expect = run(model, images)
    parametrize.register_parametrization(model.aggregator, "camera_token", Same())
    with pytest.raises(ValueError, match="class was changed after patching"):
        unpatch_vggt(model)
    assert is_patched(model) and all(torch.equal(run(model, images)[k], expect[k]) for k in KEYS)
    model, dense = make_model(), run(make_model(), images)
    parametrize.register_parametrization(model.aggregator, "camera_token", Same())
    patch_vggt(model, ratio=2)
    assert rel(run(model, images)["depth"], expect["depth"]) <= 1e-6
    unpatch_vggt(model)
    assert all(torch.equal(run(model, images)[k], dense[k]) for k in KEYS)


def test_a_layout_that_is_not_a_frame_layout_is_a_type_error():
    model = patch_vggt(make_model(), ratio=2)
    with pytest.raises(TypeError, match="layout must be a FrameLayout"):
        model.aggregator.global_blocks[0](
            torch.randn(1, 34, 32), torch.zeros(1, 34, 2, dtype=torch.long), layout=(2, 3, 4, 5)
        )
