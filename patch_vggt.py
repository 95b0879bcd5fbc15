"""Patch an existing VGGT model so that its global blocks use descriptor attention.

    from patch_vggt import patch_vggt, unpatch_vggt, stream_vggt, infer_vggt, export_vggt, load_checkpoint
    model = patch_vggt(VGGT.from_pretrained("facebook/VGGT-1B"))   # the paper: r=4, bilinear, every layer
    model = patch_vggt(model, preset="release")                    # the official flashvggt.pt semantics
    predictions = model(images)                                    # same outputs, keys, parameters
    model = unpatch_vggt(model)                                    # back to dense, bit for bit
    out = stream_vggt(model, images, chunk_size=10, retain_every=5)  # chunk-recursive streaming
    out = infer_vggt(model, images, frames_per_chunk=32)           # one forward in bounded memory
    program = export_vggt(model, images, max_frames=64)            # torch.export, any frame count (then ONNX)

The patch runs the aggregator's loop itself, so the frame layout (S, h = H // patch_size, w = W // patch_size,
patch_start_idx) and the call's keyframes (k-means over the per-frame mean of the encoder's patch tokens, once a
forward) reach every global block as arguments: x + ls1(attn(norm1(x), pos, layout=..., keyframes=...)) +
ls2(mlp(norm2(x))), in training through checkpoint(partial(block, layout=..., ...), x, pos); no state of a call is
stored. Only the model passed is changed, in place: aggregator, global blocks and attentions keep identity, submodules,
parameters, hooks, state-dict keys and take a class derived from their own (`unpatch_vggt` restores it). `stream_vggt`
and `infer_vggt` run the same loop on private copies of the global blocks (sharing parameters, submodules and hooks).

The file in its order. The core, complete without the rest: presets, finding the model, the loop (`_aggregate`), the
modules the patch adopts (`DescriptorBlock`), patch / unpatch, sequence parallelism, `load_checkpoint`. Then, each
reached only through its public function and built on the core: the heads as VGGT.forward runs them (shared by the
three below), one exported graph (`export_vggt`), chunk-recursive streaming (`stream_vggt`), bounded-memory inference
(`infer_vggt`), and the copies between host and device the last two use.

"""

from __future__ import annotations

import collections
import contextlib
import functools
import inspect
import itertools
import math
import os
import warnings
from collections.abc import Mapping
from dataclasses import replace
from typing import NamedTuple

import torch
import torch.distributed as dist
from torch import Tensor, nn

try:  # inside a package: the sibling module; at a project's top level: the top-level module
    from .flash_descriptor_attn import (
        DescriptorAttention,
        DescriptorCache,
        DescriptorOptions,
        FrameLayout,
        KeyValues,
        RopeMap,
        SequenceShard,
        _adopt,
        _adopted_from,
        _check_int,
        _restore,
        _shape,
        choose_keyframes,
        gather_frames,
        keyframe_slots,
        num_keyframes,
    )
except ImportError:
    from flash_descriptor_attn import (
        DescriptorAttention,
        DescriptorCache,
        DescriptorOptions,
        FrameLayout,
        KeyValues,  # type: ignore
        RopeMap,
        SequenceShard,
        _adopt,
        _adopted_from,
        _check_int,
        _restore,
        _shape,
        choose_keyframes,
        gather_frames,
        keyframe_slots,
        num_keyframes,
    )

__all__ = [
    "PRESETS",
    "patch_vggt",
    "unpatch_vggt",
    "stream_vggt",
    "infer_vggt",
    "INTERMEDIATES",
    "export_vggt",
    "OUTPUTS",
    "load_checkpoint",
    "resolve_options",
    "StreamOutput",
    "is_patched",
    "get_aggregator",
    "DescriptorAggregator",
    "DescriptorBlock",
]


# == the core ===============================================================================================
# -- presets ---------------------------------------------------------------------------------------
_RELEASE_LAYERS = tuple(range(9, 20))  # global blocks 9..19 (0-based) of VGGT's 24
_MODEL_DEFAULTS = dict(
    layers=None, other_layers="dense", frames_per_chunk=None
)  # options of the model, not of one layer
STREAM_CHUNK_SIZE = 10  # stream_vggt's chunks when neither the call nor the preset says (the release's demo)
POSE_WINDOW = 64  # once a memory budget has bound: the recent frames a chunk's online camera head sees besides frame 0
_STREAM_STATE = ("flash-descriptor-attn/stream", 2)  # a stream state's format and version


def _preset(options: DescriptorOptions, **model) -> dict:
    return {
        **{k: v for k, v in options.as_dict().items() if k not in ("mode", "keyframe_selector")},
        **_MODEL_DEFAULTS,
        **model,
    }


_PAPER = DescriptorOptions()  # the paper's options are the defaults
_RELEASE = replace(_PAPER, ratio=3, resize="nearest", min_keyframes=2)

PRESETS = {
    "paper": _preset(_PAPER),  # the paper (and the first official commit): every global layer, bilinear, r = 4
    # flashvggt.pt: r = 3, nearest, blocks 9..19, the other 13 frame-local, no keyframes below 400 frames
    # (S // 200 clusters)
    "release": _preset(_RELEASE, layers=_RELEASE_LAYERS, other_layers="frame"),
    # flashvggt_stream.pt: the same, with a memory in blocks 9..19 that keeps every frame; chunks of 10 (its demo);
    # no keyframes
    "release-stream": _preset(
        replace(_RELEASE, keyframes=False, chunk_size=STREAM_CHUNK_SIZE, retain_every=1),
        layers=_RELEASE_LAYERS,
        other_layers="frame",
    ),
}
_PRESET_DEPTH = {"release": 24, "release-stream": 24}  # the depth a preset's `layers` are for

_MODEL_OPTIONS = tuple(o for o in DescriptorAttention.OPTIONS if o != "mode") + (
    "layers",
    "other_layers",
    "frames_per_chunk",
)
_OTHER_LAYERS = ("dense", "frame")


def _check_layers(layers, depth: int):
    if layers is None:
        return None
    if isinstance(layers, (str, bytes)) or not hasattr(layers, "__iter__"):
        raise TypeError(f"layers must be None or an iterable of global-block indices, got {layers!r}")
    out = list(layers)
    for i in out:
        if isinstance(i, bool) or not isinstance(i, int):
            raise TypeError(f"layers must hold ints (global-block indices), got {i!r}")
        if not 0 <= i < depth:
            raise ValueError(f"layers must lie in [0, {depth}) for a model with {depth} global blocks, got {i}")
    if len(set(out)) != len(out):
        raise ValueError(f"layers must be distinct, got {sorted(out)}")
    return tuple(sorted(out))


def resolve_options(preset: str | None, options: dict, depth: int) -> tuple[dict, list[str]]:
    """A preset's options overridden by explicit ones, checked for `depth` global blocks: (options, each global block's
    mode)."""
    name = "paper" if preset is None else preset
    if not isinstance(name, str) or name not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    if unknown := sorted(set(options) - set(_MODEL_OPTIONS)):
        raise TypeError(f"unknown option(s) {unknown}; expected a subset of {list(_MODEL_OPTIONS)}")
    defaults = {k: v for k, v in DescriptorAttention.DEFAULTS.items() if k != "mode"}
    opts = {**defaults, **_MODEL_DEFAULTS, **PRESETS[name], **options}
    if "layers" not in options and name in _PRESET_DEPTH and depth != _PRESET_DEPTH[name]:
        raise ValueError(
            f"preset {name!r} selects global blocks {list(PRESETS[name]['layers'])} of a {_PRESET_DEPTH[name]}"
            f"-layer VGGT, but this model has {depth} global blocks; pass layers=... to choose its descriptor layers"
        )
    opts["layers"] = _check_layers(opts["layers"], depth)
    if opts["frames_per_chunk"] is not None:
        _check_int("frames_per_chunk", opts["frames_per_chunk"], 1)
    if opts["other_layers"] not in _OTHER_LAYERS:
        raise ValueError(f"other_layers must be one of {_OTHER_LAYERS}, got {opts['other_layers']!r}")
    opts.update(DescriptorAttention.check_options(**_module_options(opts)))
    opts.pop("mode")
    return opts, [
        "descriptor" if opts["layers"] is None or i in opts["layers"] else opts["other_layers"] for i in range(depth)
    ]


def _module_options(opts: dict) -> dict:
    return {k: v for k, v in opts.items() if k in DescriptorAttention.OPTIONS}


# -- finding the model -------------------------------------------------------------------------------
_WRAPPED = ("_checkpoint_wrapped_module", "_fsdp_wrapped_module", "module")  # where wrappers keep the module they wrap
_MODEL_WRAPPED = _WRAPPED + ("base_model", "model")  # also PEFT's PeftModel -> LoraModel -> the model
_STATE = (
    "_flash_descriptor_state"  # attribute of a patched aggregator (and camera head): its _Patch (not in the state dict)
)


def _inside(module: nn.Module, *names: str, through: tuple = _WRAPPED) -> nn.Module:
    """The module in wrappers (Checkpoint/OffloadWrapper, FSDP1, (D)DP, any `.module`) with one of `names` in its
    `_modules`."""
    while not any(n in module._modules for n in names) and (name := _wrapped(module, through)) is not None:
        module = module._modules[name]
    return module


def _wrapped(module: nn.Module, through: tuple = _WRAPPED) -> str | None:
    """The name under which a wrapper holds the module it wraps, or None."""
    return next((w for w in through if isinstance(module._modules.get(w), nn.Module)), None)


def _unwrap(model: nn.Module, compiled: str = "reject") -> nn.Module:
    """The VGGT (or Aggregator) inside its wrappers; a torch.compile'd module: refused (compiled="reject") or its
    `._orig_mod`."""
    if not isinstance(model, nn.Module):
        raise TypeError(f"expected a VGGT model or its Aggregator (an nn.Module), got {type(model).__name__}")
    inner = model
    while isinstance(getattr(inner, "_orig_mod", None), nn.Module):
        if compiled == "reject":
            raise TypeError(
                f"got a torch.compile'd module ({type(model).__name__}); patch the model before compiling it: "
                "patch_vggt(model); model = torch.compile(model)  (its uncompiled model is ._orig_mod; to re-patch, "
                "patch ._orig_mod and compile again)"
            )
        inner = inner._orig_mod
    return _inside(inner, "aggregator", "global_blocks", through=_MODEL_WRAPPED)


def get_aggregator(model: nn.Module) -> nn.Module:
    """`model.aggregator`, or `model` if it has `global_blocks`, through wrappers (DDP, checkpoint wrappers) and
    torch.compile."""
    inner = _unwrap(model, "look through")
    if isinstance(agg := inner._modules.get("aggregator"), nn.Module):
        return _inside(agg, "global_blocks")
    if "global_blocks" in inner._modules:
        return inner
    raise ValueError(
        "expected a VGGT model (with .aggregator) or an Aggregator (with .global_blocks), "
        f"got {type(model).__name__} with neither"
    )


def is_patched(model: nn.Module) -> bool:
    """Whether `patch_vggt` has been applied to this model (and not undone)."""
    return get_aggregator(model).__dict__.get(_STATE) is not None


def _patch_size(agg: nn.Module) -> int:
    p = getattr(agg, "patch_size", None)
    p = getattr(getattr(agg, "patch_embed", None), "patch_size", None) if p is None else p
    if isinstance(p, (tuple, list)) and len(p) == 2 and p[0] == p[1]:
        p = p[0]
    if isinstance(p, bool) or not isinstance(p, int) or p < 1:
        raise ValueError(f"expected aggregator.patch_size (or patch_embed.patch_size) to be a positive int, got {p!r}")
    return p


def _block(block: nn.Module) -> nn.Module:
    """The block itself inside any wrappers (apply_activation_checkpointing's CheckpointWrapper, ...)."""
    return _inside(block, "attn") if isinstance(block, nn.Module) else block


def _targets(agg: nn.Module) -> list[nn.Module]:
    """The global blocks (inside their wrappers): the modules whose .attn is patched and whose hooks run."""
    if not isinstance(blocks := getattr(agg, "global_blocks", None), (nn.ModuleList, list, tuple)) or len(blocks) == 0:
        raise ValueError(
            f"expected aggregator.global_blocks to be a non-empty ModuleList of blocks with .attn, got {blocks!r}"
        )
    inner = [_block(b) for b in blocks]
    for i, block in enumerate(inner):
        if not isinstance(block._modules.get("attn"), nn.Module):
            raise ValueError(
                f"expected aggregator.global_blocks[{i}] to have an .attn module, got {type(block).__name__} without "
                "one"
            )
    return inner


# -- the loop: the aggregator's forward, the layout handed to each global block as an argument ---------------
_BLOCK_PARTS = ("norm1", "attn", "ls1", "norm2", "mlp", "ls2")
_AGGREGATOR_METHODS = (
    "forward",
    "_process_frame_attention",
    "_process_global_attention",
)  # what the loop runs instead  # VGGT's Block: x + ls1(attn(norm1(x))) + ls2(mlp(norm2(x)))


def _check_structure(agg: nn.Module) -> None:
    """What the loop reads of the aggregator (upstream VGGT's names): a ValueError naming what is missing, before any
    change."""
    if not isinstance(getattr(agg, "patch_embed", None), nn.Module):
        raise ValueError("expected the aggregator to have a patch_embed module (the encoder)")
    if isinstance(psi := getattr(agg, "patch_start_idx", None), bool) or not isinstance(psi, int):
        raise ValueError(f"expected aggregator.patch_start_idx to be an int, got {psi!r}")
    _patch_size(agg)
    for name in ("_resnet_mean", "_resnet_std"):
        if not isinstance(getattr(agg, name, None), Tensor):
            raise ValueError(f"expected the aggregator's normalisation buffer {name} (1, 1, 3, 1, 1)")
    camera, register = getattr(agg, "camera_token", None), getattr(agg, "register_token", None)
    if not (
        isinstance(camera, Tensor)
        and isinstance(register, Tensor)
        and camera.dim() == 4 == register.dim()
        and camera.shape[1] == 2 == register.shape[1]
        and camera.shape[2] + register.shape[2] == agg.patch_start_idx
    ):
        raise ValueError(
            "expected aggregator.camera_token (1, 2, 1, C) and register_token (1, 2, R, C) with 1 + R = patch_start_idx"
        )
    frame, glob = getattr(agg, "frame_blocks", None), getattr(agg, "global_blocks", None)
    if not (isinstance(frame, nn.ModuleList) and isinstance(glob, nn.ModuleList) and len(frame) == len(glob) > 0):
        raise ValueError("expected aggregator.frame_blocks and aggregator.global_blocks: ModuleLists of equal depth")
    order, size = list(getattr(agg, "aa_order", ["frame", "global"])), getattr(agg, "aa_block_size", 1)
    if (
        sorted(order) != ["frame", "global"]
        or isinstance(size, bool)
        or not isinstance(size, int)
        or size < 1
        or len(glob) % size
    ):
        raise ValueError(
            f"expected aa_order of 'frame' and 'global' and an aa_block_size dividing the depth, got {order}, {size!r}"
        )
    if getattr(agg, "rope", None) is not None and not callable(getattr(agg, "position_getter", None)):
        raise ValueError("expected aggregator.position_getter beside its rope")
    _check_forward_not_overridden("the aggregator", agg, _AGGREGATOR_METHODS)
    for i, block in enumerate(_targets(agg)):
        _check_forward_not_overridden(f"global_blocks[{i}]", block)
        _check_forward_not_overridden(f"global_blocks[{i}].attn", block.attn)
    for i, block in enumerate(_targets(agg)):
        if missing := [n for n in _BLOCK_PARTS if not isinstance(block._modules.get(n), nn.Module)]:
            raise ValueError(
                f"expected VGGT's Block (x + ls1(attn(norm1(x))) + ls2(mlp(norm2(x)))): global_blocks[{i}] has no "
                f"{missing}"
            )
        if getattr(block, "sample_drop_ratio", 0.0):
            raise ValueError(
                f"global_blocks[{i}] uses stochastic depth (sample_drop_ratio={block.sample_drop_ratio}), "
                "which a global block taking its layout does not run: build the model with drop_path=0"
            )


def _check_forward_not_overridden(name: str, module: nn.Module, methods: tuple = ("forward",)) -> None:
    """The loop runs upstream's computation in place of the module's forward (for the aggregator, of the helpers its
    forward calls; for an attention, descriptor attention's): one set on the instance, or a subclass's that overrides
    its base class's, would be skipped silently, so it is refused (a ValueError naming both)."""
    cls = _adopted_from(module) or type(module)
    ours = (
        nn.Module,
        DescriptorAggregator,
        DescriptorBlock,
        DescriptorAttention,
    )  # (FSDP2 derives from patched classes)
    for method in methods:
        if method in module.__dict__:
            raise ValueError(
                f"{name} has a {method} of its own set on the instance (e.g. accelerate's hooks): the patch, "
                "stream_vggt and infer_vggt run the class's computation; add such hooks after patching, as "
                "forward hooks, or remove them"
            )
        owners = [c for c in cls.__mro__ if method in c.__dict__ and c not in ours]
        if len(owners) > 1 and owners[0].__dict__[method] is not owners[-1].__dict__[method]:
            raise ValueError(
                f"{name} is a {cls.__name__}, whose {method} overrides {owners[1].__name__}.{method}: the patch "
                f"(and stream_vggt, infer_vggt) run {owners[1].__name__}'s computation in its place and would "
                f"skip yours; put what your {method} adds in forward hooks or in a module it calls"
            )


class _Call(NamedTuple):
    """What one forward of the loop hands its global blocks besides tokens and positions, made for this call only."""

    blocks: list  # the global blocks to call: the model's, or a stream's or infer_vggt's private copies
    keyframes: tuple | None = None  # (keyframe_every, min_keyframes, selector) to choose them, or None
    frames_per_chunk: int | None = None
    caches: list | None = None  # a stream's per-layer memories
    first: bool = True  # the call's frame 0 is the sequence's (slot 0 of the camera/register tokens)
    group: object = None
    rope_map: RopeMap | None = None  # every rope of the call through this map (an exported graph's), made beforehand
    frame_blocks: list | None = None  # with rope_map: the frame blocks calling it (_with_rope), in place of the model's
    kmeans_dtype: torch.dtype | None = None  # the keyframe k-means' arithmetic (None: float64)
    max_frames: int | None = None  # one graph for any frame count up to this (FrameLayout.max_frames)


def _check_images(images, patch_size: int, name: str = "images", batched: bool = True, frames: int = 1) -> None:
    """The one check of images at every entry point, before any work: a (B, S, 3, H, W) tensor ((S, 3, H, W) too unless
    `batched`), RGB, floating point (in [0, 1], as VGGT normalises them), B >= 1, S >= `frames`, H and W multiples of
    the patch size."""
    want = "(B, S, 3, H, W)" if batched else "(S, 3, H, W) or (B, S, 3, H, W)"
    if not isinstance(images, Tensor):
        raise TypeError(f"{name} must be a {want} tensor, got {type(images).__name__}")
    if images.dim() != 5 and (batched or images.dim() != 4):
        raise ValueError(f"{name} must be a {want} tensor, got shape {tuple(images.shape)}")
    B, S, channels, H, W = images.shape if images.dim() == 5 else (1, *images.shape)
    if channels != 3:
        raise ValueError(
            f"{name} must be RGB: 3 channels in {want}, got {channels} (shape {tuple(images.shape)}); repeat "
            "a grey frame's channel 3 times, drop an alpha channel"
        )
    if not images.is_floating_point():
        raise ValueError(
            f"{name} must be floating point RGB in [0, 1], got {images.dtype} (8-bit frames: images.float() / 255)"
        )
    if B == 0 or S < frames:
        raise ValueError(
            f"{name} must hold at least one sequence{' and one frame' if frames else ''}, got shape "
            f"{tuple(images.shape)}"
        )
    if H % patch_size or W % patch_size:
        raise ValueError(f"image height and width must be multiples of patch_size={patch_size}, got H={H}, W={W}")


def _layout(agg: nn.Module, images, group, max_frames=None) -> tuple[FrameLayout, SequenceShard | None]:
    if group is not None and _exporting():
        raise ValueError(_NO_EXPORT["sequence parallelism"])
    shard = _exchange(group, images) if group is not None else None  # first: a bad slice raises on every rank
    p = _patch_size(agg)
    _check_images(images, p)
    B, S, _, H, W = images.shape
    return FrameLayout(S, H // p, W // p, int(agg.patch_start_idx), max_frames), shard


def _embed(agg: nn.Module, images: Tensor, first: bool) -> tuple[Tensor, Tensor]:
    """The tokens entering the first block, (B, S, P, C): [camera, registers, patches] per frame, the sequence's
    frame 0 (when `first`) in slot 0, every other frame in slot 1; and the encoder's patch tokens (B, S, h*w, C)."""
    B, S = images.shape[:2]
    x = (images - agg._resnet_mean) / agg._resnet_std
    out = agg.patch_embed(x.reshape(B * S, *x.shape[2:]))
    patches = out["x_norm_patchtokens"] if isinstance(out, dict) else out  # (B*S, h*w, C)
    patches = patches.reshape(B, S, -1, patches.shape[-1])

    def slots(token: Tensor) -> Tensor:  # (1, 2, X, C) -> (B, S, X, C)
        others = token[:, 1:2].expand(B, S, *token.shape[2:])
        return torch.cat([token[:, 0:1].expand(B, 1, *token.shape[2:]), others[:, 1:]], dim=1) if first else others

    return torch.cat([slots(agg.camera_token), slots(agg.register_token), patches], dim=2), patches


def _positions(agg: nn.Module, n: int, layout: FrameLayout, device) -> tuple[Tensor | None, bool]:
    """(n, P, 2) integer positions: (0, 0) for the special tokens, (row + 1, col + 1) for patches; None without rope.
    And whether every frame's are frame 0's by construction (the getter's grid expanded over frames: stride 0)."""
    if getattr(agg, "rope", None) is None:
        return None, True
    grid = agg.position_getter(n, layout.height, layout.width, device=device)  # (n, h*w, 2)
    tiled = n == 1 or grid.stride(0) == 0
    if layout.patch_start_idx:
        grid = torch.cat([grid.new_zeros(n, layout.patch_start_idx, 2), grid + 1], dim=1)
    return grid, tiled


def _alike_per_frame(positions: Tensor, tiled: bool) -> bool:
    """Whether every frame's positions (n, P, 2) are frame 0's, as the chunked modes' rope map and streams assume: known
    (`tiled`), or compared: free on the host, on a GPU one read once a forward (only for a getter that materialises its
    grid, as upstream's does; upstream's rope reads positions.max() at every call)."""
    if tiled or positions.device.type == "meta":
        return True
    return bool((positions == positions[:1]).all())


def _version(t: Tensor) -> int | None:
    """t's version counter (in-place changes bump it; views share it), or None for inference tensors, which have
    none."""
    try:
        return t._version
    except RuntimeError:
        return None


def _rope_map(agg: nn.Module, positions: Tensor | None, tiled: bool) -> RopeMap | None:
    """The chunked modes' rope: a RopeMap of the model's rope from frame 0's positions, made once a forward by the loop
    and handed to the blocks, or None (the rope then runs per chunk, exact for any positions): without a rope, when
    frames' positions differ, when a block's own rope is not the aggregator's, when the rope has hooks (the map calls
    it once, on a basis), when a frame or global block (or its attention) has forward pre-hooks (they could hand the
    block other positions), and for positions with no version counter (inference tensors, or under torch.compile)
    when a block has any hooks (a forward hook could change them in place unseen)."""
    if positions is None or _no_rope_map(agg, positions, tiled) is not None:
        return None
    rope_map = RopeMap(agg.rope, positions[0])
    rope_map.version = None if _unversioned(positions) else _version(positions)
    return rope_map


def _unversioned(positions: Tensor) -> bool:
    return torch.compiler.is_compiling() or _version(positions) is None


def _no_rope_map(agg: nn.Module, positions: Tensor, tiled: bool) -> str | None:
    """Why the rope cannot run as a RopeMap in this forward (`_rope_map`), or None."""
    if not _alike_per_frame(positions, tiled):
        return "the position getter gives frames different positions"
    named = [(f"{kind}.{i}", b) for kind in ("frame_blocks", "global_blocks") for i, b in enumerate(getattr(agg, kind))]
    for name, b in named:
        if getattr(_block(b).attn, "rope", None) is not agg.rope:
            return f"{name}'s attention has a rope other than the aggregator's"
    if agg.rope._forward_pre_hooks or agg.rope._forward_hooks:
        return "the aggregator's rope has hooks (the map calls it once, on a basis)"
    hooked = [
        (f"{name}{part}", m) for name, b in named for part, m in (("", b), ("", _block(b)), (".attn", _block(b).attn))
    ]
    for name, m in hooked:
        if m._forward_pre_hooks:
            return f"{name} has forward pre-hooks (they could hand it other positions)"
    for name, m in hooked if _unversioned(positions) else ():
        if m._forward_hooks:
            return f"{name} has forward hooks and the positions no version counter (an edit in place would go unseen)"
    return None


def _current(rope_map: RopeMap | None, positions: Tensor | None) -> RopeMap | None:
    """The rope map, or None once the positions it was made from have changed in place (a forward hook's edit)."""
    if rope_map is None or rope_map.version is None or _version(positions) == rope_map.version:
        return rope_map
    return None


def _with_rope(block: nn.Module, rope_map: RopeMap | None) -> nn.Module:
    """A frame block (upstream's: it takes positions, not a rope) calling `rope_map` as its rope: a copy of the block
    (in copies of its wrappers) with its attention's rope replaced, all else shared; the block itself without a map."""
    if rope_map is None:
        return block
    if "attn" not in block._modules:
        name = _wrapped(block)
        return _replaced(block, name, _with_rope(block._modules[name], rope_map))
    return _replaced(block, "attn", _replaced(block._modules["attn"], "rope", rope_map))


def _features(patches: Tensor) -> Tensor:
    """Keyframe features (B, n, C): the per-frame mean of patch tokens (B, n, h*w, C), in float32 or wider (no wider
    copy)."""
    return patches.detach().mean(dim=2, dtype=torch.promote_types(patches.dtype, torch.float32))


def _keyframes(wanted: tuple | None, means: Tensor | None, shard: SequenceShard | None, most=None, work=None):
    """(B, k) keyframes for every global layer from features (B, n, C), or None; wanted: (keyframe_every,
    min_keyframes, selector); most: max_frames, for (B, K) slots (those beyond the count for n frames empty); work: the
    k-means' dtype."""
    if wanted is None:
        return None
    every, least, selector = wanted
    if most is not None:
        k = num_keyframes(most, every, least)
        active = keyframe_slots(means.shape[1], most, every, least, means.device) if k else None
        return choose_keyframes(means, k, selector, active, work)
    if (k := num_keyframes(means.shape[1] if shard is None else shard.total, every, least)) == 0:
        return None
    means = gather_frames(means, shard)
    return choose_keyframes(means, k, selector) if shard is None else _agreed_keyframes(means, k, selector, shard)


def _run(agg: nn.Module, block: nn.Module, x: Tensor, pos: Tensor | None, arguments: dict) -> Tensor:
    """One block call as VGGT makes it: in training checkpointed (the arguments bound into the call), else plain."""
    if agg.training and torch.is_grad_enabled():
        fn = functools.partial(block, **arguments) if arguments else block
        return torch.utils.checkpoint.checkpoint(fn, x, pos, use_reentrant=getattr(agg, "use_reentrant", False))
    return block(x, pos=pos, **arguments)


def _rows(agg: nn.Module, block: nn.Module, x: Tensor, pos: Tensor | None, step: int | None, rope_map) -> Tensor:
    """A frame block on (B*S, P, C), `step` rows at a time (frames_per_chunk), into one output; its rope the map if
    one is given."""
    R = x.shape[0]
    if step is None or R <= step:
        return _run(agg, block, x, pos, {})
    block, out = _with_rope(block, rope_map), None
    for start in range(0, R, step):
        y = _run(agg, block, x[start : start + step], None if pos is None else pos[start : start + step], {})
        if out is None:
            out = y.new_empty((R, *y.shape[1:]))
        out[start : start + step] = y
    return out


def _frames(t: Tensor, start: int, stop: int, n: int) -> Tensor:
    """Frames start..stop of t (B, n*P, c): (B, (stop - start)*P, c), a view of t."""
    return t.reshape(t.shape[0], n, -1, t.shape[-1])[:, start:stop].reshape(t.shape[0], -1, t.shape[-1])


def _global_chunks(
    call, x: Tensor, pos: Tensor | None, layout: FrameLayout, step: int, key_values, offset: int, rope_map
):
    """The chunked global layer, which frames_per_chunk and infer_vggt both run: the frames of x (B, n*P, C), pos
    (B, n*P, 2) or None, `step` at a time through `call` (a global block, or its computation), their queries against
    the layer's key/value set built once before (None in a frame-local layer); x's first frame is frame `offset` of
    the set's. Yields (start, stop, output (B, (stop - start)*P, C)) a chunk at a time."""
    n = layout.frames
    for start in range(0, n, step):
        stop = min(start + step, n)
        part = FrameLayout(stop - start, layout.height, layout.width, layout.patch_start_idx)
        extra = {} if key_values is None else dict(key_values=key_values, frame_offset=offset + start)
        chunk_pos = None if pos is None else _frames(pos, start, stop, n)
        yield start, stop, call(_frames(x, start, stop, n), chunk_pos, layout=part, rope_map=rope_map, **extra)


def _joined(frame: Tensor, global_: Tensor) -> Tensor:
    """A layer's output as the heads read it: cat(frame block's, global block's) (B, n, P, 2C)."""
    return torch.cat([frame, global_], dim=-1)


def _layers(agg: nn.Module):
    """(kind, block index) in the aggregator's order, and after each round the layers it completes."""
    size, order = getattr(agg, "aa_block_size", 1), list(getattr(agg, "aa_order", ["frame", "global"]))
    for r in range(len(agg.global_blocks) // size):
        yield [(kind, r * size + j) for kind in order for j in range(size)], range(r * size, (r + 1) * size)


def _cached_layers(agg: nn.Module) -> set:
    return {int(i) for i in getattr(agg, "cached_layer_indices", None) or range(len(agg.global_blocks))}


def _aggregate(agg: nn.Module, images: Tensor, call: _Call) -> tuple[list, int]:
    """The aggregator's forward: (per layer cat(frame_out, global_out) (B, S, P, 2C) or None, patch_start_idx)."""
    layout, shard = _layout(agg, images, call.group, call.max_frames)
    B, S, P = images.shape[0], layout.frames, layout.tokens_per_frame
    tokens, patches = _embed(agg, images, call.first and (shard is None or shard.offset == 0))
    means = None if call.keyframes is None else _features(patches)
    keyframes = _keyframes(call.keyframes, means, shard, call.max_frames, call.kmeans_dtype)
    del patches, means
    (pos, tiled), C = _positions(agg, B * S, layout, images.device), tokens.shape[-1]
    if call.caches is not None and pos is not None and not _alike_per_frame(pos, tiled):
        raise ValueError(
            "stream_vggt needs a position getter that gives every frame the same positions (its chunks would "
            "take the positions of a chunk's frames, not of the stream's); run model(images) or infer_vggt"
        )
    step, rope_map = call.frames_per_chunk, call.rope_map
    frame_blocks = agg.frame_blocks if call.frame_blocks is None else call.frame_blocks
    if rope_map is None and step is not None and step < S:
        rope_map = _rope_map(agg, pos, tiled)  # the rope's work once
    x, gpos = tokens.reshape(B * S, P, C), None if pos is None else pos.reshape(B, S * P, 2)
    arguments = dict(layout=layout, keyframes=keyframes, shard=shard, frames_per_chunk=step)
    cached, outputs = _cached_layers(agg), []
    for blocks, completed in _layers(agg):
        kept = {"frame": [], "global": []}
        for kind, i in blocks:
            rope_map = _current(rope_map, pos)
            if kind == "frame":
                x = _rows(agg, frame_blocks[i], x.reshape(B * S, P, C), pos, step, rope_map)
            else:
                cache = None if call.caches is None else call.caches[i]
                extra = {"cache": cache, "rope_map": rope_map}
                x = _run(agg, call.blocks[i], x.reshape(B, S * P, C), gpos, {**arguments, **extra})
            kept[kind].append(x.view(B, S, P, C))
        for j, layer in enumerate(completed):
            outputs.append(_joined(kept["frame"][j], kept["global"][j]) if layer in cached else None)
    return outputs, agg.patch_start_idx


# -- the modules the patch adopts: each keeps its identity and takes a class derived from its own ----------
class DescriptorAggregator:
    """The aggregator of a patched model: its forward is the loop above (`_aggregate`)."""

    def forward(self, images: Tensor, *, _call: _Call | None = None):
        return _aggregate(self, images, getattr(self, _STATE).call(self) if _call is None else _call)


class DescriptorBlock:
    """A global block that hands the call's layout (keyframes, stream memory, sequence shard, rope map) to its
    attention,
    through its own modules: x + ls1(attn(norm1(x), pos, **arguments)) + ls2(mlp(norm2(x))). frames_per_chunk: N frames
    at a time (`_global_chunks`), against the layer's whole key/value set built first from norm1 of every frame.
    Called without a layout it runs its own class's forward, whose attention (descriptor attention) then raises a
    ValueError asking for one."""

    def forward(
        self,
        x: Tensor,
        pos: Tensor | None = None,
        *,
        layout: FrameLayout | None = None,
        frames_per_chunk: int | None = None,
        **arguments,
    ) -> Tensor:
        if layout is None:
            return super().forward(x, pos=pos)
        if not isinstance(layout, FrameLayout):
            raise TypeError(f"layout must be a FrameLayout, got {type(layout).__name__}")
        attn, n = self.attn, layout.frames
        if not isinstance(attn, DescriptorAttention):
            raise TypeError(
                f"this patched global block's attn is a {type(attn).__name__}, set after patching: call "
                "patch_vggt(model, ...) again to adopt it (or unpatch_vggt before swapping modules)"
            )
        chunked = frames_per_chunk is not None and n > frames_per_chunk
        chunked = chunked and arguments.get("cache") is None and "key_values" not in arguments
        if chunked and attn._forward_pre_hooks:
            warnings.warn(
                "frames_per_chunk: a global attention has forward pre-hooks of its own, which may change its input; "
                "the key/value set is built from norm1(x) without them, so that block runs whole (no memory saved "
                "there)",
                stacklevel=2,
            )
            chunked = False
        if not chunked:
            return self._residual(x, pos, layout=layout, **arguments)
        shard, rope_map = arguments.get("shard"), arguments.get("rope_map")
        kv = None
        if attn.mode != "frame":
            kv = self.key_values(x, pos, layout, arguments.get("keyframes"), shard, frames_per_chunk)
        offset = 0 if shard is None else shard.offset
        B, P, out = x.shape[0], layout.tokens_per_frame, None
        for start, stop, y in _global_chunks(self._residual, x, pos, layout, frames_per_chunk, kv, offset, rope_map):
            if out is None:
                out = y.new_empty((B, n * P, y.shape[-1]))
            out.view(B, n, P, -1)[:, start:stop] = y.view(B, stop - start, P, -1)
        return out

    def key_values(
        self, x: Tensor, pos, layout: FrameLayout, keyframes=None, shard=None, frames_per_chunk=None, project=True
    ) -> KeyValues:
        """The layer's whole key/value set from norm1 of the block's input x (B, n*P, C), `frames_per_chunk` frames at
        a time (`DescriptorAttention.key_values`)."""
        return self.attn.key_values(
            x,
            pos,
            layout,
            keyframes=keyframes,
            shard=shard,
            norm=self.norm1,
            frames_per_chunk=frames_per_chunk,
            project=project,
        )

    def _residual(self, x: Tensor, pos: Tensor | None, **arguments) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos, **arguments))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _Patch:
    """A patched model's configuration (options, each global block's mode, preset name, process group); nothing of a
    call."""

    def __init__(self, options: dict, modes: list[str], preset: str, group=None):
        self.options, self.modes, self.preset, self.group = options, modes, preset, group

    def call(self, agg: nn.Module) -> _Call:
        o = self.options
        wanted = o["keyframes"] and o["ratio"] > 1 and o["chunk_size"] is None and "descriptor" in self.modes
        keyframes = (o["keyframe_every"], o["min_keyframes"], o["keyframe_selector"]) if wanted else None
        return _Call(list(agg.global_blocks), keyframes, o["frames_per_chunk"], group=self.group)

    def __getstate__(self):
        """A ProcessGroup cannot be copied or saved: a copy runs single-process (patch it with process_group=...)."""
        state = dict(self.__dict__)
        if state["group"] is not None:
            warnings.warn(
                "copying a model patched with process_group: the copy runs single-process (a ProcessGroup "
                "cannot be copied or saved); patch_vggt(copy, process_group=...) splits it again",
                stacklevel=2,
            )
            state["group"] = None
        return state


def _shallow(module: nn.Module) -> nn.Module:
    """A copy with its own attribute dict holding the module's (not copy.copy: FSDP2's class runs __init__ in
    __new__)."""
    copied = object.__new__(type(module))
    copied.__dict__.update(module.__dict__)
    return copied


def _replaced(module: nn.Module, name: str, child: nn.Module) -> nn.Module:
    """A shallow copy of `module` with its own submodule dict, in which `name` is `child` (parameters, hooks shared)."""
    view = _shallow(module)
    view.__dict__["_modules"] = {**module._modules, name: child}
    return view


def _view(module: nn.Module, mode: str, options: dict, preset: str) -> nn.Module:
    """A private copy of a global block (in copies of its wrappers) whose attention runs with these options, all else
    shared."""
    if "attn" not in module._modules:
        name = _wrapped(module)
        return _replaced(module, name, _view(module._modules[name], mode, options, preset))
    attn = DescriptorAttention.adopt(_shallow(module._modules["attn"]), mode=mode, **_module_options(options))
    attn.preset = preset
    return _adopt(_replaced(module, "attn", attn), DescriptorBlock)


# -- patch / unpatch ---------------------------------------------------------------------------------
_NO_GROUP = (
    object()
)  # process_group not given (None is refused: it is what torch.distributed.group.WORLD is before init)


def patch_vggt(model: nn.Module, *, preset: str | None = None, process_group=_NO_GROUP, **options) -> nn.Module:
    """Use descriptor attention in the global blocks of `model` (a VGGT or its Aggregator; also through DataParallel /
    DistributedDataParallel and torch's checkpoint wrappers). Returns `model`, changed in place; patching a patched
    model reconfigures it (as if patched fresh with these arguments). Everything is validated before anything changes.

    preset: "paper" (default), "release" (the official flashvggt.pt) or "release-stream" (the official
        flashvggt_stream.pt, as the streaming-equivalent training mode); see PRESETS. Explicit options override it.
    options: DescriptorAttention's (ratio, resize, keyframe_every, min_keyframes, keyframe_selector, special_tokens,
        first_frame, keyframes, chunk_size, retain_every), layers (None = every global block, or those with descriptor
        attention), other_layers ("dense" or "frame": within each frame), frames_per_chunk (None, or N: every block
        runs N frames (frame blocks: N rows) at a time).
    process_group: a torch.distributed group over which one sequence is split: each rank's forward takes its contiguous
        slice of the frames (ranks in frame order, any sizes >= 1) and returns its own frames' outputs, equal to the
        single-process forward's."""
    inner = _unwrap(model)
    agg = get_aggregator(inner)
    blocks = _targets(agg)
    opts, modes = resolve_options(preset, options, len(blocks))
    group = _check_group(process_group)
    _check_structure(agg)
    for block in blocks:
        if not isinstance(block.attn, DescriptorAttention):
            DescriptorAttention._parts_of(block.attn)  # qkv mapping C to 3C, num_heads, proj: a TypeError otherwise
    _check_own_classes(agg, blocks, patched=is_patched(agg))
    name = "paper" if preset is None else preset
    unpatch_vggt(model)  # patching twice is patching once
    agg.__dict__[_STATE] = config = _Patch(opts, modes, name, group)
    _adopt(agg, DescriptorAggregator)
    for block, mode in zip(blocks, modes):
        _adopt(block, DescriptorBlock)
        DescriptorAttention.adopt(block.attn, mode=mode, **_module_options(opts)).preset = name
    if group is not None and inner is not agg:
        inner.register_forward_pre_hook(_reject_query_points, with_kwargs=True)
        if isinstance(head := inner._modules.get("camera_head"), nn.Module):
            head.__dict__[_STATE] = config
            _adopt(head, SplitCameraHead)
    return model


def unpatch_vggt(model: nn.Module) -> nn.Module:
    """Give the aggregator, the global blocks and their attentions back their classes (the same objects: submodules
    swapped in while patched, e.g. PEFT's, and hooks stay); a no-op if unpatched. Through wrappers and torch.compile (it
    recompiles)."""
    inner = _unwrap(model, "look through")
    agg = get_aggregator(inner)
    if agg.__dict__.get(_STATE) is None:
        return model
    _check_own_classes(agg, _targets(agg), patched=True)
    del agg.__dict__[_STATE]
    for block in _targets(agg):
        DescriptorAttention.restore(block.attn)
        _restore(block)
    _restore(agg)
    if isinstance(head := inner._modules.get("camera_head"), nn.Module) and head.__dict__.pop(_STATE, None) is not None:
        _restore(head)
    for hook_id, hook in list(inner._forward_pre_hooks.items()):
        if hook is _reject_query_points:
            del inner._forward_pre_hooks[hook_id]
            inner._forward_pre_hooks_with_kwargs.pop(hook_id, None)
    return model


def _check_own_classes(agg: nn.Module, blocks: list, patched: bool) -> None:
    """Raise, before any change, what another library changed that the loop (the class's forward) or unpatching
    needs."""
    for name, module in [("the aggregator", agg)] + [(f"global_blocks[{i}]", b) for i, b in enumerate(blocks)]:
        if "forward" in module.__dict__:
            raise ValueError(
                f"{name} has a forward of its own set on the instance (e.g. accelerate's hooks): the patch drives "
                "the class's forward; patch the model before adding such hooks, and remove them before unpatching"
            )
        for part in (module, module._modules.get("attn")) if patched else ():
            if (
                isinstance(part, (DescriptorAggregator, DescriptorBlock, DescriptorAttention))
                and "_adopted" not in type(part).__dict__
            ):
                raise ValueError(
                    f"{name}'s class was changed after patching (now {type(part).__name__}: FSDP2's fully_shard or "
                    "a parametrization, say): undo that before unpatching or re-patching, or patch after it"
                )


# -- sequence parallelism: the slices' sizes exchanged, keyframes agreed, the camera head over every frame ---------
def _exchange(group, images) -> SequenceShard:
    """Every rank's (B, S, H, W), exchanged first: inconsistent slices raise one error on every rank, no hung
    collective."""
    world, rank, ok = dist.get_world_size(group), dist.get_rank(group), isinstance(images, Tensor) and images.dim() == 5
    device = (
        images.device
        if ok
        else (
            torch.device("cuda", torch.cuda.current_device())
            if "nccl" in str(dist.get_backend(group))
            else torch.device("cpu")
        )
    )
    mine = [1, *images.shape[:2], *images.shape[3:]] if ok else [0, 0, 0, 0, 0]
    table = torch.empty(world * 5, dtype=torch.long, device=device)
    dist.all_gather_into_tensor(table, torch.tensor(mine, dtype=torch.long, device=device), group=group)
    rows = table.view(world, 5).tolist()  # a host sync, only with a process group: slice sizes are needed on the host
    if bad := [r for r, row in enumerate(rows) if not row[0]]:
        raise ValueError(f"ranks {bad} of the sequence-parallel group passed no (B, S, 3, H, W) images tensor")
    if empty := [r for r, row in enumerate(rows) if row[2] == 0]:
        raise ValueError(f"every rank of the sequence-parallel group needs at least one frame; ranks {empty} have none")
    if len(set(shapes := [tuple(row[i] for i in (1, 3, 4)) for row in rows])) > 1:
        raise ValueError(f"the ranks' slices must agree in batch size and resolution; got (B, H, W) per rank {shapes}")
    return SequenceShard(group, rank, tuple(row[2] for row in rows))


def _shard_of(group, frames: int, device) -> SequenceShard:
    """This rank's slice of `frames` frames among the group's (the sizes exchanged)."""
    counts = torch.empty(dist.get_world_size(group), dtype=torch.long, device=device)
    dist.all_gather_into_tensor(counts, torch.tensor([frames], dtype=torch.long, device=device), group=group)
    return SequenceShard(group, dist.get_rank(group), tuple(counts.tolist()))


def _agreed_keyframes(means: Tensor, k: int, selector, shard: SequenceShard) -> Tensor:
    """Keyframes for a sequence split across a group: every rank selects on the same gathered features, rank 0's choice
    is broadcast. A keyframe_selector's failure on any rank (voted on) raises one ValueError on every rank, not a hung
    collective."""
    group, error = shard.group, None
    if selector is None:
        picks = choose_keyframes(means, k)
    else:
        try:
            picks = choose_keyframes(means, k, selector)
        except Exception as err:  # noqa: BLE001  (reported on every rank below)
            picks, error = None, f"{type(err).__name__}: {err}"
        every = torch.empty(len(shard.counts), dtype=torch.long, device=means.device)
        dist.all_gather_into_tensor(
            every, torch.tensor([error is not None], dtype=torch.long, device=means.device), group=group
        )
        if failed := [r for r, bad in enumerate(every.tolist()) if bad]:  # a host sync, only with a process group
            messages = [None] * len(shard.counts)
            dist.all_gather_object(messages, error, group=group)
            raise ValueError(
                f"keyframe selection failed on rank(s) {failed} of the sequence-parallel group: {messages[failed[0]]}"
            )
    picks = picks.contiguous()
    dist.broadcast(picks, src=dist.get_global_rank(group, 0), group=group)
    return picks


def _check_group(group):
    if group is _NO_GROUP:
        return None
    if group is None:
        raise ValueError(
            "process_group=None: that is what torch.distributed.group.WORLD is before init_process_group; call "
            "torch.distributed.init_process_group first, or leave process_group out for a single process"
        )
    if not dist.is_available() or not dist.is_initialized():
        raise ValueError(
            "process_group was given but torch.distributed is not initialised (call "
            "torch.distributed.init_process_group first)"
        )
    if not isinstance(group, dist.ProcessGroup):
        raise TypeError(
            "process_group must be a torch.distributed.ProcessGroup (torch.distributed.group.WORLD or one from "
            f"torch.distributed.new_group), got {type(group).__name__}"
        )
    return group


class SplitCameraHead:
    """Under a process group the camera head runs on every rank's camera tokens (all-gathered) and returns this rank's
    poses."""

    def forward(self, aggregated_tokens_list, *args, **kwargs):
        if (config := self.__dict__.get(_STATE)) is None or config.group is None:
            return super().forward(aggregated_tokens_list, *args, **kwargs)
        last = aggregated_tokens_list[-1]
        shard = _shard_of(config.group, last.shape[1], last.device)
        every = gather_frames(last[:, :, :1], shard)  # (B, S, 1, 2C): every frame's camera token
        out = super().forward([*aggregated_tokens_list[:-1], every], *args, **kwargs)
        own = lambda t: t[:, shard.offset : shard.offset + shard.frames] if isinstance(t, Tensor) else t  # noqa: E731
        return type(out)(own(t) for t in out) if isinstance(out, (list, tuple)) else own(out)


def _reject_query_points(model, args, kwargs):
    """Pre-hook of a model patched with a process group: the tracking head needs every frame."""
    if (args[1] if len(args) > 1 else kwargs.get("query_points")) is not None:
        raise ValueError("the tracking head needs every frame: query_points is not supported under a process_group")


# -- loading the official checkpoints ------------------------------------------------------------------
_PREFIXES = ("module.", "_orig_mod.", "model.")  # DDP / DataParallel, torch.compile, trainers' wrappers


def load_checkpoint(model: nn.Module, checkpoint, *, weights_only: bool = True) -> list[str]:
    """Load a checkpoint (a path or a state dict) into `model`, as the official FlashVGGT loader does.

    Unwraps {"state_dict": ...} / {"model": ...} to any depth, strips a prefix that every key carries and the model
    lacks ("module." from DDP, "_orig_mod." from torch.compile, "model."; warned about), then loads with
    strict=False. Checked before anything is written (a ValueError, the model as it was): keys the model lacks,
    shapes, dtype kinds, tensors that cannot be copied (meta, sparse, quantised), part of a module left out (another
    depth or width?). Returns the whole top-level modules absent, which keep their weights (official checkpoints: the
    point head, the track head). Files are read with weights_only=True (tensors only; False unpickles objects: trusted
    files only); bad or empty ones: ValueError."""
    inner = _unwrap(model, "look through")
    if not isinstance(weights_only, bool):
        raise TypeError(f"weights_only must be a bool, got {type(weights_only).__name__}")
    if isinstance(checkpoint, (str, os.PathLike)):
        state = _read_checkpoint(checkpoint, weights_only)
    elif isinstance(checkpoint, Mapping):
        state = checkpoint
    else:
        raise TypeError(f"checkpoint must be a path or a state dict, got {type(checkpoint).__name__}")
    while isinstance(state, Mapping) and (
        nested := [k for k in ("state_dict", "model") if isinstance(state.get(k), Mapping)]
    ):
        state = state[nested[0]]  # {"model": {"state_dict": ...}, "epoch": ...} and the like
    # a state dict: string keys and tensors among the values (plain entries beside them, e.g. a "version", are left
    # out below)
    if not (
        isinstance(state, Mapping)
        and all(isinstance(k, str) for k in state)
        and any(isinstance(v, Tensor) for v in state.values())
    ):
        found = (
            type(state).__name__
            if not isinstance(state, Mapping)
            else f"a mapping with keys {sorted(map(str, state))[:5]}"
        )
        raise ValueError(
            "the checkpoint holds no state dict (a mapping of parameter names to tensors, possibly under "
            f'"state_dict" or "model"); found {found}'
        )
    expected, state = inner.state_dict(), dict(state)
    extra = sorted(k for k, v in state.items() if not isinstance(v, Tensor)) + sorted(
        k for k in state if k.endswith("n_averaged") and k not in expected
    )
    if extra:  # plain entries beside the tensors, and torch.optim.swa_utils.AveragedModel's counter
        warnings.warn(f"load_checkpoint: left out entries that are no parameters of the model: {extra}", stacklevel=2)
        state = {k: v for k, v in state.items() if k not in extra}
    # prefixes every key shares, stripped as often as they repeat (e.g. "module._orig_mod.") while no key matches
    prefix = ""
    while not set(state) & set(expected) and (
        strip := next((p for p in _PREFIXES if all(k.startswith(p) for k in state)), None)
    ):
        state = {k[len(strip) :]: v for k, v in state.items()}
        prefix += strip
    if prefix:
        warnings.warn(
            f"load_checkpoint: every key of the checkpoint began with {prefix!r}, which the model lacks; stripped it",
            stacklevel=2,
        )
    if unexpected := sorted(set(state) - set(expected)):
        raise ValueError(
            f"the checkpoint does not fit this model: {len(unexpected)} unexpected key(s), e.g. {unexpected[:5]}"
        )
    if wrong := [
        (k, tuple(v.shape), tuple(expected[k].shape)) for k, v in state.items() if v.shape != expected[k].shape
    ]:
        raise ValueError(f"the checkpoint does not fit this model: shape mismatch (key, checkpoint, model) {wrong[:5]}")
    if bad := [(k, why) for k, v in state.items() for why in [_uncopyable(v, expected[k])] if why]:
        raise ValueError(
            f"the checkpoint does not fit this model: {len(bad)} tensor(s) cannot be copied into it, e.g. {bad[:5]}"
        )
    missing = [k for k in expected if k not in state]
    held = {k.split(".")[0] for k in state}  # whole top-level modules (not a lone parameter) may be absent:
    absent = sorted(n for n in inner._modules if n not in held and any(k.startswith(n + ".") for k in expected))
    if partial := [k for k in missing if k.split(".")[0] not in absent]:
        raise ValueError(
            f"the checkpoint does not fit this model: it leaves out {len(partial)} parameter(s) of modules it "
            f"holds, e.g. {partial[:5]} (a checkpoint of a model of another depth or width?); only whole top-level "
            "modules may be absent"
        )
    inner.load_state_dict(state, strict=False)
    return absent


def _read_checkpoint(path, weights_only: bool):
    if not os.path.isfile(path):
        raise ValueError(f"checkpoint file {os.fspath(path)!r} does not exist (or is not a file)")
    if os.path.getsize(path) == 0:
        raise ValueError(f"checkpoint file {os.fspath(path)!r} is empty")
    try:
        return torch.load(path, map_location="cpu", weights_only=weights_only)
    except Exception as err:  # noqa: BLE001  (torch raises many kinds for a file that is not a checkpoint)
        hint = (
            "; if it holds objects besides tensors and you trust it, pass weights_only=False"
            if weights_only and "weights_only" in str(err).lower()
            else ""
        )
        raise ValueError(
            f"cannot read {os.fspath(path)!r} as a torch checkpoint: {type(err).__name__}: {str(err)[:300]}{hint}"
        ) from err


def _kind(dtype: torch.dtype) -> str:
    return (
        "bool"
        if dtype == torch.bool
        else "complex"
        if dtype.is_complex
        else "floating"
        if dtype.is_floating_point
        else "integer"
    )


def _uncopyable(value: Tensor, target: Tensor) -> str | None:
    """Why `value` cannot be copied into `target` by load_state_dict, or None."""
    return (
        f"layout {value.layout}"
        if value.layout != torch.strided
        else "a quantised tensor"
        if value.is_quantized
        else "a meta tensor (no data)"
        if value.device.type == "meta" and target.device.type != "meta"
        else f"{value.dtype} into {target.dtype}"
        if _kind(value.dtype) != _kind(target.dtype)
        else None
    )


# == built on the core, each reached through its public function ===========================================
# -- the heads, as VGGT.forward runs them (stream_vggt, infer_vggt) ------------------------------------------
_DENSE_HEADS = (("depth_head", ("depth", "depth_conf")), ("point_head", ("world_points", "world_points_conf")))


def _heads_autocast(device: torch.device):
    """VGGT.forward runs its heads with CUDA autocast off: so do stream_vggt and infer_vggt."""
    return torch.autocast("cuda", enabled=False) if device.type == "cuda" else contextlib.nullcontext()


def _dense_heads(model: nn.Module, tokens_list: list, images: Tensor, psi: int) -> dict:
    """The per-frame heads (depth, points) on these frames' layer outputs."""
    out = {}
    with _heads_autocast(images.device):
        for name, keys in _DENSE_HEADS:
            if (head := getattr(model, name, None)) is not None:
                out[keys[0]], out[keys[1]] = head(
                    tokens_list, images=images, patch_start_idx=psi
                )  # (prediction, confidence)
    return out


def _camera(model: nn.Module, cams: Tensor, depth: int) -> list | None:
    """The camera head over camera tokens (B, n, 1, 2C), the last of `depth` layers: pose encodings (last: pose_enc), or
    None."""
    if (head := getattr(model, "camera_head", None)) is None:
        return None
    with _heads_autocast(cams.device):
        out = head([None] * (depth - 1) + [cams])
    return list(out) if isinstance(out, (list, tuple)) else [out]


def _poses(model: nn.Module, cams: Tensor, depth: int, copies: _Copies, device) -> dict:
    """pose_enc and pose_enc_list over every frame's camera tokens (B, S, 1, 2C), to `device` through `copies` ({}: no
    head)."""
    poses = _camera(model, cams, depth)
    return (
        {}
        if poses is None
        else {"pose_enc": copies.to(poses[-1], device), "pose_enc_list": [copies.to(p, device) for p in poses]}
    )


def _check_device(name: str, device):
    if device is None:
        return None
    try:
        device = torch.device(device)
        torch.empty(0, device=device)  # a device this machine has
    except (RuntimeError, TypeError, AssertionError) as err:
        raise ValueError(
            f"{name} must be a torch.device (or device string) this machine has, got {device!r}: "
            f"{str(err).splitlines()[0] if str(err) else type(err).__name__}"
        ) from err
    return device


def _whole_model(caller: str, model: nn.Module, on_chunk, output_device) -> tuple:
    """stream_vggt's and infer_vggt's common checks: (the VGGT inside its wrappers, its aggregator, output_device)."""
    if on_chunk is not None and not callable(on_chunk):
        raise TypeError(f"on_chunk must be None or a callable (index, predictions), got {type(on_chunk).__name__}")
    output_device = _check_device("output_device", output_device)
    inner = _unwrap(model, "look through")
    if (agg := get_aggregator(inner)) is inner:
        raise ValueError(f"{caller} needs the whole VGGT model (its heads), got its Aggregator")
    _check_forward_not_overridden("the model", inner)  # (its heads are run as VGGT.forward runs them)
    return inner, agg, output_device


# -- one exported graph for any frame count (torch.export, then ONNX) ----------------------------------------
OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")  # an exported graph's, in order
_NO_EXPORT = {
    "stream_vggt": "stream_vggt does not export: its descriptor memory is state carried from call to call; export "
    "the one-forward model with export_vggt and run streams in PyTorch",
    "infer_vggt": "infer_vggt does not export: it loops over the frames in chunks and copies between host and "
    "device; export_vggt exports the one-forward model (every frame at once)",
    "sequence parallelism": "a model patched with a process_group does not export: sequence parallelism exchanges "
    "sizes and frames between processes; patch it without one for export_vggt",
}


def _exporting() -> bool:
    """Whether torch.export is tracing this call (torch 2.3.1 has no way to say: False)."""
    is_exporting = getattr(torch.compiler, "is_exporting", None)
    return bool(is_exporting is not None and is_exporting())


def _takes(module: nn.Module, name: str) -> bool:
    try:
        return name in inspect.signature(module.forward).parameters
    except (TypeError, ValueError):
        return False


class _ExportedVGGT(nn.Module):
    """A patched VGGT's forward as export_vggt traces it: images (B, S, 3, H, W) -> OUTPUTS, for any S up to
    max_frames: the loop with keyframe slots (FrameLayout.max_frames) and every rope through the per-position map made
    here (upstream's rope reads positions.max() on the host), the heads on every frame at once."""

    def __init__(self, model: nn.Module, images: Tensor, min_frames: int, max_frames: int, kmeans_dtype=None):
        super().__init__()
        inner = _unwrap(model, "look through")  # (a compiled model: its own; the graph is traced anew)
        if (agg := get_aggregator(inner)) is inner:
            raise ValueError("export_vggt needs the whole VGGT model (its heads), got its Aggregator")
        if (config := agg.__dict__.get(_STATE)) is None:
            raise ValueError(
                "export_vggt exports a patched model: patch_vggt(model, ...) first (ratio=1 for VGGT's dense "
                "global attention)"
            )
        if config.group is not None:
            raise ValueError(_NO_EXPORT["sequence parallelism"])
        if config.options["chunk_size"] is not None:
            raise ValueError(
                f"chunk_size={config.options['chunk_size']} (streaming-equivalent attention) loops over the frames "
                "chunk by chunk and does not export: patch with chunk_size=None (the paper or release preset)"
            )
        if config.options["keyframe_selector"] is not None:
            raise ValueError(
                "a keyframe_selector does not export (it is Python called on each call's frame count): patch with "
                "keyframe_selector=None (k-means) for export_vggt"
            )
        if inner._forward_hooks or inner._forward_pre_hooks:
            raise ValueError(
                "export_vggt runs the aggregator and the heads itself (as infer_vggt does), so hooks on the model's "
                "own forward would not run: put them on the aggregator or the heads"
            )
        _check_structure(agg)
        _check_forward_not_overridden("the model", inner)
        (H, W), p = images.shape[-2:], _patch_size(agg)
        layout = FrameLayout(2, H // p, W // p, int(agg.patch_start_idx))
        rope_map = None
        if getattr(agg, "rope", None) is not None:
            pos, tiled = _positions(agg, 2, layout, images.device)
            if (reason := _no_rope_map(agg, pos, tiled)) is not None:
                raise ValueError(
                    "export_vggt rotates every token through a per-position map of the aggregator's rope (upstream's "
                    f"rope does not trace), which this model does not allow: {reason}"
                )
            rope_map = RopeMap(agg.rope, pos[0])
            rope_map.version = None
            with torch.inference_mode(False), torch.no_grad():  # the map made now: no rope call in the graph
                for dtype in {t.dtype for t in inner.parameters() if t.is_floating_point()}:
                    rope_map._map(dtype, _block(agg.global_blocks[0]).attn.head_dim, images.device)
        self.model, self.min_frames, self.max_frames = inner, min_frames, max_frames
        # (copies of the frame blocks calling the map, registered here: torch.export traces the modules it knows)
        self.frame_blocks = (
            None if rope_map is None else nn.ModuleList(_with_rope(b, rope_map) for b in agg.frame_blocks)
        )
        self.call = config.call(agg)._replace(
            frames_per_chunk=None,
            rope_map=rope_map,
            max_frames=max_frames,
            frame_blocks=self.frame_blocks,
            kmeans_dtype=kmeans_dtype,
        )
        heads = [name for name, _ in _DENSE_HEADS if getattr(inner, name, None) is not None]
        self.whole = {name: _takes(getattr(inner, name), "frames_chunk_size") for name in heads}

    def forward(self, images: Tensor) -> dict:
        model = self.model
        tokens_list, psi = get_aggregator(model)(images, _call=self.call)  # (its hooks run)

        out = {}
        with _heads_autocast(images.device):
            if getattr(model, "camera_head", None) is not None:
                out["pose_enc"] = model.camera_head(tokens_list)[-1]
            for name, keys in _DENSE_HEADS:
                if name in self.whole:  # every frame at once (upstream's heads loop over chunks of 8 by default)
                    whole = dict(frames_chunk_size=None) if self.whole[name] else {}
                    head = getattr(model, name)
                    out[keys[0]], out[keys[1]] = head(tokens_list, images=images, patch_start_idx=psi, **whole)
        # outside min_frames..max_frames (beyond it the keyframe slots are too few): NaN, never a wrong answer, in a
        # runtime that does not check the input's size as the program does (ONNX has no assertion)
        frames = images.new_ones(()) * images.shape[1]
        inside = (frames >= self.min_frames) & (frames <= self.max_frames)
        return {key: torch.where(inside, value, torch.full_like(value, math.nan)) for key, value in out.items()}


def export_vggt(
    model: nn.Module, images: Tensor, *, max_frames: int, min_frames: int = 2, kmeans_dtype: torch.dtype = torch.float64
):
    """torch.export of a patched VGGT for any frame count from min_frames to max_frames: one ExportedProgram taking
    images (B, S, 3, H, W) in [0, 1] and returning a dict of OUTPUTS (pose_enc, depth, depth_conf, world_points,
    world_points_conf), as model(images) would. images: an example; H and W are the graph's, B (any) and S dynamic.
    The graph has num_keyframes(max_frames) keyframe slots, k-means filling the first num_keyframes(S) and the rest
    masked, so that it runs on both sides of a keyframe boundary; no rope is called in it (a per-position map of the
    aggregator's rope, made here, rotates every token); the heads run on every frame at once. Outside
    min_frames..max_frames it returns NaN (ONNX runtimes check no sizes). torch.onnx.export(program, ...,
    dynamo=True) writes it as one ONNX file. Not exported: stream_vggt (state), infer_vggt (chunks, host copies),
    sequence parallelism, a keyframe_selector (refused with a ValueError). kmeans_dtype: the keyframe k-means'
    arithmetic, float64 as in eager (exact; onnxruntime runs it) or float32, for runtimes without float64 (TensorRT);
    the graph has no other float64. The model is not changed."""
    _check_int("max_frames", max_frames, 2)
    _check_int("min_frames", min_frames, 2)
    if min_frames > max_frames:
        raise ValueError(f"min_frames must be <= max_frames, got {min_frames} > {max_frames}")
    from torch.fx.experimental import _config as shapes  # (torch.onnx.export sets the same option)

    if not hasattr(torch.compiler, "is_exporting") or not hasattr(shapes, "backed_size_oblivious"):
        raise RuntimeError(
            f"export_vggt needs a torch.export that says it is exporting and reasons about sizes as torch.onnx does "
            f"(torch.compiler.is_exporting, backed_size_oblivious; tested with torch 2.16), this is torch "
            f"{torch.__version__}"
        )
    _check_images(images, _patch_size(get_aggregator(_unwrap(model, "look through"))))
    if not min_frames <= images.shape[1] <= max_frames:
        raise ValueError(
            f"images must hold min_frames..max_frames = {min_frames}..{max_frames} frames, got shape "
            f"{tuple(images.shape)}"
        )
    if kmeans_dtype not in (torch.float32, torch.float64):
        raise ValueError(f"kmeans_dtype must be torch.float64 or torch.float32, got {kmeans_dtype!r}")
    module = _ExportedVGGT(model, images, min_frames, max_frames, kmeans_dtype)
    sizes = {0: torch.export.Dim("batch", min=1), 1: torch.export.Dim("frames", min=min_frames, max=max_frames)}
    # sizes reasoned about as torch.onnx.export does (a frame count of 2 leaves one k-means candidate, a batch may be
    # 1: no separate graph for a dimension of size 1)
    with torch.no_grad(), shapes.patch(backed_size_oblivious=True):
        return torch.export.export(module, (images,), dynamic_shapes={"images": sizes}, strict=False)


# -- chunk-recursive streaming ---------------------------------------------------------------------
class StreamOutput(dict):
    """VGGT-style predictions with, as attributes: `cache_bytes`, the memory's size (all global layers) after the chunk
    (per-chunk outputs) or after the last chunk (the whole stream); `memory_tokens`, the tokens in each global layer's
    memory then (0 for a frame-local layer); `start`, the stream's index of the first frame they cover; and `state`."""

    cache_bytes, memory_tokens, start = 0, (), 0
    _state = None  # the result's state (a dict), or on a chunk's predictions what makes it while on_chunk runs

    @property
    def state(self) -> dict | None:
        """A plain dict (tensors, ints, strings, lists) that stream_vggt(..., resume=state) continues from; on a chunk's
        predictions, while on_chunk runs, the state of a stream stopped after that chunk (checkpoints of an endless
        stream), made for the caller: its tensors are copies, so changing them changes nothing of the stream. Kept
        predictions do not keep their chunk's memory alive: after on_chunk returns, asking raises."""
        return self._state() if callable(self._state) else self._state

    def __reduce_ex__(self, protocol):
        """Saved, pickled or copied, the predictions are a plain dict of their outputs (an OrderedDict: torch.load with
        weights_only=True reads it): save `.state` on its own to resume."""
        return collections.OrderedDict, (), None, None, iter(self.items())


def _state_gone() -> dict:
    raise ValueError(
        "a chunk's predictions give their .state only while on_chunk runs (kept, they would keep every "
        "chunk's memory alive): take pred.state inside on_chunk, or the result's .state at the end"
    )


def _as_chunks(images, chunk_size: int, patch_size: int):
    """Frames from a (B, S, 3, H, W) tensor (checked by _stream_chunks) or an iterable of chunks (each checked as it
    comes: a tensor of images, of the first chunk's (B, 3, H, W) and dtype), in chunks of `chunk_size`."""
    if isinstance(images, Tensor):
        yield from images.split(chunk_size, dim=1)
        return
    if not hasattr(images, "__iter__"):
        raise TypeError(
            f"images must be a tensor or an iterable of (B, s, 3, H, W) chunks, got {type(images).__name__}"
        )
    pending, count, first = [], 0, None
    for chunk in images:
        _check_images(chunk, patch_size, "each chunk", batched=False, frames=0)  # (an empty chunk adds no frame)
        chunk = chunk[None] if chunk.dim() == 4 else chunk
        if first is None:
            first = (chunk.shape[0], *chunk.shape[2:], chunk.dtype, chunk.device)
        elif (chunk.shape[0], *chunk.shape[2:], chunk.dtype, chunk.device) != first:
            raise ValueError(
                f"every chunk must have the first chunk's (B, 3, H, W), dtype and device = {first}, got "
                f"{(chunk.shape[0], *chunk.shape[2:], chunk.dtype, chunk.device)}"
            )
        pending.append(chunk)
        count += chunk.shape[1]
        while count >= chunk_size:
            frames = torch.cat(pending, dim=1)
            yield frames[:, :chunk_size]
            pending, count = [frames[:, chunk_size:]], count - chunk_size
    if count:
        yield torch.cat(pending, dim=1)


class _Cameras:
    """The last layer's camera tokens (B, n, 1, 2C) a stream keeps: every frame's when `keep_all` (for the final
    pose_enc), and frame 0's and the later frames' (the `window` most recent once one applies), which a chunk's online
    camera head sees."""

    def __init__(self, window: int | None, keep_all: bool, keep_outputs: bool):
        self.window, self.keep_all, self.keep_outputs, self.bound = window, keep_all, keep_outputs, False
        self.all: list[Tensor] = []  # per chunk, when keep_all
        self.first = self.recent = None  # frame 0's (B, 1, 1, 2C); the frames after it (B, n, 1, 2C): at most `window`

    def add(self, cams: Tensor) -> None:
        if self.keep_all:
            self.all.append(cams)
        if self.first is None:
            self.first, self.recent, cams = cams[:, :1], cams[:, 1:1], cams[:, 1:]
        self.recent = self._trim(torch.cat([self.recent, cams], dim=1))

    def _trim(self, recent: Tensor) -> Tensor:
        return recent if self.window is None else recent[:, recent.shape[1] - min(recent.shape[1], self.window) :]

    def bind(self, window: int) -> None:
        """The budget has bound: the window applies from now; without keep_outputs only frame 0's and the window's are
        kept."""
        self.window, self.bound = window, True
        if self.recent is not None:
            self.recent = self._trim(self.recent)
        if not self.keep_outputs:
            self.keep_all, self.all = False, []

    def mark(self) -> tuple:
        """What `state` needs to describe the cameras as they are now (cheap: `all` only grows)."""
        return self.all, len(self.all), self.keep_all, self.first, self.recent

    def state(self, mark: tuple | None = None) -> dict:
        every, n, keep_all, first, recent = self.mark() if mark is None else mark
        return {
            "every_frame": torch.cat(every[:n], dim=1) if keep_all and n else None,
            "first": first,
            "recent": None if recent is None else recent.clone(),
        }

    def restore(self, state: dict, frames: int, width: int, batch: int, device) -> None:
        """The cameras of a stream state over `frames` frames (checked), moved to `device`."""

        def checked(name, t, n):
            if not (
                isinstance(t, Tensor)
                and t.dim() == 4
                and t.shape[0] == batch
                and t.shape[2] == 1
                and t.shape[3] == width
                and (n is None or t.shape[1] == n)
            ):
                raise ValueError(
                    f"resume: the state's camera tokens {name!r} must be (batch={batch}, "
                    f"{'n' if n is None else n}, 1, 2C={width}), got {_shape(t)}"
                )
            first = state.get("first")
            if not t.is_floating_point() or (isinstance(first, Tensor) and t.dtype != first.dtype):
                raise ValueError(
                    f"resume: the state's camera tokens {name!r} must be of one floating dtype, got {t.dtype}"
                )
            return t.to(device)

        if frames == 0:
            return
        if self.keep_all:
            if state.get("every_frame") is None:
                raise ValueError(
                    "resume: the state keeps the camera tokens of frame 0 and the pose window only (its "
                    "stream ran with keep_outputs=False and its memory_budget had bound): a final pose_enc over "
                    "every frame needs them all; pass keep_outputs=False"
                )
            self.all = [checked("every_frame", state.get("every_frame"), frames)]
        self.first, self.recent = checked("first", state.get("first"), 1), checked("recent", state.get("recent"), None)
        expected = frames - 1 if self.window is None else min(frames - 1, self.window)
        if self.recent.shape[1] != expected:
            raise ValueError(
                f"resume: the state's camera tokens after frame 0 hold {self.recent.shape[1]} frames, expected "
                f"{expected}"
            )


def _tensors(value) -> list:
    """Every tensor in value's dicts and lists."""
    if isinstance(value, Tensor):
        return [value]
    if isinstance(value, Mapping):
        value = list(value.values())
    return [t for v in value for t in _tensors(v)] if isinstance(value, (list, tuple)) else []


def _check_stream_state(state, settings: dict, model: dict, meta: bool = False) -> None:
    """A resume= state: its format, and the options and model it came from equal this call's."""
    if not isinstance(state, Mapping):
        raise TypeError(f"resume must be the .state of a stream_vggt result (a dict), got {type(state).__name__}")
    if (state.get("format"), state.get("version")) != _STREAM_STATE:
        raise ValueError(
            f"resume must be the .state of a stream_vggt result (format {_STREAM_STATE[0]!r}, version "
            f"{_STREAM_STATE[1]}), got format {state.get('format')!r}, version {state.get('version')!r}"
        )
    if missing := sorted(
        {"options", "model", "input", "frames", "chunks", "pending", "memory", "cameras"} - set(state)
    ):
        raise ValueError(f"resume: the state lacks {missing}")
    for group, expected in (
        ("model", model),
        ("options", settings),
    ):  # the model first: another model's layers differ too
        got = state[group] if isinstance(state[group], Mapping) else {}
        if differ := [
            f"{k}={got.get(k)!r} in the state, {v!r} in this call" for k, v in expected.items() if got.get(k) != v
        ]:
            what = "a stream with other options" if group == "options" else "another model"
            raise ValueError(
                f"resume: the state is from {what}: "
                + "; ".join(differ)
                + (
                    " (pass the options the stream ran with, under the autocast it ran with)"
                    if group == "options"
                    else ""
                )
            )
    _check_int("resume['frames']", state["frames"], 0)
    _check_int("resume['chunks']", state["chunks"], 0)
    if not meta and any(t.device.type == "meta" for t in _tensors(state)):
        raise ValueError("resume: the state holds meta tensors (no data): it is not a stream's state")
    if not isinstance(state["memory"], (list, tuple)) or len(state["memory"]) != model["global_layers"]:
        raise ValueError(
            f"resume: the state's memory must be a list of {model['global_layers']} layers, got "
            f"{_shape(state['memory'])}"
        )


def _restore_caches(
    state,
    targets: list,
    modes: list[str],
    retain_every: int,
    store: str,
    budget,
    batch: int,
    layout: FrameLayout,
    device,
    chunk_size: int,
    positions: Tensor | None,
) -> list:
    """The per-layer memories of a resume= state, checked against what the state's own record determines for the layers
    they are for: options, shapes, the tokens frame 0 keeps, each memory's length and evictions from its frames, chunk
    size and budget, and (store="tokens") its positions: a damaged state raises ValueError. positions: one frame's (P,
    2)."""
    caches = []
    for i, (block, mode, memory) in enumerate(zip(targets, modes, state["memory"])):
        if (memory is None) != (mode == "frame"):
            raise ValueError(
                f"resume: global layer {i} is {mode!r} but the state {'has' if memory is not None else 'has no'} "
                "memory for it"
            )
        if memory is None:
            caches.append(None)
            continue
        try:
            cache = DescriptorCache.from_state(memory, device)
        except (TypeError, ValueError) as err:
            raise ValueError(f"resume: layer {i}'s memory: {err}") from err
        expected = (1 if mode == "dense" else retain_every, store, budget)
        if (cache.retain_every, cache.store, cache.budget) != expected:
            raise ValueError(
                f"resume: layer {i}'s memory has (retain_every, store, budget) = "
                f"{(cache.retain_every, cache.store, cache.budget)}, expected {expected}"
            )
        attn, protected = block.attn, DescriptorCache.protected_length(block.attn, layout)
        per_token = (batch, attn.num_heads, attn.dim // attn.num_heads) if store == "kv" else (batch, attn.dim)
        t = cache.tensors[0] if cache.tensors else None
        got = None if t is None else (t.shape[0], t.shape[1], t.shape[3]) if store == "kv" else (t.shape[0], t.shape[2])
        if t is not None and (cache.protected != protected or got != per_token):
            raise ValueError(
                f"resume: layer {i}'s memory {tuple(t.shape)} with {cache.protected} protected tokens is not that of "
                f"this layer for these frames: (batch, {'heads, head_dim' if store == 'kv' else 'width'}) = "
                f"{per_token}, "
                f"{protected} tokens of frame 0"
            )
        _check_memory_record(i, cache, attn, layout, chunk_size, positions)
        caches.append(cache)
    return caches


def _check_memory_record(i: int, cache: DescriptorCache, attn, layout: FrameLayout, chunk_size: int, positions) -> None:
    """Layer i's restored memory against what its frames, chunk size and budget make: after each chunk of c frames the
    memory gains the units of len(range(0, c, p)) frames (the first chunk frame 0's patches too) and, past the budget,
    is evicted back to it; its positions are frame 0's patches' and then units' positions (after an eviction: each one a
    unit's)."""
    U, chunks = attn.unit_length(layout), cache.frames // chunk_size
    anchor = cache.protected - U if cache.frames else 0
    lengths = [
        anchor + j * len(range(0, chunk_size, cache.retain_every)) * U for j in range(1, chunks + 1)
    ]  # unevicted
    evictions = sum(n > cache.budget for n in lengths) if cache.budget is not None else 0
    length = 0 if not lengths else cache.budget if evictions else lengths[-1]
    gained = lengths[-1] if lengths else 0
    if (len(cache), cache.evictions, cache.gained) != (length, evictions, gained):
        raise ValueError(
            f"resume: layer {i}'s memory holds {len(cache)} of {cache.gained} tokens after {cache.evictions} "
            f"evictions, but {chunks} chunks of {chunk_size} frames (budget {cache.budget}) leave {length} of "
            f"{gained} after {evictions}: a damaged state"
        )
    if not cache.tensors:
        return
    slots = cache.slots.cpu()  # (B, M): strictly increasing (from_state); frame 0's first, all of them unevicted
    if not bool((slots[:, : cache.protected] == torch.arange(cache.protected)).all()) or (
        not evictions and not bool((slots == torch.arange(length)).all())
    ):
        raise ValueError(f"resume: layer {i}'s memory indices are not those its evictions can leave: a damaged state")
    if positions is None or cache.store != "tokens":
        return
    if len(cache.tensors) != 2:
        raise ValueError(f"resume: layer {i}'s memory has no positions, this model's rope needs them")
    psi = layout.patch_start_idx
    take = torch.arange(layout.tokens_per_frame) if attn.effective_ratio == 1 else attn.unit_map(layout)[0]
    unit, held = positions[take], cache.tensors[1].cpu()  # (U, 2), (B, M, 2)
    anchors = positions[psi:] if anchor else positions[:0]  # frame 0's patches, then the units in order
    natural = torch.cat([anchors, unit.repeat((gained - len(anchors)) // U, 1)])  # (gained, 2)
    if not bool((held == natural[slots]).all()):
        raise ValueError(
            f"resume: layer {i}'s memory positions are not those of frame 0's patches and of its units' "
            "tokens: a damaged state"
        )


def _after(pending: Tensor, chunks):
    """A resumed stream's pending frames (on the new frames' device), then the new frames."""
    for chunk in chunks:
        if pending is not None:
            if isinstance(chunk, Tensor) and chunk.dim() in (4, 5):
                frames = chunk[None] if chunk.dim() == 4 else chunk
                if (pending.shape[0], *pending.shape[2:], pending.dtype) != (
                    frames.shape[0],
                    *frames.shape[2:],
                    frames.dtype,
                ):
                    raise ValueError(
                        "resume: the state's stream had frames (B, 3, H, W) = "
                        f"{(pending.shape[0], *pending.shape[2:])} "
                        f"{pending.dtype}, these images have {(frames.shape[0], *frames.shape[2:])} {frames.dtype}"
                    )
                pending = pending.to(chunk.device)
            yield pending
            pending = None
        yield chunk


def stream_vggt(
    model: nn.Module,
    images,
    *,
    preset: str | None = None,
    chunk_size: int | None = None,
    retain_every: int | None = None,
    memory_budget: int | None = None,
    pose_window: int | None = None,
    resume: dict | None = None,
    output_device: torch.device | str | None = None,
    on_chunk=None,
    query_points: Tensor | None = None,
    store: str = "tokens",
    keep_outputs: bool = True,
    host_allocator=None,
    **options,
) -> StreamOutput:
    """Chunk-recursive inference (FlashVGGT sec. 3.3): frames in chunks, each chunk's global attention reading a
    per-layer memory of earlier chunks' descriptors. Returns a StreamOutput over `images` (`start`: the stream's index
    of their first frame) with pose_enc over every frame of the stream, cache_bytes, memory_tokens and state.

    model: a VGGT, patched or not; neither changed nor reconfigured (the stream runs the loop on private copies of its
        global blocks, which share every parameter, submodule and hook).
    images: (S, 3, H, W), (B, S, 3, H, W), or an iterable of chunks (B, s, 3, H, W) of any sizes, regrouped into chunks
        of `chunk_size` (default the preset's: 10; retain_every 5 for the paper, 1 for "release-stream"). Each layer's
        memory: `DescriptorCache` (no keyframes; frame-local layers keep none, dense ones every token); later chunks'
        frames take the other-frames slot.
    memory_budget: at most this many tokens in each layer's memory (None: unbounded); frame 0's are never evicted, past
        the budget the most redundant others go (DescriptorCache.evict).
    Outputs: the depth and point heads per chunk, to `output_device` (default: the images') and to `on_chunk(index,
        predictions)` with the chunk's online `pose_enc` (B, s, 9): the camera head over frame 0, the `pose_window`
        frames before the chunk (default all; POSE_WINDOW once a budget has bound) and the chunk. The result's pose_enc
        (and pose_enc_list) is the camera head over every frame. What on_chunk receives is its own (changing it changes
        nothing else). keep_outputs=False: per-frame outputs go to on_chunk only.
    store: "tokens" (pre-projection tokens, re-projected every chunk) or "kv" (keys/values).
    host_allocator: host_allocator(shape, dtype) -> a CPU tensor of that shape and dtype, for the outputs kept in host
        memory when the model is on CUDA and output_device is "cpu" (default: exact-size buffers page-locked until the
        call returns); e.g. numpy memory-mapped files for outputs larger than memory.
    resume: the `.state` of an earlier result (or of a chunk's predictions): `images` continue that stream exactly (pass
        the same options); a pending short last chunk is run again.
    options: ratio, resize, layers, other_layers, special_tokens, first_frame (see patch_vggt)."""
    if _exporting():
        raise ValueError(_NO_EXPORT["stream_vggt"])
    if query_points is not None:
        raise ValueError("stream_vggt does not support the tracking head: query_points must be None")
    if store not in DescriptorCache.STORES:
        raise ValueError(f"store must be one of {DescriptorCache.STORES}, got {store!r}")
    if "frames_per_chunk" in options:
        raise TypeError(
            "stream_vggt runs chunk by chunk already (chunk_size): frames_per_chunk is for patch_vggt and infer_vggt"
        )
    if no_keyframes := sorted(set(options) & {"keyframes", "keyframe_every", "min_keyframes", "keyframe_selector"}):
        raise TypeError(f"stream_vggt uses no keyframes (future frames are unknown); got {no_keyframes}")
    for arg, value, least in (("memory_budget", memory_budget, 1), ("pose_window", pose_window, 0)):
        if value is not None:
            _check_int(arg, value, least)
    if not isinstance(keep_outputs, bool):
        raise TypeError(f"keep_outputs must be a bool, got {type(keep_outputs).__name__}")
    inner, agg, output_device = _whole_model("stream_vggt", model, on_chunk, output_device)
    blocks, name = _targets(agg), "paper" if preset is None else preset
    base = PRESETS.get(name, {})
    chunk_size = _check_int(
        "chunk_size", chunk_size if chunk_size is not None else (base.get("chunk_size") or STREAM_CHUNK_SIZE), 1
    )
    retain_every = (
        retain_every if retain_every is not None else base.get("retain_every", DescriptorOptions.retain_every)
    )
    _check_int("retain_every", retain_every, 1)
    opts, modes = resolve_options(
        preset, {**options, "keyframes": False, "chunk_size": None, "retain_every": retain_every}, len(blocks)
    )
    _check_structure(agg)
    settings = {
        "preset": name,
        "chunk_size": chunk_size,
        "retain_every": retain_every,
        "store": store,
        "memory_budget": memory_budget,
        "pose_window": pose_window,
        "autocast": _autocast(agg.camera_token.device),
        **{k: opts[k] for k in ("ratio", "resize", "special_tokens", "first_frame")},
        "layers": list(modes),
    }
    model_info = {
        "width": int(agg.camera_token.shape[-1]),
        "global_layers": len(blocks),
        "patch_size": _patch_size(agg),
        "patch_start_idx": int(agg.patch_start_idx),
    }
    if resume is not None:
        _check_stream_state(resume, settings, model_info, agg.camera_token.device.type == "meta")
    chunks, total, skip = _stream_chunks(
        images, None if resume is None else resume["pending"], chunk_size, _patch_size(agg)
    )
    views = [_view(block, mode, opts, name) for block, mode in zip(agg.global_blocks, modes)]
    copies = _Copies(agg.camera_token.device, host_allocator)
    stream = _Stream(inner, agg, views, modes, settings, model_info, output_device, keep_outputs, total, skip, copies)
    try:
        with torch.no_grad():
            if (first := next(chunks, None)) is None:
                raise ValueError("images held no frames")
            stream.begin(first, resume)
            for chunk in itertools.chain([first], chunks):
                predictions = stream.step(chunk)
                if on_chunk is not None:  # its own copies, on the output device
                    predictions = stream.moved(predictions, chunk.device)
                    predictions._state = stream.own_state
                    try:
                        on_chunk(stream.index - 1, predictions)
                    finally:
                        predictions._state = _state_gone
            return stream.result()
    finally:
        stream.copies.finish()


def _autocast(device: torch.device) -> str | None:
    """The autocast dtype in force for `device` ("torch.bfloat16"), or None: a stream resumes under the autocast it ran
    with."""
    if device.type not in ("cpu", "cuda"):
        return None
    if hasattr(torch, "get_autocast_dtype"):  # torch >= 2.4
        enabled, dtype = torch.is_autocast_enabled(device.type), torch.get_autocast_dtype(device.type)
    elif device.type == "cpu":
        enabled, dtype = torch.is_autocast_cpu_enabled(), torch.get_autocast_cpu_dtype()
    else:
        enabled, dtype = torch.is_autocast_enabled(), torch.get_autocast_gpu_dtype()
    return str(dtype) if enabled else None


def _stream_chunks(images, pending, chunk_size: int, patch_size: int):
    """A stream's chunks (a resumed one's pending frames first), its new frames' count if known (a tensor), pending
    count."""
    total = None
    if isinstance(images, Tensor):
        _check_images(images, patch_size, batched=False)
        images = images[None] if images.dim() == 4 else images
        total = images.shape[1]
    if pending is None:
        return _as_chunks(images, chunk_size, patch_size), total, 0
    if not (isinstance(pending, Tensor) and pending.dim() == 5 and 0 < pending.shape[1] < chunk_size):
        raise ValueError(
            f"resume: the state's pending frames must be (B, n, 3, H, W) with 0 < n < chunk_size, got {_shape(pending)}"
        )
    if isinstance(images, Tensor):
        images = images.split(chunk_size, dim=1)  # regrouped with the pending frames a chunk at a time
    return _as_chunks(_after(pending, images), chunk_size, patch_size), total, pending.shape[1]


class _Stream:
    """One stream_vggt call: the loop over private copies of the global blocks, the layers' memories, cameras,
    outputs."""

    def __init__(
        self, model, agg, blocks, modes, settings, model_info, output_device, keep_outputs, total, skip, copies
    ):
        self.model, self.blocks, self.modes, self.settings, self.model_info = model, blocks, modes, settings, model_info
        self.view = _adopt(
            _shallow(agg), DescriptorAggregator
        )  # the loop, with the aggregator's own hooks; the model untouched
        self.chunk_size, self.retain_every = settings["chunk_size"], settings["retain_every"]
        self.store, self.budget, self.pose_window = (
            settings["store"],
            settings["memory_budget"],
            settings["pose_window"],
        )
        self.output_device, self.keep_outputs, self.total = output_device, keep_outputs, total
        self.skip = skip  # pending frames of a resumed stream, run again: reported by the stream that stopped
        self.outputs, self.done, self.saved = {}, 0, None  # done: new frames so far; saved: before a short last chunk
        self.copies = copies

    # -- the memory and the cameras, fresh or resumed --------------------------------------------------
    def begin(self, first: Tensor, resume) -> None:
        """Checks that need the first chunk (its shape), then the per-layer memories and cameras."""
        B, _, _, H, W = first.shape  # (checked by _check_images)
        p, psi = self.model_info["patch_size"], self.model_info["patch_start_idx"]
        self.shape, layout = {"batch": B, "height": H, "width": W}, FrameLayout(self.chunk_size, H // p, W // p, psi)
        if resume is not None and resume["input"] != self.shape:
            if not isinstance(had := resume["input"], Mapping):
                raise ValueError(
                    f"resume: the state's input must be a dict of batch, height and width, got {_shape(had)}"
                )
            raise ValueError(
                f"resume: the state's stream had (batch, height, width) = {tuple(had.get(k) for k in self.shape)}, "
                f"these images have {(B, H, W)}"
            )
        self.check_budget(layout)
        if resume is None:
            self.caches = [
                None if m == "frame" else DescriptorCache(self.every(m), self.store, self.budget) for m in self.modes
            ]
            self.seen, self.index = 0, 0  # frames and chunks before this call's first chunk
            self.cameras = _Cameras(self.window(), True, self.keep_outputs)
        else:
            positions = _positions(self.view, 1, layout, self.copies.device)[0]  # (the getter's device: it may cache)
            self.caches = _restore_caches(
                resume,
                [_block(b) for b in self.blocks],
                self.modes,
                self.retain_every,
                self.store,
                self.budget,
                B,
                layout,
                first.device,
                self.chunk_size,
                None if positions is None else positions[0].cpu(),
            )
            self.seen, self.index = resume["frames"] - self.skip, resume["chunks"]
            if self.index * self.chunk_size != self.seen:
                raise ValueError(
                    f"resume: the state's {self.index} chunks of {self.chunk_size} frames and {self.skip} pending "
                    f"frames do not make its {resume['frames']} frames: a damaged state"
                )
            if self.seen < 0 or any(c is not None and c.frames != self.seen for c in self.caches):
                raise ValueError(
                    f"resume: the state's memory has seen {[c.frames for c in self.caches if c is not None]} frames, "
                    f"expected {self.seen}"
                )
            if not isinstance(resume["cameras"], Mapping):
                raise ValueError(f"resume: the state's cameras must be a dict, got {_shape(resume['cameras'])}")
            self.cameras = _Cameras(
                self.window(), self.keep_outputs or not self.bound(), self.keep_outputs
            )  # every frame's until it binds
            self.cameras.bound = self.bound()
            self.cameras.restore(resume["cameras"], self.seen, 2 * self.model_info["width"], B, first.device)
        self.start = self.seen + self.skip  # the stream's index of this call's first new frame

    def every(self, mode: str) -> int:
        return 1 if mode == "dense" else self.retain_every

    def check_budget(self, layout: FrameLayout) -> None:
        if self.budget is None:
            return
        floors = [
            (DescriptorCache.smallest_budget(_block(b).attn, layout, self.chunk_size, self.every(m)), i)
            for i, (b, m) in enumerate(zip(self.blocks, self.modes))
            if m != "frame"
        ]
        need, layer = max(floors, key=lambda f: f[0], default=(0, None))
        if self.budget < need:
            raise ValueError(
                f"memory_budget={self.budget} is smaller than global layer {layer}'s memory after one chunk "
                f"({need} tokens: frame 0's anchor and the units a chunk of {self.chunk_size} frames retains at "
                f"{self.shape['height']}x{self.shape['width']}); pass memory_budget >= {need}"
            )

    def bound(self) -> bool:  # the memory budget has bound (evicted) in some layer
        return any(c is not None and c.evictions > 0 for c in self.caches)

    def window(self) -> int | None:
        """The online pose window: the one given; by default every earlier frame until the budget binds, POSE_WINDOW
        after."""
        return self.pose_window if self.pose_window is not None else (POSE_WINDOW if self.bound() else None)

    # -- one chunk --------------------------------------------------------------------------------
    def step(self, chunk: Tensor) -> StreamOutput:
        """The chunk through the loop (reading and extending the memories), its heads and online poses: its
        predictions."""
        s = chunk.shape[1]
        if s < self.chunk_size:  # the last chunk: a resumed stream runs it again with the frames that follow
            self.saved = self.snapshot(chunk.clone())
        tokens, psi = self.view(chunk, _call=_Call(self.blocks, caches=self.caches, first=self.seen == 0))
        cams = tokens[-1][
            :, :, :1
        ].clone()  # (B, s, 1, 2C): what the camera head reads; a copy, not a view of the layer
        if self.cameras.first is not None and self.cameras.first.dtype != cams.dtype:
            raise ValueError(
                f"resume: the state's camera tokens are {self.cameras.first.dtype}, this stream's {cams.dtype}"
            )
        if not self.cameras.bound and self.bound():
            self.cameras.bind(self.window())  # this chunk's retention evicted for the first time
        predictions = StreamOutput(_dense_heads(self.model, tokens, chunk, psi))  # on the device: moved by keep / moved
        del tokens
        before = (
            [] if self.cameras.first is None else [self.cameras.first, self.cameras.recent]
        )  # frame 0's, the later ones'
        if (poses := _camera(self.model, torch.cat([*before, cams], dim=1), len(self.blocks))) is not None:
            predictions["pose_enc"] = poses[-1][
                :, -s:
            ]  # online: frame 0, the frames before the chunk (or the window), the chunk
        self.cameras.add(cams)
        predictions.cache_bytes, predictions.memory_tokens, predictions.start = *self.sizes(), self.seen
        self.keep(predictions, s, chunk.device)
        self.seen, self.index = self.seen + s, self.index + 1
        return predictions

    def keep(self, predictions: StreamOutput, s: int, device) -> None:
        """The chunk's per-frame outputs, copied (never aliasing on_chunk's) into the result on the output device,
        unblocking."""
        drop, device = (
            min(self.skip, s),
            self.output_device or device,
        )  # pending frames run again: not this call's outputs
        for key, value in predictions.items() if self.keep_outputs else ():
            value = value[:, drop:]
            if key == "pose_enc" or value.shape[1] == 0:  # the whole stream's pose_enc comes at the end
                continue
            if self.total is None:  # frames of unknown number: concatenated at the end
                moved = self.copies.to(value, device)
                self.outputs.setdefault(key, []).append(moved.clone() if moved is value else moved)
                continue
            if key not in self.outputs:  # known number: written in place, no second copy
                shape, host = (
                    (value.shape[0], self.total, *value.shape[2:]),
                    self.copies.cuda and torch.device(device).type == "cpu",
                )
                self.outputs[key] = (
                    self.copies.host(shape, value.dtype) if host else value.new_empty(shape, device=device)
                )
            self.copies.download(value, self.outputs[key][:, self.done : self.done + value.shape[1]])
        self.skip, self.done = self.skip - drop, self.done + s - drop

    def moved(self, predictions: StreamOutput, device) -> StreamOutput:
        """The chunk's predictions on the output device, for on_chunk (the copies to the host waited for)."""
        out = StreamOutput(
            {k: _compact(self.copies.to(v, self.output_device or device), v) for k, v in predictions.items()}
        )
        out.cache_bytes, out.memory_tokens, out.start = (
            predictions.cache_bytes,
            predictions.memory_tokens,
            predictions.start,
        )
        self.copies.wait()
        return out

    def state(self) -> dict:
        """The state of the stream stopped after the chunk just run (before it, if it is pending), as a plain dict (what
        `stream_vggt(..., resume=)` continues from), from what the stream holds now: nothing is kept per chunk to make
        it."""
        memory, mark, pending, frames, chunks = self.saved if self.saved is not None else self.snapshot(None)
        frames += 0 if pending is None else pending.shape[1]
        return {
            "format": _STREAM_STATE[0],
            "version": _STREAM_STATE[1],
            "options": dict(self.settings),
            "model": dict(self.model_info),
            "input": dict(self.shape),
            "frames": frames,
            "chunks": chunks,
            "pending": pending,
            "memory": memory,
            "cameras": self.cameras.state(mark),
        }

    def own_state(self) -> dict:
        """`state`, with copies of the tensors the stream goes on with (its memories, camera tokens): the caller's
        own."""
        return _copied(self.state())

    def snapshot(self, pending: Tensor | None) -> tuple:
        """(each layer's memory state, the cameras' mark, pending frames, frames seen, chunks run): where a state
        resumes."""
        return (
            [None if c is None else c.state() for c in self.caches],
            self.cameras.mark(),
            pending,
            self.seen,
            self.index,
        )

    def sizes(self) -> tuple[int, tuple]:
        """(cache_bytes, memory_tokens): the memories' bytes, and each layer's tokens (0 for a frame-local layer)."""
        return sum(c.nbytes for c in self.caches if c is not None), tuple(
            0 if c is None else len(c) for c in self.caches
        )

    # -- the end ----------------------------------------------------------------------------------
    def result(self) -> StreamOutput:
        if self.done == 0:
            raise ValueError("images held no frames")
        result = StreamOutput()
        if self.cameras.keep_all:
            cam_tokens = torch.cat(self.cameras.all, dim=1)  # (B, S, 1, 2C): every frame of the stream
            result.update(
                _poses(self.model, cam_tokens, len(self.blocks), self.copies, self.output_device or cam_tokens.device)
            )
        for key, values in self.outputs.items():
            result[key] = (
                values if self.total is not None else values[0] if len(values) == 1 else torch.cat(values, dim=1)
            )
        result.cache_bytes, result.memory_tokens, result.start = *self.sizes(), self.start
        result._state = self.state()  # a plain dict: the result holds nothing of the stream (model, block copies)
        return result


def _compact(moved: Tensor, value: Tensor) -> Tensor:
    """`moved` (value on the output device) as a tensor of its own: a copy where it is value itself (a view of a head's
    output, whose storage holds more: saved, it would save all of it)."""
    return moved.clone() if moved is value else moved


def _copied(value):
    """value with every tensor in its dicts and lists cloned."""
    if isinstance(value, Tensor):
        return value.clone()
    if isinstance(value, dict):
        return {k: _copied(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_copied(v) for v in value)
    return value


# -- bounded-memory inference: the same loop, layer-major, frames in chunks ---------------------------------
INTERMEDIATES = ("device", "cpu", "recompute")


def infer_vggt(
    model: nn.Module,
    images: Tensor,
    *,
    frames_per_chunk: int = 32,
    intermediates: str = "device",
    output_device: torch.device | str | None = None,
    on_chunk=None,
    query_points: Tensor | None = None,
    host_allocator=None,
) -> dict:
    """One full-context forward of a VGGT model in bounded memory, under torch.no_grad(): the predictions (every key) of
    `model(images)`. model: a VGGT, patched or not (dense global attention); neither changed nor reconfigured. images:
    (S, 3, H, W) or (B, S, 3, H, W), on any device (each chunk is moved to the model's). The loop is layer-major: per
    layer, the frames `frames_per_chunk` at a time against the layer's whole key/value set, the residual stream
    (B, S, P, C) updated in place; the encoder and the depth and point heads per chunk (outputs to `output_device`,
    default the images' device, and to `on_chunk(index, predictions)` as they exist), the camera head once over every
    frame.
    intermediates: where the heads' layer outputs live: "device", "cpu" (host memory, pinned on CUDA, moved chunk by
    chunk) or "recompute" (nowhere: pass 1 stores each global layer's key/value set before projection, pass 2 reruns
    each chunk through every layer against them and runs the heads: twice the aggregator's compute).
    host_allocator: host_allocator(shape, dtype) -> a CPU tensor of that shape and dtype, for every buffer kept in host
    memory (intermediates="cpu", and the outputs when the model is on CUDA and output_device is "cpu"); default:
    exact-size buffers, page-locked on CUDA until the call returns."""
    if _exporting():
        raise ValueError(_NO_EXPORT["infer_vggt"])
    if query_points is not None:
        raise ValueError("infer_vggt does not support the tracking head: query_points must be None")
    _check_int("frames_per_chunk", frames_per_chunk, 1)
    if intermediates not in INTERMEDIATES:
        raise ValueError(f"intermediates must be one of {INTERMEDIATES}, got {intermediates!r}")
    inner, agg, output_device = _whole_model("infer_vggt", model, on_chunk, output_device)
    _check_images(images, _patch_size(agg), batched=False)
    images = images[None] if images.dim() == 4 else images
    _check_structure(agg)
    if (config := agg.__dict__.get(_STATE)) is not None and config.group is not None:
        raise ValueError(
            "infer_vggt runs in one process: this model is patched with a process_group (patch it without one)"
        )
    args = (inner, agg, config, images, frames_per_chunk, intermediates, output_device, on_chunk, host_allocator)
    run = _Inference(*args)
    try:
        with torch.no_grad():
            return run.run()
    finally:
        run.copies.finish()  # (the copies to the host complete, page-locked memory given back)


class _Inference:
    """One infer_vggt call: the loop layer-major over private copies of the global blocks, the residual stream in
    place."""

    def __init__(self, model, agg, config, images, chunk, mode, output_device, on_chunk, host_allocator):
        self.model, self.agg, self.images, self.mode, self.on_chunk, self.chunk = (
            model,
            agg,
            images,
            mode,
            on_chunk,
            chunk,
        )
        self.device = agg.camera_token.device
        self.out_device = output_device if output_device is not None else images.device
        self.copies = _Copies(self.device, host_allocator)
        (B, S, _, H, W), p = images.shape, _patch_size(agg)
        self.B, self.S, self.layout = B, S, FrameLayout(S, H // p, W // p, int(agg.patch_start_idx))
        self.P = self.layout.tokens_per_frame
        self.chunks = [(start, min(start + chunk, S)) for start in range(0, S, chunk)]
        if config is not None:
            opts, modes, preset, self.wanted = config.options, config.modes, config.preset, config.call(agg).keyframes
        else:  # unpatched: dense global attention
            opts, modes, preset, self.wanted = {}, ["dense"] * len(agg.global_blocks), None, None
        self.blocks = [_view(block, mode, opts, preset) for block, mode in zip(agg.global_blocks, modes)]
        for i, view in enumerate(self.blocks):
            if _block(view).attn._forward_pre_hooks or _block(view)._forward_pre_hooks:
                warnings.warn(
                    f"infer_vggt: global block {i} or its attention has forward pre-hooks: they see each chunk, while "
                    "the layer's key/value set is built from the block's input without them; if they change the "
                    "input, the predictions differ from model(images)",
                    stacklevel=3,
                )
        hooked = [m for b in [*agg.frame_blocks, *agg.global_blocks] for m in (b, _block(b), _block(b).attn)]
        if mode == "recompute" and any(m._forward_pre_hooks or m._forward_hooks for m in hooked):
            warnings.warn(
                "infer_vggt(intermediates='recompute'): a frame or global block or its attention has forward hooks: "
                "they run twice (the aggregator runs twice); if they change their inputs in place (the positions, "
                "say), the predictions differ from model(images)",
                stacklevel=3,
            )
        self.depth, self.keep = len(self.blocks), sorted(_cached_layers(agg))
        self.order = [
            step for steps, _ in _layers(agg) for step in steps
        ]  # (kind, block index) in the aggregator's order
        rows, tiled = _positions(agg, B * S, self.layout, self.device)  # (B*S, P, 2)
        self.positions = rows
        self.pos_all = None if rows is None else rows.view(B, S * self.P, 2)
        self.rope_map = _rope_map(agg, rows, tiled) if len(self.chunks) > 1 else None  # the rope's work once

    # -- pieces ---------------------------------------------------------------------------------
    def upload(self, start: int, stop: int) -> Tensor:
        return self.copies.upload(self.images[:, start:stop])

    def layer(self, kind: str, i: int, x: Tensor, offset: int, kv: KeyValues | None):
        """Block i of `kind` on x (B, n, P, C), the sequence's frames from `offset`, `chunk` frames at a time: yields
        (start, stop, output (B, stop - start, P, C')), start and stop counted in x."""
        (B, n, P, C), rope_map = x.shape, _current(self.rope_map, self.positions)
        pos = None if self.pos_all is None else _frames(self.pos_all, offset, offset + n, self.S)  # (a view when B = 1)
        if kind == "global":
            layout = FrameLayout(n, self.layout.height, self.layout.width, self.layout.patch_start_idx)
            flat = x.view(B, n * P, C)
            for start, stop, y in _global_chunks(self.blocks[i], flat, pos, layout, self.chunk, kv, offset, rope_map):
                yield start, stop, y.view(B, stop - start, P, -1)
            return
        block = _with_rope(self.agg.frame_blocks[i], rope_map)
        for start in range(0, n, self.chunk):
            stop = min(start + self.chunk, n)
            chunk_pos = None if pos is None else _frames(pos, start, stop, n)
            rows = None if pos is None else chunk_pos.reshape(-1, P, 2)
            y = block(x[:, start:stop].reshape(-1, P, C), pos=rows)
            if rows is not None and B > 1 and stop - start < n:  # rows is a copy: what a hook changed in place
                chunk_pos.copy_(rows.view(chunk_pos.shape))  # goes back, as model(images) keeps it
            yield start, stop, y.view(B, stop - start, P, -1)

    def key_values(self, i: int, x: Tensor, keyframes) -> KeyValues | None:
        """Global layer i's key/value set over the whole residual stream x (B, S, P, C), before projection."""
        block = _block(self.blocks[i])
        if block.attn.mode == "frame":
            return None
        flat = x.view(x.shape[0], -1, x.shape[-1])
        kv = block.key_values(flat, self.pos_all, self.layout, keyframes, None, self.chunk, project=False)
        if _storage_key(kv.tokens) == _storage_key(x):  # never alias x, which the layer overwrites
            kv = kv._replace(tokens=kv.tokens.clone())
        return kv

    def project(self, i: int, kv: KeyValues | None) -> KeyValues | None:
        return None if kv is None else _block(self.blocks[i]).attn.project_key_values(kv, self.chunk * self.P)

    # -- the run --------------------------------------------------------------------------------
    def run(self) -> dict:
        B, S, P, x, means = self.B, self.S, self.P, None, []
        for (start, stop), images in zip(self.chunks, self.copies.ahead(self.upload, self.chunks)):  # the encoder
            tokens, patches = _embed(self.agg, images, start == 0)
            if x is None:
                x = tokens.new_empty((B, S, P, tokens.shape[-1]))
            x[:, start:stop] = tokens
            if self.wanted is not None:
                means.append(_features(patches))
        keyframes = _keyframes(self.wanted, torch.cat(means, dim=1), None) if means else None
        del means
        recompute = self.mode == "recompute"
        stores = [None] * self.depth  # recompute: each global layer's key/value set, before projection
        kept = {}  # layer -> [frame half, global half]: (B, S, P, C) on the device, (S, B, P, C) on the host
        cams, last = None, self.depth - 1  # cams (B, S, 1, 2C): the last layer's camera tokens, for the camera head
        for kind, i in self.order:
            kv = self.key_values(i, x, keyframes) if kind == "global" else None
            if recompute and kind == "global":
                stores[i] = kv
            kv, half = self.project(i, kv), 0 if kind == "frame" else 1
            for start, stop, y in self.layer(kind, i, x, 0, kv):
                if y.dtype != x.dtype:
                    x = x.to(y.dtype)
                x[:, start:stop] = y
                if not recompute and i in self.keep:
                    self.keep_half(kept, i, half, start, stop, y)
                if not recompute and i == last:  # the camera tokens: this half of cams
                    if cams is None:
                        cams = y.new_empty((B, S, 1, 2 * y.shape[-1]))
                    cams[:, start:stop, :, half * y.shape[-1] : (half + 1) * y.shape[-1]] = y[:, :, :1]
            del kv
        del x
        outputs, host = {}, self.copies.cuda and torch.device(self.out_device).type == "cpu"

        def load(a: int, b: int) -> tuple:
            """On the side stream: the images, and the layer outputs from the host ("cpu")."""
            layers = [self.bring_back(kept[i], a, b) for i in self.keep] if self.mode == "cpu" else None
            return self.upload(a, b), layers

        loads = self.copies.ahead(load, self.chunks)  # (next(), not zip: a zip's reused tuple would keep a third chunk)
        for index, (start, stop) in enumerate(self.chunks):
            images, kept_layers = next(loads)
            if recompute:
                tokens_list, cam = self.rerun(images, start, stores)
                if cams is None:
                    cams = cam.new_empty((B, S, *cam.shape[2:]))
                cams[:, start:stop] = cam
            else:
                tokens_list, tokens = [None] * self.depth, None
                kept_layers = kept_layers or [self.bring_back(kept[i], start, stop) for i in self.keep]
                for layer, tokens in zip(self.keep, kept_layers):
                    tokens_list[layer] = tokens
            predictions = _dense_heads(self.model, tokens_list, images, self.layout.patch_start_idx)
            for key, value in predictions.items():  # to the outputs (on the host: page-locked, without blocking)
                if key not in outputs:
                    shape = (value.shape[0], S, *value.shape[2:])
                    on_host = self.copies.host(shape, value.dtype) if host else None
                    outputs[key] = on_host if host else value.new_empty(shape, device=self.out_device)
                self.copies.download(value, outputs[key][:, start:stop])
            if self.on_chunk is not None:  # its own copies, on the output device
                if host:
                    self.copies.wait()
                    own = {k: outputs[k][:, start:stop].clone() for k in predictions}
                else:
                    own = {k: v.to(self.out_device) for k, v in predictions.items()}
                self.on_chunk(index, own)
            # before the chunk after next loads
            images = kept_layers = tokens_list = tokens = predictions = value = own = None
        stores.clear(), kept.clear()  # (before the camera head: every layer's outputs freed)
        return {**_poses(self.model, cams, self.depth, self.copies, self.out_device), **outputs, "images": self.images}

    def keep_half(self, kept: dict, layer: int, half: int, start: int, stop: int, y: Tensor) -> None:
        halves, device = kept.setdefault(layer, [None, None]), self.mode == "device"
        if halves[half] is None:  # in host memory frame-major, so that a chunk is one contiguous block
            shape = (self.B, self.S, *y.shape[2:]) if device else (self.S, self.B, *y.shape[2:])
            halves[half] = y.new_empty(shape) if device else self.copies.host(shape, y.dtype)
        if device:
            halves[half][:, start:stop] = y
        else:
            self.copies.download(y.transpose(0, 1), halves[half][start:stop])

    def bring_back(self, halves: list, start: int, stop: int) -> Tensor:
        """The chunk's layer output cat(frame, global) (B, n, P, 2C) on the device."""
        if self.mode == "device":
            return _joined(halves[0][:, start:stop], halves[1][:, start:stop])
        frame, global_ = [self.copies.upload(h[start:stop]).transpose(0, 1) for h in halves]
        return _joined(frame, global_)

    def rerun(self, images: Tensor, start: int, stores: list) -> tuple[list, Tensor]:
        """`images` (frames from `start`) through every layer against the stored key/value sets: heads' inputs, camera
        tokens."""
        x, _ = _embed(self.agg, images, start == 0)
        tokens_list, halves, cam, last = [None] * self.depth, {}, None, self.depth - 1
        for kind, i in self.order:
            kv = self.project(i, stores[i]) if kind == "global" else None
            ((_, _, x),) = self.layer(kind, i, x, start, kv)  # (a chunk: one piece)
            if i not in self.keep and i != last:
                continue
            pair = halves.setdefault(i, [None, None])
            pair[0 if kind == "frame" else 1] = x
            if pair[0] is not None and pair[1] is not None:
                full = _joined(*halves.pop(i))  # (B, n, P, 2C)
                if i in self.keep:
                    tokens_list[i] = full
                if i == last:
                    cam = full[:, :, :1]
        return tokens_list, cam


def _storage_key(t: Tensor):
    try:
        return t.untyped_storage()._cdata  # the StorageImpl's address: shared by views (unique on meta too)
    except Exception:  # noqa: BLE001  (tensor subclasses and fake tensors without a plain storage)
        return None


# -- copies between host and device ---------------------------------------------------------------------------
class _Copies:
    """One call's copies between the host and `device`. On CUDA they do not block and run on a side stream, ordered by
    events, so that they overlap compute: uploads from page-locked memory, issued a chunk ahead (`ahead`); downloads
    into host buffers the library page-locks at their exact size (`host`, cudaHostRegister: no power-of-two rounding, no
    pinned cache) and releases in `finish`, which waits once for the copies to the host. Elsewhere plain copies
    (emulated CUDA: the CUDA path without streams)."""

    def __init__(self, device: torch.device, allocator=None):
        if allocator is not None and not callable(allocator):
            raise TypeError(
                f"host_allocator must be None or a function (shape, dtype) -> tensor, got {type(allocator).__name__}"
            )
        self.device, self.cuda, self.allocator = device, device.type == "cuda", allocator
        self.side = torch.cuda.Stream(device) if self.cuda and torch.cuda.is_available() else None
        self.registered, self.pending = [], False  # page-locked host buffers; copies to the host issued, not waited for
        self.spans = []  # the caller's host buffers' memory: (first byte, byte after the last)

    def _stream(self):
        return contextlib.nullcontext() if self.side is None else torch.cuda.stream(self.side)

    def host(self, shape: tuple, dtype: torch.dtype) -> Tensor:
        """A host buffer: the caller's allocator's, or exact-size (page-locked on CUDA until `finish`; meta for a meta
        model)."""
        if self.allocator is not None:
            return self._allocated(tuple(shape), dtype)
        if self.device.type == "meta":
            return torch.empty(shape, dtype=dtype, device="meta")
        t = torch.empty(shape, dtype=dtype)
        if (
            self.side is not None
            and t.numel()
            and int(torch.cuda.cudart().cudaHostRegister(t.data_ptr(), t.nbytes, 0)) == 0
        ):
            self.registered.append(t)
        return t

    def _allocated(self, shape: tuple, dtype: torch.dtype) -> Tensor:
        """The caller's buffer, checked: a contiguous host tensor of `shape` and `dtype`, sharing no memory with the
        call's other buffers (each is written on its own)."""
        t = self.allocator(shape, dtype)
        host = "meta" if self.device.type == "meta" else "cpu"  # (a meta model's host buffers are meta too)
        if not isinstance(t, Tensor) or tuple(t.shape) != shape or t.dtype != dtype or t.device.type != host:
            got = f"{tuple(t.shape)} {t.dtype} on {t.device}" if isinstance(t, Tensor) else type(t).__name__
            raise ValueError(
                f"host_allocator{(shape, dtype)} must return a {host} tensor of that shape and dtype, got {got}"
            )
        if not t.is_contiguous():
            raise ValueError(
                f"host_allocator{(shape, dtype)} must return a contiguous tensor, got strides {t.stride()}"
            )
        if host == "cpu" and t.numel():
            span = (t.data_ptr(), t.data_ptr() + t.numel() * t.element_size())
            if any(a < span[1] and span[0] < b for a, b in self.spans):
                raise ValueError(
                    f"host_allocator{(shape, dtype)} returned memory that an earlier buffer of this call holds: "
                    "each buffer must be its own"
                )
            self.spans.append(span)
        return t

    def upload(self, t: Tensor) -> Tensor:
        """t on the device; from the host on CUDA through page-locked memory, without blocking."""
        if not self.cuda or t.device.type != "cpu":
            return t.to(self.device)
        if self.side is not None and not t.is_pinned():
            t = torch.empty(t.shape, dtype=t.dtype, pin_memory=True).copy_(t)
        return t.to(self.device, non_blocking=True)

    def ahead(self, load, bounds):
        """load(start, stop) of each chunk on the side stream, the next issued before this one is yielded (waited for
        alone)."""
        pending = None
        for bound in [*bounds, None]:
            issued = None
            if bound is not None:
                with self._stream():
                    issued = (load(*bound), None if self.side is None else torch.cuda.Event())
                    if issued[1] is not None:
                        issued[1].record(self.side)
            if pending is not None:
                yield self._ready(*pending)  # (no reference kept here: two chunks' loads live at most)
            pending = issued

    def _ready(self, out, event):
        if event is not None:
            current = torch.cuda.current_stream(self.device)
            current.wait_event(event)
            for u in [
                u
                for t in (out if isinstance(out, (list, tuple)) else [out])
                for u in (t if isinstance(t, list) else [t])
            ]:
                if isinstance(u, Tensor) and u.is_cuda:
                    u.record_stream(current)  # made on the side stream, used on this one
        return out

    def download(self, value: Tensor, out: Tensor) -> None:
        """out (host) <- value (device): on CUDA after the compute so far, without blocking (valid after `wait`)."""
        if not (self.cuda and value.device.type == "cuda" and out.device.type == "cpu"):
            out.copy_(value)
            return
        if self.side is not None:
            self.side.wait_stream(torch.cuda.current_stream(self.device))
            value.record_stream(self.side)
        with self._stream():
            out.copy_(value, non_blocking=True)
        self.pending = True

    def to(self, value: Tensor, device) -> Tensor:
        """value on `device`: to the host through page-locked memory, without blocking (valid after `wait`)."""
        if not (self.cuda and value.device.type == "cuda" and torch.device(device).type == "cpu"):
            return value.to(device)
        out = torch.empty(value.shape, dtype=value.dtype, pin_memory=self.side is not None)
        self.download(value, out)
        return out

    def wait(self) -> None:
        """The host waits for the copies to the host issued so far: one event (none issued: no wait)."""
        if self.pending and self.side is not None:
            event = torch.cuda.Event()
            event.record(self.side)
            event.synchronize()
        self.pending = False

    def finish(self) -> None:
        """Wait for the copies, then give the page-locked host buffers back as ordinary memory."""
        self.pending = self.pending or bool(self.registered)
        self.wait()
        for t in self.registered:
            torch.cuda.cudart().cudaHostUnregister(t.data_ptr())
        self.registered = []
