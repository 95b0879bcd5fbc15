"""
A tiny, randomly initialised stand-in for VGGT (facebookresearch/vggt).

It mirrors upstream's module tree, attribute names and call conventions
(aggregator with alternating frame / global attention, shared 2D rotary
embedding, camera / depth / point heads) so that code which patches upstream
VGGT (e.g. replacing `model.aggregator.global_blocks[i].attn`, hooking
`model.aggregator`, `model.aggregator.patch_embed` or the global blocks) can be
tested on CPU, on the meta device and under torch.compile. Written from a
structural description; no upstream code. Torch only.
"""

from __future__ import annotations

import contextlib
import math
from typing import Iterable, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.utils.checkpoint

__all__ = [
    "VGGT",
    "Aggregator",
    "Block",
    "Attention",
    "RotaryPositionEmbedding2D",
    "CameraHead",
    "DenseHead",
    "PatchEmbed",
    "tiny_vggt",
    # extras
    "Mlp",
    "LayerScale",
    "PositionGetter",
    "ViTEncoder",
    "slot_expand",
    "default_cached_layer_indices",
]

_RESNET_MEAN = (0.485, 0.456, 0.406)
_RESNET_STD = (0.229, 0.224, 0.225)


# -----------------------------------------------------------------------------
# rotary position embedding


class RotaryPositionEmbedding2D(nn.Module):
    """2D RoPE: first half of head_dim rotates with y (row), second half with x (col).

    No parameters, no buffers, no state written by a forward (so one module can
    serve several threads). With `table_size` set, cos/sin come from a table of
    that many rows, looked up with F.embedding as upstream does; left None (as
    the Aggregator leaves it), the angles are computed from the positions
    directly, which equals an unbounded table and needs neither
    `int(positions.max())` (a host sync, upstream's way of sizing the table) nor
    a table size written per call. Plain torch ops: meta / compile friendly.
    """

    def __init__(self, frequency: float = 100.0, table_size: int | None = None):
        super().__init__()
        self.base_frequency = float(frequency)
        self.table_size = table_size  # python int or None (angles from the positions)

    def _table(self, dim: int, device: torch.device, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """cos, sin tables of shape (table_size, dim) for a 1-D rope of width `dim`."""
        if self.table_size is None:
            raise RuntimeError("RotaryPositionEmbedding2D.table_size is not set (the Aggregator sets it in forward)")
        cdtype = torch.float64 if dtype == torch.float64 else torch.float32
        exponents = torch.arange(0, dim, 2, device=device, dtype=cdtype) / dim  # (dim/2,)
        inv_freq = 1.0 / (self.base_frequency**exponents)  # (dim/2,)
        t = torch.arange(int(self.table_size), device=device, dtype=cdtype)  # (T,)
        angles = (
            t[:, None] * torch.cat((inv_freq, inv_freq))[None, :]
        )  # (T, dim); cat first: torch 2.3.1's inductor mis-compiles cat(outer, outer)
        return angles.cos().to(dtype), angles.sin().to(dtype)

    @staticmethod
    def _rotate_half(x: torch.Tensor) -> torch.Tensor:
        x1, x2 = x.chunk(2, dim=-1)
        return torch.cat((-x2, x1), dim=-1)

    def _apply_1d(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        # x (B, heads, N, d), pos (B, N) integer
        d = x.shape[-1]
        if self.table_size is not None:
            cos_t, sin_t = self._table(d, x.device, x.dtype)
            cos = F.embedding(pos, cos_t)[:, None]  # (B, 1, N, d)
            sin = F.embedding(pos, sin_t)[:, None]  # (B, 1, N, d)
        else:
            cdtype = torch.float64 if x.dtype == torch.float64 else torch.float32
            inv_freq = 1.0 / (self.base_frequency ** (torch.arange(0, d, 2, device=x.device, dtype=cdtype) / d))
            angles = (pos.to(cdtype)[..., None] * torch.cat((inv_freq, inv_freq)))[:, None]  # (B, 1, N, d)
            cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
        return x * cos + self._rotate_half(x) * sin

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        # tokens (B, heads, N, D), positions (B, N, 2) integer (y, x)
        if positions.dtype.is_floating_point or positions.dtype.is_complex or positions.dtype == torch.bool:
            raise TypeError(f"positions must have an integer dtype, got {positions.dtype}")
        if positions.dim() != 3 or positions.shape[-1] != 2:
            raise ValueError(f"positions must be (B, N, 2), got {tuple(positions.shape)}")
        D = tokens.shape[-1]
        if D % 4 != 0:
            raise ValueError(f"head_dim must be divisible by 4 for 2D rope, got {D}")
        if positions.dtype not in (torch.int32, torch.int64):
            positions = positions.long()
        half = D // 2
        y, x = tokens[..., :half], tokens[..., half:]  # (B, heads, N, D/2) each
        y = self._apply_1d(y, positions[..., 0])
        x = self._apply_1d(x, positions[..., 1])
        return torch.cat((y, x), dim=-1)  # (B, heads, N, D)

    def extra_repr(self) -> str:
        return f"frequency={self.base_frequency}, table_size={self.table_size}"


class PositionGetter:
    """Makes the integer (row, col) patch grid, shape (batch_size, h*w, 2). Caches nothing."""

    def __call__(self, batch_size: int, height: int, width: int, device: torch.device) -> torch.Tensor:
        ys = torch.arange(height, device=device, dtype=torch.long)
        xs = torch.arange(width, device=device, dtype=torch.long)
        grid = torch.stack(torch.meshgrid(ys, xs, indexing="ij"), dim=-1)  # (h, w, 2)
        return grid.reshape(1, height * width, 2).expand(batch_size, -1, -1)  # (batch, h*w, 2)


# -----------------------------------------------------------------------------
# transformer pieces (DINOv2 style)


class Attention(nn.Module):
    """Multi-head self-attention with optional qk-norm and rope."""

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
    ):
        super().__init__()
        assert dim % num_heads == 0, "dim must be divisible by num_heads"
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

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        B, N, C = x.shape  # (B, N, C)
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # (B, heads, N, D) each
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None:
            q = self.rope(q, pos)
            k = self.rope(k, pos)
        if self.fused_attn:
            x = F.scaled_dot_product_attention(q, k, v, dropout_p=self.attn_drop.p if self.training else 0.0)
        else:
            q = q * self.scale
            attn = (q @ k.transpose(-2, -1)).softmax(dim=-1)  # (B, heads, N, N)
            attn = self.attn_drop(attn)
            x = attn @ v  # (B, heads, N, D)
        x = x.transpose(1, 2).reshape(B, N, C)  # (B, N, C)
        x = self.proj(x)
        x = self.proj_drop(x)
        return x


class LayerScale(nn.Module):
    """Per-channel residual scale `gamma`, initialised to init_values."""

    def __init__(self, dim: int, init_values: float = 1e-5):
        super().__init__()
        self.gamma = nn.Parameter(init_values * torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    """fc1 -> act -> fc2 (-> dropout)."""

    def __init__(
        self,
        in_features: int,
        hidden_features: int | None = None,
        out_features: int | None = None,
        act_layer: type[nn.Module] = nn.GELU,
        drop: float = 0.0,
        bias: bool = True,
    ):
        super().__init__()
        hidden_features = hidden_features or in_features
        out_features = out_features or in_features
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = act_layer()
        self.fc2 = nn.Linear(hidden_features, out_features, bias=bias)
        self.drop = nn.Dropout(drop)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.act(self.fc1(x))))


class Block(nn.Module):
    """Pre-norm transformer block: x += ls1(attn(norm1(x))); x += ls2(mlp(norm2(x)))."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        drop: float = 0.0,
        attn_drop: float = 0.0,
        init_values: float | None = None,
        act_layer: type[nn.Module] = nn.GELU,
        norm_layer: type[nn.Module] = nn.LayerNorm,
        qk_norm: bool = False,
        fused_attn: bool = True,
        rope: nn.Module | None = None,
    ):
        super().__init__()
        self.norm1 = norm_layer(dim)
        self.attn = Attention(
            dim,
            num_heads=num_heads,
            qkv_bias=qkv_bias,
            proj_bias=proj_bias,
            attn_drop=attn_drop,
            proj_drop=drop,
            qk_norm=qk_norm,
            fused_attn=fused_attn,
            rope=rope,
        )
        self.ls1 = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = norm_layer(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), act_layer=act_layer, drop=drop, bias=ffn_bias)
        self.ls2 = LayerScale(dim, init_values) if init_values else nn.Identity()

    def forward(self, x: torch.Tensor, pos: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos=pos))
        x = x + self.ls2(self.mlp(self.norm2(x)))
        return x


# -----------------------------------------------------------------------------
# patch embedding


class PatchEmbed(nn.Module):
    """Conv patchify: (N, 3, H, W) -> (N, h*w, C)."""

    def __init__(self, img_size: int = 518, patch_size: int = 14, in_chans: int = 3, embed_dim: int = 1024):
        super().__init__()
        self.img_size = img_size
        self.patch_size = patch_size
        self.in_chans = in_chans
        self.embed_dim = embed_dim
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)
        self.norm = nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _, _, H, W = x.shape  # (N, 3, H, W)
        if H % self.patch_size or W % self.patch_size:
            raise ValueError(f"image size {H}x{W} is not a multiple of patch_size {self.patch_size}")
        x = self.proj(x)  # (N, C, h, w)
        x = x.flatten(2).transpose(1, 2)  # (N, h*w, C)
        return self.norm(x)


class ViTEncoder(nn.Module):
    """DINOv2-like encoder: conv patchify + Blocks (no rope) + LayerNorm; returns a dict."""

    def __init__(
        self,
        img_size: int = 518,
        patch_size: int = 14,
        in_chans: int = 3,
        embed_dim: int = 1024,
        depth: int = 1,
        num_heads: int = 4,
        mlp_ratio: float = 4.0,
        init_values: float | None = 1.0,
    ):
        super().__init__()
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.patch_embed = PatchEmbed(img_size, patch_size, in_chans, embed_dim)
        self.blocks = nn.ModuleList(
            [Block(embed_dim, num_heads, mlp_ratio, init_values=init_values) for _ in range(depth)]
        )
        self.norm = nn.LayerNorm(embed_dim)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        x = self.patch_embed(x)  # (N, h*w, C)
        for blk in self.blocks:
            x = blk(x)
        return {"x_norm_patchtokens": self.norm(x), "x_prenorm": x}  # (N, h*w, C) each


# -----------------------------------------------------------------------------
# aggregator


def slot_expand(token: torch.Tensor, B: int, S: int) -> torch.Tensor:
    """(1, 2, X, C) -> (B*S, X, C): frame 0 gets slot 0, frames 1..S-1 get slot 1."""
    first = token[:, 0:1].expand(B, 1, *token.shape[2:])  # (B, 1, X, C)
    others = token[:, 1:2].expand(B, S - 1, *token.shape[2:])  # (B, S-1, X, C)
    out = torch.cat([first, others], dim=1)  # (B, S, X, C)
    return out.reshape(B * S, *token.shape[2:])  # (B*S, X, C)


def default_cached_layer_indices(depth: int) -> list[int]:
    """All layers for depth <= 4, else four spread layers ending at depth-1 (24 -> 4, 11, 17, 23)."""
    if depth <= 4:
        return list(range(depth))
    fracs = (5 / 24, 1 / 2, 3 / 4, 1.0)
    return sorted({int(math.floor(depth * f + 0.5)) - 1 for f in fracs})


class Aggregator(nn.Module):
    """Alternating frame / global attention over patch tokens of S frames."""

    def __init__(
        self,
        img_size: int = 518,
        patch_size: int = 14,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        num_register_tokens: int = 4,
        patch_embed: str = "conv",
        encoder_depth: int = 1,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        qk_norm: bool = True,
        rope_freq: float = 100.0,
        init_values: float = 0.01,
        fused_attn: bool = True,
        aa_order: Sequence[str] = ("frame", "global"),
        aa_block_size: int = 1,
        cached_layer_indices: Iterable[int] | None = None,
    ):
        super().__init__()
        if patch_embed == "conv":
            self.patch_embed = PatchEmbed(img_size, patch_size, 3, embed_dim)
        elif patch_embed == "vit":
            self.patch_embed = ViTEncoder(img_size, patch_size, 3, embed_dim, encoder_depth, num_heads, mlp_ratio)
        else:
            raise ValueError(f"unknown patch_embed {patch_embed!r} (use 'conv' or 'vit')")

        self.rope = RotaryPositionEmbedding2D(frequency=rope_freq) if rope_freq > 0 else None
        self.position_getter = PositionGetter() if self.rope is not None else None

        def make_blocks() -> nn.ModuleList:
            return nn.ModuleList(
                [
                    Block(
                        embed_dim,
                        num_heads,
                        mlp_ratio,
                        qkv_bias=qkv_bias,
                        proj_bias=proj_bias,
                        ffn_bias=ffn_bias,
                        init_values=init_values,
                        qk_norm=qk_norm,
                        fused_attn=fused_attn,
                        rope=self.rope,
                    )
                    for _ in range(depth)
                ]
            )

        self.frame_blocks = make_blocks()
        self.global_blocks = make_blocks()

        self.depth = depth
        self.aa_order = list(aa_order)
        self.patch_size = patch_size
        self.aa_block_size = aa_block_size
        if depth % aa_block_size != 0:
            raise ValueError(f"depth ({depth}) must be divisible by aa_block_size ({aa_block_size})")
        self.aa_block_num = depth // aa_block_size
        for t in self.aa_order:
            if t not in ("frame", "global"):
                raise ValueError(f"unknown attention type {t!r} in aa_order")

        if cached_layer_indices is None:
            cached_layer_indices = default_cached_layer_indices(depth)
        cached = {int(i) for i in cached_layer_indices}
        if (depth - 1) not in cached or any(i < 0 or i >= depth for i in cached):
            raise ValueError(f"cached_layer_indices {sorted(cached)} must lie in [0, {depth}) and include {depth - 1}")
        self.cached_layer_indices = cached

        # camera / register tokens: slot 0 for the first frame, slot 1 for the rest
        self.camera_token = nn.Parameter(torch.empty(1, 2, 1, embed_dim))
        self.register_token = nn.Parameter(torch.empty(1, 2, num_register_tokens, embed_dim))
        nn.init.normal_(self.camera_token, std=0.02)
        nn.init.normal_(self.register_token, std=0.02)
        self.num_register_tokens = num_register_tokens
        self.patch_start_idx = 1 + num_register_tokens

        self.register_buffer("_resnet_mean", torch.tensor(_RESNET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(_RESNET_STD).view(1, 1, 3, 1, 1), persistent=False)
        self.use_reentrant = False  # checkpointing in training mode

    def _process_frame_attention(self, tokens, B, S, P, C, frame_idx, pos=None):
        """aa_block_size frame blocks from frame_idx on (B*S, P, C); returns (tokens, frame_idx, intermediates)."""
        tokens = tokens.view(B * S, P, C)  # (B*S, P, C)
        pos = pos.view(B * S, P, 2) if pos is not None else None
        return self._run(self.frame_blocks, tokens, pos, frame_idx, (B, S, P, C))

    def _process_global_attention(self, tokens, B, S, P, C, global_idx, pos=None):
        """aa_block_size global blocks from global_idx on (B, S*P, C); returns (tokens, global_idx, intermediates)."""
        tokens = tokens.view(B, S * P, C)  # (B, S*P, C)
        pos = pos.view(B, S * P, 2) if pos is not None else None
        return self._run(self.global_blocks, tokens, pos, global_idx, (B, S, P, C))

    def _run(self, blocks, tokens, pos, idx, shape):
        intermediates = []
        for _ in range(self.aa_block_size):
            block = blocks[idx]
            if self.training and torch.is_grad_enabled():
                tokens = torch.utils.checkpoint.checkpoint(block, tokens, pos, use_reentrant=self.use_reentrant)
            else:
                tokens = block(tokens, pos=pos)
            idx += 1
            intermediates.append(tokens.view(*shape))  # (B, S, P, C)
        return tokens, idx, intermediates

    def forward(self, images: torch.Tensor) -> tuple[list[torch.Tensor | None], int]:
        if images.dim() != 5:
            raise ValueError(f"images must be (B, S, 3, H, W), got {tuple(images.shape)}")
        B, S, _, H, W = images.shape
        if H % self.patch_size or W % self.patch_size:
            raise ValueError(f"image size {H}x{W} is not a multiple of patch_size {self.patch_size}")
        h, w = H // self.patch_size, W // self.patch_size

        images = (images - self._resnet_mean) / self._resnet_std
        images = images.view(B * S, *images.shape[2:])  # (B*S, 3, H, W)
        patch_tokens = self.patch_embed(images)
        if isinstance(patch_tokens, dict):
            patch_tokens = patch_tokens["x_norm_patchtokens"]  # (B*S, h*w, C)
        C = patch_tokens.shape[-1]

        camera = slot_expand(self.camera_token, B, S)  # (B*S, 1, C)
        register = slot_expand(self.register_token, B, S)  # (B*S, R, C)
        tokens = torch.cat([camera, register, patch_tokens], dim=1)  # (B*S, P, C)
        P = tokens.shape[1]

        pos = None
        if self.rope is not None:
            pos = self.position_getter(B * S, h, w, images.device) + 1  # (B*S, h*w, 2)
            pos_special = torch.zeros(B * S, self.patch_start_idx, 2, device=images.device, dtype=torch.long)
            pos = torch.cat([pos_special, pos], dim=1)  # (B*S, P, 2)

        frame_idx = global_idx = 0
        output_list: list[torch.Tensor | None] = []
        for _ in range(self.aa_block_num):
            frame_inter: list[torch.Tensor] = []
            global_inter: list[torch.Tensor] = []
            for kind in self.aa_order:
                if kind == "frame":
                    tokens, frame_idx, frame_inter = self._process_frame_attention(
                        tokens, B, S, P, C, frame_idx, pos=pos
                    )
                else:
                    tokens, global_idx, global_inter = self._process_global_attention(
                        tokens, B, S, P, C, global_idx, pos=pos
                    )
            for i in range(self.aa_block_size):
                layer = len(output_list)
                if layer in self.cached_layer_indices:
                    output_list.append(torch.cat([frame_inter[i], global_inter[i]], dim=-1))  # (B, S, P, 2C)
                else:
                    output_list.append(None)
        return output_list, self.patch_start_idx


# -----------------------------------------------------------------------------
# heads


class CameraHead(nn.Module):
    """Camera tokens (B, S, 2C) -> pose encoding (B, S, 9); trunk attends across frames.

    Returns a list with one pose encoding per refinement iteration (upstream convention);
    the last entry is the prediction.
    """

    def __init__(
        self,
        dim_in: int = 2048,
        trunk_dim: int = 64,
        trunk_depth: int = 1,
        num_heads: int = 4,
        mlp_ratio: float = 4.0,
        init_values: float = 0.01,
        num_iterations: int = 1,
        target_dim: int = 9,
    ):
        super().__init__()
        self.target_dim = target_dim
        self.num_iterations = num_iterations
        self.token_norm = nn.LayerNorm(dim_in)
        self.input_proj = nn.Linear(dim_in, trunk_dim)
        self.embed_pose = nn.Linear(target_dim, trunk_dim)
        self.trunk = nn.Sequential(
            *[Block(trunk_dim, num_heads, mlp_ratio, init_values=init_values, qk_norm=True) for _ in range(trunk_depth)]
        )
        self.trunk_norm = nn.LayerNorm(trunk_dim)
        self.pose_branch = nn.Linear(trunk_dim, target_dim)

    def forward(self, aggregated_tokens_list: list[torch.Tensor | None]) -> list[torch.Tensor]:
        tokens = aggregated_tokens_list[-1]  # (B, S, P, 2C)
        x = self.input_proj(self.token_norm(tokens[:, :, 0]))  # (B, S, trunk_dim)
        B, S, _ = x.shape
        pose = torch.zeros(B, S, self.target_dim, device=x.device, dtype=x.dtype)  # (B, S, 9)
        pose_list = []
        for _ in range(self.num_iterations):
            h = self.trunk(x + self.embed_pose(pose))  # (B, S, trunk_dim), sequence = frames
            pose = pose + self.pose_branch(self.trunk_norm(h))  # (B, S, 9)
            pose_list.append(pose)
        return pose_list


class DenseHead(nn.Module):
    """Small DPT-like per-frame head: cached layers' patch tokens -> (B, S, H, W, out-1), conf (B, S, H, W)."""

    def __init__(
        self,
        dim_in: int = 2048,
        out_channels: int = 2,
        layer_indices: Sequence[int] = (4, 11, 17, 23),
        patch_size: int = 14,
        features: int = 32,
        activation: str = "exp",
        conf_activation: str = "expp1",
    ):
        super().__init__()
        if activation not in ("exp", "linear"):
            raise ValueError(f"unknown activation {activation!r}")
        if conf_activation != "expp1":
            raise ValueError(f"unknown conf_activation {conf_activation!r}")
        self.layer_indices = list(layer_indices)
        self.patch_size = patch_size
        self.out_channels = out_channels
        self.activation = activation
        self.conf_activation = conf_activation
        self.projects = nn.ModuleList([nn.Linear(dim_in, features) for _ in self.layer_indices])
        self.conv = nn.Conv2d(features, features, kernel_size=3, padding=1)
        self.act = nn.GELU()
        self.output_conv = nn.Conv2d(features, out_channels, kernel_size=1)

    def forward(
        self,
        aggregated_tokens_list: list[torch.Tensor | None],
        images: torch.Tensor,
        patch_start_idx: int,
        frames_chunk_size: int | None = 8,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per frame; like upstream's DPT head, frames_chunk_size frames at a time (None: all at once)."""
        S = images.shape[1]
        if frames_chunk_size is None or S <= frames_chunk_size:
            return self._forward(aggregated_tokens_list, images, patch_start_idx)
        preds, confs = [], []
        for start in range(0, S, frames_chunk_size):
            stop = min(start + frames_chunk_size, S)
            tokens = [None if t is None else t[:, start:stop] for t in aggregated_tokens_list]
            pred, conf = self._forward(tokens, images[:, start:stop], patch_start_idx)
            preds.append(pred)
            confs.append(conf)
        return torch.cat(preds, dim=1), torch.cat(confs, dim=1)

    def _forward(
        self, aggregated_tokens_list: list[torch.Tensor | None], images: torch.Tensor, patch_start_idx: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        B, S, _, H, W = images.shape
        h, w = H // self.patch_size, W // self.patch_size
        feat = None
        for proj, idx in zip(self.projects, self.layer_indices):
            t = aggregated_tokens_list[idx][:, :, patch_start_idx:]  # (B, S, h*w, 2C)
            f = proj(t)  # (B, S, h*w, F)
            feat = f if feat is None else feat + f
        x = feat.reshape(B * S, h, w, -1).permute(0, 3, 1, 2)  # (B*S, F, h, w)
        x = self.act(self.conv(x))
        x = F.interpolate(x, size=(H, W), mode="bilinear", align_corners=True)  # (B*S, F, H, W)
        x = self.output_conv(x)  # (B*S, out, H, W)
        x = x.view(B, S, self.out_channels, H, W).permute(0, 1, 3, 4, 2)  # (B, S, H, W, out)
        preds, conf = x[..., :-1], x[..., -1]
        preds = torch.exp(preds) if self.activation == "exp" else preds  # (B, S, H, W, out-1)
        conf = 1.0 + torch.exp(conf)  # (B, S, H, W)
        return preds, conf


# -----------------------------------------------------------------------------
# full model


class VGGT(nn.Module):
    """Aggregator + camera / depth / point heads; track head not implemented."""

    def __init__(
        self,
        img_size: int = 56,
        patch_size: int = 14,
        embed_dim: int = 32,
        depth: int = 2,
        num_heads: int = 4,
        mlp_ratio: float = 4.0,
        num_register_tokens: int = 4,
        patch_embed: str = "conv",
        encoder_depth: int = 1,
        cached_layer_indices: Iterable[int] | None = None,
        enable_camera: bool = True,
        enable_depth: bool = True,
        enable_point: bool = True,
        init_values: float = 0.01,
        fused_attn: bool = True,
    ):
        super().__init__()
        self.aggregator = Aggregator(
            img_size=img_size,
            patch_size=patch_size,
            embed_dim=embed_dim,
            depth=depth,
            num_heads=num_heads,
            mlp_ratio=mlp_ratio,
            num_register_tokens=num_register_tokens,
            patch_embed=patch_embed,
            encoder_depth=encoder_depth,
            init_values=init_values,
            fused_attn=fused_attn,
            cached_layer_indices=cached_layer_indices,
        )
        layers = sorted(self.aggregator.cached_layer_indices)
        dim_in = 2 * embed_dim
        self.camera_head = CameraHead(dim_in=dim_in, num_heads=num_heads) if enable_camera else None
        self.depth_head = DenseHead(dim_in, 2, layers, patch_size, activation="exp") if enable_depth else None
        self.point_head = DenseHead(dim_in, 4, layers, patch_size, activation="linear") if enable_point else None
        self.track_head = None

    def forward(self, images: torch.Tensor, query_points: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        if query_points is not None:
            raise ValueError("track head is not implemented in the reference VGGT; query_points must be None")
        if images.dim() == 4:
            images = images.unsqueeze(0)  # (1, S, 3, H, W)
        if images.dim() != 5:
            raise ValueError(f"images must be (S, 3, H, W) or (B, S, 3, H, W), got {tuple(images.shape)}")
        aggregated_tokens_list, patch_start_idx = self.aggregator(images)

        predictions: dict[str, torch.Tensor] = {}
        # like upstream: the heads run with CUDA autocast off
        with torch.autocast("cuda", enabled=False) if images.device.type == "cuda" else contextlib.nullcontext():
            predictions.update(self._heads(aggregated_tokens_list, images, patch_start_idx))
        predictions["images"] = images
        return predictions

    def _heads(self, aggregated_tokens_list, images, patch_start_idx) -> dict[str, torch.Tensor]:
        predictions: dict[str, torch.Tensor] = {}
        if self.camera_head is not None:
            pose_enc_list = self.camera_head(aggregated_tokens_list)
            predictions["pose_enc"] = pose_enc_list[-1]  # (B, S, 9)
            predictions["pose_enc_list"] = pose_enc_list  # one per refinement iteration, as upstream returns them
        if self.depth_head is not None:
            depth, depth_conf = self.depth_head(aggregated_tokens_list, images, patch_start_idx)
            predictions["depth"] = depth  # (B, S, H, W, 1)
            predictions["depth_conf"] = depth_conf  # (B, S, H, W)
        if self.point_head is not None:
            pts, pts_conf = self.point_head(aggregated_tokens_list, images, patch_start_idx)
            predictions["world_points"] = pts  # (B, S, H, W, 3)
            predictions["world_points_conf"] = pts_conf  # (B, S, H, W)
        return predictions


def tiny_vggt(**overrides) -> VGGT:
    """VGGT with the tiny defaults, overridable by keyword. Does not seed: callers seed themselves."""
    cfg = dict(
        img_size=56,
        patch_size=14,
        embed_dim=32,
        depth=2,
        num_heads=4,
        mlp_ratio=4.0,
        num_register_tokens=4,
        patch_embed="conv",
        encoder_depth=1,
        cached_layer_indices=None,
        enable_camera=True,
        enable_depth=True,
        enable_point=True,
    )
    cfg.update(overrides)
    return VGGT(**cfg)
