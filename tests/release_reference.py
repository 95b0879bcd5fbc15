"""An independent, frame-by-frame statement of the official FlashVGGT release's global attention.

Written from ../shared/vggt-interface.md ("The official FlashVGGT code and checkpoints"), not from
the library: nothing here calls flash_descriptor_attn or patch_vggt. It computes what the release
computes, the way the release computes it: q/k/v projected for *all* tokens, k_norm and RoPE at
full resolution, and only then each frame's key and value grids subsampled with
F.interpolate(mode="nearest") in a float32 round trip (float64 kept as float64 here); anchors
(frame 0's patches, then the keyframes' patches) placed *before* the per-frame units. The paper's
resize modes (bilinear, area) are computed before the projection, as the paper describes.
Explicit loops over batch items and frames, explicit softmax: slow and plain, for tests only.

`reference_vggt(model, layout, ...)` returns a copy of a reference VGGT whose global attentions
are replaced by `ReleaseGlobalAttention` modules configured for one input shape.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn


class ReleaseGlobalAttention(nn.Module):
    """kind: "descriptor", "frame" (attention within each frame, the release's 13 other layers)
    or "dense". S, h, w, psi: the input's frames, patch grid and special tokens. keyframes:
    (B, k) frame indices or None. chunk, retain: the streaming semantics (each query frame sees
    frame 0's patches, the units of frames 0, p, 2p, ... of every earlier chunk of `chunk`
    frames, and all units of its own chunk; no keyframes)."""

    def __init__(
        self,
        attn,
        S,
        h,
        w,
        psi,
        *,
        kind="descriptor",
        ratio=3,
        resize="nearest",
        keyframes=None,
        special=True,
        first=True,
        chunk=None,
        retain=1,
    ):
        super().__init__()
        self.attn = attn
        self.S, self.h, self.w, self.psi = S, h, w, psi
        self.kind, self.r, self.resize, self.keyframes = kind, ratio, resize, keyframes
        self.special, self.first, self.chunk, self.retain = special, first, chunk, retain

    # the projections, written out
    def heads(self, t):  # (n, C) -> (H, n, D)
        a = self.attn
        return t.view(t.shape[0], a.num_heads, -1).transpose(0, 1)

    def qkv(self, x, pos):  # x (n, C), pos (n, 2) -> q, k, v (H, n, D), normed and rotated
        a = self.attn
        C = x.shape[-1]
        full = a.qkv(x)
        q, k, v = (self.heads(full[:, i * C : (i + 1) * C]) for i in range(3))
        q, k = a.q_norm(q), a.k_norm(k)
        if a.rope is not None:
            q, k = a.rope(q[None], pos[None])[0], a.rope(k[None], pos[None])[0]
        return q, k, v

    def kv(self, x, pos):  # only keys and values, for pre-projection descriptors
        _, k, v = self.qkv(x, pos)
        return k, v

    def softmax_attention(self, q, k, v):  # (H, n, D) x (H, L, D)
        return ((q @ k.transpose(-1, -2)) * self.attn.scale).softmax(-1) @ v

    def frame_units(self, x, pos, k, v, s):
        """Frame s's unit keys/values (H, U, D): special tokens, then its descriptors."""
        P, psi, h, w, r = self.psi + self.h * self.w, self.psi, self.h, self.w, self.r
        hd, wd = max(1, h // r), max(1, w // r)
        lo = s * P
        ks, vs = [], []
        if self.special:
            ks.append(k[:, lo : lo + psi]), vs.append(v[:, lo : lo + psi])
        if self.resize == "nearest":  # the release: subsample the projected, rotated k and v grids
            for t, out in ((k, ks), (v, vs)):
                grid = t[:, lo + psi : lo + P].transpose(1, 2).reshape(1, -1, h, w)  # (1, H*D, h, w)
                # the release rounds to float32 here: exact for bf16/fp16/fp32 keys, lossy for float64,
                # which these float64 tests keep (nearest only selects, whatever the dtype)
                work = torch.promote_types(t.dtype, torch.float32)
                sub = F.interpolate(grid.to(work), size=(hd, wd), mode="nearest").to(t.dtype)
                out.append(sub.reshape(t.shape[0], -1, hd * wd).transpose(1, 2))
        else:  # the paper: resize the tokens, then project; positions of the nearest tokens
            grid = x[lo + psi : lo + P].T.reshape(1, -1, h, w).to(torch.promote_types(x.dtype, torch.float32))
            if self.resize == "bilinear":
                d = F.interpolate(grid, size=(hd, wd), mode="bilinear", align_corners=False)
            else:
                d = F.adaptive_avg_pool2d(grid, (hd, wd))
            d = d.to(x.dtype).reshape(-1, hd * wd).T
            gp = pos[lo + psi : lo + P].T.reshape(1, 2, h, w).float()
            dp = F.interpolate(gp, size=(hd, wd), mode="nearest").reshape(2, -1).T.to(pos.dtype)
            kd, vd = self.kv(d, dp)
            ks.append(kd), vs.append(vd)
        return torch.cat(ks, 1), torch.cat(vs, 1)

    def forward(self, x, pos=None):
        B, N, C = x.shape
        P, psi = self.psi + self.h * self.w, self.psi
        outs = []
        for b in range(B):
            xb, pb = x[b], pos[b]
            q, k, v = self.qkv(xb, pb)
            if self.kind == "frame":
                o = torch.cat(
                    [
                        self.softmax_attention(
                            q[:, s * P : (s + 1) * P], k[:, s * P : (s + 1) * P], v[:, s * P : (s + 1) * P]
                        )
                        for s in range(self.S)
                    ],
                    dim=1,
                )
            elif self.kind == "dense" or self.r == 1:
                o = self.softmax_attention(q, k, v)
            else:
                units = [self.frame_units(xb, pb, k, v, s) for s in range(self.S)]
                anchors = ([0] if self.first else []) + (
                    [] if self.keyframes is None or self.chunk else [int(i) for i in self.keyframes[b]]
                )
                ak = [k[:, s * P + psi : (s + 1) * P] for s in anchors]
                av = [v[:, s * P + psi : (s + 1) * P] for s in anchors]
                if self.chunk is None:  # anchors first, as the release places them
                    kk = torch.cat(ak + [u[0] for u in units], 1)
                    vv = torch.cat(av + [u[1] for u in units], 1)
                    o = self.softmax_attention(q, kk, vv)
                else:
                    c, p, parts = self.chunk, self.retain, []
                    for s in range(self.S):
                        j = s // c
                        seen = [t for t in range(j * c) if (t - (t // c) * c) % p == 0] + list(
                            range(j * c, min(j * c + c, self.S))
                        )
                        kk = torch.cat(ak + [units[t][0] for t in seen], 1)
                        vv = torch.cat(av + [units[t][1] for t in seen], 1)
                        parts.append(self.softmax_attention(q[:, s * P : (s + 1) * P], kk, vv))
                    o = torch.cat(parts, 1)
            outs.append(self.attn.proj(o.transpose(0, 1).reshape(N, C)))
        return torch.stack(outs)


def reference_vggt(model, S, h, w, *, layers=None, other="dense", **kwargs):
    """A copy of `model` (a reference VGGT) whose global attentions follow the statement above:
    the blocks in `layers` (None: all) as descriptor layers, the others as `other`."""
    clone = copy.deepcopy(model)
    agg = clone.aggregator
    for i, block in enumerate(agg.global_blocks):
        kind = "descriptor" if layers is None or i in layers else other
        block.attn = ReleaseGlobalAttention(block.attn, S, h, w, agg.patch_start_idx, kind=kind, **kwargs)
    return clone
