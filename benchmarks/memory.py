"""Peak device memory of one full-context forward, counted on the meta device: dense VGGT,
descriptor attention, the drop-in chunked forward and infer_vggt's three intermediates modes.

The VGGT-1B-sized reference model (tests/reference_vggt.py: C = 1024, 24 + 24 blocks, a ViT-L
encoder, heads that run 8 frames at a time as upstream's DPT heads do), bf16 weights and
activations, 392x518 images, with the shared count of benchmarks/_memory.py (live tensor bytes;
SDPA counted as a fused kernel). Weights and input are not counted; outputs are, as they are
kept. On meta nothing is computed: a count takes seconds to a minute.

    python benchmarks/memory.py                                   # S = 200, 1000, 2000, 3000 (about 30 min)
    python benchmarks/memory.py --frames 10000 --variants infer-cpu infer-recompute   # over an hour here
    python benchmarks/memory.py --frames 200 1000 --preset release
    python benchmarks/memory.py --out benchmarks                  # rewrite memory.csv and memory.png
    python benchmarks/memory.py --tiny --frames 9 --chunk 4       # the tiny model (tests)
    python benchmarks/memory.py --from-csv benchmarks/memory.csv --out benchmarks   # replot, count nothing
    python benchmarks/memory.py --time --threads 1                # CPU time of the chunked calls at S = 64

--time measures wall time instead, on this CPU, of the same calls on a smaller reference model
(C = 128, 4 + 4 blocks, 224x224, float32, the paper's options), interleaved in rounds (whole,
drop-in, infer-device, infer-cpu, infer-recompute, whole, ...), medians and ratios of one run.

Variants: dense = model(images) unpatched; patched = patch_vggt(model, preset=...); drop-in =
patch_vggt(model, preset=..., frames_per_chunk=N), model(images); infer-device / infer-cpu /
infer-recompute = infer_vggt(patched model, images, frames_per_chunk=N, intermediates=...). For
infer-cpu the host buffers are not device memory and are left out of the count (reported apart).
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402  (sets up import paths)
import _memory  # noqa: E402
import torch  # noqa: E402

import patch_vggt as pv  # noqa: E402

VARIANTS = _common.variants("dense", "patched", "drop-in", "infer-device", "infer-cpu", "infer-recompute")
GIB = _memory.GIB


def sweep(frames, *, tiny=False, preset="paper", chunk=32, variants=VARIANTS, device="meta", log=print, big=10_000):
    cfg = _common.TINY if tiny else _common.VGGT_1B
    H, W = _common.TINY_IMAGE if tiny else _common.VGGT_1B_IMAGE
    device = torch.device(device)
    model = _common.build_vggt(cfg, device).to(torch.bfloat16)
    options = _common.preset_options(preset, len(model.aggregator.global_blocks))  # of every variant but dense
    rows = []
    for S in frames:
        images = (
            torch.rand(1, S, 3, H, W, device=device).to(torch.bfloat16)
            if device.type != "meta"
            else torch.empty(1, S, 3, H, W, device=device, dtype=torch.bfloat16)
        )
        row = dict(frames=S, preset=preset, chunk=chunk, height=H, width=W)
        for name in variants:
            if S >= big and name not in _common.CHUNKED:
                continue  # dense and patched whole forwards at 10,000 frames: not run (far beyond any GPU)
            t = time.perf_counter()
            r = _memory.count_variant(model, images, name, options, chunk)
            row[f"{name}_peak_bytes"] = r["activations"]
            row[f"{name}_outputs_bytes"] = r["outputs"]
            row[f"{name}_host_bytes"] = r["host"]
            row[f"{name}_peak_op"] = r["peak_op"]
            row[f"{name}_s"] = round(time.perf_counter() - t, 1)
        row["weights_bytes"] = r["resident"] - images.numel() * images.element_size()
        rows.append(row)
        log(
            f"S={S}: "
            + ", ".join(f"{n} {row[f'{n}_peak_bytes'] / GIB:.2f} GiB" for n in variants if f"{n}_peak_bytes" in row)
            + f" ({sum(row.get(f'{n}_s', 0) for n in variants):.0f} s)"
        )
    return rows


def table(rows, unit=GIB) -> str:
    names = [n for n in VARIANTS if any(f"{n}_peak_bytes" in r for r in rows)]
    lines = [
        "| frames | " + " | ".join(names) + " | outputs (in each peak) | infer-cpu host memory |",
        "|---|" + "---|" * (len(names) + 2),
    ]
    for r in rows:
        cells = [f"{r[f'{n}_peak_bytes'] / unit:.2f}" if f"{n}_peak_bytes" in r else "-" for n in names]
        out = r.get("infer-device_outputs_bytes", r.get("drop-in_outputs_bytes", 0))
        host = r.get("infer-cpu_host_bytes")
        lines.append(
            f"| {r['frames']} | "
            + " | ".join(cells)
            + f" | {out / unit:.2f} | {'-' if host is None else f'{host / unit:.2f}'} |"
        )
    return "\n".join(lines)


def frames_that_fit(rows, variant: str, budget_gib: float) -> int | None:
    """The most frames whose counted peak (plus weights) stays under budget_gib: linear between
    the counted sizes, and past the largest along its last segment (memory grows linearly in S
    for the chunked variants). None with fewer than two counts."""
    pts = [
        (r["frames"], (r[f"{variant}_peak_bytes"] + r["weights_bytes"]) / GIB)
        for r in rows
        if f"{variant}_peak_bytes" in r
    ]
    if len(pts) < 2:
        return None
    # the first segment that ends over the budget, else the last one (extrapolated)
    end = next((i for i in range(1, len(pts)) if pts[i][1] > budget_gib), len(pts) - 1)
    (s0, m0), (s1, m1) = pts[end - 1], pts[end]
    if m1 <= m0:
        return None
    n = int(s0 + (budget_gib - m0) * (s1 - s0) / (m1 - m0))
    return n if n >= pts[0][0] or m0 <= budget_gib else None


def plot(rows, path: str) -> bool:
    plt = _common.pyplot()
    if plt is None:
        return False
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name in VARIANTS:
        pts = [
            (r["frames"], (r[f"{name}_peak_bytes"] + r["weights_bytes"]) / GIB)
            for r in rows
            if f"{name}_peak_bytes" in r
        ]
        if pts:
            same = name == "dense" and all(r.get("dense_peak_bytes") == r.get("patched_peak_bytes") for r in rows)
            ax.plot(
                *zip(*pts),
                marker="o",
                label="dense (= patched)" if same else name,
                linestyle="--" if same else "-",
                zorder=3 if same else 2,
            )
    for gb, style in ((24, ":"), (80, "--")):
        ax.axhline(gb * 1e9 / GIB, color="grey", linestyle=style, linewidth=1)
        ax.text(rows[0]["frames"], gb * 1e9 / GIB, f" {gb} GB", va="bottom", color="grey")
    ax.set_xlabel("frames (392x518)")
    ax.set_ylabel("peak device memory, GiB (weights included)")
    ax.set_title(f"VGGT-1B size, bf16, meta-device count ({rows[0]['preset']}, chunks of {rows[0]['chunk']})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return True


TIME_CONFIG = dict(img_size=224, patch_size=14, embed_dim=128, depth=4, num_heads=4, patch_embed="conv")


def time_calls(S: int, chunk: int, repeats: int, min_time: float) -> dict:
    """Median seconds of model(images) whole and in chunks, and of infer_vggt's three modes."""
    torch.manual_seed(0)
    model = _common.build_vggt(TIME_CONFIG, "cpu")
    whole = copy.deepcopy(model)
    pv.patch_vggt(whole)
    chunked = copy.deepcopy(model)
    pv.patch_vggt(chunked, frames_per_chunk=chunk)
    images = torch.rand(1, S, 3, 224, 224)

    def call(fn):
        def run():
            with torch.no_grad():
                fn()

        return run

    fns = {"patched": call(lambda: whole(images)), "drop-in": call(lambda: chunked(images))}
    for mode in pv.INTERMEDIATES:
        fns[f"infer-{mode}"] = call(
            lambda mode=mode: pv.infer_vggt(whole, images, frames_per_chunk=chunk, intermediates=mode)
        )
    return _common.interleaved(fns, repeats, min_time)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--frames",
        type=int,
        nargs="+",
        default=None,
        help="sequence lengths S (default 200 1000 2000 3000; with --time 64)",
    )
    ap.add_argument(
        "--preset", default="paper", choices=sorted(pv.PRESETS), help="patch_vggt preset of every variant but dense"
    )
    ap.add_argument("--chunk", type=int, default=32, help="frames_per_chunk of the chunked variants (default 32)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS, help="what to count")
    ap.add_argument("--tiny", action="store_true", help="the tiny model (tests)")
    ap.add_argument("--device", default="meta", help="meta (default) or cpu: the same count on real tensors")
    ap.add_argument("--out", help="folder to write memory.csv and memory.png into")
    ap.add_argument("--from-csv", help="reprint (and with --out replot) the counts of a memory.csv: count nothing")
    ap.add_argument("--time", action="store_true", help="time the calls on this CPU instead (S = --frames, default 64)")
    ap.add_argument("--repeats", type=int, default=5, help="--time: at least this many rounds (default 5)")
    ap.add_argument("--threads", type=int, default=None, help="--time: torch.set_num_threads")
    args = ap.parse_args(argv)
    args.frames = args.frames or ([64] if args.time else [200, 1000, 2000, 3000])
    if min(args.frames) < 1 or args.chunk < 1 or args.repeats < 1 or (args.threads is not None and args.threads < 1):
        ap.error("--frames, --chunk, --repeats and --threads must be >= 1")
    if args.time:
        if args.threads is not None:
            torch.set_num_threads(args.threads)
        print(
            f"# CPU time, reference model C=128 depth 4 224x224 float32, paper options, chunks of {args.chunk}; "
            f"machine: {_common.describe_machine()}"
        )
        print(
            "| frames | patched (whole) s | drop-in s | infer-device s | infer-cpu s | infer-recompute s | "
            "drop-in / whole | recompute / whole | rounds |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        for S in args.frames:
            t = time_calls(S, args.chunk, args.repeats, min_time=10.0)
            m = {k: v["median"] for k, v in t.items()}
            print(
                f"| {S} | {m['patched']:.3f} | {m['drop-in']:.3f} | {m['infer-device']:.3f} | {m['infer-cpu']:.3f} | "
                f"{m['infer-recompute']:.3f} | {m['drop-in'] / m['patched']:.3f} | "
                f"{m['infer-recompute'] / m['patched']:.3f} | {t['patched']['repeats']} |"
            )
        return 0
    print(
        f"# peak memory (bf16, {args.device} count), {'tiny' if args.tiny else 'VGGT-1B-sized'} model, "
        f"preset {args.preset}, chunks of {args.chunk}; machine: {_common.describe_machine()}"
    )
    if args.from_csv:
        # a variant not counted at some size (dense at 10,000 frames) has no keys in that row
        rows = [{k: v for k, v in r.items() if v is not None} for r in _common.read_csv(args.from_csv)]
        args.variants = [v for v in VARIANTS if any(f"{v}_peak_bytes" in r for r in rows)]
    else:
        rows = sweep(
            sorted(args.frames),
            tiny=args.tiny,
            preset=args.preset,
            chunk=args.chunk,
            variants=args.variants,
            device=args.device,
        )
    print()
    unit, name = (2**20, "MiB") if args.tiny else (GIB, "GiB")
    print(f"peak device memory minus weights and input, {name}:")
    print(table(rows, unit))
    for variant in [
        v for v in ("patched", "drop-in", "infer-device", "infer-cpu", "infer-recompute") if v in args.variants
    ]:
        fits = {gb: frames_that_fit(rows, variant, gb * 1e9 / GIB) for gb in (24, 48, 80)}
        print(
            f"frames that fit ({variant}, weights included, linear between counted sizes): "
            + ", ".join(f"{gb} GB: {'-' if n is None else n}" for gb, n in fits.items())
        )
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        path = os.path.join(args.out, "memory.csv")
        _common.write_csv(path, rows, columns=sorted({k for r in rows for k in r}))
        print(f"wrote {path}")
        if plot(rows, os.path.join(args.out, "memory.png")):
            print(f"wrote {os.path.join(args.out, 'memory.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
