"""The peak-memory count shared by the benchmarks: live tensor bytes under a TorchDispatchMode.

On the meta device nothing is computed or allocated, so a VGGT-1B-sized forward over thousands
of frames is counted in seconds. Every new storage an op creates adds its bytes, a weakref
finalizer on the storage removes them (views and in-place results share their base's storage and
add nothing); weights, buffers and inputs are counted once, apart (`resident`).
F.scaled_dot_product_attention is replaced by a stand-in allocating what a fused (flash) kernel
allocates, its output and a float32 logsumexp: on meta, SDPA would otherwise take its math path
and materialise (heads, N, L) scores. The count is the high-water mark of tensor bytes of the eager
program, what torch.cuda.max_memory_allocated reports up to allocator rounding, without the CUDA
context and cuBLAS/cuDNN workspaces. The same count on real CPU tensors gives byte-identical peaks
(tests/test_benchmarks.py checks it), so meta kernels allocate like real ones.

count_variant counts one call of a benchmark variant (benchmarks/_common.py), the host buffers of
infer_vggt(intermediates="cpu") apart. LiveBytes(device="cpu") alone counts the host tensors of a
call on a real device (benchmarks/gpu.py: the page-locked host memory of a CUDA forward).
"""

from __future__ import annotations

import functools
import gc
import weakref

import _common
import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode, _disable_current_modes
from torch.utils._pytree import tree_leaves

GIB = 2**30


class LiveBytes(TorchDispatchMode):
    """High-water mark of the bytes held by tensors created inside the mode.

    One entry per storage; an entry is dropped by a weakref finalizer on the storage, i.e. when
    the last tensor using it dies. Storages registered with `resident` (weights, inputs) are
    counted once, apart. device: count only the storages on this device type ("cpu": host memory).
    """

    def __init__(self, resident=(), device: str | None = None):
        super().__init__()
        self.device = device
        self.live: dict[int, int] = {}
        self.resident_keys = set()
        self.resident = 0
        for t in resident:
            st = t.untyped_storage()
            if st._cdata not in self.resident_keys:
                self.resident_keys.add(st._cdata)
                self.resident += st.nbytes()
        self.excluded = set()  # storages left out while they live (see exclude)
        self.current = 0
        self.peak = 0
        self.peak_op = None  # the op whose output set the peak
        self.window_peak = self.entry = self.working_set = 0

    def _free(self, key: int) -> None:
        self.current -= self.live.pop(key, 0)

    def _track(self, t: torch.Tensor, func) -> None:
        if self.device is not None and t.device.type != self.device:
            return
        st = t.untyped_storage()
        key = st._cdata
        if key in self.live or key in self.resident_keys or key in self.excluded:
            return
        n = st.nbytes()
        self.live[key] = n
        self.current += n
        self.window_peak = max(self.window_peak, self.current)
        if self.current > self.peak:
            self.peak = self.current
            self.peak_op = str(func)
        weakref.finalize(st, self._free, key)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_leaves(out):
            if isinstance(t, torch.Tensor):
                self._track(t, func)
        return out

    def exclude(self, t: torch.Tensor) -> None:
        """Leave t's storage out of the count for as long as it lives (memory that is not the device's).
        Forgotten when it dies, so that a later storage at the same address is counted."""
        st = t.untyped_storage()
        key = st._cdata
        self._free(key)
        self.excluded.add(key)
        weakref.finalize(st, self.excluded.discard, key)

    def bytes_of(self, tensors) -> int:
        """Bytes of the live storages (created inside the mode) behind `tensors`, each counted once."""
        keys = {t.untyped_storage()._cdata for t in tensors if isinstance(t, torch.Tensor)}
        return sum(self.live.get(k, 0) for k in keys)

    def watch(self, modules) -> list:
        """Record, over all calls of `modules`, the largest rise of live bytes above the level at
        the call's entry (the call's working set) in `self.working_set`."""

        def enter(module, args):
            self.window_peak = self.entry = self.current

        def leave(module, args, output):
            self.working_set = max(self.working_set, self.window_peak - self.entry)

        return [h for m in modules for h in (m.register_forward_pre_hook(enter), m.register_forward_hook(leave))]


class FusedAttentionStandIn(TorchFunctionMode):
    """F.scaled_dot_product_attention -> an empty output plus a transient float32 logsumexp: the
    allocations of a fused (flash) kernel, instead of the math path's (heads, N, N) scores."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is F.scaled_dot_product_attention:
            q, _, v = args[:3]
            out = q.new_empty((*q.shape[:-1], v.shape[-1]))
            torch.empty(q.shape[:-1], dtype=torch.float32, device=q.device)  # the kernel's logsumexp, dropped at once
            return out
        return func(*args, **kwargs)


def measure(fn, resident=(), watch=(), on_mode=None) -> dict:
    """Run fn() without gradients under the count. Returns resident bytes (weights, inputs), the
    peak of everything else ("activations"), the op that set it, the bytes of what fn returned
    that is still alive ("outputs", counted in the peak), and the largest working set of one
    call of a module in `watch`."""
    gc.collect()  # earlier garbage gone, and no collection during the count: when tensors die is
    gc.disable()  # then decided by reference counts alone, the same on every run
    mode = LiveBytes(resident)
    if on_mode is not None:
        on_mode(mode)
    handles = mode.watch(watch)
    try:
        with torch.no_grad(), FusedAttentionStandIn(), mode:
            out = fn()
            outputs = mode.bytes_of(tree_leaves(out))
            del out
    finally:
        for h in handles:
            h.remove()
        gc.enable()
    return dict(
        resident=mode.resident,
        activations=mode.peak,
        total=mode.resident + mode.peak,
        peak_op=mode.peak_op,
        outputs=outputs,
        working_set=mode.working_set,
    )


def peak_memory(module: torch.nn.Module, images: torch.Tensor, watch=()) -> dict:
    """measure() of one forward module(images), with the module's parameters, buffers and the images resident."""
    return measure(lambda: module(images), [*module.parameters(), *module.buffers(), images], watch)


def count_variant(model, images, variant: str, options: dict | None = None, chunk: int = 32) -> dict:
    """measure() of one call of `variant` (benchmarks/_common.py: the model patched in place for it, then unpatched),
    with the model's parameters, buffers and the images resident. The buffers infer_vggt and stream_vggt keep in host
    memory are not device memory: they are made by this count's host_allocator, outside the count, and their bytes
    are returned as "host" (0 where a variant keeps none)."""
    import patch_vggt

    _common.apply_variant(model, variant, options, chunk)
    resident = [*model.parameters(), *model.buffers(), images]
    host = {"bytes": 0}
    live = {}

    def host_buffer(shape, dtype):
        with _disable_current_modes():
            if images.device.type == "meta":  # a meta model's host buffers are meta too
                t = torch.empty(shape, dtype=dtype, device="meta")
            else:
                t = torch.empty(shape, dtype=dtype, pin_memory=images.device.type == "cuda")
        host["bytes"] += t.numel() * t.element_size()
        live["mode"].exclude(t)
        return t

    def keep_mode(mode):
        live["mode"] = mode

    try:
        call = functools.partial(_common.run_variant, model, variant, images, chunk, host_allocator=host_buffer)
        result = measure(call, resident, on_mode=keep_mode)
    finally:
        patch_vggt.unpatch_vggt(model)
    result["host"] = host["bytes"]
    return result
