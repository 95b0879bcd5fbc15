"""Patch an existing VGGT model so that its global blocks use descriptor attention.

    from patch_vggt import patch_vggt, unpatch_vggt
    model = patch_vggt(VGGT.from_pretrained("facebook/VGGT-1B"))   # ratio=4, keyframe every 200
    predictions = model(images)                                    # same outputs, keys, parameters
    model = unpatch_vggt(model)                                    # back to dense, bit for bit

Only the model you pass is changed: each `aggregator.global_blocks[i].attn` is replaced by a
`DescriptorAttention` that shares the original's submodules (the same Parameter objects), so
state-dict keys, order and tensors stay as they were. VGGT's code is not edited; forward hooks tell
the attention the frame layout (S from the images, h = H // patch_size, w = W // patch_size,
patch_start_idx from the aggregator) and the keyframes, chosen once per forward by k-means over the
per-frame mean of the encoder's patch tokens and shared by every global layer.

Per-forward state is bound to the global blocks' input tensors, so checkpoint recomputation in
the backward pass (training mode) sees exactly the layout and keyframes of its own forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from flash_descriptor_attn import DescriptorAttention, FrameLayout, num_keyframes, select_keyframes

__all__ = ["patch_vggt", "unpatch_vggt", "is_patched", "get_aggregator"]

_STATE = "_flash_descriptor_state"  # attribute on the aggregator (plain object: not in the state dict)
_CTX = "_flash_descriptor_ctx"  # attribute on each global block's input tensor


def get_aggregator(model: nn.Module) -> nn.Module:
    """The VGGT aggregator: `model.aggregator`, or `model` itself if it has `global_blocks`."""
    if not isinstance(model, nn.Module):
        raise TypeError(f"expected a VGGT model or its Aggregator (an nn.Module), got {type(model).__name__}")
    agg = getattr(model, "aggregator", None)
    if isinstance(agg, nn.Module):
        return agg
    if hasattr(model, "global_blocks"):
        return model
    raise ValueError(
        f"expected a VGGT model (with .aggregator) or an Aggregator (with .global_blocks), got {type(model).__name__} with neither"
    )


def is_patched(model: nn.Module) -> bool:
    """Whether `patch_vggt` has been applied to this model (and not undone)."""
    return getattr(get_aggregator(model), _STATE, None) is not None


def _patch_size(agg: nn.Module) -> int:
    p = getattr(agg, "patch_size", None)
    if p is None:
        p = getattr(getattr(agg, "patch_embed", None), "patch_size", None)
    if isinstance(p, (tuple, list)) and len(p) == 2 and p[0] == p[1]:
        p = p[0]
    if isinstance(p, bool) or not isinstance(p, int) or p < 1:
        raise ValueError(f"expected aggregator.patch_size (or patch_embed.patch_size) to be a positive int, got {p!r}")
    return p


@dataclass
class _Context:
    """What one aggregator forward tells its global attentions."""

    layout: FrameLayout
    keyframes: Tensor | None = None


class _PatchState:
    """Hooks and bookkeeping of one patched aggregator. Hooks are bound methods of this object, so
    a deep copy of the model copies a consistent state along with it."""

    def __init__(self, agg: nn.Module, originals: list[nn.Module], options: dict):
        self.aggregator = agg
        self.originals = originals  # the Attention modules to put back
        self.options = options
        self.patch_size = _patch_size(agg)
        self.current: _Context | None = None  # set during an aggregator forward
        self.active: _Context | None = None  # the context of the global block being run
        self.handles = []

    # -- hooks ------------------------------------------------------------------------------

    def install(self) -> None:
        agg = self.aggregator
        self.handles.append(agg.register_forward_pre_hook(self.on_aggregator, with_kwargs=True))
        self.handles.append(agg.register_forward_hook(self.on_aggregator_done, always_call=True))
        self.handles.append(agg.patch_embed.register_forward_hook(self.on_patch_embed))
        for block in agg.global_blocks:
            self.handles.append(block.register_forward_pre_hook(self.on_global_block, with_kwargs=True))
            self.handles.append(block.attn.register_forward_pre_hook(self.on_attention, with_kwargs=True))

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()
        self.handles.clear()

    def on_aggregator(self, agg, args, kwargs):
        images = args[0] if args else kwargs.get("images")
        if not isinstance(images, Tensor) or images.dim() != 5:
            got = tuple(images.shape) if isinstance(images, Tensor) else type(images).__name__
            raise ValueError(f"the aggregator expects images of shape (B, S, 3, H, W), got {got}")
        B, S, _, H, W = images.shape
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"image height and width must be multiples of patch_size={p}, got H={H}, W={W}")
        layout = FrameLayout(S, H // p, W // p, int(agg.patch_start_idx))
        self.current = _Context(layout)
        self.active = None

    def on_aggregator_done(self, agg, args, output):
        self.current = None
        self.active = None

    def on_patch_embed(self, module, args, output):
        ctx = self.current
        opts = self.options
        if ctx is None or opts["ratio"] == 1 or not opts["keyframes"]:
            return
        k = num_keyframes(ctx.layout.frames, opts["keyframe_every"])
        if k == 0:
            return
        tokens = output["x_norm_patchtokens"] if isinstance(output, dict) else output
        S = ctx.layout.frames
        if not isinstance(tokens, Tensor) or tokens.dim() != 3 or tokens.shape[0] % S:
            got = tuple(tokens.shape) if isinstance(tokens, Tensor) else type(tokens).__name__
            raise ValueError(f"expected patch_embed to give patch tokens (B*S, h*w, C) with S={S}, got {got}")
        frame_means = tokens.detach().reshape(tokens.shape[0] // S, S, -1, tokens.shape[-1]).mean(dim=2)  # (B, S, C)
        ctx.keyframes = select_keyframes(frame_means, k)  # (B, k), shared by all global layers

    def on_global_block(self, block, args, kwargs):
        tokens = args[0] if args else kwargs.get("x")
        ctx = getattr(tokens, _CTX, None)  # set: this is a checkpoint recomputation
        if ctx is None and self.current is not None and isinstance(tokens, Tensor):
            ctx = self.current
            setattr(tokens, _CTX, ctx)
        self.active = ctx

    def on_attention(self, attn, args, kwargs):
        ctx = self.active
        if ctx is not None:
            kwargs.setdefault("layout", ctx.layout)
            kwargs.setdefault("keyframes", ctx.keyframes)
        return args, kwargs


def _targets(agg: nn.Module) -> list[nn.Module]:
    blocks = getattr(agg, "global_blocks", None)
    if not isinstance(blocks, (nn.ModuleList, list, tuple)) or len(blocks) == 0:
        raise ValueError(f"expected aggregator.global_blocks to be a non-empty ModuleList of blocks with .attn, got {blocks!r}")
    for i, block in enumerate(blocks):
        if not isinstance(getattr(block, "attn", None), nn.Module):
            raise ValueError(f"expected aggregator.global_blocks[{i}] to have an .attn module, got {type(block).__name__} without one")
    return list(blocks)


def patch_vggt(model: nn.Module, *, ratio: int = 4, keyframe_every: int = 200, **options) -> nn.Module:
    """Use descriptor attention in every global block of `model` (a VGGT or its Aggregator).

    ratio: descriptor compression r (each frame's h x w grid -> max(1, h//r) x max(1, w//r)).
    keyframe_every: one k-means keyframe per this many frames (k = min(S // keyframe_every, S - 1)).
    options: special_tokens, first_frame, keyframes (bools, default True) -- see DescriptorAttention.

    Returns `model`, changed in place. Patching a patched model reconfigures it. Everything is
    validated before anything changes.
    """
    agg = get_aggregator(model)
    opts = DescriptorAttention.check_options(ratio=ratio, keyframe_every=keyframe_every, **options)
    blocks = _targets(agg)
    state = getattr(agg, _STATE, None)
    if state is not None:  # already patched: reconfigure, never stack
        for block in blocks:
            if not isinstance(block.attn, DescriptorAttention):
                raise ValueError("the model is marked as patched but a global block's attention is not a DescriptorAttention")
        for block in blocks:
            block.attn.configure(**opts)
        state.options = opts
        return model

    if not isinstance(getattr(agg, "patch_embed", None), nn.Module):
        raise ValueError("expected the aggregator to have a patch_embed module (the encoder)")
    if isinstance(getattr(agg, "patch_start_idx", None), bool) or not isinstance(getattr(agg, "patch_start_idx", None), int):
        raise ValueError(f"expected aggregator.patch_start_idx to be an int, got {getattr(agg, 'patch_start_idx', None)!r}")
    _patch_size(agg)
    for i, block in enumerate(blocks):
        if isinstance(block.attn, DescriptorAttention):
            raise ValueError(f"global_blocks[{i}].attn is already a DescriptorAttention but the model has no patch state")
    wrappers = [DescriptorAttention.from_attention(block.attn, **opts) for block in blocks]  # validates all first

    state = _PatchState(agg, [block.attn for block in blocks], opts)
    for block, wrapper in zip(blocks, wrappers):
        block.attn = wrapper
    setattr(agg, _STATE, state)
    state.install()
    return model


def unpatch_vggt(model: nn.Module) -> nn.Module:
    """Put the original Attention modules back and remove every hook. A no-op on an unpatched model."""
    agg = get_aggregator(model)
    state = getattr(agg, _STATE, None)
    if state is None:
        return model
    state.remove()
    for block, original in zip(agg.global_blocks, state.originals):
        block.attn = original
    delattr(agg, _STATE)
    return model
