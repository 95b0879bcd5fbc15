"""One rank of the sequence-parallel tests (tests/test_sequence_parallel.py starts every rank).

Each rank builds the same reference VGGT (same seed) and the same whole sequence, computes the
single-process patched forward itself, then runs its own contiguous slice under the process
group and compares. Results go to stdout as one JSON object; a case that fails records its error
instead of stopping the others (every rank runs the same cases in the same order, so a failing
case cannot leave the ranks out of step unless it hangs, which the gloo timeout turns into an
error).

    python tests/seqpar_worker.py RANK WORLD RENDEZVOUS_FILE

The ranks meet through a file (no TCP port to pick, so no race for a free one).
"""

from __future__ import annotations

import datetime
import json
import os
import sys
import traceback

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE, os.path.dirname(HERE)]

import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402
from conftest import KEYS, rel  # noqa: E402
from conftest import grad_error as grad_error_of  # noqa: E402  (relative to the model's gradient scale)
from reference_vggt import tiny_vggt  # noqa: E402

from patch_vggt import infer_vggt, is_patched, patch_vggt, stream_vggt, unpatch_vggt  # noqa: E402


def model_and_images(B, S, dtype=torch.float32, depth=2, h=3, w=4, seed=0):
    torch.manual_seed(seed)
    model = tiny_vggt(depth=depth, init_values=1.0).to(dtype).eval()
    g = torch.Generator().manual_seed(seed + 1)
    images = torch.rand(B, S, 3, 14 * h, 14 * w, generator=g, dtype=dtype)
    return model, images


def slices(counts):
    starts = [sum(counts[:i]) for i in range(len(counts))]
    return [slice(a, a + n) for a, n in zip(starts, counts)]


def grad_error(grads, expect, params, group) -> float:
    """The sum over ranks of each parameter's gradient against the single-process gradient (see conftest.grad_error)."""
    expect = [torch.zeros_like(p) if e is None else e for e, p in zip(expect, params)]
    summed = []
    for g, e in zip(grads, expect):
        g = torch.zeros_like(e) if g is None else g.clone()
        dist.all_reduce(g, group=group)  # the sum over ranks
        summed.append(g)
    return grad_error_of(summed, list(expect))


def forward_case(rank, group, counts, B, dtype, options, train=False, group_options=None):
    """Outputs of this rank's slice vs the single-process forward's; with train=True also the
    summed gradients of the summed loss (checkpointing: the reference VGGT's train mode).
    group_options: added for the split forward only (e.g. frames_per_chunk)."""
    S = sum(counts)
    model, images = model_and_images(B, S, dtype, depth=options.pop("depth", 2))
    mine = slices(counts)[rank]
    single = patch_vggt(model, **options)
    if train:
        model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    with torch.set_grad_enabled(train):
        full = {k: v for k, v in single(images).items() if k in KEYS}
        loss = sum(v.sum() for v in full.values())
        expect = torch.autograd.grad(loss, params, allow_unused=True) if train else None
    patch_vggt(model, process_group=group, **options, **(group_options or {}))
    with torch.set_grad_enabled(train):
        out = {k: v for k, v in model(images[:, mine]).items() if k in KEYS}
        result = {f"out_{k}": rel(out[k], full[k][:, mine]) for k in KEYS}
        result["shapes_ok"] = all(out[k].shape == full[k][:, mine].shape for k in KEYS)
        if train:
            grads = torch.autograd.grad(sum(v.sum() for v in out.values()), params, allow_unused=True)
            result["grad"] = grad_error(grads, expect, params, group)
    unpatch_vggt(model)
    return result


def count_collectives(fn):
    """Calls of each collective (and their bytes) while fn() runs."""
    names = ("all_gather_into_tensor", "reduce_scatter_tensor", "all_reduce", "broadcast")
    calls = {n: 0 for n in names}
    originals = {n: getattr(dist, n) for n in names}

    def counting(name):
        def wrapper(*args, **kwargs):
            calls[name] += 1
            return originals[name](*args, **kwargs)

        return wrapper

    for n in names:
        setattr(dist, n, counting(n))
    try:
        fn()
    finally:
        for n in names:
            setattr(dist, n, originals[n])
    return calls


def expect_error(fn):
    try:
        fn()
    except (ValueError, TypeError) as err:
        return f"{type(err).__name__}: {err}"
    except Exception as err:  # noqa: BLE001  (a hang turned into an error by the timeout lands here)
        return f"UNEXPECTED {type(err).__name__}: {err}"
    return "NO ERROR"


def main(rank: int, world: int, rendezvous: str) -> dict:
    torch.set_num_threads(1)
    # the timeout only turns a hang into an error; generous, so a loaded machine is never mistaken for one
    dist.init_process_group(
        "gloo", init_method=f"file://{rendezvous}", rank=rank, world_size=world, timeout=datetime.timedelta(seconds=300)
    )
    group = dist.group.WORLD
    uneven = {2: [3, 4], 3: [2, 1, 4]}[world]
    results = {}

    def case(name, fn):
        try:
            results[name] = fn()
        except Exception:  # noqa: BLE001
            results[name] = {"error": traceback.format_exc()}

    # outputs equal the single-process patched forward: uneven slices, B in {1, 2}, keyframes on
    for B in (1, 2):
        case(
            f"forward_B{B}",
            lambda B=B: forward_case(rank, group, uneven, B, torch.float32, dict(ratio=2, keyframe_every=2)),
        )
    case(
        "forward_f64_flags",
        lambda: forward_case(
            rank, group, uneven, 2, torch.float64, dict(ratio=2, keyframe_every=3, special_tokens=False, resize="area")
        ),
    )
    case(
        "forward_release_layers",
        lambda: forward_case(
            rank, group, uneven, 1, torch.float64, dict(preset="release", keyframe_every=2, layers=[1], depth=3)
        ),
    )
    case(
        "forward_dense_layers",
        lambda: forward_case(
            rank, group, uneven, 1, torch.float64, dict(ratio=2, keyframe_every=2, layers=[0], other_layers="dense")
        ),
    )
    case(
        "forward_chunked",
        lambda: forward_case(rank, group, uneven, 2, torch.float64, dict(ratio=2, chunk_size=2, retain_every=2)),
    )
    # each rank's blocks in chunks of frames: the same outputs and gradients
    case(
        "forward_frames_per_chunk",
        lambda: forward_case(
            rank,
            group,
            uneven,
            2,
            torch.float64,
            dict(ratio=2, keyframe_every=2),
            group_options=dict(frames_per_chunk=1),
        ),
    )
    case(
        "train_frames_per_chunk",
        lambda: forward_case(
            rank,
            group,
            uneven,
            1,
            torch.float64,
            dict(ratio=2, chunk_size=2, retain_every=2),
            train=True,
            group_options=dict(frames_per_chunk=1),
        ),
    )
    # training: gradients with checkpointing (train mode) and without (eval mode, grad enabled)
    case(
        "train_checkpointing",
        lambda: forward_case(rank, group, uneven, 1, torch.float64, dict(ratio=2, keyframe_every=2), train=True),
    )
    case(
        "train_chunked",
        lambda: forward_case(
            rank, group, uneven, 2, torch.float64, dict(ratio=2, chunk_size=3, retain_every=1), train=True
        ),
    )

    def train_without_checkpointing():
        model, images = model_and_images(1, sum(uneven), torch.float64)
        params = list(model.parameters())
        patch_vggt(model, ratio=2, keyframe_every=2)
        expect = torch.autograd.grad(
            sum(v.sum() for k, v in model(images).items() if k in KEYS), params, allow_unused=True
        )
        patch_vggt(model, ratio=2, keyframe_every=2, process_group=group)
        out = model(images[:, slices(uneven)[rank]])
        grads = torch.autograd.grad(sum(v.sum() for k, v in out.items() if k in KEYS), params, allow_unused=True)
        return {"grad": grad_error(grads, expect, params, group)}

    case("train_no_checkpointing", train_without_checkpointing)

    # a group of size 1 equals the plain patch
    def size_one():
        singles = [dist.new_group([r]) for r in range(world)]  # every rank creates every group, in order
        model, images = model_and_images(2, 5)
        with torch.no_grad():
            plain = patch_vggt(model, ratio=2, keyframe_every=2)(images)
            grouped = patch_vggt(model, ratio=2, keyframe_every=2, process_group=singles[rank])(images)
        return {f"out_{k}": rel(grouped[k], plain[k]) for k in KEYS}

    case("size_one", size_one)

    # frame-local layers communicate nothing: only the size exchange and the camera head remain
    def frame_local_collectives():
        model, images = model_and_images(1, sum(uneven))
        patch_vggt(model, layers=(), other_layers="frame", process_group=group)
        with torch.no_grad():
            frame_only = count_collectives(lambda: model(images[:, slices(uneven)[rank]]))
        patch_vggt(model, ratio=2, keyframe_every=100, process_group=group)  # descriptor layers, no keyframes
        with torch.no_grad():
            descriptor = count_collectives(lambda: model(images[:, slices(uneven)[rank]]))
        return {"frame_only": frame_only, "descriptor": descriptor}

    case("collectives", frame_local_collectives)

    # DistributedDataParallel is looked through
    def ddp():
        model, images = model_and_images(1, sum(uneven))
        wrapped = torch.nn.parallel.DistributedDataParallel(model)
        patch_vggt(wrapped, ratio=2, keyframe_every=2)
        ok = is_patched(wrapped) and is_patched(model)
        with torch.no_grad():
            out = wrapped(images)["depth"]
            ref = model(images)["depth"]
        return {"patched": ok, "same": bool(torch.equal(out, ref))}

    case("ddp", ddp)

    # a copy of a process-group-patched model: warned, runs single-process, equals the plain patch
    def copied():
        import copy
        import io
        import warnings

        model, images = model_and_images(1, sum(uneven))
        patch_vggt(model, ratio=2, keyframe_every=2, process_group=group)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            twin = copy.deepcopy(model)
            saved = io.BytesIO()
            torch.save(model, saved)  # pickles the whole module: the group is left out the same way
        with torch.no_grad():
            alone = twin(images)
            plain = patch_vggt(model_and_images(1, sum(uneven))[0], ratio=2, keyframe_every=2)(images)
        saved.seek(0)
        loaded = torch.load(saved, weights_only=False)  # our own bytes, just written
        return {
            "warned": sum("single-process" in str(w.message) for w in caught) == 2,
            "patched": is_patched(twin) and is_patched(loaded),
            **{f"out_{k}": rel(alone[k], plain[k]) for k in KEYS},
        }

    case("copy", copied)

    # FSDP2 (fully_shard on every block and the model) around a patched model: the plain patch's
    # outputs and gradients (every rank runs the whole sequence: data parallel, same data)
    def fsdp2():
        import torch.distributed.fsdp as fsdp

        fully_shard = getattr(fsdp, "fully_shard", None)
        if fully_shard is None:  # torch < 2.6: only the private, CUDA-only composable API
            return {"skipped": f"torch {torch.__version__} has no public torch.distributed.fsdp.fully_shard"}
        from reference_vggt import Block

        model, images = model_and_images(1, 5, torch.float64)
        ref = patch_vggt(model_and_images(1, 5, torch.float64)[0], ratio=2, keyframe_every=2).train()
        patch_vggt(model, ratio=2, keyframe_every=2)
        for m in model.modules():
            if isinstance(m, Block):
                fully_shard(m)
        fully_shard(model)
        model.train()
        out, expect = model(images), ref(images)
        sum(out[k].sum() for k in KEYS).backward()
        sum(expect[k].sum() for k in KEYS).backward()
        mine = dict(model.named_parameters())
        grads, ref_grads = [], []
        for name, p in ref.named_parameters():
            if p.grad is not None:
                g = mine[name].grad
                grads.append(g.full_tensor() if hasattr(g, "full_tensor") else g)
                ref_grads.append(p.grad)
        result = {
            "grad": grad_error_of(grads, ref_grads),
            **{f"out_{k}": rel(out[k].detach(), expect[k].detach()) for k in KEYS},
        }
        # streams and infer_vggt run on (private copies of) sharded global blocks; unpatching a model sharded
        # after patching is refused, unchanged
        sharded = patch_vggt(model_and_images(1, 5, torch.float64)[0], ratio=2, keyframe_every=2)
        for block in sharded.aggregator.global_blocks:
            fully_shard(block)
        ref.eval()
        with torch.no_grad():
            for name, fn in (
                ("stream", lambda m: stream_vggt(m, images, chunk_size=2)),
                ("infer", lambda m: infer_vggt(m, images, frames_per_chunk=2)),
            ):
                got, want = fn(sharded), fn(ref)
                result[f"{name}_same"] = all(rel(got[k], want[k]) <= 1e-12 for k in KEYS)
        try:
            unpatch_vggt(model)
            result["unpatch"] = "no error"
        except ValueError as err:
            result["unpatch"] = "changed after patching" in str(err) and is_patched(model)
        return result

    case("fsdp2", fsdp2)

    # bad input: a clear error on every rank, never a hang
    model, images = model_and_images(2, 8)
    patch_vggt(model, ratio=2, process_group=group)
    bad = {
        "no_frames": images[:, :0] if rank == world - 1 else images[:, :2],
        "batch": images[:1, :2] if rank == 0 else images[:, :2],
        "resolution": images[:, :2, :, :28] if rank == 0 else images[:, :2],
        "not_a_tensor": "frames" if rank == 1 else images[:, :2],
    }
    with torch.no_grad():
        for name, x in bad.items():
            results[f"bad_{name}"] = expect_error(lambda x=x: model.aggregator(x))
        results["bad_query_points"] = expect_error(lambda: model(images[:, :2], query_points=torch.zeros(2, 3, 2)))
        results["bad_group"] = expect_error(lambda: patch_vggt(model, process_group="world"))

        def failing_selector(features, k):  # fails on one rank only: every rank must raise, none wait
            if rank == 1:
                raise RuntimeError("selector broke on this rank")
            return torch.arange(1, k + 1).expand(features.shape[0], k)

        def misshapen_selector(features, k):  # a wrong shape on rank 0 only (its choice is the one broadcast)
            return torch.arange(1, k + (2 if rank == 0 else 1)).expand(features.shape[0], -1)

        for name, selector in (("failing", failing_selector), ("misshapen", misshapen_selector)):
            patch_vggt(model, ratio=2, keyframe_every=2, keyframe_selector=selector, process_group=group)
            results[f"bad_selector_{name}"] = expect_error(
                lambda: model(images[:, slices([4, 4] if world == 2 else [3, 3, 2])[rank]])
            )
        patch_vggt(model, ratio=2, process_group=group)
        out = model(images[:, slices([4, 4] if world == 2 else [3, 3, 2])[rank]])  # the ranks are still in step
        results["after_errors"] = tuple(out["depth"].shape)
    return results  # the process group stays up: the process leaves with os._exit (see below)


if __name__ == "__main__":
    rank, world = (int(a) for a in sys.argv[1:3])
    print(json.dumps(main(rank, world, sys.argv[3])), flush=True)
    # torch 2.3.1's gloo can deadlock while a process group is torn down (its worker thread waits
    # for the GIL, which the group's destructor holds while joining it): the report is out, skip teardown
    os._exit(0)
