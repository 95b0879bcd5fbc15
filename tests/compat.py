"""What the installed torch can do, probed once, for tests that check more where torch allows it.

The suite runs on the newest torch and on torch 2.3.1 (the version upstream VGGT pins); a test that
depends on one of these says what it checks in each case.
"""
from __future__ import annotations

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
