"""Per-call state: one patched model serving threads, nested calls and streams at once.

Every concurrent or nested call must give exactly (bit for bit) the result of the same call made
alone. References are computed in a thread of their own, one at a time, so that the only
difference is the concurrency.
"""

from __future__ import annotations

import copy
import io
import pickle
import threading

import pytest
import torch
from conftest import KEYS, hook_count, make_images, make_model, run

from flash_descriptor_attn import DescriptorAttention
from patch_vggt import is_patched, patch_vggt, stream_vggt, unpatch_vggt

DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"))]


def assert_same(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for key in a:
        pairs = zip(a[key], b[key]) if isinstance(a[key], list) else [(a[key], b[key])]  # pose_enc_list: a list
        assert all(torch.equal(x, y) for x, y in pairs), key


def in_thread(fn):
    """fn() in a new thread (its own context, as a server's worker has); re-raises its error."""
    box = {}

    def target():
        try:
            box["out"] = fn()
        except BaseException as err:  # noqa: BLE001
            box["err"] = err

    t = threading.Thread(target=target)
    t.start()
    t.join()
    if "err" in box:
        raise box["err"]
    return box["out"]


def concurrently(jobs, iterations: int):
    """Each job in its own thread, `iterations` times, all released together by a barrier each
    time. Returns results[job][iteration]; re-raises the first error."""
    barrier = threading.Barrier(len(jobs))
    results = [[None] * iterations for _ in jobs]
    errors = []

    def worker(j):
        try:
            for it in range(iterations):
                barrier.wait(timeout=600)
                results[j][it] = jobs[j](it)
        except BaseException as err:  # noqa: BLE001
            errors.append(err)
            barrier.abort()

    threads = [threading.Thread(target=worker, args=(j,)) for j in range(len(jobs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return results


# inputs that differ in S, resolution, batch size and content
SHAPES = [(1, 3, 3, 4), (2, 5, 4, 3), (1, 2, 3, 3), (1, 6, 3, 4)]


def inputs(device="cpu"):
    return [make_images(B, S, h, w, seed=i).to(device) for i, (B, S, h, w) in enumerate(SHAPES)]


@pytest.mark.parametrize("device", DEVICES)
def test_threads_each_get_their_own_result(device):
    model = patch_vggt(make_model(depth=2), ratio=2, keyframe_every=2).to(device)
    images = inputs(device)
    solo = [in_thread(lambda x=x: run(model, x)) for x in images]
    jobs = [lambda it, j=j: run(model, images[(j + it) % len(images)]) for j in range(len(images))]
    results = concurrently(jobs, iterations=6)
    for j, outs in enumerate(results):
        for it, out in enumerate(outs):
            assert_same(out, solo[(j + it) % len(images)])
    assert_same(run(model, images[0]), solo[0])  # and the model is as it was


@pytest.mark.parametrize("device", DEVICES)
def test_threads_train_with_checkpointing(device):
    """Forward + backward (checkpoint recomputation) in several threads at once."""
    model = patch_vggt(make_model(depth=2, dtype=torch.float64), ratio=2, keyframe_every=2).to(device).train()
    params = list(model.aggregator.global_blocks.parameters())
    images = [x.double() for x in inputs(device)]

    def grads(x):
        out = model(x)
        loss = sum(out[k].mean() for k in KEYS)
        return torch.autograd.grad(loss, params)

    solo = [in_thread(lambda x=x: grads(x)) for x in images]
    jobs = [lambda it, j=j: grads(images[(j + it) % len(images)]) for j in range(len(images))]
    for j, outs in enumerate(concurrently(jobs, iterations=3)):
        for it, got in enumerate(outs):
            for a, b in zip(got, solo[(j + it) % len(images)]):
                assert torch.equal(a, b)


@pytest.mark.parametrize("patched", [False, True])
def test_stream_in_one_thread_forwards_in_another(patched):
    model = make_model(depth=2)
    if patched:
        patch_vggt(model, ratio=2, keyframe_every=2)
    stream_images, plain_images = make_images(1, 7, seed=5), make_images(2, 4, 4, 3, seed=6)
    solo_stream = in_thread(lambda: stream_vggt(model, stream_images, chunk_size=2, retain_every=1))
    solo_plain = in_thread(lambda: run(model, plain_images))
    barrier = threading.Barrier(2)
    plain_out = []

    def on_chunk(index, predictions):  # interleave: a plain forward runs while each chunk is done
        barrier.wait(timeout=600)
        barrier.wait(timeout=600)

    def plain_forwards():
        for _ in range(4):  # 7 frames in chunks of 2: 4 chunks
            barrier.wait(timeout=600)
            plain_out.append(run(model, plain_images))
            barrier.wait(timeout=600)

    thread = threading.Thread(target=plain_forwards)
    thread.start()
    streamed = stream_vggt(model, stream_images, chunk_size=2, retain_every=1, on_chunk=on_chunk)
    thread.join()
    assert_same(dict(streamed), dict(solo_stream))
    assert len(plain_out) == 4
    for out in plain_out:
        assert_same(out, solo_plain)


@pytest.mark.parametrize("patched", [False, True])
def test_forward_inside_on_chunk_is_independent(patched):
    model = make_model(depth=2)
    if patched:
        patch_vggt(model, ratio=2, keyframe_every=2)
    images, other = make_images(1, 6, seed=7), make_images(1, 3, 4, 4, seed=8)
    expect_stream = stream_vggt(model, images, chunk_size=2)
    expect_other = run(model, other)
    nested = []
    streamed = stream_vggt(model, images, chunk_size=2, on_chunk=lambda i, pred: nested.append(run(model, other)))
    assert_same(dict(streamed), dict(expect_stream))
    assert len(nested) == 3
    for out in nested:
        assert_same(out, expect_other)


@pytest.mark.parametrize("where", ["global_block", "global_attention", "patch_embed", "frame_block"])
def test_forward_inside_a_hook_is_independent(where):
    model = patch_vggt(make_model(depth=2), ratio=2, keyframe_every=2)
    images, other = make_images(1, 5, seed=9), make_images(2, 3, 4, 4, seed=10)
    expect_outer, expect_inner = run(model, images), run(model, other)
    agg = model.aggregator
    module = {
        "global_block": agg.global_blocks[0],
        "global_attention": agg.global_blocks[1].attn,
        "patch_embed": agg.patch_embed,
        "frame_block": agg.frame_blocks[1],
    }[where]
    inner, busy = [], []

    def hook(mod, args, output):
        if not busy:  # one level of nesting
            busy.append(True)
            inner.append(run(model, other))
            busy.pop()

    handle = module.register_forward_hook(hook)
    outer = run(model, images)
    handle.remove()
    assert_same(outer, expect_outer)
    assert len(inner) == 1
    assert_same(inner[0], expect_inner)


def test_copies_inside_on_chunk_are_the_model_outside_any_call():
    model = patch_vggt(make_model(depth=2), ratio=2, keyframe_every=2)
    images, probe = make_images(1, 6, seed=11), make_images(1, 4, seed=12)
    expect = run(model, probe)
    hooks = hook_count(model)
    copies = {}

    def on_chunk(index, predictions):
        if index == 1:
            copies["deep"] = copy.deepcopy(model)
            copies["pickle"] = pickle.loads(pickle.dumps(model))
            buffer = io.BytesIO()
            torch.save(model, buffer)
            buffer.seek(0)
            copies["save"] = torch.load(buffer, weights_only=False)  # our own in-memory object, not a user file

    stream_vggt(model, images, chunk_size=2, on_chunk=on_chunk)
    dense = run(unpatch_vggt(copy.deepcopy(model)), probe)
    for name, clone in copies.items():
        assert is_patched(clone) and hook_count(clone) == hooks, name
        assert_same(run(clone, probe), expect)
        unpatch_vggt(clone)
        assert hook_count(clone) == hook_count(make_model(depth=2)), name
        assert_same(run(clone, probe), dense)


def test_stream_leaves_the_unpatched_model_alone_while_it_runs():
    model = make_model(depth=2)
    originals = [b.attn for b in model.aggregator.global_blocks]
    hooks = hook_count(model)
    seen = []

    def on_chunk(index, predictions):
        seen.append(
            (is_patched(model), hook_count(model), [b.attn for b in model.aggregator.global_blocks] == originals)
        )

    stream_vggt(model, make_images(1, 5), chunk_size=2, on_chunk=on_chunk)
    assert seen == [(False, hooks, True)] * 3


def test_layer_configuration_survives_streaming():
    model = patch_vggt(make_model(depth=2), ratio=4, keyframe_every=2)
    model.aggregator.global_blocks[0].attn.configure(ratio=1)
    probe = make_images(1, 5, seed=13)
    expect = run(model, probe)
    options = [b.attn.options for b in model.aggregator.global_blocks]
    stream_vggt(model, make_images(1, 6), chunk_size=2, ratio=2)
    assert [b.attn.options for b in model.aggregator.global_blocks] == options
    assert_same(run(model, probe), expect)


# -- checkpoint recomputation ---------------------------------------------------------------------------


def grads_of(model, images):
    out = model(images)
    loss = sum(out[k].mean() for k in KEYS)
    return torch.autograd.grad(loss, list(model.aggregator.parameters()), allow_unused=True)


def interleaved_grads(model, images, other):
    """Gradients of a forward on `images`, taken after a second forward with another shape."""
    params = list(model.aggregator.parameters())
    loss = sum(v.mean() for k, v in model(images).items() if k in KEYS)
    loss_b = sum(v.mean() for k, v in model(other).items() if k in KEYS)
    return torch.autograd.grad(loss + 0 * loss_b, params, allow_unused=True)


def assert_grads_equal(a, b, tol=1e-12):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert (x is None) == (y is None)
        if x is not None:
            torch.testing.assert_close(x, y, rtol=tol, atol=tol)


@pytest.mark.parametrize("when", ["before", "after", "after-prepend"])
def test_recomputation_with_user_hooks_returning_new_tensors(when):
    images, other = make_images(1, 5, seed=14).double(), make_images(1, 3, 4, 3, seed=15).double()
    plain = patch_vggt(make_model(depth=2, dtype=torch.float64), ratio=2, keyframe_every=2).train()
    expect = interleaved_grads(plain, images, other)
    model = make_model(depth=2, dtype=torch.float64).train()

    def add_hooks():
        for block in model.aggregator.global_blocks:
            prepend = when == "after-prepend"
            block.register_forward_pre_hook(lambda m, args: (args[0].clone(), *args[1:]), prepend=prepend)
            block.register_forward_hook(lambda m, args, out: out * 1.0, prepend=prepend)

    if when == "before":
        add_hooks()
    patch_vggt(model, ratio=2, keyframe_every=2)
    if when != "before":
        add_hooks()
    assert_grads_equal(interleaved_grads(model, images, other), expect)


def test_backward_on_another_thread_finds_its_forward():
    """CPU autograd runs backward on the calling thread: a worker thread is a context without the
    forward's; the recomputed blocks must still find their own forward's layout and keyframes."""
    images, other = make_images(1, 5, seed=16).double(), make_images(2, 3, 3, 4, seed=17).double()
    model = patch_vggt(make_model(depth=2, dtype=torch.float64), ratio=2, keyframe_every=2)
    params = list(model.aggregator.parameters())
    expect = grads_of(model.eval(), images)  # another path: eval mode does not checkpoint (nothing recomputed)
    model.train()
    loss = sum(v.mean() for k, v in model(images).items() if k in KEYS)
    loss_b = sum(v.mean() for k, v in model(other).items() if k in KEYS)  # another forward in between
    got = in_thread(lambda: torch.autograd.grad(loss + 0 * loss_b, params, allow_unused=True))
    assert_grads_equal(got, expect)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (autograd's device threads)")
def test_cuda_backward_on_autograd_device_thread():
    images = make_images(1, 5, seed=18).double().cuda()
    model = patch_vggt(make_model(depth=2, dtype=torch.float64), ratio=2, keyframe_every=2).cuda()
    expect = grads_of(model.eval(), images)  # no checkpointing: nothing recomputed
    model.train()
    got = in_thread(lambda: grads_of(model, images))
    assert_grads_equal(got, expect)


def test_configuration_is_all_a_module_holds():
    """Nothing of a call stays on the model: its attributes are the same before, during and after."""
    model = patch_vggt(make_model(depth=2), ratio=2, keyframe_every=2)

    def snapshot():
        return [(name, sorted(m.__dict__)) for name, m in model.named_modules()], [
            (b.attn.options, b.attn.preset) for b in model.aggregator.global_blocks
        ]

    before = snapshot()
    during = []
    handle = model.aggregator.global_blocks[1].register_forward_hook(lambda m, a, o: during.append(snapshot()))
    run(model, make_images(1, 4))
    handle.remove()
    stream_vggt(model, make_images(1, 4), chunk_size=2, on_chunk=lambda i, p: during.append(snapshot()))
    assert during and all(s == before for s in during) and snapshot() == before
    assert all(isinstance(b.attn, DescriptorAttention) for b in model.aggregator.global_blocks)
