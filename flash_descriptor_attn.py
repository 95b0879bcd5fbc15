"""Compressed descriptor attention (FlashVGGT, sec. 3.2) as a drop-in for VGGT's global attention.

VGGT's global attention is dense self-attention over every token of every frame: O((S*P)^2).
Descriptor attention keeps every token as a query but lets it attend to a compact key/value set,
gathered from the attention's input *before* the key/value projection:

  (a) per frame: its special tokens (camera + registers) unchanged, and its h x w patch grid
      resized bilinearly to (max(1, h // r), max(1, w // r)) -- the "descriptors";
  (b) anchor frames at full resolution (patch tokens only): frame 0, which defines the world
      frame, and k-means keyframes (one every `keyframe_every` frames).

For chunk-recursive streaming (sec. 3.3) a `DescriptorCache` per layer keeps earlier chunks'
descriptors (M_t = [M_{t-1}, D_t[::p]], frame 0's patches first); the `chunk_size`/`retain_every`
options give one whole-sequence forward exactly the key/value sets that streaming gives each frame.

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
    "DescriptorCache",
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
    chunk_size, retain_every: the streaming-equivalent training mode (chunk_size=None: off). Each
        query frame then sees exactly what chunk-recursive inference (`DescriptorCache`) gives it:
        frame 0's patches, the units of frames 0, p, 2p, ... of every earlier chunk of c frames,
        and all units of its own chunk; no keyframes. c = p = 1 is the paper's causal stage.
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
        chunk_size: int | None = None,
        retain_every: int = 5,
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
            chunk_size=chunk_size,
            retain_every=retain_every,
        )

    # -- construction -------------------------------------------------------------------------

    OPTIONS = ("ratio", "keyframe_every", "special_tokens", "first_frame", "keyframes", "chunk_size", "retain_every")

    @staticmethod
    def check_options(**options) -> dict:
        """Validate descriptor options; returns them with defaults filled in. Raises before any change."""
        unknown = sorted(set(options) - set(DescriptorAttention.OPTIONS))
        if unknown:
            raise TypeError(f"unknown DescriptorAttention option(s) {unknown}; expected a subset of {list(DescriptorAttention.OPTIONS)}")
        opts = dict(ratio=4, keyframe_every=200, special_tokens=True, first_frame=True, keyframes=True, chunk_size=None, retain_every=5)
        opts.update(options)
        _check_int("ratio", opts["ratio"], 1)
        _check_int("keyframe_every", opts["keyframe_every"], 1)
        if opts["chunk_size"] is not None:
            _check_int("chunk_size", opts["chunk_size"], 1)
        _check_int("retain_every", opts["retain_every"], 1)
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
        text = (
            f"heads={self.num_heads}, head_dim={self.head_dim}, ratio={self.ratio}, "
            f"keyframe_every={self.keyframe_every}, special_tokens={self.special_tokens}, "
            f"first_frame={self.first_frame}, keyframes={self.keyframes}, fused_attn={self.fused_attn}"
        )
        if self.chunk_size is not None:
            text += f", chunk_size={self.chunk_size}, retain_every={self.retain_every}"
        return text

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

    def frame_units(self, x: Tensor, pos: Tensor | None, layout: FrameLayout) -> tuple[Tensor, Tensor | None]:
        """Each frame's key/value unit, before projection: [special tokens, descriptors].

        x: (B, S*P, C), pos: (B, S*P, 2) or None. Returns (B, S, U, C) and (B, S, U, 2) or None,
        U = psi + h'*w' (h'*w' with special_tokens=False). At ratio 1 a unit is the whole frame.
        """
        B, _, C = x.shape
        S, h, w, psi = layout.frames, layout.height, layout.width, layout.patch_start_idx
        frames = x.reshape(B, S, psi + h * w, C)
        fpos = None if pos is None else pos.reshape(B, S, psi + h * w, 2)
        if self.ratio == 1:
            return frames, fpos
        hd, wd = self.descriptor_size(layout)
        grid = frames[:, :, psi:].reshape(B * S, h, w, C).permute(0, 3, 1, 2)  # (B*S, C, h, w)
        work = torch.promote_types(x.dtype, torch.float32)  # bf16/fp16 -> float32; float64 stays
        desc = F.interpolate(grid.to(work), size=(hd, wd), mode="bilinear", align_corners=False, antialias=False)
        desc = desc.to(x.dtype).permute(0, 2, 3, 1).reshape(B, S, hd * wd, C)  # (B, S, h'*w', C)
        units = torch.cat([frames[:, :, :psi], desc], dim=2) if self.special_tokens else desc
        if fpos is None:
            return units, None
        gpos = fpos[:, :, psi:].reshape(B * S, h, w, 2).permute(0, 3, 1, 2)  # (B*S, 2, h, w)
        dpos = F.interpolate(gpos.float(), size=(hd, wd), mode="nearest").to(pos.dtype)
        dpos = dpos.permute(0, 2, 3, 1).reshape(B, S, hd * wd, 2)
        upos = torch.cat([fpos[:, :, :psi], dpos], dim=2) if self.special_tokens else dpos
        return units, upos

    @staticmethod
    def anchor_tokens(x: Tensor, pos: Tensor | None, layout: FrameLayout, frames: Tensor) -> tuple[Tensor, Tensor | None]:
        """Full-resolution patch tokens of the frames `frames` (B, a): (B, a*h*w, C), (B, a*h*w, 2)."""
        B, _, C = x.shape
        S, psi, hw = layout.frames, layout.patch_start_idx, layout.height * layout.width
        a = frames.shape[1]
        flat = (frames + S * torch.arange(B, device=x.device)[:, None]).reshape(-1)  # (B*a,)
        tokens = x.reshape(B * S, psi + hw, C)[:, psi:].index_select(0, flat).reshape(B, a * hw, C)
        if pos is None:
            return tokens, None
        return tokens, pos.reshape(B * S, psi + hw, 2)[:, psi:].index_select(0, flat).reshape(B, a * hw, 2)

    def kv_tokens(self, x: Tensor, pos: Tensor | None, layout: FrameLayout, keyframes: Tensor | None):
        """The whole-sequence key/value tokens, before projection, and their positions.

        x: (B, S*P, C), pos: (B, S*P, 2) integer or None, keyframes: (B, k) long or None (then
        chosen from x). Returns (B, L, C) and (B, L, 2) or None.
        Order: every frame's unit [special tokens, descriptors], then frame 0's patches, then the
        keyframes' patches.
        """
        B, _, C = x.shape
        S, psi = layout.frames, layout.patch_start_idx
        units, upos = self.frame_units(x, pos, layout)
        kv, kv_pos = units.reshape(B, -1, C), None if upos is None else upos.reshape(B, -1, 2)
        if self.ratio == 1:
            return kv, kv_pos
        anchors = []  # (B, a) frame indices kept at full resolution
        if self.first_frame:
            anchors.append(torch.zeros(B, 1, dtype=torch.long, device=x.device))
        if self.keyframes:
            if keyframes is None:
                k = num_keyframes(S, self.keyframe_every)
                if k > 0:
                    keyframes = select_keyframes(x.reshape(B, S, -1, C)[:, :, psi:].mean(dim=2), k)
            if keyframes is not None and keyframes.shape[1] > 0:
                anchors.append(keyframes.to(device=x.device, dtype=torch.long))
        if not anchors:
            return kv, kv_pos
        tokens, tpos = self.anchor_tokens(x, pos, layout, torch.cat(anchors, dim=1))
        kv = torch.cat([kv, tokens], dim=1)
        kv_pos = None if pos is None else torch.cat([kv_pos, tpos], dim=1)
        return kv, kv_pos

    # -- projections and attention ----------------------------------------------------------------

    def project_q(self, x: Tensor, pos: Tensor | None) -> Tensor:
        """Queries from the first C rows of qkv, q_norm, rope: (B, N, C) -> (B, heads, N, D)."""
        B, N, C = x.shape
        bias = None if self.qkv.bias is None else self.qkv.bias[:C]
        q = F.linear(x, self.qkv.weight[:C], bias).view(B, N, self.num_heads, self.head_dim).transpose(1, 2)
        q = self.q_norm(q)
        return q if self.rope is None else self.rope(q, pos)

    def project_kv(self, tokens: Tensor, pos: Tensor | None) -> tuple[Tensor, Tensor]:
        """Keys/values from the last 2C rows of qkv, k_norm, rope: (B, L, C) -> 2 x (B, heads, L, D)."""
        B, L, C = tokens.shape
        bias = None if self.qkv.bias is None else self.qkv.bias[C:]
        kv = F.linear(tokens, self.qkv.weight[C:], bias).view(B, L, 2, self.num_heads, self.head_dim)
        k, v = kv.permute(2, 0, 3, 1, 4).unbind(0)  # (B, heads, L, D)
        k = self.k_norm(k)
        return (k if self.rope is None else self.rope(k, pos)), v

    def attend(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """Unmasked attention, (B, heads, N, D) x (B, heads, L, D) -> (B, heads, N, D)."""
        if self.fused_attn:
            return F.scaled_dot_product_attention(q, k, v, dropout_p=self.attn_drop.p if self.training else 0.0)
        attn = (q * self.scale) @ k.transpose(-2, -1)  # (B, heads, N, L)
        return self.attn_drop(attn.softmax(dim=-1)) @ v

    # -- forward -----------------------------------------------------------------------------

    def forward(
        self,
        x: Tensor,
        pos: Tensor | None = None,
        *,
        layout: FrameLayout | None = None,
        keyframes: Tensor | None = None,
        cache: DescriptorCache | None = None,
    ) -> Tensor:
        """x: (B, S*P, C) frame-major (token t of frame s at s*P + t); pos: (B, S*P, 2) integer
        (y, x) or None; layout: the FrameLayout of x; keyframes: (B, k) frame indices, or None to
        choose them from x (per-frame mean of patch tokens); cache: a DescriptorCache to run x as
        the next chunk of chunk-recursive inference (it is updated). Returns (B, S*P, C)."""
        self._check_inputs(x, pos, layout, keyframes, cache)
        B, N, C = x.shape
        q = self.project_q(x, pos)  # (B, H, N, D)
        if cache is not None:
            out = self._attend_streaming(q, x, pos, layout, cache)
        elif self.chunk_size is not None:
            out = self._attend_chunked(q, x, pos, layout)
        else:
            out = self.attend(q, *self.project_kv(*self.kv_tokens(x, pos, layout, keyframes)))
        out = out.transpose(1, 2).reshape(B, N, C)  # (B, N, C)
        return self.proj_drop(self.proj(out))

    def _frame0(self, x: Tensor, pos: Tensor | None, layout: FrameLayout):
        frame0 = torch.zeros(x.shape[0], 1, dtype=torch.long, device=x.device)
        return self.anchor_tokens(x, pos, layout, frame0)

    def _attend_chunked(self, q: Tensor, x: Tensor, pos: Tensor | None, layout: FrameLayout) -> Tensor:
        """Streaming-equivalent training: one attention call per chunk of c frames over
        [frame 0's patches, retained units of earlier chunks, this chunk's units]."""
        S, P = layout.frames, layout.tokens_per_frame
        c, p = self.chunk_size, self.retain_every
        units, upos = self.frame_units(x, pos, layout)  # (B, S, U, C)
        B, _, U, C = units.shape
        k, v = self.project_kv(units.reshape(B, S * U, C), None if upos is None else upos.reshape(B, S * U, 2))
        k, v = k.unflatten(2, (S, U)), v.unflatten(2, (S, U))  # (B, H, S, U, D)
        keys, values = [], []  # the memory: anchor first, then retained units in frame order
        if self.first_frame and self.ratio > 1:
            ka, va = self.project_kv(*self._frame0(x, pos, layout))
            keys.append(ka), values.append(va)
        outs = []
        for start in range(0, S, c):
            stop = min(start + c, S)
            kt = torch.cat([*keys, k[:, :, start:stop].flatten(2, 3)], dim=2)
            vt = torch.cat([*values, v[:, :, start:stop].flatten(2, 3)], dim=2)
            outs.append(self.attend(q[:, :, start * P:stop * P], kt, vt))
            keys.append(k[:, :, start:stop:p].flatten(2, 3))
            values.append(v[:, :, start:stop:p].flatten(2, 3))
        return torch.cat(outs, dim=2)

    def _attend_streaming(self, q: Tensor, x: Tensor, pos: Tensor | None, layout: FrameLayout, cache: DescriptorCache) -> Tensor:
        """One chunk of chunk-recursive inference: keys/values [memory, this chunk's units]; then
        the memory gains this chunk's units of frames 0, p, 2p, ... (and frame 0's patches on the
        first chunk)."""
        B, _, C = x.shape
        s, p = layout.frames, cache.retain_every
        units, upos = self.frame_units(x, pos, layout)  # (B, s, U, C)
        U = units.shape[2]
        flat = lambda t, last: None if t is None else t.reshape(B, -1, last)  # noqa: E731
        new = []  # what joins the memory before this chunk's units: frame 0's patches
        if cache.frames == 0 and self.first_frame and self.ratio > 1:
            new.append(self._frame0(x, pos, layout))
        cur = (flat(units, C), flat(upos, 2))
        if cache.store == "kv":
            projected = [self.project_kv(*t) for t in (*new, cur)]
            k = torch.cat([*cache.tensors[:1], *(kv[0] for kv in projected)], dim=2)
            v = torch.cat([*cache.tensors[1:], *(kv[1] for kv in projected)], dim=2)
            out = self.attend(q, k, v)
            ks, vs = projected[-1]
            keep_k = ks.unflatten(2, (s, U))[:, :, ::p].flatten(2, 3)
            keep_v = vs.unflatten(2, (s, U))[:, :, ::p].flatten(2, 3)
            cache.append([*(kv[0] for kv in projected[:-1]), keep_k], [*(kv[1] for kv in projected[:-1]), keep_v])
        else:
            parts = [*new, cur]
            tokens = torch.cat([*cache.tensors[:1], *(t[0] for t in parts)], dim=1)
            tpos = None if pos is None else torch.cat([*cache.tensors[1:], *(t[1] for t in parts)], dim=1)
            out = self.attend(q, *self.project_kv(tokens, tpos))
            kept = (flat(units[:, ::p], C), flat(None if upos is None else upos[:, ::p], 2))  # frames 0, p, 2p, ...
            cache.append([*(t[0] for t in new), kept[0]], None if pos is None else [*(t[1] for t in new), kept[1]])
        cache.frames += s
        return out

    # -- input validation ---------------------------------------------------------------------------

    def _check_inputs(self, x, pos, layout, keyframes, cache) -> None:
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
        if cache is not None:
            if not isinstance(cache, DescriptorCache):
                raise TypeError(f"cache must be a DescriptorCache, got {type(cache).__name__}")
            cache.check(B, layout)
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


class DescriptorCache:
    """The memory M_t of chunk-recursive inference for one global layer (paper sec. 3.3).

    Pass it as `cache=` to DescriptorAttention.forward once per chunk, in order. The keys/values
    of a chunk are [memory, the chunk's units (special tokens + descriptors)]; afterwards the
    memory gains the units of the chunk's frames 0, p, 2p, ... (p = retain_every: M_t =
    [M_{t-1}, D_t[::p]]), and, on the first chunk, frame 0's full-resolution patches (the anchor,
    first in the memory). No keyframes: future frames are unknown.

    store="tokens" (default) keeps pre-projection tokens and their positions (C numbers a token,
    keys/values re-projected every chunk); store="kv" keeps projected, normed, rotated keys and
    values (2C numbers a token, nothing recomputed).
    """

    STORES = ("kv", "tokens")

    def __init__(self, retain_every: int = 5, store: str = "tokens") -> None:
        _check_int("retain_every", retain_every, 1)
        if store not in self.STORES:
            raise ValueError(f"store must be one of {self.STORES}, got {store!r}")
        self.retain_every = retain_every
        self.store = store
        self.frames = 0  # frames seen so far
        self.tensors: list[Tensor] = []  # [k, v] (B, H, M, D) or [tokens (B, M, C), pos (B, M, 2)]
        self._shape: tuple | None = None  # (B, height, width, patch_start_idx) of the first chunk

    def check(self, batch: int, layout: FrameLayout) -> None:
        shape = (batch, layout.height, layout.width, layout.patch_start_idx)
        if self._shape is None:
            self._shape = shape
        elif shape != self._shape:
            raise ValueError(
                f"a chunk must match the first chunk's (batch, height, width, patch_start_idx) = {self._shape}, got {shape}"
            )

    def append(self, first: list[Tensor], second: list[Tensor] | None) -> None:
        groups = [first] if second is None else [first, second]
        dim = 2 if self.store == "kv" else 1
        if self.tensors:
            self.tensors = [torch.cat([old, *new], dim=dim) for old, new in zip(self.tensors, groups)]
        else:
            self.tensors = [torch.cat(new, dim=dim) for new in groups]

    def __len__(self) -> int:
        """Tokens in the memory."""
        if not self.tensors:
            return 0
        return self.tensors[0].shape[2] if self.store == "kv" else self.tensors[0].shape[1]

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.tensors)
