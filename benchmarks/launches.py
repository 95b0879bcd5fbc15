"""Kernel launches, RoPE calls, host reads and transfers per forward, on emulated CUDA (no GPU needed).

The VGGT-1B-sized reference is built under torch's FakeTensorMode on device "cuda": tensors carry
shapes, dtypes and a CUDA device but no data, so the CUDA branches of the library run, a forward
over 1000 frames takes seconds, and any read of a tensor value on the host (.item(), .tolist(),
bool(t), data-dependent shapes) raises. Per variant and forward it counts:

- launches: aten ops that run a kernel: every op that is not a view, `_unsafe_view` (metadata
  only) or an allocation (empty, empty_strided, new_empty); F.scaled_dot_product_attention counts
  once (on a GPU one fused kernel; under fake tensors it would decompose);
- rope_calls: forward calls of the model's rotary embedding modules (upstream's RoPE reads
  int(positions.max()) on the host at every call: a device sync each);
- blocking_transfers / async_transfers: copies between the device and the host (a blocking one
  is a host sync);
- host_reads: "none", or the error a read raised.

Needs a torch whose fake tensors can be CUDA tensors without a GPU (the newest does; torch 2.3.1
initialises CUDA instead).

    python benchmarks/launches.py                      # S = 1000 at 392x518, every variant (about 5 minutes on 2 cores)
    python benchmarks/launches.py --frames 128 --variants patched drop-in
    python benchmarks/launches.py --tiny --frames 6    # seconds (the tests)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402  (sets up import paths)
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch.overrides import TorchFunctionMode  # noqa: E402
from torch.utils._python_dispatch import TorchDispatchMode  # noqa: E402

from patch_vggt import unpatch_vggt  # noqa: E402

VARIANTS = _common.variants("dense", "patched", "release", *_common.CHUNKED, "stream", "stream-budget")
_NO_KERNEL = {
    "_unsafe_view",
    "empty",
    "empty_strided",
    "new_empty",
    "new_empty_strided",
    "detach",
    "alias",
    "lift_fresh",
}


class Launches(TorchDispatchMode):
    """Counts the kernels a forward launches and the copies between host and device."""

    def __init__(self):
        super().__init__()
        self.launches = self.blocking = self.asynchronous = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = func.__name__.split(".")[0]
        if func.namespace == "aten" and not func.is_view and name not in _NO_KERNEL:
            self.launches += 1
        if name in ("_to_copy", "copy_"):
            source = args[1] if name == "copy_" else args[0]
            target = args[0].device if name == "copy_" else kwargs.get("device", source.device)
            if (
                isinstance(source, torch.Tensor)
                and target is not None
                and torch.device(target).type != source.device.type
            ):
                nb = args[2] if name == "copy_" and len(args) > 2 else kwargs.get("non_blocking", False)
                self.asynchronous += bool(nb)
                self.blocking += not nb
        return func(*args, **kwargs)


class OneKernelAttention(TorchFunctionMode):
    """F.scaled_dot_product_attention as one kernel: an empty output (the fused kernel's), counted once."""

    def __init__(self, counter: Launches):
        super().__init__()
        self.counter = counter

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func is F.scaled_dot_product_attention:
            q, _, v = args[:3]
            self.counter.launches += 1
            return q.new_empty((*q.shape[:-1], v.shape[-1]))
        return func(*args, **(kwargs or {}))


def count_all(
    variants, frames: int, *, tiny: bool = False, chunk: int = 32, dtype=torch.bfloat16, log=None
) -> list[dict]:
    """The counts of one forward of each variant over `frames` frames on emulated CUDA (one fake model for all)."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    cfg, (H, W) = (_common.TINY, _common.TINY_IMAGE) if tiny else (_common.VGGT_1B, _common.VGGT_1B_IMAGE)
    rows = []
    with FakeTensorMode():
        default = torch.get_default_dtype()
        torch.set_default_dtype(dtype)  # built in `dtype` (fake parameters cannot be converted in place)
        try:
            model = _common.build_vggt(cfg, "cuda")
        finally:
            torch.set_default_dtype(default)
        images = torch.empty(1, frames, 3, H, W, device="cuda", dtype=dtype)
        budget = _floor(model, H, W)  # stream-budget: the smallest budget, binding from the second chunk
        ropes = _common.RopeCalls(model)  # (a global hook: removed below, whatever happens)
        try:
            for variant in variants:
                counter, reads, start = Launches(), "none", time.perf_counter()
                ropes.count = 0
                try:
                    with torch.no_grad(), OneKernelAttention(counter), counter:
                        _common.apply_variant(model, variant, chunk=chunk)  # the paper's options unless release
                        _common.run_variant(model, variant, images, chunk, memory_budget=budget)
                except Exception as err:  # noqa: BLE001  (a host read under fake tensors: report it)
                    reads = f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"[:300]
                finally:
                    unpatch_vggt(model)
                rows.append(
                    dict(
                        variant=variant,
                        frames=frames,
                        chunk=chunk if variant in _common.CHUNKED else None,
                        memory_budget=budget if variant == "stream-budget" else None,
                        launches=counter.launches,
                        rope_calls=ropes.count,
                        blocking_transfers=counter.blocking,
                        async_transfers=counter.asynchronous,
                        host_reads=reads,
                        seconds=round(time.perf_counter() - start, 1),
                    )
                )
                if log is not None:
                    log(rows[-1])
        finally:
            ropes.remove()
    return rows


def _floor(model, H: int, W: int) -> int:
    from flash_descriptor_attn import DescriptorAttention, DescriptorCache, FrameLayout

    p = model.aggregator.patch_size
    layout = FrameLayout(10, H // p, W // p, int(model.aggregator.patch_start_idx))
    attn = DescriptorAttention(model.aggregator.camera_token.shape[-1], num_heads=1)  # the paper's options
    return DescriptorCache.smallest_budget(attn, layout, 10, attn.retain_every)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--chunk", type=int, default=32, help="frames_per_chunk of drop-in and infer-* (default 32)")
    ap.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    ap.add_argument("--tiny", action="store_true", help="the tiny model (tests)")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.chunk < 1:
        ap.error(f"--frames and --chunk must be >= 1, got {args.frames}, {args.chunk}")
    rows = count_all(
        args.variants, args.frames, tiny=args.tiny, chunk=args.chunk, log=lambda r: print(json.dumps(r), flush=True)
    )
    base = next((r for r in rows if r["variant"] == "patched"), None)
    print(
        "\n| variant | launches | x patched | RoPE calls | blocking / async transfers | host reads |", file=sys.stderr
    )
    print("|---|---|---|---|---|---|", file=sys.stderr)
    for r in rows:
        ratio = f"{r['launches'] / base['launches']:.2f}" if base else "-"
        print(
            f"| {r['variant']} | {r['launches']:,} | {ratio} | {r['rope_calls']} | {r['blocking_transfers']} / "
            f"{r['async_transfers']} | {r['host_reads']} |",
            file=sys.stderr,
        )
    return 1 if any(r["host_reads"] != "none" for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
