"""Wall time on this CPU: dense vs descriptor attention, one global layer and the whole aggregator.

Model: the reference VGGT (tests/reference_vggt.py, random weights) with C=128, 4 heads, patch 14,
conv patch embedding, qk-norm and 2D RoPE as in VGGT, depth 2 by default (--depth: frame + global
block pairs; the speed-up of a pair does not depend on how many there are); images 224x224 (16x16
patch grid, P = 5 + 256 tokens a frame); eval mode, no_grad, float32.

(a) layer: one global attention layer, the reference `Attention` vs
    `DescriptorAttention.from_attention(attn, ratio=4)` (same weights), x of shape (1, S*P, C);
    and the release's descriptor layer (r = 3, nearest) two ways: ours (select the kept tokens,
    then project only them) and the release's order (project q/k/v for every token, k-norm and
    RoPE at full resolution, then subsample k and v with F.interpolate(nearest)); and a
    frame-local layer (the release's 13 other global layers).
(b) aggregator: `VGGT(...).aggregator`, dense vs a deep copy patched with `patch_vggt(m, ratio=4)`;
    with --depth 24 also `patch_vggt(m, preset="release")`.
(c) overhead: DescriptorAttention vs the irreducible work of the same attention, on the same
    Q/K/V sizes, built from the same weights:
      bare           = q projection (N tokens) + k/v projection (L pre-gathered tokens)
                       + F.scaled_dot_product_attention (N queries, L keys) + output projection;
      bare+norm+rope = bare + qk-norm (LayerNorm per head) + RoPE on q and k, i.e. everything
                       DescriptorAttention does except building the key/value set;
      kv_tokens      = DescriptorAttention.key_values(project=False) alone (descriptors + anchors, gathered).
    overhead = descriptor / bare - 1 (split into qk-norm+RoPE, kv_tokens and the rest).

Timing: warm-up, then rounds that call every variant once in turn (dense, patched, dense, ...);
median over >= --repeats rounds (more for cheap calls, up to --min-time seconds per variant);
ratios come from the same process and the same rounds. S < keyframe_every (200), so no keyframes:
the anchors are frame 0 only. Respects --threads (torch.set_num_threads); prints what it used.

    python benchmarks/cpu_speed.py                      # S = 8 16 32 64 128, prints the tables
    python benchmarks/cpu_speed.py --threads 1 --depth 4 --out benchmarks  # RESULTS.md; rewrites cpu_speed.csv
    python benchmarks/cpu_speed.py --threads 1 --depth 24 --frames 8 16 32 --only aggregator  # the release row
    python benchmarks/cpu_speed.py --threads 1 --frames 16 64 --repeats 7
    python benchmarks/cpu_speed.py --profile --frames 64 --only layer   # op/stage profile of DescriptorAttention
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402  (sets up import paths)
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from reference_vggt import Attention, PositionGetter, RotaryPositionEmbedding2D  # noqa: E402

from flash_descriptor_attn import DescriptorAttention, FrameLayout  # noqa: E402
from patch_vggt import patch_vggt  # noqa: E402

PSI = 5  # camera + 4 register tokens


def loadavg() -> str:
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return "n/a"


def positions(S: int, h: int, w: int, device="cpu") -> torch.Tensor:
    """VGGT's positions for a global layer: (1, S*P, 2), patches (row+1, col+1), special tokens 0."""
    pos = PositionGetter()(S, h, w, device) + 1
    pos = torch.cat([torch.zeros(S, PSI, 2, dtype=torch.long, device=device), pos], dim=1)
    return pos.reshape(1, S * (PSI + h * w), 2)


def make_layer(C: int, heads: int, grid: int, ratio: int, device="cpu"):
    with torch.device(device):
        rope = RotaryPositionEmbedding2D(frequency=100.0)
        rope.table_size = grid + 1  # what the Aggregator sets
        attn = Attention(C, heads, qk_norm=True, rope=rope).eval()
    return attn, DescriptorAttention.from_attention(attn, ratio=ratio).eval()


def bare_attention(attn: Attention, x: torch.Tensor, kv: torch.Tensor, pos=None, kv_pos=None, norm_rope=False):
    """The irreducible work: q/k/v/out projections and SDPA on (N queries, L keys) [+ qk-norm, RoPE]."""
    B, N, C = x.shape
    L = kv.shape[1]
    H, D = attn.num_heads, attn.head_dim
    w, b = attn.qkv.weight, attn.qkv.bias
    q = F.linear(x, w[:C], b[:C]).view(B, N, H, D).transpose(1, 2)  # (B, H, N, D)
    k, v = F.linear(kv, w[C:], b[C:]).view(B, L, 2, H, D).permute(2, 0, 3, 1, 4).unbind(0)  # (B, H, L, D)
    if norm_rope:
        q, k = attn.q_norm(q), attn.k_norm(k)
        q, k = attn.rope(q, pos), attn.rope(k, kv_pos)
    out = F.scaled_dot_product_attention(q, k, v)
    return attn.proj(out.transpose(1, 2).reshape(B, N, C))


def release_order(attn: Attention, x: torch.Tensor, pos: torch.Tensor, layout: FrameLayout, ratio: int = 3):
    """The official release's descriptor layer, in its order: q/k/v for every token, qk-norm and
    RoPE at full resolution, then each frame's k and v grid subsampled with F.interpolate(nearest)
    (a float32 round trip), frame 0's patches as the anchor, one SDPA call."""
    B, N, C = x.shape
    H, D = attn.num_heads, attn.head_dim
    S, h, w, psi = layout.frames, layout.height, layout.width, layout.patch_start_idx
    q, k, v = attn.qkv(x).view(B, N, 3, H, D).permute(2, 0, 3, 1, 4).unbind(0)  # (B, H, N, D)
    q, k = attn.rope(attn.q_norm(q), pos), attn.rope(attn.k_norm(k), pos)

    def units(t):  # (B, H, N, D) -> anchor + per-frame [special, subsampled grid]
        f = t.view(B, H, S, psi + h * w, D)
        grid = f[:, :, :, psi:].permute(0, 2, 1, 4, 3).reshape(B * S, H * D, h, w)
        sub = F.interpolate(grid.float(), size=(h // ratio, w // ratio), mode="nearest").to(t.dtype)
        sub = sub.view(B, S, H, D, -1).permute(0, 2, 1, 4, 3)  # (B, H, S, h'w', D)
        return torch.cat([f[:, :, 0, psi:], torch.cat([f[:, :, :, :psi], sub], dim=3).flatten(2, 3)], dim=2)

    out = F.scaled_dot_product_attention(q, units(k), units(v))
    return attn.proj(out.transpose(1, 2).reshape(B, N, C))


def layer_flops(C: int, heads: int, S: int, grid: int, ratio: int) -> tuple[int, int]:
    """FlopCounterMode counts of one dense and one descriptor layer, on meta."""
    from torch.utils.flop_counter import FlopCounterMode

    attn, desc = make_layer(C, heads, grid, ratio, "meta")
    x = torch.empty(1, S * (PSI + grid * grid), C, device="meta")
    pos = positions(S, grid, grid, "meta")
    layout = FrameLayout(S, grid, grid, PSI)
    out = []
    for fn in (lambda: attn(x, pos), lambda: desc(x, pos, layout=layout)):
        with torch.no_grad(), FlopCounterMode(display=False) as fc:
            fn()
        out.append(fc.get_total_flops())
    return out[0], out[1]


def aggregator_flops(cfg: dict, S: int, image: int, ratio: int, preset: str | None = None) -> tuple[int, int]:
    model = _common.build_vggt(cfg, "meta")
    x = torch.empty(1, S, 3, image, image, device="meta")
    dense = _common.count_flops(model.aggregator, x)[0]
    if preset:
        patch_vggt(model, preset=preset)
    else:
        patch_vggt(model, ratio=ratio)
    return dense, _common.count_flops(model.aggregator, x)[0]


def layer_setup(args, S: int):
    """One global layer (dense Attention and the DescriptorAttention wrapping it) and its inputs."""
    g = args.image // 14
    torch.manual_seed(0)
    attn, desc = make_layer(args.dim, args.heads, g, args.ratio)
    layout = FrameLayout(S, g, g, PSI)
    x = torch.randn(1, S * layout.tokens_per_frame, args.dim)
    pos = positions(S, g, g)
    return attn, desc, layout, x, pos


def bench_layer(args, S: int) -> dict:
    attn, desc, layout, x, pos = layer_setup(args, S)
    release = DescriptorAttention.from_attention(
        attn, ratio=3, resize="nearest", keyframe_every=200, min_keyframes=2
    ).eval()
    frame = DescriptorAttention.from_attention(attn, mode="frame").eval()
    with torch.no_grad():
        kv, kv_pos = desc.key_values(x, pos, layout, project=False)[:2]
        torch.testing.assert_close(
            release_order(attn, x, pos, layout), release(x, pos, layout=layout), rtol=1e-4, atol=1e-5
        )
        fns = dict(
            dense=lambda: attn(x, pos),
            descriptor=lambda: desc(x, pos, layout=layout),
            bare=lambda: bare_attention(attn, x, kv),
            bare_norm_rope=lambda: bare_attention(attn, x, kv, pos, kv_pos, norm_rope=True),
            kv_tokens=lambda: desc.key_values(x, pos, layout, project=False),
            release=lambda: release(x, pos, layout=layout),
            release_order=lambda: release_order(attn, x, pos, layout),
            frame=lambda: frame(x, pos, layout=layout),
        )
        t = _common.interleaved(fns, args.repeats, args.min_time)
    fd, fp = layer_flops(args.dim, args.heads, S, layout.height, args.ratio)
    ms = {k: v["median"] * 1e3 for k, v in t.items()}
    bare = ms["bare"]
    return dict(
        bench="layer",
        frames=S,
        tokens=x.shape[1],
        kv_len=kv.shape[1],
        threads=torch.get_num_threads(),
        repeats=t["dense"]["repeats"],
        dense_ms=ms["dense"],
        patched_ms=ms["descriptor"],
        speedup=ms["dense"] / ms["descriptor"],
        flop_ratio=fd / fp,
        bare_ms=bare,
        bare_norm_rope_ms=ms["bare_norm_rope"],
        kv_tokens_ms=ms["kv_tokens"],
        overhead_pct=100 * (ms["descriptor"] / bare - 1),
        norm_rope_pct=100 * (ms["bare_norm_rope"] / bare - 1),
        kv_tokens_pct=100 * ms["kv_tokens"] / bare,
        dense_min_ms=t["dense"]["min"] * 1e3,
        patched_min_ms=t["descriptor"]["min"] * 1e3,
        bare_min_ms=t["bare"]["min"] * 1e3,
        overhead_min_pct=100 * (t["descriptor"]["min"] / t["bare"]["min"] - 1),  # fastest runs: least disturbed
        release_ms=ms["release"],
        release_order_ms=ms["release_order"],
        frame_ms=ms["frame"],
        release_kv_len=release.kv_length(layout),
        release_vs_release_order=ms["release_order"] / ms["release"],
    )


def bench_aggregator(args, S: int, model) -> dict:
    dense = model
    patched = patch_vggt(copy.deepcopy(model), ratio=args.ratio)
    fns = dict(dense=lambda: dense.aggregator(images), patched=lambda: patched.aggregator(images))
    if args.depth == 24:  # the release preset's layers are those of a 24-layer VGGT
        released = patch_vggt(copy.deepcopy(model), preset="release")
        fns["release"] = lambda: released.aggregator(images)
    torch.manual_seed(1)
    images = torch.rand(1, S, 3, args.image, args.image)
    with torch.no_grad():
        t = _common.interleaved(fns, args.repeats, args.min_time)
    fd, fp = aggregator_flops(args.cfg, S, args.image, args.ratio)
    g = args.image // 14
    row = dict(
        bench="aggregator",
        frames=S,
        tokens=S * (PSI + g * g),
        kv_len=patched.aggregator.global_blocks[0].attn.kv_length(FrameLayout(S, g, g, PSI)),
        threads=torch.get_num_threads(),
        repeats=t["dense"]["repeats"],
        dense_ms=t["dense"]["median"] * 1e3,
        patched_ms=t["patched"]["median"] * 1e3,
        speedup=t["dense"]["median"] / t["patched"]["median"],
        flop_ratio=fd / fp,
        dense_min_ms=t["dense"]["min"] * 1e3,
        patched_min_ms=t["patched"]["min"] * 1e3,
    )
    if "release" in t:
        fr = aggregator_flops(args.cfg, S, args.image, args.ratio, preset="release")[1]
        row.update(
            release_ms=t["release"]["median"] * 1e3,
            release_speedup=t["dense"]["median"] / t["release"]["median"],
            release_flop_ratio=fd / fr,
        )
    return row


def profile_layer(args, S: int) -> None:
    """torch.profiler table of DescriptorAttention.forward, with its stages labelled."""
    from torch.profiler import ProfilerActivity, profile, record_function

    attn, desc, layout, x, pos = layer_setup(args, S)

    def label(obj, name, tag):
        fn = getattr(obj, name, None)
        if fn is None:
            return

        def wrapped(*a, **k):
            with record_function(tag):
                return fn(*a, **k)

        setattr(obj, name, wrapped)  # instance attribute: shadows the method on this object only

    for name in ("project_q", "key_values", "frame_units", "anchor_tokens", "project_kv", "attend"):
        label(desc, name, f"## DescriptorAttention.{name}")
    for name in ("q_norm", "k_norm", "rope", "proj"):
        sub = getattr(desc, name, None)
        if isinstance(sub, torch.nn.Module):
            label(sub, "forward", f"## {name}")
    with torch.no_grad():
        for _ in range(2):
            desc(x, pos, layout=layout)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(args.repeats):
                with record_function("## DescriptorAttention.forward (total)"):
                    desc(x, pos, layout=layout)
    print(
        f"\nprofile of DescriptorAttention.forward, S={S}, N={x.shape[1]}, {args.repeats} calls, "
        f"threads={torch.get_num_threads()} (stages '## ...'; nested stages overlap):"
    )
    print(prof.key_averages().table(sort_by="cpu_time_total", row_limit=40))


def table(rows: list[dict]) -> str:
    out = []
    layer = [r for r in rows if r["bench"] == "layer"]
    agg = [r for r in rows if r["bench"] == "aggregator"]
    if layer:
        out += [
            "(a) one global attention layer, ms (median):",
            "",
            "| S | N | L | dense | descriptor | speed-up | FLOP ratio |",
            "|---|---|---|---|---|---|---|",
        ]
        out += [
            f"| {r['frames']} | {r['tokens']} | {r['kv_len']} | {r['dense_ms']:.1f} | {r['patched_ms']:.1f} | "
            f"{r['speedup']:.2f}x | {r['flop_ratio']:.2f}x |"
            for r in layer
        ]
        out += [
            "",
            "(a') the release's layers, ms (median): its descriptor layer (r = 3, nearest) ours vs in the release's "
            "order (project every token, then subsample k/v), and a frame-local layer:",
            "",
            "| S | L | dense | release layer, ours | release layer, release's order | ours faster by "
            "| frame-local layer |",
            "|---|---|---|---|---|---|---|",
        ]
        out += [
            f"| {r['frames']} | {r['release_kv_len']} | {r['dense_ms']:.1f} | {r['release_ms']:.1f} | "
            f"{r['release_order_ms']:.1f} | {r['release_vs_release_order']:.2f}x | {r['frame_ms']:.1f} |"
            for r in layer
        ]
        out += [
            "",
            "(c) DescriptorAttention vs the irreducible work (bare = q/kv/out projections + SDPA on N x L), ms:",
            "",
            "| S | descriptor | bare | bare+qk-norm+RoPE | kv_tokens | overhead vs bare | qk-norm+RoPE "
            "| kv_tokens | rest | overhead, min-based |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        out += [
            f"| {r['frames']} | {r['patched_ms']:.1f} | {r['bare_ms']:.1f} | {r['bare_norm_rope_ms']:.1f} | "
            f"{r['kv_tokens_ms']:.2f} | {r['overhead_pct']:+.1f} % | {r['norm_rope_pct']:+.1f} % | "
            f"{r['kv_tokens_pct']:+.1f} % | {r['overhead_pct'] - r['norm_rope_pct'] - r['kv_tokens_pct']:+.1f} % | "
            f"{r['overhead_min_pct']:+.1f} % |"
            for r in layer
        ]
    if agg:
        out += [
            "",
            "(b) whole aggregator, ms (median):",
            "",
            "| S | N | L | dense | patched | speed-up | FLOP ratio |",
            "|---|---|---|---|---|---|---|",
        ]
        out += [
            f"| {r['frames']} | {r['tokens']} | {r['kv_len']} | {r['dense_ms']:.1f} | {r['patched_ms']:.1f} | "
            f"{r['speedup']:.2f}x | {r['flop_ratio']:.2f}x |"
            for r in agg
        ]
        if any("release_ms" in r for r in agg):
            out += [
                "",
                "(b') whole aggregator, the release preset (depth 24), ms (median):",
                "",
                "| S | dense | paper preset | release preset | paper speed-up | release speed-up "
                "| release FLOP ratio |",
                "|---|---|---|---|---|---|---|",
            ]
            out += [
                f"| {r['frames']} | {r['dense_ms']:.1f} | {r['patched_ms']:.1f} | {r['release_ms']:.1f} | "
                f"{r['speedup']:.2f}x | {r['release_speedup']:.2f}x | {r['release_flop_ratio']:.2f}x |"
                for r in agg
                if "release_ms" in r
            ]
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, nargs="+", default=[8, 16, 32, 64, 128])
    ap.add_argument("--repeats", type=int, default=5, help="at least this many interleaved rounds (default 5)")
    ap.add_argument("--min-time", type=float, default=1.0, help="cheap calls: add rounds up to this many seconds each")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: leave torch's)")
    ap.add_argument("--dim", type=int, default=128)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument(
        "--depth",
        type=int,
        default=2,
        help="frame + global block pairs of the aggregator (default 2; "
        "RESULTS.md used 4, which takes ~11 min on a loaded 2-core machine)",
    )
    ap.add_argument("--image", type=int, default=224, help="square image side, a multiple of 14")
    ap.add_argument("--ratio", type=int, default=4)
    ap.add_argument("--only", choices=("layer", "aggregator"), default=None)
    ap.add_argument("--profile", action="store_true", help="also profile DescriptorAttention at the largest S")
    ap.add_argument("--csv", default=None, help="CSV output (default: none, or OUT/cpu_speed.csv with --out)")
    ap.add_argument(
        "--out", default=None, help="write cpu_speed.csv into this folder (e.g. benchmarks: the committed results)"
    )
    args = ap.parse_args(argv)
    if args.repeats < 1 or any(s < 1 for s in args.frames) or args.image % 14 or args.dim % args.heads:
        ap.error("need --repeats >= 1, --frames >= 1, --image a multiple of 14, --dim divisible by --heads")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    args.cfg = dict(img_size=args.image, patch_size=14, embed_dim=args.dim, depth=args.depth, num_heads=args.heads)

    info = _common.describe_machine()
    print("machine: " + ", ".join(f"{k}={v}" for k, v in info.items()))
    print(
        f"config: C={args.dim}, heads={args.heads}, depth={args.depth}, {args.image}x{args.image} "
        f"({args.image // 14}x{args.image // 14} grid), ratio={args.ratio}, float32, eval, no_grad; "
        f"threads={torch.get_num_threads()}; load average at start {loadavg()}"
    )
    t0 = time.perf_counter()
    rows = []
    if args.only in (None, "layer"):
        for S in args.frames:
            rows.append(bench_layer(args, S))
            r = rows[-1]
            print(
                f"layer S={S}: dense {r['dense_ms']:.1f} ms, descriptor {r['patched_ms']:.1f} ms, "
                f"bare {r['bare_ms']:.1f} ms ({r['repeats']} rounds, {time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    if args.only in (None, "aggregator"):
        torch.manual_seed(0)
        model = _common.build_vggt(args.cfg)
        for S in args.frames:
            rows.append(bench_aggregator(args, S, model))
            r = rows[-1]
            print(
                f"aggregator S={S}: dense {r['dense_ms']:.1f} ms, patched {r['patched_ms']:.1f} ms "
                f"({r['repeats']} rounds, {time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    print(
        f"\nthreads={torch.get_num_threads()}, load average at end {loadavg()}, "
        f"total {time.perf_counter() - t0:.0f} s\n"
    )
    for r in rows:  # the configuration, in every CSV row
        r.update(
            dim=args.dim,
            heads=args.heads,
            depth=args.depth if r["bench"] == "aggregator" else 1,
            image=args.image,
            ratio=args.ratio,
            cpu=info["cpu"],
        )
    print(table(rows))
    csv_path = args.csv or (os.path.join(args.out, "cpu_speed.csv") if args.out else None)
    if csv_path:
        _common.write_csv(csv_path, rows)
        print(f"\nwrote {csv_path}")
    if args.profile:
        profile_layer(args, max(args.frames))
    return 0


if __name__ == "__main__":
    sys.exit(main())
