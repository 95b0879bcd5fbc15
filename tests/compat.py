"""What the installed torch can do, probed once, for tests that check more where torch allows it.

The suite runs on the newest torch and on torch 2.3.1 (the version upstream VGGT pins); a test that
depends on one of these says what it checks in each case.
"""

from __future__ import annotations

import contextlib

import torch
import torch.utils.checkpoint


def _checkpoint_runs_on_meta() -> bool:
    """torch 2.3.1's checkpoint looks up a device module named after the tensors' device, and
    there is no `torch.meta`: checkpointing (VGGT's training mode) cannot run on the meta device."""
    try:
        x = torch.empty(2, device="meta", requires_grad=True)
        torch.utils.checkpoint.checkpoint(lambda t: t * 2, x, use_reentrant=False)
        return True
    except AttributeError:
        return False


CHECKPOINT_ON_META = _checkpoint_runs_on_meta()


def _cpu_bf16_sdpa_runs() -> bool:
    """Newer torch's fused CPU attention kernel for bfloat16 packs its operands with AVX-512
    instructions whenever the processor has them, and refuses to when ATEN_CPU_CAPABILITY asks for
    less ("pack_vnni2 is only supported when avx512 is supported"): a torch limitation of that
    setting, not a property of the code under test."""
    q = torch.zeros(1, 1, 64, 16, dtype=torch.bfloat16)
    try:
        torch.nn.functional.scaled_dot_product_attention(q, q, q)
        return True
    except RuntimeError:
        return False


CPU_BF16_SDPA = _cpu_bf16_sdpa_runs()


def cpu_bf16_attention():
    """A context for bfloat16 work on the CPU: as it is where torch's fused kernel runs, else with
    the math kernel (the same attention, computed without the fused kernel)."""
    if CPU_BF16_SDPA:
        return contextlib.nullcontext()
    from torch.nn.attention import SDPBackend, sdpa_kernel

    return sdpa_kernel([SDPBackend.MATH])


def _dynamo_builds_dataclasses() -> bool:
    """torch 2.3.1's dynamo cannot build a (frozen) dataclass such as FrameLayout inside a compiled
    region: a model whose forward makes its layout from the images' shape breaks the graph there."""
    import dataclasses

    import torch._dynamo

    @dataclasses.dataclass(frozen=True)
    class Pair:
        a: int
        b: int

    def f(x):
        return x * Pair(x.shape[0], 2).b

    try:
        torch.compile(f, backend="eager", fullgraph=True)(torch.ones(2))
        return True
    except Exception:  # noqa: BLE001  (dynamo's Unsupported and friends)
        return False
    finally:
        torch._dynamo.reset()


DYNAMO_BUILDS_DATACLASSES = _dynamo_builds_dataclasses()


def _fakes_cuda() -> bool:
    """Whether this torch makes fake CUDA tensors without a GPU (torch 2.3.1 initialises CUDA instead)."""
    try:
        from torch._subclasses.fake_tensor import FakeTensorMode

        with FakeTensorMode():
            torch.empty(1, device="cuda")
        return True
    except Exception:  # noqa: BLE001
        return False


FAKE_CUDA = _fakes_cuda()
