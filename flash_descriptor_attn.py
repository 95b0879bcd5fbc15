"""Compressed descriptor attention (FlashVGGT, sec. 3.2) as a drop-in for VGGT's global attention.

VGGT's global attention is dense over every token of every frame: O((S*P)^2). Descriptor attention keeps every token as
a query but attends to a compact key/value set, gathered before the key/value projection: per frame its special tokens
and its patch grid resized r times smaller (descriptors), and frame 0's (the world frame's) and k-means keyframes' patch
tokens at full resolution (`DescriptorAttention`). Streaming (sec. 3.3): `DescriptorCache`; sequence parallelism:
`SequenceShard`. Exactly the parameters of VGGT's `Attention` (queries: qkv's first C channels, keys/values the
last 2C); qkv, proj called as modules (LoRA, quantised, FP8 take part). ratio=1 is dense attention. Torch only: copy
this file.
"""

from __future__ import annotations

import contextlib
import copy
import math
import operator
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch
import torch.distributed
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "FrameLayout",
    "SequenceShard",
    "DescriptorAttention",
    "DescriptorCache",
    "DescriptorOptions",
    "KeyValues",
    "RopeMap",
    "select_keyframes",
    "choose_keyframes",
    "num_keyframes",
    "keyframe_slots",
    "gather_frames",
    "KMEANS_ITERS",
    "TIE_TOLERANCE",
    "MODES",
    "RESIZE_MODES",
]

KMEANS_ITERS = 20  # fixed Lloyd iteration count: no data-dependent stopping, no host sync
TIE_TOLERANCE = 1e-5  # k-means: distances this close (relative to the features' RMS norm) are ties
MODES = ("descriptor", "dense", "frame")
RESIZE_MODES = ("bilinear", "nearest", "area")


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int >= {minimum}, got {type(value).__name__} {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def _integer(value):
    """A Python int for integer scalars of other libraries (numpy's); anything else (bools, tensors, SymInts) as it
    is."""
    if isinstance(value, (bool, int, Tensor, torch.SymInt)) or not hasattr(value, "__index__"):
        return value
    return operator.index(value)


def _check_choice(name: str, value, choices: tuple) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


def _wide(dtype: torch.dtype) -> torch.dtype:
    return torch.promote_types(dtype, torch.float32)


def _shape(t) -> object:
    return tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__


@dataclass(frozen=True)
class FrameLayout:
    """How a sequence (B, S*P, C) splits into frames: frames S (with a shard, this process's), the patch grid height x
    width, and patch_start_idx special tokens (camera + registers, 5 in VGGT) before each frame's h*w patch tokens.
    max_frames: for one graph that serves any S up to it (torch.export): the keyframes then fill
    num_keyframes(max_frames) slots, those beyond num_keyframes(S) masked (`keyframe_slots`); None: S's own count."""

    frames: int
    height: int
    width: int
    patch_start_idx: int
    max_frames: int | None = None

    def __post_init__(self):
        for name, minimum in (("height", 1), ("width", 1), ("patch_start_idx", 0)):
            _check_int(f"FrameLayout.{name}", getattr(self, name), minimum)
        if not isinstance(self.frames, torch.SymInt):  # (torch.export's frame count stays symbolic)
            _check_int("FrameLayout.frames", self.frames, 1)
        if self.max_frames is not None:
            _check_int("FrameLayout.max_frames", self.max_frames, 1)
            if isinstance(self.frames, int) and self.frames > self.max_frames:
                raise ValueError(f"FrameLayout.frames must be <= max_frames={self.max_frames}, got {self.frames}")

    @property
    def tokens_per_frame(self) -> int:  # P
        return self.patch_start_idx + self.height * self.width


# -- the options: one definition, with the paper's values as defaults -----------------------------------
@dataclass(frozen=True)
class DescriptorOptions:
    """DescriptorAttention's options (meanings there), the paper's values as defaults; checked when made (errors name
    them)."""

    mode: str = "descriptor"
    ratio: int = 4
    resize: str = "bilinear"
    keyframe_every: int = 200
    min_keyframes: int = 1
    keyframe_selector: object = None
    special_tokens: bool = True
    first_frame: bool = True
    keyframes: bool = True
    chunk_size: int | None = None
    retain_every: int = 5

    def __post_init__(self):
        _check_choice("mode", self.mode, MODES)
        _check_int("ratio", self.ratio, 1)
        _check_choice("resize", self.resize, RESIZE_MODES)
        _check_int("keyframe_every", self.keyframe_every, 1)
        _check_int("min_keyframes", self.min_keyframes, 1)
        if self.keyframe_selector is not None and not callable(self.keyframe_selector):
            raise TypeError(
                "keyframe_selector must be None or a callable (frame_features, k) -> (B, k), got "
                f"{self.keyframe_selector!r}"
            )
        if self.chunk_size is not None:
            _check_int("chunk_size", self.chunk_size, 1)
        _check_int("retain_every", self.retain_every, 1)
        for flag in ("special_tokens", "first_frame", "keyframes"):
            if not isinstance(value := getattr(self, flag), bool):
                raise TypeError(f"{flag} must be a bool, got {type(value).__name__} {value!r}")

    @classmethod
    def names(cls) -> tuple:
        return tuple(f.name for f in fields(cls))

    def as_dict(self) -> dict:
        return {name: getattr(self, name) for name in self.names()}


def num_keyframes(frames: int, keyframe_every: int, min_keyframes: int = 1) -> int:
    """k = min(S // keyframe_every, S - 1), or 0 when S // keyframe_every < min_keyframes (1: the paper, one keyframe
    per `keyframe_every` frames, never frame 0; 2: the official release, none until there are two). frames: S >= 0 (a
    symbolic size under torch.compile too); keyframe_every, min_keyframes >= 1, as the options."""
    frames, keyframe_every, min_keyframes = (_integer(v) for v in (frames, keyframe_every, min_keyframes))
    if not isinstance(frames, torch.SymInt):
        _check_int("frames", frames, 0)
    _check_int("keyframe_every", keyframe_every, 1)
    _check_int("min_keyframes", min_keyframes, 1)
    k = frames // keyframe_every
    return 0 if k < min_keyframes else min(k, frames - 1)


def keyframe_slots(frames, max_frames: int, keyframe_every: int, min_keyframes: int = 1, device=None) -> Tensor:
    """(K,) bool, K = num_keyframes(max_frames, ...): which of a graph's K keyframe slots hold a keyframe at `frames`
    frames, the first num_keyframes(frames, ...), computed with no branch on `frames` (a symbolic size under
    torch.export: one graph on both sides of a keyframe boundary)."""
    K = num_keyframes(max_frames, keyframe_every, min_keyframes)
    j = torch.arange(K, device=device)
    enough = torch.full_like(j, min_keyframes * keyframe_every) <= frames  # frames // keyframe_every >= min_keyframes
    return ((j + 1) * keyframe_every <= frames) & (j + 2 <= frames) & enough  # j < frames // every, j < frames - 1


# -- a layer's key/value set, built once per forward and attended a chunk of queries at a time --------
class KeyValues(NamedTuple):
    """A global layer's key/value set for one forward (`DescriptorAttention.key_values`), attended by any frames'
    queries, a chunk at a time. tokens, pos: before projection, (B, L, C), (B, L, 2) or None; k, v: projected, normed,
    rotated, (B, heads, L, D) (None until `project_key_values`); frames, unit: S, U; grid: (height, width,
    patch_start_idx), which the queries' layout must share; anchor: None for one-forward attention ([every unit, frame
    0's and the keyframes' patches]), with chunk_size the count of anchor tokens (frame 0's patches) before the S units;
    mask: (L,) bool, the keys that count (None: all), False for empty keyframe slots (`FrameLayout.max_frames`) (a
    NamedTuple: torch.compile builds it)."""

    tokens: Tensor | None
    pos: Tensor | None
    k: Tensor | None
    v: Tensor | None
    frames: int
    unit: int
    anchor: int | None = None
    grid: tuple | None = None
    mask: Tensor | None = None


# -- the rope as a linear map per position: one call of the rope a forward, not one a chunk -------------------
class RopeMap(nn.Module):
    """A rope applied to whole frames' tokens as one linear map per position (a bmm), for frames that all have the
    same positions: `positions` (P, 2), one frame's. Row j of the map at position p is rope(e_j) at p, computed by one
    call of the rope per dtype on a basis of every (position, channel). Exact for a rope that is linear in the tokens
    (every rotary embedding is). The chunked modes make it once a forward and hand it to each block as an argument,
    in place of a call of the rope per chunk (upstream's reads positions.max() on the host at every call).

        rope_map = RopeMap(model.aggregator.rope, positions[0])
        rotated = rope_map.rotate(q)  # q (B, heads, n*P, D): n whole frames
    """

    def __init__(self, rope: nn.Module, positions: Tensor):
        super().__init__()
        if not isinstance(positions, Tensor) or positions.dim() != 2 or positions.shape[-1] != 2:
            raise ValueError(f"positions must be one frame's (P, 2) positions, got {_shape(positions)}")
        self.rope, self.maps = rope, {}
        self.positions = positions.clone()  # its own: an in-place edit of the caller's cannot change the map

    @property
    def tokens_per_frame(self) -> int:
        return self.positions.shape[0]

    def _map(self, dtype: torch.dtype, D: int, device) -> Tensor:
        """(P, D, D) in `dtype`: the rope of every basis vector e_j at every position p."""
        # (a map made in inference mode cannot enter autograd; torch.compile traces no inference-mode query)
        inference = not torch.compiler.is_compiling() and torch.is_inference_mode_enabled()
        key = (dtype, D, device, inference)
        if key not in self.maps:
            P = self.tokens_per_frame
            basis = torch.eye(D, dtype=dtype, device=device).repeat(P, 1)[None, None]  # (1, 1, P*D, D)
            positions = self.positions.to(device).repeat_interleave(D, dim=0)[None]  # (1, P*D, 2)
            self.maps[key] = self.rope(basis, positions).reshape(P, D, D)  # (autocast off: see rotate)
        return self.maps[key]

    def check(self, positions: Tensor) -> None:
        """That positions (..., n*P, 2) are this map's, frame after frame: compared for CPU tensors outside
        torch.compile (no sync), as keyframes are; on other devices the caller's promise (a ValueError otherwise)."""
        P = self.tokens_per_frame
        if positions.dim() < 2 or positions.shape[-1] != 2 or positions.shape[-2] % P:
            raise ValueError(f"positions {_shape(positions)} are not whole frames of {P} positions")
        if positions.device.type != "cpu" or self.positions.device.type != "cpu" or torch.compiler.is_compiling():
            return
        frames = positions.reshape(-1, P, 2)
        if not bool((frames == self.positions.to(frames.dtype)).all()):
            raise ValueError("rope_map: these positions are not the map's positions in every frame")

    def rotate(self, tokens: Tensor, rows: Tensor | None = None) -> Tensor:
        """tokens (B, heads, n*P, D) of n whole frames, rotated as rope(tokens, positions of those frames); with rows
        (R,) long, indices into a frame's P positions: tokens (B, heads, n*R, D), n groups of R tokens at those
        positions (a key/value set's units, anchors' patches)."""
        P = self.tokens_per_frame if rows is None else rows.shape[0]
        if tokens.dim() != 4 or tokens.shape[2] % P:
            whole = "whole frames" if rows is None else "whole groups of the rows' positions"
            raise ValueError(f"RopeMap.rotate takes (B, heads, n*{P}, D) tokens of {whole}, got {_shape(tokens)}")
        B, H, N, D = tokens.shape
        groups = tokens.reshape(B * H * (N // P), P, D).transpose(0, 1)  # (P, B*H*n, D)
        maps = self._map(tokens.dtype, D, tokens.device)
        with _autocast_off(tokens.device):  # in the tokens' dtype, as the rope's own arithmetic
            out = torch.bmm(groups, maps if rows is None else maps.index_select(0, rows))
        return out.transpose(0, 1).reshape(B, H, N, D)

    def forward(self, tokens: Tensor, positions: Tensor) -> Tensor:
        """As a rope module: for callers that hand it whole frames whose positions are `positions` by construction
        (the frame blocks of the chunked modes); `positions` checked as `check` does."""
        if positions.shape[-2] * positions.shape[0] != tokens.shape[0] * tokens.shape[2]:
            raise ValueError(f"positions {_shape(positions)} do not match tokens {_shape(tokens)}")
        self.check(positions)
        return self.rotate(tokens)


def _autocast_off(device: torch.device):
    """Autocast off on the device (the rope map rotates in the tokens' dtype, as the rope's own arithmetic)."""
    if device.type in ("cpu", "cuda"):
        return torch.autocast(device.type, enabled=False)
    return contextlib.nullcontext()


# -- adopting a module in place: its class swapped for one that derives from a mixin and its own ------------
_ADOPTED: dict = {}  # (mixin, class) -> the class of the two, made once


def _adopted_class(mixin: type, base: type) -> type:
    if (mixin, base) not in _ADOPTED:
        _ADOPTED[(mixin, base)] = type(
            mixin.__name__.lstrip("_"),
            (mixin, base),
            {"_adopted": (mixin, base), "__reduce_ex__": _reduce_adopted, "__module__": mixin.__module__},
        )
    return _ADOPTED[(mixin, base)]


def _reduce_adopted(self, protocol):
    return (
        _rebuild_adopted,
        type(self)._adopted,
        self.__dict__,
    )  # copies, pickles: the class rebuilt from the two (by name)


def _rebuild_adopted(mixin: type, base: type):
    return (cls := _adopted_class(mixin, base)).__new__(cls)


def _adopted_from(module) -> type | None:
    """The class a module had before it adopted a mixin, or None."""
    return pair[1] if (pair := type(module).__dict__.get("_adopted")) else None


def _adopt(module: nn.Module, mixin: type) -> nn.Module:
    """Give `module` the behaviour of `mixin` in place, keeping everything it holds (a no-op if it has it)."""
    if not isinstance(module, mixin):
        module.__class__ = _adopted_class(mixin, type(module))
    return module


def _restore(module: nn.Module) -> nn.Module:
    module.__class__ = _adopted_from(module) or type(module)
    return module


# -- the attention ------------------------------------------------------------------------------------
class DescriptorAttention(nn.Module):
    """Global attention from every token to compressed descriptors plus full-resolution anchors.

    Constructor arguments (and submodule names: qkv, q_norm, k_norm, attn_drop, proj, proj_drop, rope) mirror VGGT's
    Attention, so state dicts are interchangeable. Keyword-only options:
    mode: "descriptor" (default), "dense" (plain global attention), or "frame" (within each frame, this layer's
        weights).
    ratio: r >= 1; each frame's h x w patch grid becomes (max(1, h//r), max(1, w//r)) descriptors; 1: dense attention.
    resize: "bilinear" (the paper; align_corners=False, in float32), "nearest" (the tokens F.interpolate(mode="nearest")
        selects: the official release), "area" (average pooling). Descriptors sit at the nearest tokens' positions.
    keyframe_every, min_keyframes: `num_keyframes` k-means keyframes (min_keyframes 1: the paper; 2: the official
        release).
    keyframe_selector: None (k-means) or callable(frame_features (B, S, C), k) -> (B, k) distinct frames in
        1..S-1, checked.
    special_tokens: keep each frame's camera + register tokens; first_frame, keyframes: frame 0's / keyframes'
        full patches.
    chunk_size, retain_every: the streaming-equivalent training mode (None: off): a query frame sees what
        `DescriptorCache` gives it: frame 0's patches, the units of frames 0, p, 2p, ... of each earlier chunk of c
        frames, all units of its own chunk; no keyframes (c = p = 1: the paper's causal stage). Dense layers keep
        every earlier token (r = p = 1)."""

    OPTIONS = DescriptorOptions.names()
    DEFAULTS = DescriptorOptions().as_dict()  # the paper's
    preset: str | None = None  # the patch_vggt preset these options came from (shown by extra_repr)

    def __init__(
        self,
        dim: int,
        num_heads: int = 8,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
        norm_layer: type[nn.Module] = nn.LayerNorm,
        qk_norm: bool = False,
        fused_attn: bool = True,
        rope: nn.Module | None = None,
        **options,
    ) -> None:
        super().__init__()
        _check_int("dim", dim, 1)
        _check_int("num_heads", num_heads, 1)
        if dim % num_heads:
            raise ValueError(f"dim must be divisible by num_heads, got dim={dim}, num_heads={num_heads}")
        opts = self.check_options(**options)
        self.num_heads, self.head_dim, self.dim = num_heads, dim // num_heads, dim
        self.scale, self.fused_attn = self.head_dim**-0.5, fused_attn
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = norm_layer(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = norm_layer(self.head_dim) if qk_norm else nn.Identity()
        self.attn_drop = nn.Dropout(attn_drop)
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.proj_drop = nn.Dropout(proj_drop)
        self.rope = rope
        self.configure(**opts)

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def check_options(cls, **options) -> dict:
        """Validate descriptor options; returns them with defaults filled in. Raises before any change."""
        if unknown := sorted(set(options) - set(cls.OPTIONS)):
            raise TypeError(
                f"unknown DescriptorAttention option(s) {unknown}; expected a subset of {list(cls.OPTIONS)}"
            )
        return DescriptorOptions(**options).as_dict()  # defaults filled in, every value checked

    def configure(self, **options) -> DescriptorAttention:
        """Change options in place (validated first); unspecified ones keep their current value."""
        opts = self.check_options(**{**{n: getattr(self, n) for n in self.OPTIONS if hasattr(self, n)}, **options})
        for name, value in opts.items():
            setattr(self, name, value)
        self.preset = None  # changed by hand: no longer a preset's options (patch_vggt sets it again)
        return self

    @property
    def options(self) -> dict:
        return {name: getattr(self, name) for name in self.OPTIONS}

    @classmethod
    def _parts_of(cls, attn: nn.Module) -> dict:
        """What descriptor attention reads of a VGGT-style Attention, checked (TypeError otherwise): num_heads, proj,
        qkv mapping C to 3C (in_features/out_features or a (3C, C) weight); head_dim, scale, fused_attn where it has
        them."""
        missing = [n for n in ("num_heads", "qkv", "proj") if not hasattr(attn, n)]
        if not isinstance(attn, nn.Module) or missing:
            raise TypeError(
                f"expected a VGGT-style Attention module with num_heads, qkv, proj; got {type(attn).__name__} "
                f"(missing {missing})"
            )
        if not isinstance(qkv := attn.qkv, nn.Module):
            raise TypeError(f"expected attn.qkv to be a module mapping C to 3C channels, got {type(qkv).__name__}")
        dim, c_out = getattr(qkv, "in_features", None), getattr(qkv, "out_features", None)
        if not (isinstance(dim, int) and isinstance(c_out, int)):
            if isinstance(weight := getattr(qkv, "weight", None), Tensor) and weight.dim() == 2:
                c_out, dim = weight.shape
        if not (isinstance(dim, int) and isinstance(c_out, int)) or dim < 1 or c_out != 3 * dim:
            raise TypeError(
                f"expected attn.qkv to map C to 3C channels (in_features/out_features or a (3C, C) weight), got "
                f"{type(qkv).__name__} with in={dim}, out={c_out}"
            )
        if attn.num_heads * (head_dim := getattr(attn, "head_dim", dim // attn.num_heads)) != dim:
            raise TypeError(f"expected num_heads * head_dim = C = {dim}, got {attn.num_heads} * {head_dim}")
        return dict(
            dim=dim,
            head_dim=head_dim,
            scale=getattr(attn, "scale", head_dim**-0.5),
            fused_attn=getattr(attn, "fused_attn", True),
        )

    def _take_parts(self, parts: dict) -> list[str]:
        """Set the attributes descriptor attention needs and `self` lacks; returns their names. Missing q_norm, k_norm,
        attn_drop, proj_drop, rope get stateless stand-ins outside the submodule dict (the state dict is unchanged)."""
        added, stand_ins = (
            [],
            dict(
                q_norm=nn.Identity,
                k_norm=nn.Identity,
                attn_drop=lambda: nn.Dropout(0.0),
                proj_drop=lambda: nn.Dropout(0.0),
                rope=lambda: None,
            ),
        )
        for name, value in (*parts.items(), *((n, None) for n in stand_ins)):
            if name not in self.__dict__ and name not in self._modules:
                object.__setattr__(self, name, stand_ins[name]() if name in stand_ins else value)
                added.append(name)
        return added

    @classmethod
    def from_attention(cls, attn: nn.Module, **options) -> DescriptorAttention:
        """A new DescriptorAttention over `attn`'s very submodules and Parameters, same names, same order (its
        `state_dict()` is `attn`'s); `attn` and its hooks are left as they are. attn.qkv may be any module mapping C to
        3C channels (nn.Linear, PEFT LoRA, quantised, FP8, ...): it is called, never bypassed. In place: `adopt`."""
        parts, opts = cls._parts_of(attn), cls.check_options(**options)
        self = cls.__new__(cls)
        nn.Module.__init__(self)
        for name in ("_modules", "_parameters", "_buffers", "_non_persistent_buffers_set"):
            if name in attn.__dict__:  # same names, same order -> same state dict
                self.__dict__[name] = copy.copy(attn.__dict__[name])
        self.num_heads = attn.num_heads
        self._take_parts(parts)
        self.configure(**opts)
        self.training = attn.training
        return self

    @classmethod
    def adopt(cls, attn: nn.Module, **options) -> nn.Module:
        """Make `attn` itself a descriptor attention in place (all checked first) and return it: its class becomes one
        deriving from DescriptorAttention and its own (made once per class): submodules (also PEFT's later),
        parameters, state-dict keys, hooks stay its own; `restore(attn)` undoes it. A DescriptorAttention is
        reconfigured (unset options: defaults)."""
        if isinstance(attn, DescriptorAttention):
            return attn.configure(**{**cls.DEFAULTS, **cls.check_options(**options)})
        parts, opts = cls._parts_of(attn), cls.check_options(**options)
        _adopt(attn, cls)
        added = attn._take_parts(parts)
        attn.__dict__["_adopted_attributes"] = (
            *added,
            *(n for n in (*cls.OPTIONS, "preset") if n not in attn.__dict__),
        )
        return attn.configure(**opts)

    @staticmethod
    def restore(attn: nn.Module) -> nn.Module:
        """Undo `adopt`: `attn` gets back its own class, and loses the attributes adopt gave it."""
        if _adopted_from(attn) is not None:
            for name in attn.__dict__.pop("_adopted_attributes", ()):
                attn.__dict__.pop(name, None)
            _restore(attn)
        return attn

    def extra_repr(self) -> str:
        text = f"preset={self.preset!r}, " if self.preset is not None else ""
        text += f"mode={self.mode!r}, heads={self.num_heads}, head_dim={self.head_dim}"
        if self.mode == "descriptor":
            text += (
                f", ratio={self.ratio}, resize={self.resize!r}, keyframe_every={self.keyframe_every}, "
                f"min_keyframes={self.min_keyframes}, special_tokens={self.special_tokens}, "
                f"first_frame={self.first_frame}, keyframes={self.keyframes}"
            )
            if self.keyframe_selector is not None:
                text += (
                    f", keyframe_selector={getattr(self.keyframe_selector, '__name__', repr(self.keyframe_selector))}"
                )
        if self.chunk_size is not None and self.mode != "frame":
            text += f", chunk_size={self.chunk_size}, retain_every={self.retain_every}"
        return text + f", fused_attn={self.fused_attn}"

    # -- the key/value set, in the paper's order (sec. 3.2) ------------------------------------------
    # (1) descriptor size: what one frame's patch grid becomes
    @property
    def effective_ratio(self) -> int:
        """r, or 1 for a dense layer (its key/value unit is the whole frame)."""
        return 1 if self.mode == "dense" else self.ratio

    def descriptor_size(self, layout: FrameLayout) -> tuple[int, int]:
        """(h', w') = (max(1, h // r), max(1, w // r))."""
        return max(1, layout.height // self.ratio), max(1, layout.width // self.ratio)

    # (2) the resize rule
    def resize_weights(self, layout: FrameLayout, device=None, dtype=torch.float32) -> tuple[Tensor, Tensor | None]:
        """(nearest, weights): the h'*w' tokens nearest selects (their positions are the descriptors'), and the
        (h'*w', h*w) matrix of the bilinear (align_corners=False) or area resize in `dtype` (None for nearest): torch's
        resize of the identity, computed in float32 (float64 stays), so that the resize is one matmul of the tokens."""
        (h, w), size = (layout.height, layout.width), self.descriptor_size(layout)
        grid = torch.arange(h * w, device=device, dtype=torch.float32).view(1, 1, h, w)  # exact below 2**24
        nearest = F.interpolate(grid, size=size, mode="nearest").view(-1).long()
        if self.resize == "nearest":
            return nearest, None
        eye = torch.eye(h * w, device=device, dtype=_wide(dtype)).view(h * w, 1, h, w)
        out = (
            F.interpolate(eye, size=size, mode="bilinear", align_corners=False, antialias=False)
            if self.resize == "bilinear"
            else F.adaptive_avg_pool2d(eye, size)
        )
        return nearest, out.reshape(h * w, -1).t().to(dtype)

    def descriptors(
        self, patches: Tensor, layout: FrameLayout, nearest: Tensor, weights: Tensor | None = None
    ) -> Tensor:
        """The resize rule: patch tokens (B, S, h*w, C) -> descriptors (B, S, h'*w', C) (also frames (B, S, P, C) ->
        units with unit_map's matrix). nearest selects tokens; bilinear and area are the matmul with `weights`
        (resize_weights), accumulated in float32 or wider without a wider copy of the tokens (bf16/fp16 tokens: weights
        rounded to theirs)."""
        if self.resize == "nearest":
            return patches.index_select(2, nearest)
        B, S, hw, C = patches.shape
        if weights is None:
            weights = self.resize_weights(layout, patches.device, patches.dtype)[1]
        return torch.bmm(weights.to(patches.dtype).expand(B * S, *weights.shape), patches.reshape(B * S, hw, C)).view(
            B, S, -1, C
        )

    # (3) frame units: special tokens + descriptors
    def unit_map(self, layout: FrameLayout, device=None, dtype=torch.float32) -> tuple[Tensor, Tensor | None]:
        """(take, weights): the U frame tokens whose positions a unit's are (nearest: its tokens), and the (U, P) matrix
        making a unit of its frame (identity rows for special tokens, resize_weights; None for nearest): one op makes
        every unit."""
        psi, P = layout.patch_start_idx, layout.tokens_per_frame
        nearest, weights = self.resize_weights(layout, device, dtype)
        take = torch.cat([torch.arange(psi if self.special_tokens else 0, device=device), nearest + psi])
        if weights is not None:
            weights = F.pad(weights, (psi, 0))  # (h'*w', P): no weight on the special tokens
            if self.special_tokens:
                weights = torch.cat([torch.eye(psi, P, dtype=dtype, device=device), weights])
        return take, weights

    def frame_units(
        self, x: Tensor, pos: Tensor | None, layout: FrameLayout, units: tuple | None = None
    ) -> tuple[Tensor, Tensor | None]:
        """Each frame's key/value unit before projection, [special tokens, descriptors] (ratio 1: the whole frame): x
        (B, S*P, C), pos (B, S*P, 2) or None -> (B, S, U, C), (B, S, U, 2) or None; U = psi + h'*w' (or h'*w'); units:
        unit_map's if known."""
        (B, N, C), P = x.shape, layout.tokens_per_frame
        S = N // P  # layout.frames, or the frames of a chunk of the sequence
        frames, fpos = x.reshape(B, S, P, C), None if pos is None else pos.reshape(B, S, P, 2)
        if self.effective_ratio == 1:
            return frames, fpos
        take, weights = self.unit_map(layout, x.device, x.dtype) if units is None else units
        return self.descriptors(frames, layout, take, weights), None if fpos is None else fpos.index_select(2, take)

    # (4) anchors: frame 0 and the keyframes at full resolution
    def _anchor_list(self, batch: int, device, keyframes: Tensor | None) -> Tensor | None:
        """(B, a): frame 0 (first_frame), then the keyframes, or None (also at ratio 1)."""
        if self.effective_ratio == 1:
            return None
        anchors = []
        if self.first_frame:
            anchors.append(torch.zeros(batch, 1, dtype=torch.long, device=device))
        if self.keyframes and keyframes is not None and keyframes.shape[1] > 0:
            anchors.append(keyframes.to(device=device, dtype=torch.long))
        return torch.cat(anchors, dim=1) if anchors else None

    def anchor_tokens(
        self,
        x: Tensor,
        pos: Tensor | None,
        layout: FrameLayout,
        frames: Tensor,
        shard: SequenceShard | None = None,
        norm=None,
    ) -> tuple[Tensor, Tensor | None]:
        """Full-resolution patch tokens of the frames `frames` (B, a): (B, a*h*w, C), (B, a*h*w, 2), indexed per batch
        item (a bad index fails). With a shard `frames` index the sequence, each sent by its rank; norm: applied
        first."""
        B, _, C = x.shape
        n, psi, hw = layout.frames, layout.patch_start_idx, layout.height * layout.width
        a, index, mine = frames.shape[1], frames, None
        if shard is not None:  # the owner's local index; a bad value stays out of range everywhere
            local = frames - shard.offset
            mine, valid = (local >= 0) & (local < n), (frames >= 0) & (frames < shard.total)
            index = torch.where(mine, local, torch.where(valid, torch.zeros_like(frames), frames))
        index = torch.where(
            index < 0, torch.full_like(index, n), index
        )  # negatives must fail, not wrap (inductor wraps)

        def take(t: Tensor, norm=None) -> Tensor:  # (B, n*P, c) -> (B, a*h*w, c)
            patches = t.reshape(B, n, psi + hw, t.shape[-1])[:, :, psi:]
            out = patches.gather(1, index[:, :, None, None].expand(B, a, hw, t.shape[-1]))
            if norm is not None:
                out = norm(out.reshape(B, a * hw, t.shape[-1])).reshape(out.shape)
            return (out if mine is None else _from_owner(out, mine, shard)).reshape(B, a * hw, t.shape[-1])

        return take(x, norm), (None if pos is None else take(pos))

    # (5) the key/value set of a layer
    def key_values(
        self,
        x: Tensor,
        pos: Tensor | None,
        layout: FrameLayout,
        *,
        keyframes: Tensor | None = None,
        shard: SequenceShard | None = None,
        norm=None,
        frames_per_chunk: int | None = None,
        project: bool = True,
    ) -> KeyValues:
        """This layer's whole key/value set (k, v None with project=False), built `frames_per_chunk` frames at a time, x
        (B, n*P, C) the block's input (`norm`: its norm1, applied here) or the attention's; the rest as in `forward`.
        The set `forward` attends to: every (rank's) frame's unit, frame 0's and the keyframes' patches (chosen from
        norm(x) if not given), or with chunk_size frame 0's patches first; no x-sized buffer beyond a chunk (dense
        layers: whole frames)."""
        if self.mode == "frame":
            raise ValueError("a frame-local layer (mode='frame') has no global key/value set")
        _check_inputs(self, x, pos, layout, keyframes, None, shard)
        if norm is not None and not torch.compiler.is_compiling() and not callable(norm):
            raise TypeError(
                f"norm must be None or a module applied to x (the block's norm1), got {type(norm).__name__}"
            )
        if frames_per_chunk is not None:
            _check_int("frames_per_chunk", frames_per_chunk, 1)
        return self._key_values(
            x,
            pos,
            layout,
            keyframes=keyframes,
            shard=shard,
            norm=norm,
            frames_per_chunk=frames_per_chunk,
            project=project,
        )

    def _key_values(
        self,
        x,
        pos,
        layout,
        *,
        keyframes=None,
        shard=None,
        norm=None,
        frames_per_chunk=None,
        project=True,
        rope_map=None,
    ) -> KeyValues:
        """key_values without the checks of its inputs (forward has made them); rope_map: the keys rotate through it."""
        (B, _, C), n, P, psi = x.shape, layout.frames, layout.tokens_per_frame, layout.patch_start_idx
        whole = frames_per_chunk is None  # (no loop over a frame count that torch.compile keeps symbolic)
        bounds = [(0, n)] if whole else [(a, min(a + frames_per_chunk, n)) for a in range(0, n, frames_per_chunk)]
        total, streaming = n if shard is None else shard.total, self.chunk_size is not None
        most = total if layout.max_frames is None else layout.max_frames  # keyframe slots: a graph's for any S
        k_count = num_keyframes(most, self.keyframe_every, self.min_keyframes) if self.keyframes else 0
        active = None
        if layout.max_frames is not None and k_count and not streaming and self.effective_ratio > 1:
            active = keyframe_slots(total, most, self.keyframe_every, self.min_keyframes, x.device)
        choose = not streaming and self.effective_ratio > 1 and keyframes is None and k_count > 0
        frames = x.reshape(B, n, P, C)
        units_map = (
            None if self.effective_ratio == 1 else self.unit_map(layout, x.device, x.dtype)
        )  # once, not per chunk
        upos = None if pos is None else pos.reshape(B, n, P, 2)
        upos = upos if upos is None or units_map is None else upos.index_select(2, units_map[0])
        units, means = None, []
        for start, stop in bounds:
            part = frames[:, start:stop].reshape(B, (stop - start) * P, C)
            part = part if norm is None else norm(part)
            u, _ = self.frame_units(
                part, None, layout, units_map
            )  # (frame_units reads the chunk's frames off its shape)
            if (
                choose
            ):  # keyframe features: the per-frame mean of the attention input's patch tokens, in float32 or wider
                means.append(part.reshape(B, stop - start, P, C)[:, :, psi:].detach().mean(dim=2, dtype=_wide(x.dtype)))
            if len(bounds) == 1:
                units = u
                continue
            if units is None:  # one buffer for the whole sequence's units, filled chunk by chunk
                units = u.new_empty((B, n, *u.shape[2:]))
            units[:, start:stop] = u
        U = units.shape[2]
        units, upos = gather_frames(units, shard), (None if upos is None else gather_frames(upos, shard))
        tokens, tpos = units.reshape(B, total * U, C), None if upos is None else upos.reshape(B, total * U, 2)
        if choose:  # (never when streaming: no keyframes)
            means = torch.cat(means, dim=1) if len(means) > 1 else means[0]
            keyframes = choose_keyframes(gather_frames(means, shard), k_count, self.keyframe_selector, active)
        if active is not None:  # empty slots take frame 0, masked below
            keyframes = torch.where(active, keyframes, torch.zeros_like(keyframes))
        anchors, count = self._anchor_list(B, x.device, None if streaming else keyframes), 0
        if anchors is not None:
            a_tok, a_pos = self.anchor_tokens(x, pos, layout, anchors, shard, norm=norm)
            count = a_tok.shape[1]
            first, second = ((a_tok, tokens), (a_pos, tpos)) if streaming else ((tokens, a_tok), (tpos, a_pos))
            tokens, tpos = torch.cat(first, dim=1), None if pos is None else torch.cat(second, dim=1)
        mask = None
        if active is not None:  # every unit and frame 0's patches count; a keyframe slot's patches if it holds one
            hw = layout.height * layout.width
            kept = torch.ones(total * U + count - active.shape[0] * hw, dtype=torch.bool, device=x.device)
            mask = torch.cat([kept, active.repeat_interleave(hw)])
        grid = (layout.height, layout.width, psi)
        kv = KeyValues(tokens, tpos, None, None, total, U, count if streaming else None, grid, mask)
        return (
            self.project_key_values(kv, None if whole else frames_per_chunk * P, rope_map=rope_map) if project else kv
        )

    def project_key_values(
        self, kv: KeyValues, piece: int | None = None, keep_tokens: bool = False, rope_map: RopeMap | None = None
    ) -> KeyValues:
        """kv, k and v projected (qkv's last 2C, k_norm, rope) `piece` tokens at a time (None: all), the rope once on
        every key (through rope_map if given: then every token at once); tokens kept if keep_tokens."""
        tokens, tpos = kv.tokens, kv.pos
        if tokens is None:
            raise ValueError("KeyValues without tokens: it is projected already (k, v) or empty")
        L = tokens.shape[1]
        if rope_map is not None:
            k, v = self._normed_kv(tokens)
            k = self._rotate_keys(k, kv, rope_map)
        elif piece is None or piece >= L:
            k, v = self.project_kv(tokens, tpos)
        else:
            k = v = None
            for start in range(0, L, piece):
                kc, vc = self._normed_kv(tokens[:, start : start + piece])
                if k is None:
                    k, v = kc.new_empty((*kc.shape[:2], L, kc.shape[3])), vc.new_empty((*vc.shape[:2], L, vc.shape[3]))
                k[:, :, start : start + piece], v[:, :, start : start + piece] = kc, vc
            k = self._rotate(k, tpos, None)
        kept = (tokens, tpos) if keep_tokens else (None, None)
        return KeyValues(
            *kept, k, v, kv.frames, kv.unit, kv.anchor, kv.grid, kv.mask
        )  # (not _replace: torch 2.3.1 cannot compile it)

    def _rotate_keys(self, k: Tensor, kv: KeyValues, rope_map: RopeMap) -> Tensor:
        """The rope on a one-forward key set's keys (B, heads, L, D) through rope_map: each unit's at its tokens'
        positions in the frame, then the anchors' at the patches'."""
        if self.rope is None:
            return k
        if kv.anchor is not None:
            raise ValueError("a rope map rotates one-forward key/value sets only (chunk_size=None)")
        h, w, psi = kv.grid
        units = kv.frames * kv.unit
        rows = None if self.effective_ratio == 1 else self.unit_map(FrameLayout(1, h, w, psi), k.device)[0]
        parts = [rope_map.rotate(k[:, :, :units], rows)]
        if k.shape[2] > units:  # the anchors: full-resolution patches
            parts.append(rope_map.rotate(k[:, :, units:], torch.arange(psi, psi + h * w, device=k.device)))
        return torch.cat(parts, dim=2)

    def unit_length(self, layout: FrameLayout) -> int:
        """Tokens in one frame's key/value unit: psi + h'*w' (h'*w' without special tokens; P at ratio 1)."""
        if self.effective_ratio == 1:
            return layout.tokens_per_frame
        return (layout.patch_start_idx if self.special_tokens else 0) + math.prod(self.descriptor_size(layout))

    def kv_length(self, layout: FrameLayout, total_frames: int | None = None) -> int:
        """Key/value tokens a query sees for `layout` (or `total_frames` frames, split across processes): every unit
        plus the anchors; with chunk_size what the last chunk's queries see; in a frame-local layer its own frame."""
        S = layout.frames if total_frames is None else total_frames
        hw, U = layout.height * layout.width, self.unit_length(layout)
        if self.mode == "frame":
            return layout.tokens_per_frame
        if self.chunk_size is not None:
            c, p = self.chunk_size, (1 if self.mode == "dense" else self.retain_every)
            last = (S - 1) // c * c  # the last chunk's first frame
            kept = sum(len(range(a, min(a + c, S), p)) for a in range(0, last, c))
            return (hw if self.first_frame and self.effective_ratio > 1 else 0) + (kept + S - last) * U
        if self.effective_ratio == 1:
            return S * U
        k = num_keyframes(S, self.keyframe_every, self.min_keyframes) if self.keyframes else 0
        return S * U + (int(self.first_frame) + k) * hw

    # -- projections and attention ----------------------------------------------------------------
    def _project(self, x: Tensor, rows: slice) -> Tensor:
        """qkv(x)'s output channels `rows`. A plain nn.Linear (exactly that type, no hooks of its own: pruning and
        old-style weight_norm recompute the weight in a pre-hook) projects only those rows of its weight; anything else
        (LoRA, quantised, FP8, a subclass, a hooked Linear) is called on all of x and sliced, as in dense attention."""
        qkv = self.qkv
        if type(qkv) is nn.Linear and not (
            qkv._forward_pre_hooks
            or qkv._forward_hooks
            or qkv._backward_hooks
            or getattr(qkv, "_backward_pre_hooks", None)
        ):
            return F.linear(x, qkv.weight[rows], None if qkv.bias is None else qkv.bias[rows])
        return qkv(x)[..., rows]

    def _rotate(self, t: Tensor, pos: Tensor | None, rope_map: RopeMap | None) -> Tensor:
        """The rope on t (B, heads, N, D) at pos: through rope_map (whole frames at one frame's positions) if given."""
        if self.rope is None:
            return t
        return self.rope(t, pos) if rope_map is None else rope_map.rotate(t)

    def project_q(self, x: Tensor, pos: Tensor | None, rope_map: RopeMap | None = None) -> Tensor:
        """Queries from the first C output channels of qkv, q_norm, rope: (B, N, C) -> (B, heads, N, D)."""
        B, N, C = x.shape
        q = self.q_norm(self._project(x, slice(0, C)).reshape(B, N, self.num_heads, self.head_dim).transpose(1, 2))
        return self._rotate(q, pos, rope_map)

    def _normed_kv(self, tokens: Tensor) -> tuple[Tensor, Tensor]:
        """Keys/values from the last 2C output channels of qkv, k_norm: (B, L, C) -> 2 x (B, heads, L, D)."""
        B, L, C = tokens.shape
        kv = self._project(tokens, slice(C, 3 * C)).reshape(B, L, 2, self.num_heads, self.head_dim)
        k, v = kv.permute(2, 0, 3, 1, 4).unbind(0)  # (B, heads, L, D)
        return self.k_norm(k), v

    def project_kv(self, tokens: Tensor, pos: Tensor | None) -> tuple[Tensor, Tensor]:
        """Keys/values from the last 2C output channels of qkv, k_norm, rope: (B, L, C) -> 2 x (B, heads, L, D)."""
        k, v = self._normed_kv(tokens)
        return self._rotate(k, pos, None), v

    def attend(self, q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None = None) -> Tensor:
        """Attention, (B, heads, N, D) x (B, heads, L, D) -> (B, heads, N, D); mask: (L,) bool, the keys that count
        (None: all)."""
        mask = None if mask is None else mask.view(1, 1, 1, -1)
        if self.fused_attn:
            p = self.attn_drop.p if self.training else 0.0
            return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        attn = (q * self.scale) @ k.transpose(-2, -1)  # (B, heads, N, L)
        if mask is not None:
            attn = attn.masked_fill(~mask, -math.inf)
        return self.attn_drop(attn.softmax(dim=-1)) @ v

    def output(self, out: Tensor) -> Tensor:
        """(B, heads, N, D) -> proj -> (B, N, C)."""
        B, _, N, _ = out.shape
        return self.proj_drop(self.proj(out.transpose(1, 2).reshape(B, N, -1)))

    def attend_key_values(self, q: Tensor, kv: KeyValues, frame_offset: int, layout: FrameLayout) -> Tensor:
        """Queries (B, heads, n*P, D) of frames frame_offset .. frame_offset + n - 1 attend to all of `kv`, or with
        chunk_size, per chunk, to [frame 0's patches, earlier chunks' retained units, the chunk's own units]."""
        if kv.k is None:
            raise ValueError("KeyValues must be projected (project_key_values) before queries attend to them")
        if kv.anchor is None:
            return self.attend(q, kv.k, kv.v, kv.mask)
        n, P, S, U, a = layout.frames, layout.tokens_per_frame, kv.frames, kv.unit, kv.anchor
        c, p = self.chunk_size, (1 if self.mode == "dense" else self.retain_every)
        ku, vu = kv.k[:, :, a:].unflatten(2, (S, U)), kv.v[:, :, a:].unflatten(2, (S, U))  # (B, H, S, U, D)
        keys, values = ([kv.k[:, :, :a]], [kv.v[:, :, :a]]) if a else ([], [])
        outs = []
        for start in range(0, S, c):
            stop = min(start + c, S)
            lo, hi = max(start, frame_offset), min(stop, frame_offset + n)  # the query frames in this chunk
            if lo < hi:
                kt = torch.cat([*keys, ku[:, :, start:stop].flatten(2, 3)], dim=2)
                vt = torch.cat([*values, vu[:, :, start:stop].flatten(2, 3)], dim=2)
                outs.append(self.attend(q[:, :, (lo - frame_offset) * P : (hi - frame_offset) * P], kt, vt))
            if stop >= frame_offset + n:
                break  # later chunks hold none of these queries
            keys.append(ku[:, :, start:stop:p].flatten(2, 3))
            values.append(vu[:, :, start:stop:p].flatten(2, 3))
        return outs[0] if len(outs) == 1 else torch.cat(outs, dim=2)

    def full_attention(self, x: Tensor, pos: Tensor | None, rope_map: RopeMap | None = None) -> Tensor:
        """Plain self-attention over x (B, N, C), computed as VGGT's Attention computes it."""
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # (B, heads, N, D)
        q, k = self.q_norm(q), self.k_norm(k)
        q, k = self._rotate(q, pos, rope_map), self._rotate(k, pos, rope_map)
        return self.output(self.attend(q, k, v))

    def frame_attention(
        self, x: Tensor, pos: Tensor | None, layout: FrameLayout, rope_map: RopeMap | None = None
    ) -> Tensor:
        """Each frame's tokens attend to their own frame only: (B, S*P, C) viewed as (B*S, P, C)."""
        (B, N, C), S, P = x.shape, layout.frames, layout.tokens_per_frame
        fpos = None if pos is None else pos.reshape(B * S, P, 2)
        return self.full_attention(x.reshape(B * S, P, C), fpos, rope_map).reshape(B, N, C)

    # -- forward -----------------------------------------------------------------------------
    def forward(
        self,
        x: Tensor,
        pos: Tensor | None = None,
        *,
        layout: FrameLayout | None = None,
        keyframes: Tensor | None = None,
        cache: DescriptorCache | None = None,
        shard: SequenceShard | None = None,
        key_values: KeyValues | None = None,
        frame_offset: int = 0,
        rope_map: RopeMap | None = None,
    ) -> Tensor:
        """x: (B, S*P, C) frame-major (token t of frame s at s*P + t); pos: (B, S*P, 2) integer (y, x) or None; layout:
        the FrameLayout of x; keyframes: (B, k) frame indices, or None to choose them from x (per-frame mean of patch
        tokens); cache: a DescriptorCache (updated), x the next chunk of chunk-recursive inference; shard: x is this
        process's frames of a sequence split across a group; key_values: the layer's whole set (`key_values`), x its
        frames from frame_offset; rope_map: a RopeMap of this attention's rope, when every frame's positions are its
        positions (the queries, and in a frame-local or dense layer the keys, rotated through it)."""
        _check_inputs(self, x, pos, layout, keyframes, cache, shard, key_values, frame_offset)
        _check_rope_map(self, rope_map, layout, pos)
        if self.mode == "frame":  # local: no memory, no communication
            return self.frame_attention(x, pos, layout, rope_map)
        if key_values is not None:
            q = self.project_q(x, pos, rope_map)
            return self.output(self.attend_key_values(q, key_values, frame_offset, layout))
        if cache is not None:
            # one chunk: keys/values [memory, frame 0's patches on the first chunk, the chunk's units]
            q, (units, upos) = self.project_q(x, pos, rope_map), self.frame_units(x, pos, layout)  # (B, s, U, C)
            anchor = None
            if cache.frames == 0 and self.first_frame and self.effective_ratio > 1:
                anchor = self.anchor_tokens(
                    x, pos, layout, torch.zeros(x.shape[0], 1, dtype=torch.long, device=x.device)
                )
            return self.output(self.attend(q, *cache.step(self.project_kv, units, upos, anchor, x.dtype)))
        if self.chunk_size is not None:
            kv = self._key_values(x, pos, layout, shard=shard)
            q = self.project_q(x, pos, rope_map)
            return self.output(self.attend_key_values(q, kv, 0 if shard is None else shard.offset, layout))
        if self.mode == "dense" and shard is None:
            return self.full_attention(x, pos, rope_map)
        kv = self._key_values(x, pos, layout, keyframes=keyframes, shard=shard, rope_map=rope_map)
        return self.output(self.attend(self.project_q(x, pos, rope_map), kv.k, kv.v, kv.mask))


# -- keyframes: deterministic, tie-tolerant k-means ---------------------------------------------------
def _argmin(d: Tensor, dim: int, tol: float) -> Tensor:
    """The first index along `dim` within `tol` of the minimum (near ties: the lower index); _argmin(-d): tie-tolerant
    argmax."""
    n = d.shape[dim]
    shape = [1] * d.dim()
    shape[dim] = n
    index = torch.arange(n, device=d.device).view(shape)
    return torch.where(d <= d.amin(dim, keepdim=True) + tol, index, torch.full_like(index, n)).amin(dim)


def select_keyframes(
    frame_features: Tensor, k: int, iters: int = KMEANS_ITERS, active: Tensor | None = None, work=None
) -> Tensor:
    """k representative frames by k-means over per-frame features (B, S, C), e.g. the per-frame mean of the encoder's
    patch tokens: (B, k) long, sorted, distinct frames in 1..S-1 (frame 0 is an anchor already). A cluster's
    representative: its member nearest the centre (empty: the unchosen frame farthest from its own centre); NaN/Inf
    frames sit at the others' mean. Not decided by rounding: features centred, unit RMS norm, float64 distances (MPS:
    float32, from the differences), within TIE_TOLERANCE tied (lower index wins). Deterministic (farthest-point start,
    `iters` Lloyd steps):

    no RNG, no host sync, no gradient. active: (k,) bool, True on a prefix (`keyframe_slots`): k slots of which the
    active ones are k-means with that many clusters, as without `active`; the others hold S, after them (one graph for
    any count). work: the dtype of its arithmetic, None for float64 (float32 on MPS), torch.float32 for a graph that
    runs where float64 does not (TensorRT)."""
    if not isinstance(frame_features, Tensor) or frame_features.dim() != 3:
        raise ValueError(f"frame_features must be a (B, S, C) tensor, got {_shape(frame_features)}")
    if not frame_features.is_floating_point():
        raise TypeError(f"frame_features must be floating point, got {frame_features.dtype}")
    B, S, _ = frame_features.shape
    _check_int("k", k, 0)
    if active is None and k > S - 1:
        raise ValueError(f"k must be <= S - 1 = {S - 1} (frame 0 is never a keyframe), got k={k}")
    if active is not None and (not isinstance(active, Tensor) or active.dtype != torch.bool or active.shape != (k,)):
        raise ValueError(f"active must be a ({k},) bool tensor, got {_shape(active)}")
    _check_int("iters", iters, 0)
    device = frame_features.device
    if k == 0:
        return torch.zeros(B, 0, dtype=torch.long, device=device)
    if work is None:
        work = torch.float32 if device.type == "mps" else torch.float64
    elif work not in (torch.float32, torch.float64):
        raise ValueError(f"work must be None, torch.float32 or torch.float64, got {work!r}")
    x = frame_features.detach()[:, 1:].to(work)  # (B, M, C) candidates: frames 1..S-1
    finite = torch.isfinite(x).all(
        -1, keepdim=True
    )  # (B, M, 1); total on any input: NaN/Inf frames sit at the finite mean
    x = torch.where(finite, x, torch.zeros_like(x))
    mean = x.sum(dim=1, keepdim=True) / finite.sum(dim=1, keepdim=True).clamp_min(1)
    x = torch.where(finite, x - mean, torch.zeros_like(x))
    spread = (x * x).sum(-1).mean(dim=1)  # (B,) mean squared norm
    scale = torch.where(spread > 0, spread.sqrt(), torch.ones_like(spread))  # (all alike: x is 0 already)
    x = x / scale[:, None, None]  # unit mean squared norm: scale-free
    x2 = (x * x).sum(-1)  # (B, M)
    M, tol = x.shape[1], TIE_TOLERANCE

    def dist(c: Tensor) -> Tensor:  # (B, k', C) -> (B, M, k') Euclidean distances
        if work == torch.float32:  # from the differences: the expansion's cancellation would break ties (B*M*k'*C)
            return (x[:, :, None] - c[:, None]).square().sum(-1).sqrt()
        return (x2[:, :, None] - 2 * torch.bmm(x, c.transpose(1, 2)) + (c * c).sum(-1)[:, None, :]).clamp_min(0).sqrt()

    def live(d: Tensor) -> Tensor:  # (B, M, k): distances to inactive centres infinite
        return d if active is None else torch.where(active, d, torch.full_like(d, math.inf))

    def pick(index: Tensor) -> Tensor:  # (B,) -> (B, 1, C)
        return x.gather(1, index[:, None, None].expand(-1, 1, x.shape[2]))

    # farthest-point initialisation: the point farthest from the mean, then the one farthest from every centre so far
    centres = pick(_argmin(-x2.sqrt(), 1, tol))  # (B, 1, C)
    nearest = dist(centres)[:, :, 0]  # (B, M)
    for _ in range(k - 1):
        c = pick(_argmin(-nearest, 1, tol))
        centres, nearest = torch.cat([centres, c], dim=1), torch.minimum(nearest, dist(c)[:, :, 0])

    for _ in range(iters):  # Lloyd; an empty cluster keeps its centre
        onehot = (_argmin(live(dist(centres)), 2, tol)[..., None] == torch.arange(k, device=device)).to(x.dtype)
        counts = onehot.sum(dim=1)  # (B, k)
        centres = torch.where(
            counts[..., None] > 0, torch.bmm(onehot.transpose(1, 2), x) / counts.clamp_min(1)[..., None], centres
        )

    d = live(dist(centres))  # (B, M, k)
    assign = _argmin(d, 2, tol)  # (B, M)
    member = assign[:, :, None] == torch.arange(k, device=device)  # (B, M, k)
    nonempty = member.any(dim=1)  # (B, k)
    rep = _argmin(torch.where(member, d, torch.full_like(d, math.inf)), 1, tol)  # (B, k) nearest member
    # non-empty (disjoint) clusters have distinct representatives; an empty one takes the unchosen frame worst
    # served by its own centre (first index on ties), in order
    frames = torch.arange(
        M, device=device
    )  # (comparisons, not F.one_hot: the frame count stays symbolic under torch.compile)
    chosen = ((rep.clamp_max(M - 1)[..., None] == frames) & nonempty[..., None]).any(1)  # (B, M)
    own = d.gather(2, assign[:, :, None])[:, :, 0]  # (B, M)
    columns = []
    for j in range(k):
        filler = _argmin(
            torch.where(chosen, torch.full_like(own, math.inf), -own), 1, tol
        )  # (B,) the farthest unchosen
        empty = ~nonempty[:, j] if active is None else ~nonempty[:, j] & active[j]
        column = torch.where(empty, filler, rep[:, j])
        columns.append(column if active is None else torch.where(active[j], column, torch.full_like(column, M)))
        chosen = chosen | ((filler[:, None] == frames) & empty[:, None])
    return torch.stack(columns, dim=1).sort(dim=1).values + 1  # back to frame indices 1..S-1 (inactive: S)


def _check_keyframes(
    keyframes, batch: int, frames: int, *, name: str = "keyframes", anchors: bool = False, host: bool = False
) -> Tensor:
    """Shape and dtype always; values (range; with anchors=True no frame 0, distinct), in eager mode, as a ValueError:
    of CPU keyframes (no sync), and with host=True of device keyframes too, copied to the host (one sync: where they are
    chosen, once a forward, not in every layer). Unchecked device keyframes with a bad index fail in the gather."""
    if not isinstance(keyframes, Tensor) or keyframes.dim() != 2 or keyframes.shape[0] != batch:
        raise ValueError(f"{name} must be a (B, k) = ({batch}, k) long tensor, got {_shape(keyframes)}")
    if keyframes.dtype not in (torch.long, torch.int32):
        raise ValueError(f"{name} must be an integer (long) tensor, got {keyframes.dtype}")
    first, values = 1 if anchors else 0, keyframes
    if values.device.type not in ("cpu", "meta") and host and values.numel() and not torch.compiler.is_compiling():
        values = values.cpu()
    if values.device.type == "cpu" and values.numel() and not torch.compiler.is_compiling():
        lo, hi = int(values.min()), int(values.max())
        if lo < first or hi >= frames:
            raise ValueError(f"{name} must lie in [{first}, S) = [{first}, {frames}), got values in [{lo}, {hi}]")
        if anchors and bool((values.sort(dim=1).values.diff(dim=1) == 0).any()):
            raise ValueError(f"{name} must be distinct within each batch item, got {values.tolist()}")
    return keyframes.long()


def choose_keyframes(
    frame_features: Tensor, k: int, selector=None, active: Tensor | None = None, work=None
) -> Tensor | None:
    """(B, k) keyframes for per-frame features (B, S, C) of the whole sequence, or None when k = 0. selector: None
    (k-means) or callable(frame_features, k) -> (B, k) long, checked (shape, dtype; range, distinct where no sync).
    active, work: k slots, some empty, and the k-means' dtype (`select_keyframes`; k-means only)."""
    B, S, _ = frame_features.shape
    if k == 0:
        return None
    if selector is None:
        return select_keyframes(frame_features, k, active=active, work=work)
    if active is not None:
        raise ValueError(
            "a keyframe_selector serves a known frame count: a graph for any frame count (FrameLayout.max_frames) "
            "chooses keyframes with k-means (keyframe_selector=None)"
        )
    with torch.no_grad():
        picks = selector(frame_features.detach(), k)
    picks = _check_keyframes(picks, B, S, name="keyframe_selector output", anchors=True, host=True)
    if picks.shape[1] != k:
        raise ValueError(f"keyframe_selector must return (B, k) = ({B}, {k}) frame indices, got {tuple(picks.shape)}")
    return picks.to(frame_features.device)


class DescriptorCache:
    """The memory M_t of chunk-recursive inference for one global layer (paper sec. 3.3), passed as `cache=` to
    DescriptorAttention.forward once per chunk, in order. A chunk's keys/values are [memory, its units]; then the memory
    gains the units of its frames 0, p, 2p, ... (p = retain_every: M_t = [M_{t-1}, D_t[::p]]) and, on the first chunk,
    frame 0's full-resolution patches (the anchor, first). No keyframes: future frames are unknown. store="tokens"
    (default) keeps pre-projection tokens and positions (C numbers a token, re-projected every chunk), "kv" projected,
    normed, rotated keys and values (2C numbers a token). budget: at most this many tokens (None: no bound); frame 0's
    patches and unit are never evicted, past it the most redundant others are (`evict`); at least `smallest_budget`."""

    STORES = ("kv", "tokens")

    def __init__(self, retain_every: int = 5, store: str = "tokens", budget: int | None = None) -> None:
        _check_int("retain_every", retain_every, 1)
        _check_choice("store", store, self.STORES)
        if budget is not None:
            _check_int("budget", budget, 1)
        self.retain_every, self.store, self.budget = retain_every, store, budget
        # frames seen so far; tokens at the front of the memory never evicted (frame 0's); chunks after which the
        # budget bound
        self.frames, self.protected, self.evictions = 0, 0, 0
        self.tensors: list[Tensor] = []  # [k, v] (B, H, M, D) or [tokens (B, M, C), pos (B, M, 2)]
        # (B, M) long: each token's index among all the memory ever gained (its place had nothing been evicted), and
        # how many it gained: a resumed memory is checked against them
        self.slots: Tensor | None = None
        self.gained = 0
        self._shape: tuple | None = None  # (B, height, width, patch_start_idx) of the first chunk

    @staticmethod
    def protected_length(attn, layout: FrameLayout) -> int:
        """The tokens of frame 0 that layer `attn`'s memory never evicts: its patches (if kept as anchor) and its
        unit."""
        return (
            layout.height * layout.width if attn.first_frame and attn.effective_ratio > 1 else 0
        ) + attn.unit_length(layout)

    @staticmethod
    def smallest_budget(attn, layout: FrameLayout, chunk_size: int, retain_every: int) -> int:
        """The least budget: `attn`'s memory after a first chunk of `chunk_size` frames (frame 0's tokens, frames p, 2p,
        ...'s)."""
        later = len(range(0, chunk_size, retain_every)) - 1
        return DescriptorCache.protected_length(attn, layout) + later * attn.unit_length(layout)

    def check(self, batch: int, layout: FrameLayout) -> None:
        shape = (batch, layout.height, layout.width, layout.patch_start_idx)
        if self._shape is None:
            self._shape = shape
        elif shape != self._shape:
            raise ValueError(
                f"a chunk must match the first chunk's (batch, height, width, patch_start_idx) = {self._shape}, "
                f"got {shape}"
            )

    def step(
        self, project, units: Tensor, upos: Tensor | None, anchor: tuple | None, dtype: torch.dtype | None = None
    ) -> tuple[Tensor, Tensor]:
        """One chunk, in order: its keys/values (B, heads, L, D) of [memory, `anchor` (frame 0's patches, first chunk
        only), its units]; then retains the anchor and the units of frames 0, p, 2p, ..., counts frames, evicts to the
        budget. project: the layer's (tokens (B, L, C), pos or None) -> (k, v); units (B, s, U, C), upos or None;
        anchor (tokens, pos); dtype: the layer input's (default the units'), which a memory of tokens may hold
        besides the units' (autocast)."""
        dtype = units.dtype if dtype is None else dtype
        (B, s, U, C), p = units.shape, self.retain_every
        new = [] if anchor is None else [anchor]
        before = len(self) + sum(t[0].shape[1] for t in new)  # memory and anchor, ahead of the units in k
        retained = len(range(0, s, p))  # frames 0, p, 2p, ... of the chunk
        if self.frames == 0 and self.budget is not None and before + retained * U > self.budget:
            raise ValueError(
                f"budget={self.budget} is smaller than the first chunk's memory ({before + retained * U} tokens: "
                f"frame 0's anchor and the units of {retained} frames); see DescriptorCache.smallest_budget"
            )
        current = (units.reshape(B, s * U, C), None if upos is None else upos.reshape(B, s * U, 2))
        if self.store == "kv":  # projected once; the memory holds keys and values
            projected = [project(*t) for t in (*new, current)]
            self._check_dtype(projected[-1][0], "keys")
            k = torch.cat([*self.tensors[:1], *(kv[0] for kv in projected)], dim=2)
            v = torch.cat([*self.tensors[1:], *(kv[1] for kv in projected)], dim=2)
            keep = [t.unflatten(2, (s, U))[:, :, ::p].flatten(2, 3) for t in projected[-1]]  # frames 0, p, 2p, ...
            self.append([*(kv[0] for kv in projected[:-1]), keep[0]], [*(kv[1] for kv in projected[:-1]), keep[1]])
        else:  # the memory holds tokens before projection: the whole set is projected every chunk
            units = self._in_memory_dtype(units, dtype)
            new = [(self._in_memory_dtype(t, dtype), tp) for t, tp in new]
            if (upos is not None and len(self.tensors) == 1) or (upos is None and len(self.tensors) == 2):
                raise ValueError(
                    "the memory's tokens "
                    + ("have no" if upos is not None else "have")
                    + " positions but this chunk's "
                    + ("have" if upos is not None else "have none")
                )
            parts = [*new, current]
            tokens = torch.cat([*self.tensors[:1], *(t[0] for t in parts)], dim=1)
            tpos = None if upos is None else torch.cat([*self.tensors[1:], *(t[1] for t in parts)], dim=1)
            k, v = project(tokens, tpos)
            self.append(
                [*(t[0] for t in new), units[:, ::p].reshape(B, -1, C)],  # frames 0, p, 2p, ...
                None if upos is None else [*(t[1] for t in new), upos[:, ::p].reshape(B, -1, 2)],
            )
        if self.frames == 0:
            self.protected = before + U  # the anchor and frame 0's unit
        self.frames += s
        if self.budget is not None and len(self) > self.budget:
            # the memory's keys as the layer attends with them: those just computed, of the retained tokens
            keys = (
                self.tensors[0]
                if self.store == "kv"
                else torch.cat(
                    [k[:, :, :before], k[:, :, before:].unflatten(2, (s, U))[:, :, ::p].flatten(2, 3)], dim=2
                )
            )
            self.evict(keys)
        return k, v

    def append(self, first: list[Tensor], second: list[Tensor] | None) -> None:
        """Add tokens (or keys, with store="kv") and their positions (values) after the memory."""
        groups = [first] if second is None else [first, second]
        olds = [[t] for t in self.tensors] if self.tensors else [[] for _ in groups]
        self.tensors = [torch.cat([*old, *new], dim=2 if self.store == "kv" else 1) for old, new in zip(olds, groups)]
        added = sum(t.shape[2 if self.store == "kv" else 1] for t in first)
        slots = torch.arange(self.gained, self.gained + added, device=first[0].device).expand(first[0].shape[0], added)
        self.slots = slots if self.slots is None else torch.cat([self.slots, slots], dim=1)
        self.gained += added

    def evict(self, keys: Tensor) -> None:
        """Keep `budget` tokens: the protected ones and the least redundant others. keys (B, heads, M, D): the memory's
        keys as attended. Redundancy: the cosine of a candidate's normalised key and the normalised mean of the
        candidates' ones, averaged over heads (both stores drop alike; no attention weights); the lowest `budget -
        protected` stay (ties: the earlier), in memory order."""
        if self.budget is None:
            raise ValueError("evict keeps `budget` tokens: this cache has budget=None")
        B, P = keys.shape[0], self.protected
        unit = F.normalize(keys[:, :, P:].float(), dim=-1)  # (B, H, Mc, D)
        centre = F.normalize(unit.mean(dim=2, keepdim=True), dim=-1)  # (B, H, 1, D)
        redundancy = (unit * centre).sum(dim=-1).mean(dim=1)  # (B, Mc)
        chosen = torch.sort(redundancy, dim=1, stable=True).indices[:, : self.budget - P]
        index = torch.cat(
            [torch.arange(P, device=keys.device).expand(B, P), torch.sort(chosen, dim=1).values + P], dim=1
        )
        if self.store == "kv":  # (B, H, M, D)
            self.tensors = [
                t.gather(2, index[:, None, :, None].expand(-1, t.shape[1], -1, t.shape[3])) for t in self.tensors
            ]
        else:  # (B, M, C) and (B, M, 2)
            self.tensors = [t.gather(1, index[:, :, None].expand(-1, -1, t.shape[2])) for t in self.tensors]
        self.slots = None if self.slots is None else self.slots.gather(1, index)
        self.evictions += 1

    # -- the memory as data: what a stream keeps to resume ----------------------------------------
    def state(self) -> dict:
        """The memory as a plain dict (tensors, ints, strings): `DescriptorCache.from_state` rebuilds it."""
        return {
            "store": self.store,
            "retain_every": self.retain_every,
            "budget": self.budget,
            "frames": self.frames,
            "protected": self.protected,
            "evictions": self.evictions,
            "shape": None if self._shape is None else list(self._shape),
            "tensors": list(self.tensors),
            "slots": self.slots,
            "gained": self.gained,
        }

    @classmethod
    def from_state(cls, state: dict, device=None) -> "DescriptorCache":
        """The cache `state()` described, its tensors moved to `device` (default: where they are)."""
        if not isinstance(state, dict) or set(state) != set(cls(1).state()):
            got = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"a DescriptorCache state must be a dict with keys {sorted(cls(1).state())}, got {got}")
        cache = cls(state["retain_every"], state["store"], state["budget"])
        frames, protected, shape, tensors = state["frames"], state["protected"], state["shape"], state["tensors"]
        for name in ("frames", "protected", "evictions"):
            _check_int(name, state[name], 0)
        if (
            not isinstance(tensors, (list, tuple))
            or len(tensors) > 2
            or not all(isinstance(t, Tensor) for t in tensors)
        ):
            raise ValueError(
                f"a DescriptorCache state's tensors must be a list of up to 2 tensors, got {_shape(tensors)}"
            )
        if (frames == 0) != (len(tensors) == 0) or (frames > 0 and shape is None):
            raise ValueError(
                f"a DescriptorCache state of {frames} frames must hold {'no' if frames == 0 else 'its'} memory"
            )
        if (
            tensors
        ):  # what the store keeps: kv: keys and values (B, H, M, D) alike; tokens: (B, M, C), integer (B, M, 2)
            first = tensors[0]
            if cache.store == "kv":
                ok = (
                    len(tensors) == 2
                    and first.dim() == 4
                    and tensors[1].shape == first.shape
                    and first.is_floating_point()
                    and tensors[1].dtype == first.dtype
                )
                want = "keys and values of one shape (B, heads, M, head_dim) and one floating dtype"
            else:
                ok = (
                    first.dim() == 3
                    and first.is_floating_point()
                    and (
                        len(tensors) == 1
                        or (
                            tensors[1].shape == (*first.shape[:2], 2)
                            and not tensors[1].is_floating_point()
                            and not tensors[1].is_complex()
                            and tensors[1].dtype != torch.bool
                        )
                    )
                )
                want = "tokens (B, M, C) of a floating dtype and their integer positions (B, M, 2)"
            held = first.shape[2] if first.dim() == 4 else first.shape[1] if first.dim() == 3 else -1
            if not ok or protected > held:
                got = ", ".join(f"{tuple(t.shape)} {t.dtype}" for t in tensors)
                raise ValueError(f"a store={cache.store!r} memory holds {want}, at least {protected} tokens; got {got}")
        slots, gained = state["slots"], state["gained"]
        _check_int("gained", gained, 0)
        if tensors:  # strictly increasing indices below `gained`, one per token: the order eviction keeps
            ok = (
                isinstance(slots, Tensor) and slots.dtype == torch.long and tuple(slots.shape) == (first.shape[0], held)
            )
            if ok and slots.device.type != "meta":
                values = slots.cpu()
                ok = bool((values[:, 1:] > values[:, :-1]).all()) and bool(
                    (values >= 0).all() & (values < gained).all()
                )
            if not ok:
                raise ValueError(
                    f"a memory of {held} tokens holds their indices as a strictly increasing (B, {held}) long "
                    f"tensor below gained={gained}, got {_shape(slots)}: a damaged state"
                )
        cache.frames, cache.protected, cache.evictions = frames, protected, state["evictions"]
        cache._shape = None if shape is None else tuple(shape)
        cache.tensors = [t if device is None else t.to(device) for t in tensors]
        cache.slots = None if not tensors else slots if device is None else slots.to(device)
        cache.gained = gained
        return cache

    def _check_dtype(self, new: Tensor, what: str) -> None:
        """A memory restored from a state meets the chunk's keys: one dtype (else a raw torch error)."""
        if self.tensors and self.tensors[0].dtype != new.dtype:
            raise ValueError(
                f"the memory holds {self.tensors[0].dtype} {what} but this chunk's are {new.dtype} "
                "(a state from a model or autocast of another dtype?)"
            )

    def _in_memory_dtype(self, new: Tensor, dtype: torch.dtype | None) -> Tensor:
        """Tokens joining a memory of tokens, in its dtype: under autocast the descriptors (a matmul) come in the
        autocast dtype while the anchor (frame 0's patches) and so the memory stay in the layer input's `dtype`, as the
        one-forward streaming-equivalent set is (torch.cat promotes). A memory of any other dtype raises (a state from a
        model or autocast of another dtype)."""
        if not self.tensors or self.tensors[0].dtype == new.dtype:
            return new
        held = self.tensors[0].dtype
        if held != dtype or torch.promote_types(held, new.dtype) != held:
            raise ValueError(
                f"the memory holds {held} tokens but this chunk's are {new.dtype} "
                "(a state from a model or autocast of another dtype?)"
            )
        return new.to(held)

    def __len__(self) -> int:  # tokens in the memory
        return self.tensors[0].shape[2 if self.store == "kv" else 1] if self.tensors else 0

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.tensors)


# -- sequence parallelism: the processes of a group hold contiguous slices of the frames -------------
@dataclass(frozen=True, eq=False)
class SequenceShard:
    """This process's contiguous slice of a sequence split across a torch.distributed `group` whose ranks hold the
    frames in rank order: `rank`, this process's rank; `counts`, the frames each rank holds (Python ints >= 1)."""

    group: object
    rank: int
    counts: tuple
    offset = property(lambda self: sum(self.counts[: self.rank]))  # the sequence's index of this rank's first frame
    frames = property(lambda self: self.counts[self.rank])  # this rank's frame count
    total = property(lambda self: sum(self.counts))  # the sequence's frame count


def _all_gather(x: Tensor, shard: SequenceShard) -> Tensor:
    """(n, ...) on every rank -> (S, ...): each rank's rows in rank order (padded to equal sizes)."""
    most, x = max(shard.counts), x.contiguous()
    if x.shape[0] < most:
        x = torch.cat([x, x.new_zeros(most - x.shape[0], *x.shape[1:])])
    out = x.new_empty(len(shard.counts) * most, *x.shape[1:])
    torch.distributed.all_gather_into_tensor(out, x, group=shard.group)
    return torch.cat([out[i * most : i * most + n] for i, n in enumerate(shard.counts)])


class _GatherFrames(torch.autograd.Function):
    """All-gather along the frame axis; backward: reduce-scatter (each rank gets the sum over ranks of its frames'
    gradient)."""

    @staticmethod
    def forward(ctx, x: Tensor, shard: SequenceShard) -> Tensor:
        ctx.shard = shard
        return _all_gather(x, shard)

    @staticmethod
    def backward(ctx, grad: Tensor):
        shard, most = ctx.shard, max(ctx.shard.counts)
        parts = [
            t
            for part in grad.split(list(shard.counts))
            for t in (part, part.new_zeros(most - part.shape[0], *part.shape[1:]))
        ]
        out = grad.new_empty(most, *grad.shape[1:])
        torch.distributed.reduce_scatter_tensor(out, torch.cat(parts).contiguous(), group=shard.group)
        return out[: shard.frames], None


class _AllReduceSum(torch.autograd.Function):
    """Sum over the ranks of a group; backward: the sum over ranks of the gradient."""

    @staticmethod
    def forward(ctx, x: Tensor, group) -> Tensor:
        ctx.group = group
        out = x.clone(memory_format=torch.contiguous_format)
        torch.distributed.all_reduce(out, group=group)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        grad = grad.clone(memory_format=torch.contiguous_format)
        torch.distributed.all_reduce(grad, group=ctx.group)
        return grad, None


def gather_frames(x: Tensor, shard: SequenceShard | None, dim: int = 1) -> Tensor:
    """Every rank's frames along `dim` in rank order, (.., n, ..) -> (.., S, ..); differentiable for floats (backward:
    reduce-scatter); x itself when shard is None."""
    if shard is None:
        return x
    moved = x.movedim(dim, 0)
    return (_GatherFrames.apply(moved, shard) if x.is_floating_point() else _all_gather(moved, shard)).movedim(0, dim)


def _from_owner(t: Tensor, mine: Tensor, shard: SequenceShard) -> Tensor:
    """t (B, a, ...) valid where `mine` (B, a): every rank's valid rows, summed over the group."""
    t = t * mine.view(*mine.shape, *([1] * (t.dim() - 2))).to(t.dtype)
    if t.is_floating_point():
        return _AllReduceSum.apply(t, shard.group)
    t = t.contiguous()
    torch.distributed.all_reduce(t, group=shard.group)
    return t


# -- input validation ---------------------------------------------------------------------------------
def _check_rope_map(attn, rope_map, layout: FrameLayout, pos) -> None:
    if rope_map is None:
        return
    if not isinstance(rope_map, RopeMap):
        raise TypeError(f"rope_map must be None or a RopeMap, got {type(rope_map).__name__}")
    exporting = getattr(torch.compiler, "is_exporting", bool)()  # (torch.export's tracer proxies modules: no identity)
    if rope_map.rope is not attn.rope and not exporting:
        raise ValueError("rope_map must be made from this attention's rope (RopeMap(attn.rope, positions))")
    if rope_map.tokens_per_frame != layout.tokens_per_frame:
        raise ValueError(
            f"rope_map holds {rope_map.tokens_per_frame} positions a frame, the layout {layout.tokens_per_frame} tokens"
        )
    if pos is not None:
        rope_map.check(pos)


def _check_inputs(attn, x, pos, layout, keyframes, cache, shard, key_values=None, frame_offset=0) -> None:
    """DescriptorAttention.forward's (and key_values') inputs: a clear ValueError/TypeError for each."""
    if not isinstance(x, Tensor) or x.dim() != 3:
        raise ValueError(f"x must be a (B, S*P, C) tensor, got {_shape(x)}")
    B, N, C = x.shape
    if C != attn.dim:
        raise ValueError(f"x must have C={attn.dim} channels, got {C}")
    if layout is None:
        raise ValueError(
            "DescriptorAttention needs layout=FrameLayout(frames, height, width, patch_start_idx) "
            "(patch_vggt supplies it from the images); got layout=None"
        )
    if not isinstance(layout, FrameLayout):
        raise TypeError(f"layout must be a FrameLayout, got {type(layout).__name__}")
    if N != layout.frames * layout.tokens_per_frame:
        raise ValueError(
            f"x has N={N} tokens but layout {layout} expects S*P = {layout.frames}*{layout.tokens_per_frame}"
            f" = {layout.frames * layout.tokens_per_frame}"
        )
    if pos is None:
        if attn.rope is not None:
            raise ValueError("pos must be given (B, S*P, 2) integer positions when rope is set, got None")
    elif not isinstance(pos, Tensor) or tuple(pos.shape) != (B, N, 2):
        raise ValueError(f"pos must have shape (B, S*P, 2) = {(B, N, 2)}, got {_shape(pos)}")
    elif pos.dtype.is_floating_point or pos.dtype.is_complex or pos.dtype == torch.bool:
        raise ValueError(f"pos must have an integer dtype (positions index the RoPE table), got {pos.dtype}")
    if shard is not None:
        if not isinstance(shard, SequenceShard):
            raise TypeError(f"shard must be a SequenceShard, got {type(shard).__name__}")
        if shard.frames != layout.frames:
            raise ValueError(f"shard holds {shard.frames} frames on this rank but layout has {layout.frames}")
    if cache is not None:
        if not isinstance(cache, DescriptorCache):
            raise TypeError(f"cache must be a DescriptorCache, got {type(cache).__name__}")
        if attn.mode == "frame":
            raise ValueError("a frame-local layer (mode='frame') keeps no streaming memory: pass cache=None")
        if shard is not None:
            raise ValueError("streaming (cache=) and sequence parallelism (shard=) do not combine")
        cache.check(B, layout)
    if key_values is not None:
        if not isinstance(key_values, KeyValues):
            raise TypeError(
                f"key_values must be a KeyValues (DescriptorAttention.key_values), got {type(key_values).__name__}"
            )
        if attn.mode == "frame":
            raise ValueError("a frame-local layer (mode='frame') attends within each frame: pass key_values=None")
        if cache is not None or shard is not None or keyframes is not None:
            raise ValueError("key_values is the layer's whole key/value set: pass no cache, shard or keyframes with it")
        if key_values.k is None or key_values.k.shape[0] != B:
            raise ValueError(f"key_values must be projected keys/values for batch size {B}, got {_shape(key_values.k)}")
        grid = (layout.height, layout.width, layout.patch_start_idx)
        if key_values.grid is not None and tuple(key_values.grid) != grid:
            raise ValueError(
                f"key_values were built from frames of (height, width, patch_start_idx) = {tuple(key_values.grid)}, "
                f"the queries' layout has {grid}"
            )
        if (key_values.anchor is None) != (attn.chunk_size is None):
            built = "one-forward" if key_values.anchor is None else "streaming-equivalent"
            runs = "one-forward" if attn.chunk_size is None else f"chunk_size={attn.chunk_size}"
            raise ValueError(
                f"key_values were built for {built} attention but this layer runs {runs} attention: "
                "build them with this layer's key_values()"
            )
        if (
            isinstance(frame_offset, bool)
            or not isinstance(frame_offset, int)
            or not 0 <= frame_offset <= key_values.frames - layout.frames
        ):
            raise ValueError(
                f"frame_offset must be an int in [0, {key_values.frames - layout.frames}] (the set covers "
                f"{key_values.frames} frames, x holds {layout.frames}), got {frame_offset!r}"
            )
    elif frame_offset != 0:
        raise ValueError(
            "frame_offset places x in a sequence whose key_values are given: pass key_values=..., got "
            f"frame_offset={frame_offset!r} alone"
        )
    if keyframes is not None and layout.max_frames is not None:  # slots, some empty: their shape
        slots = num_keyframes(layout.max_frames, attn.keyframe_every, attn.min_keyframes)
        if not isinstance(keyframes, Tensor) or tuple(keyframes.shape) != (B, slots):
            raise ValueError(
                f"keyframes must be ({B}, {slots}) slots for max_frames={layout.max_frames} (num_keyframes of it), "
                f"got {_shape(keyframes)}"
            )
        if keyframes.dtype not in (torch.long, torch.int32):
            raise ValueError(f"keyframes must be an integer (long) tensor, got {keyframes.dtype}")
    elif keyframes is not None:  # the checks a keyframe_selector's output gets
        _check_keyframes(keyframes, B, layout.frames if shard is None else shard.total, anchors=True)
