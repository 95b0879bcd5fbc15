"""Compressed descriptor attention (FlashVGGT, sec. 3.2) as a drop-in for VGGT's global attention.

VGGT's global attention is dense self-attention over every token of every frame: O((S*P)^2).
Descriptor attention keeps every token as a query but lets it attend to a compact key/value set,
gathered from the attention's input *before* the key/value projection:

  (a) per frame: its special tokens (camera + registers) unchanged, and its h x w patch grid
      resized bilinearly to (max(1, h // r), max(1, w // r)) -- the "descriptors";
  (b) anchor frames at full resolution (patch tokens only): frame 0, which defines the world
      frame, and k-means keyframes (one every `keyframe_every` frames).

Queries use the first C rows of `qkv`, keys/values the last 2C rows, so the module has exactly the
parameters (and state-dict keys) of VGGT's `Attention` and loads its checkpoints unchanged. With
ratio=1 the key/value set is the dense token set and the output equals dense attention.

This file depends on torch only and imports nothing from VGGT: copy it into your project.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "FrameLayout",
    "DescriptorAttention",
    "select_keyframes",
    "num_keyframes",
    "KMEANS_ITERS",
]

KMEANS_ITERS = 20  # fixed Lloyd iteration count: no data-dependent stopping, no host sync


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int >= {minimum}, got {type(value).__name__} {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


@dataclass(frozen=True)
class FrameLayout:
    """How a global-attention sequence (B, S*P, C) splits into frames.

    frames: S. height, width: the patch grid h x w. patch_start_idx: special tokens per frame
    (camera + registers, 5 in VGGT), stored before the h*w patch tokens of each frame.
    """

    frames: int
    height: int
    width: int
    patch_start_idx: int

    def __post_init__(self):
        _check_int("FrameLayout.frames", self.frames, 1)
        _check_int("FrameLayout.height", self.height, 1)
        _check_int("FrameLayout.width", self.width, 1)
        _check_int("FrameLayout.patch_start_idx", self.patch_start_idx, 0)

    @property
    def tokens_per_frame(self) -> int:
        """P = patch_start_idx + height * width."""
        return self.patch_start_idx + self.height * self.width


def num_keyframes(frames: int, keyframe_every: int) -> int:
    """k = min(S // keyframe_every, S - 1): one keyframe per `keyframe_every` frames, never frame 0."""
    return min(frames // keyframe_every, frames - 1)


def select_keyframes(frame_features: Tensor, k: int, iters: int = KMEANS_ITERS) -> Tensor:
    """Pick k representative frames by k-means over per-frame features.

    frame_features: (B, S, C), e.g. the per-frame mean of the encoder's patch tokens.
    Returns (B, k) long, sorted ascending: k distinct frames in 1..S-1 (frame 0 is an anchor
    already, so it is left out of the clustering). Each cluster is represented by its member
    nearest the centre; a cluster left empty takes the unchosen frame farthest from its own centre.
    Deterministic (farthest-point initialisation, `iters` Lloyd steps, first index on ties), no
    global RNG, no host synchronisation; computed in float32 on centred data, without gradient.
    """
    if not isinstance(frame_features, Tensor) or frame_features.dim() != 3:
        got = tuple(frame_features.shape) if isinstance(frame_features, Tensor) else type(frame_features).__name__
        raise ValueError(f"frame_features must be a (B, S, C) tensor, got {got}")
    if not frame_features.is_floating_point():
        raise TypeError(f"frame_features must be floating point, got {frame_features.dtype}")
    B, S, _ = frame_features.shape
    _check_int("k", k, 0)
    if k > S - 1:
        raise ValueError(f"k must be <= S - 1 = {S - 1} (frame 0 is never a keyframe), got k={k}")
    _check_int("iters", iters, 0)
    device = frame_features.device
    if k == 0:
        return torch.zeros(B, 0, dtype=torch.long, device=device)

    x = frame_features.detach()[:, 1:].float()  # (B, M, C) candidates: frames 1..S-1
    x = x - x.mean(dim=1, keepdim=True)  # centred: the |x|^2 - 2xc + |c|^2 form stays accurate
    M = x.shape[1]
    x2 = (x * x).sum(-1)  # (B, M)

    def sq_dist(c: Tensor) -> Tensor:  # (B, k', C) -> (B, M, k')
        return (x2[:, :, None] - 2 * x @ c.transpose(1, 2) + (c * c).sum(-1)[:, None, :]).clamp_min(0)

    # farthest-point initialisation: the point farthest from the mean, then repeatedly the point
    # farthest from every centre chosen so far
    first = x2.argmax(dim=1)  # (B,)
    centres = x.gather(1, first[:, None, None].expand(-1, 1, x.shape[2]))  # (B, 1, C)
    nearest = sq_dist(centres)[:, :, 0]  # (B, M)
    for _ in range(k - 1):
        nxt = nearest.argmax(dim=1)
        c = x.gather(1, nxt[:, None, None].expand(-1, 1, x.shape[2]))
        centres = torch.cat([centres, c], dim=1)
        nearest = torch.minimum(nearest, sq_dist(c)[:, :, 0])

    for _ in range(iters):  # Lloyd; an empty cluster keeps its centre
        assign = sq_dist(centres).argmin(dim=2)  # (B, M)
        onehot = F.one_hot(assign, k).to(x.dtype)  # (B, M, k)
        counts = onehot.sum(dim=1)  # (B, k)
        sums = onehot.transpose(1, 2) @ x  # (B, k, C)
        centres = torch.where(counts[..., None] > 0, sums / counts.clamp_min(1)[..., None], centres)

    d = sq_dist(centres)  # (B, M, k)
    assign = d.argmin(dim=2)  # (B, M)
    member = assign[:, :, None] == torch.arange(k, device=device)  # (B, M, k)
    nonempty = member.any(dim=1)  # (B, k)
    rep = torch.where(member, d, torch.full_like(d, math.inf)).argmin(dim=1)  # (B, k) nearest member
    # clusters are disjoint, so non-empty clusters have distinct representatives; empty ones take
    # the unchosen frames worst served by their own centre, in order
    chosen = torch.zeros(B, M, device=device).scatter_add(1, rep, nonempty.float()) > 0  # (B, M)
    own = d.gather(2, assign[:, :, None])[:, :, 0]  # (B, M)
    order = torch.where(chosen, torch.full_like(own, -1.0), own).argsort(dim=1, descending=True, stable=True)
    slot = (~nonempty).long().cumsum(dim=1) - 1  # (B, k): rank among empty clusters
    filler = order.gather(1, slot.clamp_min(0))
    rep = torch.where(nonempty, rep, filler)
    return rep.sort(dim=1).values + 1  # back to frame indices 1..S-1


class DescriptorAttention(nn.Module):
    """Global attention from every token to compressed descriptors plus full-resolution anchors.

    Constructor arguments mirror VGGT's Attention (and its submodule names: qkv, q_norm, k_norm,
    attn_drop, proj, proj_drop, rope), so state dicts are interchangeable. Keyword-only options:

    ratio: r >= 1; each frame's h x w patch grid becomes (max(1, h//r), max(1, w//r)) descriptors.
        ratio=1 is exactly dense attention (the anchor flags then add nothing).
    keyframe_every: one k-means keyframe per this many frames: k = min(S // keyframe_every, S - 1).
    special_tokens: keep every frame's camera + register tokens in the key/value set.
    first_frame: keep frame 0's patch tokens at full resolution.
    keyframes: keep the keyframes' patch tokens at full resolution.
    """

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
        *,
        ratio: int = 4,
        keyframe_every: int = 200,
        special_tokens: bool = True,
        first_frame: bool = True,
        keyframes: bool = True,
    ) -> None:
        super().__init__()
        _check_int("dim", dim, 1)
        _check_int("num_heads", num_heads, 1)
        if dim % num_heads:
            raise ValueError(f"dim must be divisible by num_heads, got dim={dim}, num_heads={num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim**-0.5
        self.fused_attn = fused_attn
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = norm_layer(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = norm_layer(self.head_dim) if qk_norm else nn.Identity()
        self.attn_drop = nn.Dropout(attn_drop)
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.proj_drop = nn.Dropout(proj_drop)
        self.rope = rope
        self.configure(
            ratio=ratio,
            keyframe_every=keyframe_every,
            special_tokens=special_tokens,
            first_frame=first_frame,
            keyframes=keyframes,
        )

    # -- construction -------------------------------------------------------------------------

    OPTIONS = ("ratio", "keyframe_every", "special_tokens", "first_frame", "keyframes")
    _SUBMODULES = ("qkv", "q_norm", "k_norm", "attn_drop", "proj", "proj_drop")

    @staticmethod
    def check_options(**options) -> dict:
        """Validate descriptor options; returns them with defaults filled in. Raises before any change."""
        unknown = sorted(set(options) - set(DescriptorAttention.OPTIONS))
        if unknown:
            raise TypeError(f"unknown DescriptorAttention option(s) {unknown}; expected a subset of {list(DescriptorAttention.OPTIONS)}")
        opts = dict(ratio=4, keyframe_every=200, special_tokens=True, first_frame=True, keyframes=True)
        opts.update(options)
        _check_int("ratio", opts["ratio"], 1)
        _check_int("keyframe_every", opts["keyframe_every"], 1)
        for flag in ("special_tokens", "first_frame", "keyframes"):
            if not isinstance(opts[flag], bool):
                raise TypeError(f"{flag} must be a bool, got {type(opts[flag]).__name__} {opts[flag]!r}")
        return opts

    def configure(self, **options) -> DescriptorAttention:
        """Change options in place (validated first); unspecified ones keep their current value."""
        current = {name: getattr(self, name) for name in self.OPTIONS if hasattr(self, name)}
        opts = self.check_options(**{**current, **options})
        for name, value in opts.items():
            setattr(self, name, value)
        return self

    @classmethod
    def from_attention(cls, attn: nn.Module, **options) -> DescriptorAttention:
        """Wrap an existing VGGT Attention, sharing its submodules (the very same Parameters).

        The wrapper registers the original's submodules under the same names in the same order,
        so `state_dict()` keys, order and tensors are identical.
        """
        missing = [n for n in ("num_heads", "qkv", "proj") if not hasattr(attn, n)]
        if not isinstance(attn, nn.Module) or missing:
            raise TypeError(f"expected a VGGT-style Attention module with num_heads, qkv, proj; got {type(attn).__name__} (missing {missing})")
        qkv = attn.qkv
        if not isinstance(qkv, nn.Linear) or qkv.out_features != 3 * qkv.in_features:
            raise TypeError(f"expected attn.qkv to be nn.Linear(C, 3C), got {qkv!r}")
        opts = cls.check_options(**options)
        self = cls.__new__(cls)
        nn.Module.__init__(self)
        dim = qkv.in_features
        self.num_heads = attn.num_heads
        self.head_dim = getattr(attn, "head_dim", dim // attn.num_heads)
        self.scale = getattr(attn, "scale", self.head_dim**-0.5)
        self.fused_attn = getattr(attn, "fused_attn", True)
        for name, module in attn._modules.items():  # same names, same order -> same state dict
            self._modules[name] = module
        for name, p in attn._parameters.items():
            self._parameters[name] = p
        for name, b in attn._buffers.items():
            self._buffers[name] = b
        self._non_persistent_buffers_set = set(attn._non_persistent_buffers_set)
        defaults = dict(q_norm=nn.Identity(), k_norm=nn.Identity(), attn_drop=nn.Dropout(0.0), proj_drop=nn.Dropout(0.0), rope=None)
        for name, default in defaults.items():
            if name not in self._modules:
                setattr(self, name, default)
        self.configure(**opts)
        self.train(attn.training)
        return self

    def extra_repr(self) -> str:
        return (
            f"heads={self.num_heads}, head_dim={self.head_dim}, ratio={self.ratio}, "
            f"keyframe_every={self.keyframe_every}, special_tokens={self.special_tokens}, "
            f"first_frame={self.first_frame}, keyframes={self.keyframes}, fused_attn={self.fused_attn}"
        )

    # -- the key/value set ----------------------------------------------------------------------

    def descriptor_size(self, layout: FrameLayout) -> tuple[int, int]:
        """(h', w') = (max(1, h // r), max(1, w // r))."""
        return max(1, layout.height // self.ratio), max(1, layout.width // self.ratio)

    def kv_length(self, layout: FrameLayout) -> int:
        """Number of key/value tokens for one sequence with this layout (k from keyframe_every)."""
        S, psi, hw = layout.frames, layout.patch_start_idx, layout.height * layout.width
        if self.ratio == 1:
            return S * (psi + hw)
        hd, wd = self.descriptor_size(layout)
        k = num_keyframes(S, self.keyframe_every) if self.keyframes else 0
        return S * ((psi if self.special_tokens else 0) + hd * wd) + (int(self.first_frame) + k) * hw

    def kv_tokens(self, x: Tensor, pos: Tensor | None, layout: FrameLayout, keyframes: Tensor | None):
        """Gather the key/value tokens from x (pre-projection) and their positions.

        x: (B, S*P, C), pos: (B, S*P, 2) integer or None, keyframes: (B, k) long or None.
        Returns kv (B, L, C) and kv_pos (B, L, 2) or None.
        Order: per frame [special tokens, descriptors], then frame 0's patches, then keyframes'.
        """
        B, N, C = x.shape
        S, h, w, psi = layout.frames, layout.height, layout.width, layout.patch_start_idx
        if self.ratio == 1:
            return x, pos
        hd, wd = self.descriptor_size(layout)
        frames = x.view(B, S, psi + h * w, C)
        grid = frames[:, :, psi:].reshape(B * S, h, w, C).permute(0, 3, 1, 2)  # (B*S, C, h, w)
        work = torch.promote_types(x.dtype, torch.float32)  # bf16/fp16 -> float32; float64 stays
        desc = F.interpolate(grid.to(work), size=(hd, wd), mode="bilinear", align_corners=False, antialias=False)
        desc = desc.to(x.dtype).permute(0, 2, 3, 1).reshape(B, S, hd * wd, C)
        parts = [torch.cat([frames[:, :, :psi], desc], dim=2) if self.special_tokens else desc]
        parts = [parts[0].reshape(B, -1, C)]  # (B, S*(psi'+hd*wd), C)

        if pos is not None:
            fpos = pos.view(B, S, psi + h * w, 2)
            gpos = fpos[:, :, psi:].reshape(B * S, h, w, 2).permute(0, 3, 1, 2)  # (B*S, 2, h, w)
            dpos = F.interpolate(gpos.float(), size=(hd, wd), mode="nearest").to(pos.dtype)
            dpos = dpos.permute(0, 2, 3, 1).reshape(B, S, hd * wd, 2)
            pos_parts = [torch.cat([fpos[:, :, :psi], dpos], dim=2) if self.special_tokens else dpos]
            pos_parts = [pos_parts[0].reshape(B, -1, 2)]

        anchors = []  # (B, a) frame indices kept at full resolution
        if self.first_frame:
            anchors.append(torch.zeros(B, 1, dtype=torch.long, device=x.device))
        if self.keyframes:
            if keyframes is None:
                k = num_keyframes(S, self.keyframe_every)
                keyframes = select_keyframes(frames[:, :, psi:].mean(dim=2), k) if k > 0 else None
            if keyframes is not None and keyframes.shape[1] > 0:
                anchors.append(keyframes.to(device=x.device, dtype=torch.long))
        if anchors:
            idx = torch.cat(anchors, dim=1)  # (B, a)
            a = idx.shape[1]
            flat = (idx + S * torch.arange(B, device=x.device)[:, None]).reshape(-1)  # (B*a,)
            patches = frames[:, :, psi:].reshape(B * S, h * w, C)
            parts.append(patches.index_select(0, flat).reshape(B, a * h * w, C))
            if pos is not None:
                ppos = fpos[:, :, psi:].reshape(B * S, h * w, 2)
                pos_parts.append(ppos.index_select(0, flat).reshape(B, a * h * w, 2))
        kv = torch.cat(parts, dim=1)
        kv_pos = torch.cat(pos_parts, dim=1) if pos is not None else None
        return kv, kv_pos

    # -- forward -----------------------------------------------------------------------------

    def _check_inputs(self, x: Tensor, pos: Tensor | None, layout: FrameLayout | None, keyframes: Tensor | None) -> None:
        if not isinstance(x, Tensor) or x.dim() != 3:
            got = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"x must be a (B, S*P, C) tensor, got {got}")
        B, N, C = x.shape
        if C != self.qkv.in_features:
            raise ValueError(f"x must have C={self.qkv.in_features} channels, got {C}")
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
            if self.rope is not None:
                raise ValueError("pos must be given (B, S*P, 2) integer positions when rope is set, got None")
        else:
            if not isinstance(pos, Tensor) or tuple(pos.shape) != (B, N, 2):
                got = tuple(pos.shape) if isinstance(pos, Tensor) else type(pos).__name__
                raise ValueError(f"pos must have shape (B, S*P, 2) = {(B, N, 2)}, got {got}")
            if pos.is_floating_point() or pos.is_complex() or pos.dtype == torch.bool:
                raise ValueError(f"pos must have an integer dtype (positions index the RoPE table), got {pos.dtype}")
        if keyframes is not None:
            if not isinstance(keyframes, Tensor) or keyframes.dim() != 2 or keyframes.shape[0] != B:
                got = tuple(keyframes.shape) if isinstance(keyframes, Tensor) else type(keyframes).__name__
                raise ValueError(f"keyframes must be a (B, k) = ({B}, k) long tensor, got {got}")
            if keyframes.dtype not in (torch.long, torch.int32):
                raise ValueError(f"keyframes must be an integer (long) tensor, got {keyframes.dtype}")
            if keyframes.device.type == "cpu" and keyframes.numel() and not torch.compiler.is_compiling():
                # value check only where it costs no device sync; elsewhere index_select asserts
                lo, hi = int(keyframes.min()), int(keyframes.max())
                if lo < 0 or hi >= layout.frames:
                    raise ValueError(f"keyframes must lie in [0, S) = [0, {layout.frames}), got values in [{lo}, {hi}]")

    def forward(
        self,
        x: Tensor,
        pos: Tensor | None = None,
        *,
        layout: FrameLayout | None = None,
        keyframes: Tensor | None = None,
    ) -> Tensor:
        """x: (B, S*P, C) frame-major (token t of frame s at s*P + t); pos: (B, S*P, 2) integer
        (y, x) or None; layout: the FrameLayout of x; keyframes: (B, k) frame indices, or None to
        choose them from x (per-frame mean of patch tokens). Returns (B, S*P, C)."""
        self._check_inputs(x, pos, layout, keyframes)
        B, N, C = x.shape
        H, D = self.num_heads, self.head_dim
        w_q, w_kv = self.qkv.weight[:C], self.qkv.weight[C:]
        b_q, b_kv = (None, None) if self.qkv.bias is None else (self.qkv.bias[:C], self.qkv.bias[C:])

        q = F.linear(x, w_q, b_q).view(B, N, H, D).transpose(1, 2)  # (B, H, N, D)
        kv, kv_pos = self.kv_tokens(x, pos, layout, keyframes)  # (B, L, C), (B, L, 2)
        L = kv.shape[1]
        k, v = F.linear(kv, w_kv, b_kv).view(B, L, 2, H, D).permute(2, 0, 3, 1, 4).unbind(0)  # (B, H, L, D)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None:
            q = self.rope(q, pos)
            k = self.rope(k, kv_pos)

        if self.fused_attn:
            out = F.scaled_dot_product_attention(q, k, v, dropout_p=self.attn_drop.p if self.training else 0.0)
        else:
            attn = (q * self.scale) @ k.transpose(-2, -1)  # (B, H, N, L)
            attn = self.attn_drop(attn.softmax(dim=-1))
            out = attn @ v
        out = out.transpose(1, 2).reshape(B, N, C)  # (B, N, C)
        return self.proj_drop(self.proj(out))
