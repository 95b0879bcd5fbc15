"""FLOPs and an estimated peak activation memory of dense vs descriptor-attention VGGT.

Counts every matmul/conv FLOP of the VGGT-1B-sized reference model (tests/reference_vggt.py,
random weights: C=1024, 24 frame + 24 global blocks, 16 heads, patch 14, a ViT-L-sized encoder,
the reference's camera/depth/point heads) at 392x518 with torch.utils.flop_counter.FlopCounterMode,
on the meta device: nothing is computed or allocated, one count takes seconds. "patched" is
`patch_vggt(model, ratio=4, keyframe_every=200)` (the paper), "release" is
`patch_vggt(model, preset="release")` (the official flashvggt.pt: r = 3, nearest, descriptor
attention in global blocks 9..19, the other 13 global blocks attending within each frame, no
keyframes below 400 frames).

FlopCounterMode convention: a multiply-add is 2 FLOPs; matmuls, convolutions and attention are
counted, elementwise work (norms, RoPE, softmax, GELU, interpolation) is not. On meta,
F.scaled_dot_product_attention runs its math path (two bmm), which is counted exactly.

The memory estimate (bf16 weights and activations; skip it with --no-memory) tracks the bytes of
live meta tensors (one count per storage, freed by a weakref finalizer when the storage dies) and
replaces F.scaled_dot_product_attention by a stand-in that allocates what a fused (flash) kernel
allocates: its output and a float32 logsumexp. It is the high-water mark of tensor bytes of this
eager program: what torch.cuda.max_memory_allocated would report up to allocator rounding, without
CUDA context and cuBLAS/cuDNN workspaces. It has not been checked against a GPU here
(benchmarks/gpu.py --meta-estimate prints it beside the measured peak).

    python benchmarks/flops.py                       # S = 200 ... 1200, prints the tables
    python benchmarks/flops.py --out benchmarks      # ... and rewrites benchmarks/flops.csv
    python benchmarks/flops.py --frames 200 1000 --plot flops.png
    python benchmarks/flops.py --tiny --frames 8 --csv /tmp/f.csv   # tiny model, for tests
    python benchmarks/flops.py --from-csv benchmarks/flops.csv       # reprint the tables, count nothing
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402  (sets up import paths)
import torch  # noqa: E402
from _common import (
    PAPER_FRAMES,
    PAPER_MEM_FLASH,
    PAPER_MEM_VGGT,
    PAPER_PFLOPS_FLASH,
    PAPER_PFLOPS_VGGT,  # noqa: E402
    PF,
    count_flops,
)
from _memory import GIB, peak_memory  # noqa: E402  (the shared peak count)

from patch_vggt import unpatch_vggt  # noqa: E402

VARIANTS = _common.variants("dense", "patched", "release")


# -- counting -----------------------------------------------------------------------------------


def _is_attention_op(op) -> bool:
    name = str(op)
    return name.startswith(("aten.bmm", "aten.baddbmm", "aten._scaled_dot_product"))


def breakdown(counts: dict, model: torch.nn.Module) -> dict:
    """Split a FlopCounterMode table into encoder / frame blocks / global blocks (projections,
    attention matmuls, MLP) / heads / other (k-means and anything unattributed)."""
    root = type(model).__name__
    agg = f"{root}.aggregator"

    def total(name: str) -> int:
        return sum(counts.get(name, {}).values())

    depth = len(model.aggregator.global_blocks)
    out = dict(encoder=total(f"{agg}.patch_embed"))
    out["frame_blocks"] = sum(total(f"{agg}.frame_blocks.{i}") for i in range(len(model.aggregator.frame_blocks)))
    g_attn_mm = g_proj = g_total = 0
    for i in range(depth):
        attn = counts.get(f"{agg}.global_blocks.{i}.attn", {})
        g_attn_mm += sum(v for op, v in attn.items() if _is_attention_op(op))
        g_proj += sum(v for op, v in attn.items() if not _is_attention_op(op))
        g_total += total(f"{agg}.global_blocks.{i}")
    out["global_proj"] = g_proj  # q, k/v and output projections
    out["global_attn"] = g_attn_mm  # Q K^T and A V
    out["global_mlp"] = g_total - g_proj - g_attn_mm
    out["aggregator_other"] = total(agg) - out["encoder"] - out["frame_blocks"] - g_total  # k-means
    out["heads"] = sum(total(f"{root}.{h}") for h in ("camera_head", "depth_head", "point_head", "track_head"))
    out["other"] = total(root) - total(agg) - out["heads"]
    return out


def analytic(
    cfg: dict,
    S: int,
    H: int,
    W: int,
    *,
    modes=None,
    ratio: int = 4,
    keyframe_every: int = 200,
    min_keyframes: int = 1,
    psi: int = 5,
    resize: str = "bilinear",
) -> dict:
    """Closed-form matmul/conv FLOPs of encoder, frame blocks and global blocks (heads excluded).

    modes: each global block's mode ("dense", "frame" or "descriptor"; None: all dense).
    Per block and token: qkv 6C^2, proj 2C^2, MLP 16C^2 (mlp_ratio 4) -> 24C^2; attention 4 n C
    per query over n keys. Dense: n = N = S*P keys; frame-local: n = P (own frame); descriptor: q
    and proj on N queries, k/v (4C^2) on the L key/value tokens, n = L = S*(psi + h'w') + (1 + k)*hw;
    a bilinear or area resize makes the units with a (U, P) matmul per frame (2 S U P C, counted with attention).
    """
    C, depth, p = cfg["embed_dim"], cfg["depth"], cfg["patch_size"]
    modes = modes or ["dense"] * depth
    m = 2 * cfg.get("mlp_ratio", 4.0)  # fc1 + fc2: 2 m C^2 FLOPs per token
    block = (6 + 2 + 2 * m) * C * C  # per token
    h, w = H // p, W // p
    hw, P = h * w, psi + h * w
    N = S * P
    enc = 2 * S * hw * C * 3 * p * p  # conv patchify
    if cfg.get("patch_embed", "conv") == "vit":
        enc += cfg.get("encoder_depth", 1) * S * (hw * block + 4 * hw * hw * C)
    frame = depth * S * (P * block + 4 * P * P * C)
    L = _common.kv_length(S, h, w, psi, ratio=ratio, keyframe_every=keyframe_every, min_keyframes=min_keyframes)
    proj = attn = 0
    for mode in modes:
        keys = {"dense": N, "frame": P, "descriptor": L}[mode]
        kv_tokens = L if mode == "descriptor" else N  # k/v projected on these
        proj += N * 4 * C * C + kv_tokens * 4 * C * C  # q + out on N, k + v
        attn += 4 * N * keys * C
        if mode == "descriptor" and resize != "nearest" and ratio > 1:  # the unit matrix (U, P) on every frame
            attn += 2 * S * (psi + max(1, h // ratio) * max(1, w // ratio)) * P * C
    mlp = depth * N * 2 * m * C * C
    return dict(
        encoder=enc,
        frame_blocks=frame,
        global_proj=proj,
        global_attn=attn,
        global_mlp=mlp,
        kv_len=L if "descriptor" in modes else N,
        total=enc + frame + proj + attn + mlp,
    )


def paper_style(cfg: dict, S: int, H: int, W: int, *, patched: bool, ratio: int) -> float:
    """A guess at how tab:resources was counted: attention matmuls only (global + frame), patch
    tokens only (P = h*w, no camera/register tokens), N_k = S*h*w/r^2 keys (no floor, no anchors),
    no projections, MLPs, encoder or heads."""
    C, depth, p = cfg["embed_dim"], cfg["depth"], cfg["patch_size"]
    hw = (H // p) * (W // p)
    n = S * hw
    nk = n / ratio**2 if patched else n
    return depth * 4 * C * n * nk + depth * 4 * C * S * hw * hw


# -- the sweep ----------------------------------------------------------------------------------


def sweep(
    frames,
    *,
    tiny: bool = False,
    ratio: int = 4,
    keyframe_every: int = 200,
    memory: bool = True,
    variants=VARIANTS,
    log=print,
) -> list[dict]:
    cfg = _common.TINY if tiny else _common.VGGT_1B
    H, W = _common.TINY_IMAGE if tiny else _common.VGGT_1B_IMAGE
    paper = dict(ratio=ratio, keyframe_every=keyframe_every)  # the options of "patched"
    t0 = time.perf_counter()
    model = _common.build_vggt(cfg, "meta")
    log(
        f"built {'tiny' if tiny else 'VGGT-1B-sized'} reference model on meta: "
        f"{sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters ({time.perf_counter() - t0:.1f} s)"
    )
    rows = []
    for S in frames:
        images = torch.empty(1, S, 3, H, W, device="meta")
        row = dict(frames=S, height=H, width=W, ratio=ratio, keyframe_every=keyframe_every)
        for name in variants:
            _common.apply_variant(model, name, paper)
            t = time.perf_counter()
            total, counts = count_flops(model, images)
            row[f"{name}_count_s"] = round(time.perf_counter() - t, 2)
            row[f"{name}_flops"] = total
            for part, v in breakdown(counts, model).items():
                row[f"{name}_{part}"] = v
            attns = [b.attn for b in model.aggregator.global_blocks]
            modes = [getattr(a, "mode", "dense") for a in attns]
            for mode in ("dense", "frame", "descriptor"):  # attention matmuls of the global blocks, by mode
                row[f"{name}_global_attn_{mode}"] = sum(
                    v
                    for i, m in enumerate(modes)
                    if m == mode
                    for op, v in counts.get(f"{type(model).__name__}.aggregator.global_blocks.{i}.attn", {}).items()
                    if _is_attention_op(op)
                )
            first = next((a for a in attns if getattr(a, "mode", None) == "descriptor"), None)
            opts = (
                dict(
                    ratio=first.ratio,
                    keyframe_every=first.keyframe_every,
                    min_keyframes=first.min_keyframes,
                    resize=first.resize,
                )
                if first
                else {}
            )
            ana = analytic(cfg, S, H, W, modes=modes, **opts)
            row[f"{name}_analytic"] = ana["total"]
            row[f"{name}_kv_len"] = ana["kv_len"]
            if name != "release":
                row[f"{name}_paper_style"] = paper_style(cfg, S, H, W, patched=name == "patched", ratio=ratio)
        unpatch_vggt(model)
        row["ratio_dense_patched"] = row["dense_flops"] / row["patched_flops"]
        if "release" in variants:
            row["ratio_dense_release"] = row["dense_flops"] / row["release_flops"]
        row["paper_vggt_pflops"] = PAPER_PFLOPS_VGGT.get(S)
        row["paper_flash_pflops"] = PAPER_PFLOPS_FLASH.get(S)
        row["paper_mem_vggt_gb"] = PAPER_MEM_VGGT.get(S)
        row["paper_mem_flash_gb"] = PAPER_MEM_FLASH.get(S)
        rows.append(row)
        log(
            f"S={S}: "
            + ", ".join(f"{n} {row[f'{n}_flops'] / PF:.3f} PFLOPs" for n in variants)
            + f" ({sum(row[f'{n}_count_s'] for n in variants):.1f} s)"
        )

    if memory:  # bf16 weights and activations
        model = model.to(torch.bfloat16)
        for row in rows:
            images = torch.empty(1, row["frames"], 3, H, W, device="meta", dtype=torch.bfloat16)
            for name in variants:
                _common.apply_variant(model, name, paper)
                t = time.perf_counter()
                attns = [block.attn for block in model.aggregator.global_blocks]
                full = peak_memory(model, images, watch=attns)
                agg = peak_memory(model.aggregator, images)
                row[f"{name}_weights_bytes"] = full["resident"]
                row[f"{name}_peak_bytes"] = full["total"]
                row[f"{name}_peak_op"] = full["peak_op"]
                row[f"{name}_aggregator_peak_bytes"] = agg["total"]
                row[f"{name}_global_attn_working_set_bytes"] = full["working_set"]
                row[f"{name}_mem_s"] = round(time.perf_counter() - t, 2)
            unpatch_vggt(model)
            log(
                f"S={row['frames']}: est. peak bf16 "
                + ", ".join(f"{n} {row[f'{n}_peak_bytes'] / GIB:.2f} GiB" for n in variants)
            )
    return rows


# -- output ---------------------------------------------------------------------------------------


def _f(v, fmt=".2f", none="-"):
    return none if v is None else format(v, fmt)


def gap_terms(row: dict, cfg: dict, *, patched: bool) -> dict:
    """Counted FLOPs split into linear layers + heads and the three attention terms, beside the two
    terms of the paper-style count."""
    name = "patched" if patched else "dense"
    C, depth, p = cfg["embed_dim"], cfg["depth"], cfg["patch_size"]
    S, hw = row["frames"], (row["height"] // p) * (row["width"] // p)
    P = 5 + hw
    enc = cfg.get("encoder_depth", 1) * S * 4 * hw * hw * C if cfg.get("patch_embed") == "vit" else 0
    frame = depth * S * 4 * P * P * C
    glob = row[f"{name}_global_attn"]
    per_frame = depth * 4 * C * S * hw * hw
    return dict(
        linear=row[f"{name}_flops"] - enc - frame - glob,
        encoder_attn=enc,
        frame_attn=frame,
        global_attn=glob,
        paper_frame=per_frame,
        paper_global=paper_style(cfg, S, row["height"], row["width"], patched=patched, ratio=row["ratio"]) - per_frame,
    )


def tables(rows: list[dict], *, paper: bool = True, cfg: dict | None = None) -> str:
    cfg = cfg or _common.VGGT_1B
    big = rows[0]["dense_flops"] > 1e13
    U, u = (PF, "PFLOPs") if big else (1e9, "GFLOPs")
    M, mu = (GIB, "GiB") if big else (2**20, "MiB")
    lines = [f"FLOPs (FlopCounterMode on meta, 1 multiply-add = 2 FLOPs), {u}:", ""]
    head = "| S | dense | patched | dense/patched | L (kv tokens) |"
    sep = "|---|---|---|---|---|"
    if paper:
        head += " paper VGGT | paper FlashVGGT | paper ratio |"
        sep += "---|---|---|"
    lines += [head, sep]
    for r in rows:
        line = (
            f"| {r['frames']} | {r['dense_flops'] / U:.2f} | {r['patched_flops'] / U:.2f} | "
            f"{r['ratio_dense_patched']:.1f}x | {r['patched_kv_len']} of {r['dense_kv_len']} |"
        )
        if paper:
            pv, pf = r["paper_vggt_pflops"], r["paper_flash_pflops"]
            line += f" {_f(pv)} | {_f(pf)} | {_f(pv / pf if pv and pf else None, '.1f')}{'x' if pv and pf else ''} |"
        lines.append(line)

    variants = [v for v in VARIANTS if f"{v}_flops" in rows[0]]
    if "release" in variants:
        lines += [
            "",
            f"The release preset (flashvggt.pt: r = 3, nearest, descriptor layers 9..19, 13 frame-local layers, "
            f"keyframes from 400 frames) beside the paper's (r = 4, every layer), {u}:",
            "",
        ]
        lines += [
            "| S | dense | paper preset | release preset | dense/release | release/paper | L (release) | global attn: "
            "release, descriptor layers | release, frame-local layers | paper, descriptor layers |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            lines.append(
                f"| {r['frames']} | {r['dense_flops'] / U:.2f} | {r['patched_flops'] / U:.2f} | "
                f"{r['release_flops'] / U:.2f} | {r['ratio_dense_release']:.1f}x | "
                f"{r['release_flops'] / r['patched_flops']:.2f} | {r['release_kv_len']} | "
                f"{r['release_global_attn_descriptor'] / U:.3f} | {r['release_global_attn_frame'] / U:.3f} | "
                f"{r['patched_global_attn_descriptor'] / U:.3f} |"
            )

    lines += ["", f"Breakdown ({u}; 'global attn' = Q K^T + A V matmuls, 'global proj' = q, k/v, out projections):", ""]
    parts = ("encoder", "frame_blocks", "global_proj", "global_attn", "global_mlp", "heads", "aggregator_other")
    lines.append(
        "| S | model | " + " | ".join(p.replace("_", " ") for p in parts) + " | counted | analytic (no heads) | diff |"
    )
    lines.append("|---|---|" + "---|" * len(parts) + "---|---|---|")
    for r in rows:
        for name in variants:
            vals = " | ".join(f"{r[f'{name}_{p}'] / U:.4f}" for p in parts)
            ana = r[f"{name}_analytic"]
            diff = (
                r[f"{name}_flops"] - r[f"{name}_heads"] - r[f"{name}_aggregator_other"] - r[f"{name}_other"]
            ) / ana - 1
            lines.append(
                f"| {r['frames']} | {name} | {vals} | {r[f'{name}_flops'] / U:.4f} | {ana / U:.4f} | "
                f"{100 * diff:+.3f} % |"
            )

    if paper:
        lines += [
            "",
            "Paper-style count (attention matmuls only, patch tokens only, N/r^2 keys; see RESULTS.md), PFLOPs:",
            "",
        ]
        lines += ["| S | VGGT guess | paper VGGT | FlashVGGT guess | paper FlashVGGT |", "|---|---|---|---|---|"]
        for r in rows:
            lines.append(
                f"| {r['frames']} | {r['dense_paper_style'] / PF:.3f} | {_f(r['paper_vggt_pflops'])} | "
                f"{r['patched_paper_style'] / PF:.3f} | {_f(r['paper_flash_pflops'])} |"
            )

    if paper:
        lines += [
            "",
            "Where counted and paper differ (PFLOPs): counted = linear layers + heads + encoder attention + "
            "frame attention + global attention; the paper-style count keeps one per-frame attention term "
            "24*4*C*S*(hw)^2 and the global attention with P = hw and N/r^2 keys:",
            "",
        ]
        lines += [
            "| S | model | counted | linear + heads | encoder attn | frame attn | global attn "
            "| paper-style global attn | paper-style per-frame term | paper |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            for name in ("dense", "patched"):
                g = gap_terms(r, cfg, patched=name == "patched")
                paper_value = r["paper_vggt_pflops"] if name == "dense" else r["paper_flash_pflops"]
                lines.append(
                    f"| {r['frames']} | {name} | {r[f'{name}_flops'] / PF:.3f} | {g['linear'] / PF:.3f} | "
                    f"{g['encoder_attn'] / PF:.3f} | {g['frame_attn'] / PF:.3f} | {g['global_attn'] / PF:.3f} | "
                    f"{g['paper_global'] / PF:.3f} | {g['paper_frame'] / PF:.3f} | {_f(paper_value)} |"
                )

    if "release_peak_bytes" in rows[0]:
        lines += [
            "",
            f"Estimated peak memory of the release preset, bf16, {mu}: whole model "
            + ", ".join(f"S={r['frames']}: {r['release_peak_bytes'] / M:.2f}" for r in rows),
        ]
    if "dense_peak_bytes" in rows[0]:
        lines += ["", f"Estimated peak memory, bf16 (weights + live tensors on meta, fused attention), {mu}:", ""]
        head = (
            "| S | weights + input | dense: aggregator | dense: whole model | patched: aggregator "
            "| patched: whole model | global attn working set, dense | ... patched |"
        )
        sep = "|---|---|---|---|---|---|---|---|"
        if paper:
            head += " paper VGGT (GB) | paper FlashVGGT (GB) |"
            sep += "---|---|"
        lines += [head, sep]
        for r in rows:
            line = (
                f"| {r['frames']} | {r['dense_weights_bytes'] / M:.2f} | {r['dense_aggregator_peak_bytes'] / M:.2f} | "
                f"{r['dense_peak_bytes'] / M:.2f} | {r['patched_aggregator_peak_bytes'] / M:.2f} | "
                f"{r['patched_peak_bytes'] / M:.2f} | {r['dense_global_attn_working_set_bytes'] / M:.2f} | "
                f"{r['patched_global_attn_working_set_bytes'] / M:.2f} |"
            )
            if paper:
                line += f" {_f(r['paper_mem_vggt_gb'])} | {_f(r['paper_mem_flash_gb'])} |"
            lines.append(line)
        ops = sorted({r[f"{n}_peak_op"] for r in rows for n in ("dense", "patched")})
        lines += ["", f"The peak is set by the output of: {', '.join(ops)}"]
    return "\n".join(lines)


def plot(rows: list[dict], path: str, paper: bool = True) -> bool:
    plt = _common.pyplot()
    if plt is None:
        return False
    fig, ax = plt.subplots(figsize=(6, 4.5))
    _common.plot_flops(ax, rows, paper)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--frames", type=int, nargs="+", default=list(PAPER_FRAMES), help="sequence lengths S (default: the paper's)"
    )
    ap.add_argument(
        "--tiny", action="store_true", help="a tiny model (C=64, depth 2, 112x112) instead of the VGGT-1B-sized one"
    )
    ap.add_argument("--ratio", type=int, default=4)
    ap.add_argument("--keyframe-every", type=int, default=200)
    ap.add_argument("--csv", default=None, help="CSV output (default: none, or OUT/flops.csv with --out)")
    ap.add_argument(
        "--out", default=None, help="write flops.csv into this folder (e.g. benchmarks: the committed results)"
    )
    ap.add_argument("--plot", default=None, help="PNG of PFLOPs vs frames (needs matplotlib)")
    ap.add_argument("--no-memory", dest="memory", action="store_false", help="skip the peak-memory estimate")
    ap.add_argument(
        "--from-csv", default=None, help="print the tables (and --plot) from a CSV of an earlier run; count nothing"
    )
    args = ap.parse_args(argv)
    if args.from_csv:
        rows = _common.read_csv(args.from_csv)
        print(tables(rows, paper=not args.tiny, cfg=_common.TINY if args.tiny else _common.VGGT_1B))
        if args.plot and plot(rows, args.plot, paper=not args.tiny):
            print(f"wrote {args.plot}")
        return 0
    if any(s < 1 for s in args.frames):
        ap.error(f"--frames must be positive, got {args.frames}")
    if args.ratio < 1 or args.keyframe_every < 1:
        ap.error("--ratio and --keyframe-every must be >= 1")

    info = _common.describe_machine()
    print("machine: " + ", ".join(f"{k}={v}" for k, v in info.items()))
    rows = sweep(args.frames, tiny=args.tiny, ratio=args.ratio, keyframe_every=args.keyframe_every, memory=args.memory)
    print()
    print(tables(rows, paper=not args.tiny, cfg=_common.TINY if args.tiny else _common.VGGT_1B))
    csv_path = args.csv if args.csv is not None else (os.path.join(args.out, "flops.csv") if args.out else None)
    if csv_path:
        _common.write_csv(csv_path, rows)
        print(f"\nwrote {csv_path}")
    if args.plot and plot(rows, args.plot, paper=not args.tiny):
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
