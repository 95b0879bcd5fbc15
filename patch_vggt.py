"""Patch an existing VGGT model so that its global blocks use descriptor attention.

    from patch_vggt import patch_vggt, unpatch_vggt
    model = patch_vggt(VGGT.from_pretrained("facebook/VGGT-1B"))   # ratio=4, keyframe every 200
    predictions = model(images)                                    # same outputs, keys, parameters
    model = unpatch_vggt(model)                                    # back to dense, bit for bit
    out = stream_vggt(model, images, chunk_size=10, retain_every=5)  # chunk-recursive streaming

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

from flash_descriptor_attn import DescriptorAttention, DescriptorCache, FrameLayout, _check_int, num_keyframes, select_keyframes

__all__ = ["patch_vggt", "unpatch_vggt", "stream_vggt", "StreamOutput", "is_patched", "get_aggregator"]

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
        self.caches: list[DescriptorCache] | None = None  # per global layer, while streaming
        self.layer = 0  # index of the global block being run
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
        if ctx is None or opts["ratio"] == 1 or not opts["keyframes"] or opts["chunk_size"] is not None or self.caches is not None:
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
        if self.caches is not None:
            self.layer = next(i for i, b in enumerate(self.aggregator.global_blocks) if b is block)

    def on_attention(self, attn, args, kwargs):
        ctx = self.active
        if ctx is not None:
            kwargs.setdefault("layout", ctx.layout)
            kwargs.setdefault("keyframes", ctx.keyframes)
            if self.caches is not None:
                kwargs.setdefault("cache", self.caches[self.layer])
        return args, kwargs

    def other_frames_slot(self, block, args, kwargs):
        """First block of a later chunk: its first frame gets the "other frames" camera/register
        slot, as it would in one forward over the whole sequence (the aggregator gave it slot 0)."""
        tokens = args[0] if args else kwargs["x"]
        agg, layout = self.aggregator, self.current.layout
        special = torch.cat([agg.camera_token[0, 1], agg.register_token[0, 1]], dim=0)  # (psi, C)
        tokens = tokens.clone()  # (B*S, P, C) or (B, S*P, C)
        view = tokens.view(-1, layout.frames, layout.tokens_per_frame, tokens.shape[-1])  # (B, S, P, C)
        view[:, 0, : layout.patch_start_idx] = special.to(tokens.dtype)
        return ((tokens, *args[1:]), kwargs) if args else (args, {**kwargs, "x": tokens})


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
    options: special_tokens, first_frame, keyframes (bools, default True) -- see DescriptorAttention;
        chunk_size=c, retain_every=p (default None, 5): the streaming-equivalent training mode, in
        which every query frame sees exactly the keys/values that `stream_vggt` with the same c
        and p gives it (no keyframes). chunk_size=1, retain_every=1 is the paper's causal stage.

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


# -- chunk-recursive streaming ---------------------------------------------------------------------


class StreamOutput(dict):
    """VGGT-style predictions, plus `cache_bytes`: the descriptor memory's size (all global layers)
    after the chunk (per-chunk outputs) or after the last chunk (the whole stream)."""

    cache_bytes: int = 0


def _as_chunks(images, chunk_size: int):
    """Frames from a tensor or an iterable of chunks, regrouped into chunks of `chunk_size`."""
    if isinstance(images, Tensor):
        if images.dim() == 4:
            images = images[None]
        if images.dim() != 5:
            raise ValueError(f"images must be (S, 3, H, W), (B, S, 3, H, W) or an iterable of chunks, got shape {tuple(images.shape)}")
        yield from images.split(chunk_size, dim=1)
        return
    if not hasattr(images, "__iter__"):
        raise TypeError(f"images must be a tensor or an iterable of (B, s, 3, H, W) chunks, got {type(images).__name__}")
    pending, count, first = [], 0, None
    for chunk in images:
        if not isinstance(chunk, Tensor) or chunk.dim() not in (4, 5):
            got = tuple(chunk.shape) if isinstance(chunk, Tensor) else type(chunk).__name__
            raise ValueError(f"each chunk must be a (B, s, 3, H, W) tensor, got {got}")
        chunk = chunk[None] if chunk.dim() == 4 else chunk
        if first is None:
            first = (chunk.shape[0], *chunk.shape[2:])
        elif (chunk.shape[0], *chunk.shape[2:]) != first:
            raise ValueError(f"every chunk must have the first chunk's (B, 3, H, W) = {first}, got {(chunk.shape[0], *chunk.shape[2:])}")
        pending.append(chunk)
        count += chunk.shape[1]
        while count >= chunk_size:
            frames = torch.cat(pending, dim=1)
            yield frames[:, :chunk_size]
            pending, count = [frames[:, chunk_size:]], count - chunk_size
    if count:
        yield torch.cat(pending, dim=1)


def stream_vggt(
    model: nn.Module,
    images,
    *,
    chunk_size: int = 10,
    retain_every: int = 5,
    ratio: int = 4,
    output_device: torch.device | str | None = None,
    on_chunk=None,
    query_points: Tensor | None = None,
    store: str = "tokens",
    keep_outputs: bool = True,
    **options,
) -> StreamOutput:
    """Chunk-recursive inference (FlashVGGT sec. 3.3): frames in chunks, each chunk's global
    attention reading a per-layer memory of earlier chunks' descriptors.

    model: a VGGT (patched or not; if not, it is patched for the call and restored after, even on
        error; if so, its options are restored after). images: (S, 3, H, W), (B, S, 3, H, W), or an
        iterable of chunks (B, s, 3, H, W) of any sizes, regrouped into chunks of `chunk_size`.
    Per chunk and global layer, keys/values = [memory, the chunk's special tokens + descriptors].
    The memory starts with frame 0's full-resolution patches and gains the units of each chunk's
    frames 0, p, 2p, ... (p = retain_every). No keyframes. Later chunks' frames get the
    "other frames" camera/register slot, exactly as in one full forward.
    The depth and point heads run per chunk; their outputs go to `output_device` (default: the
    images' device) and to `on_chunk(index, predictions)` as soon as they exist. The camera head
    runs once at the end over all frames' camera tokens.
    store: "tokens" (default) keeps pre-projection tokens (half the bytes; keys/values re-projected
        every chunk), "kv" keeps projected, normed, rotated keys/values (no recompute).
    keep_outputs: False hands the per-frame outputs to `on_chunk` only (nothing accumulates: for
        unbounded online streams); the result then holds pose_enc alone.
    options: special_tokens, first_frame (see DescriptorAttention).
    Returns a StreamOutput with pose_enc, depth, depth_conf, world_points, world_points_conf over
    all S frames (those whose heads the model has) and cache_bytes.
    """
    _check_int("chunk_size", chunk_size, 1)
    _check_int("retain_every", retain_every, 1)
    if query_points is not None:
        raise ValueError("stream_vggt does not support the tracking head: query_points must be None")
    if store not in DescriptorCache.STORES:
        raise ValueError(f"store must be one of {DescriptorCache.STORES}, got {store!r}")
    if "keyframes" in options or "chunk_size" in options:
        raise TypeError("stream_vggt uses no keyframes and takes chunk_size itself; got " + ", ".join(sorted(options)))
    agg = get_aggregator(model)
    if agg is model:
        raise ValueError("stream_vggt needs the whole VGGT model (its heads), got its Aggregator")
    opts = DescriptorAttention.check_options(ratio=ratio, keyframes=False, **options)
    blocks = _targets(agg)
    first_kind = agg.aa_order[0] if getattr(agg, "aa_order", None) else "frame"
    first_block = (agg.frame_blocks if first_kind == "frame" else agg.global_blocks)[0]
    camera, register = getattr(agg, "camera_token", None), getattr(agg, "register_token", None)
    if not (isinstance(camera, Tensor) and isinstance(register, Tensor) and camera.shape[1] == 2 == register.shape[1]
            and camera.shape[2] + register.shape[2] == agg.patch_start_idx):
        raise ValueError("expected aggregator.camera_token (1, 2, 1, C) and register_token (1, 2, R, C) with 1 + R = patch_start_idx")

    saved = getattr(agg, _STATE, None)
    saved = None if saved is None else dict(saved.options)
    patch_vggt(model, **opts)
    state = getattr(agg, _STATE)
    handle = None
    try:
        state.caches = [DescriptorCache(retain_every, store) for _ in blocks]
        cams, outputs, done = [], {}, 0  # done: frames streamed so far
        total = images.shape[-4] if isinstance(images, Tensor) and images.dim() in (4, 5) else None  # S
        with torch.no_grad():
            for index, chunk in enumerate(_as_chunks(images, chunk_size)):
                device = output_device if output_device is not None else chunk.device
                if index == 1:
                    handle = first_block.register_forward_pre_hook(state.other_frames_slot, with_kwargs=True)
                tokens, psi = agg(chunk)
                cams.append(tokens[-1][:, :, :1].clone())  # (B, s, 1, 2C): what the camera head reads; a copy, not a view of the layer
                predictions = StreamOutput()
                for name, keys in (("depth_head", ("depth", "depth_conf")), ("point_head", ("world_points", "world_points_conf"))):
                    head = getattr(model, name, None)
                    if head is not None:
                        with torch.autocast(chunk.device.type, enabled=False):  # as VGGT.forward runs its heads
                            pred, conf = head(tokens, chunk, psi)
                        predictions[keys[0]], predictions[keys[1]] = pred.to(device), conf.to(device)
                del tokens
                predictions.cache_bytes = sum(c.nbytes for c in state.caches)
                for key, value in (predictions.items() if keep_outputs else ()):
                    if total is None:  # frames of unknown number: concatenate at the end
                        outputs.setdefault(key, []).append(value)
                        continue
                    if key not in outputs:  # known number: write in place, no second copy
                        outputs[key] = value.new_empty((value.shape[0], total, *value.shape[2:]))
                    outputs[key][:, done:done + value.shape[1]] = value
                done += chunk.shape[1]
                if on_chunk is not None:
                    on_chunk(index, predictions)
            if done == 0:
                raise ValueError("images held no frames")
            result = StreamOutput()
            if getattr(model, "camera_head", None) is not None:
                cam_tokens = torch.cat(cams, dim=1)  # (B, S, 1, 2C)
                with torch.autocast(cam_tokens.device.type, enabled=False):
                    pose = model.camera_head([None] * (len(blocks) - 1) + [cam_tokens])
                result["pose_enc"] = (pose[-1] if isinstance(pose, (list, tuple)) else pose).to(device)
            for key, values in outputs.items():
                result[key] = values if total is not None else torch.cat(values, dim=1)
            result.cache_bytes = sum(c.nbytes for c in state.caches)
        return result
    finally:
        if handle is not None:
            handle.remove()
        state.caches = None
        state.current = state.active = None
        if saved is None:
            unpatch_vggt(model)
        else:
            patch_vggt(model, **saved)
