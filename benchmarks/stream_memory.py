"""Memory of chunk-recursive streaming, measured on CPU with the reference VGGT.

For N = 100, 200, 400, 800 frames (each in a fresh process, so that peak RSS means something) it
streams synthetic frames through the reference model (C=128, 4 layers, 224x224: a 16x16 grid) with
`stream_vggt(chunk_size=10, retain_every=5, ratio=4)` and records the descriptor memory's size in
bytes, the process's peak RSS and the wall time. The per-frame outputs go to an `on_chunk`
consumer and are not kept (`keep_outputs=False`), as in an online application, so that peak RSS
shows the model, its activations and the cache rather than N frames of depth and point maps. The
StreamVGGT-style cache (every token of every frame, r = 1, p = 1) is given by its formula,
L * N * P * 2C * 4 bytes, and checked against a measured stream with r = 1, p = 1 at
N = --check-frames. It also times the two cache stores ("kv": projected keys/values; "tokens":
pre-projection tokens, re-projected every chunk) side by side in one process.

    python benchmarks/stream_memory.py                 # the README's table, about 3 minutes on 2 cores
    python benchmarks/stream_memory.py --out benchmarks  # ... and rewrite stream_memory.csv / .png there
    python benchmarks/stream_memory.py --frames 100 200 --csv /tmp/mem.csv

With --endless N it instead streams N frames twice, without and with `memory_budget`, each in a
fresh process, through the setting of an endless stream (reference VGGT C=128, 4 layers,
112x112: an 8x8 grid; chunks of 4, retain_every=1, ratio=2; store="tokens"; outputs handed to
`on_chunk`, not kept), and records every chunk's wall time and the memory's bytes and tokens:

    python benchmarks/stream_memory.py --endless 10000 --out benchmarks   # stream_endless.csv / .png
    python benchmarks/stream_memory.py --endless-from-csv benchmarks/stream_endless.csv --plot /tmp/endless.png
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests"), os.path.dirname(os.path.abspath(__file__))]

import _common  # noqa: E402

CONFIG = dict(img_size=224, embed_dim=128, depth=4, num_heads=4, init_values=1.0)
SIZE, CHUNK, RETAIN, RATIO = 224, 10, 5, 4


def frames(n: int, chunk: int, seed: int = 0):
    """Synthetic frames, generated chunk by chunk (nothing of the whole sequence is held)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    for start in range(0, n, chunk):
        s = min(chunk, n - start)
        coarse = torch.rand(1, s, 3, 8, 8, generator=g)
        yield torch.nn.functional.interpolate(coarse.flatten(0, 1), size=(SIZE, SIZE), mode="bilinear").view(
            1, s, 3, SIZE, SIZE
        )


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB


def child(n: int, ratio: int, retain: int, store: str) -> dict:
    """One stream in this process; returns the measurements."""
    import torch
    from reference_vggt import VGGT

    from patch_vggt import stream_vggt

    torch.manual_seed(0)
    model = VGGT(**CONFIG).eval()
    before = rss_mib()
    sizes = []
    t0 = time.perf_counter()
    outputs = []

    def consume(index, pred):  # an online consumer: look at the chunk's outputs, keep nothing
        sizes.append(pred.cache_bytes)
        outputs.append(sum(v.numel() * v.element_size() for v in pred.values()))

    out = stream_vggt(
        model,
        frames(n, CHUNK),
        chunk_size=CHUNK,
        retain_every=retain,
        ratio=ratio,
        store=store,
        on_chunk=consume,
        keep_outputs=False,
    )
    seconds = time.perf_counter() - t0
    outputs = sum(outputs)
    return dict(
        frames=n,
        ratio=ratio,
        retain_every=retain,
        store=store,
        cache_bytes=out.cache_bytes,
        output_bytes=outputs,
        rss_before_mib=round(before, 1),
        peak_rss_mib=round(rss_mib(), 1),
        seconds=round(seconds, 2),
        cache_after_first_chunk=sizes[0],
    )


def run_child(n: int, ratio: int, retain: int, store: str) -> dict:
    cmd = [sys.executable, __file__, "--child", str(n), str(ratio), str(retain), store]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def streamvggt_bytes(n: int) -> int:
    P = 5 + (SIZE // 14) ** 2
    return CONFIG["depth"] * n * P * 2 * CONFIG["embed_dim"] * 4


def time_stores(n: int, repeats: int) -> dict:
    """Both cache stores, interleaved in this process: median seconds per stream of n frames."""
    import torch
    from reference_vggt import VGGT

    from patch_vggt import stream_vggt

    torch.manual_seed(0)
    model = VGGT(**CONFIG).eval()
    times = {"kv": [], "tokens": []}
    for _ in range(repeats):
        for store in times:
            t0 = time.perf_counter()
            stream_vggt(model, frames(n, CHUNK), chunk_size=CHUNK, retain_every=RETAIN, ratio=RATIO, store=store)
            times[store].append(time.perf_counter() - t0)
    return {store: statistics.median(t) for store, t in times.items()}


def plot(rows: list[dict], path: str) -> bool:
    """Cache size against frames, ours (both stores) vs the StreamVGGT-style cache (matplotlib optional)."""
    plt = _common.pyplot()
    if plt is None:
        return False
    ours = [r for r in rows if int(r["ratio"]) == RATIO]
    fig, ax = plt.subplots(figsize=(6, 4))
    for store, colour in (("kv", "tab:blue"), ("tokens", "tab:green")):
        pts = sorted((int(r["frames"]), int(r["cache_bytes"]) / 2**20) for r in ours if r["store"] == store)
        ax.plot(*zip(*pts), "o-", color=colour, label=f"descriptor memory, store={store} (r={RATIO}, p={RETAIN})")
    pts = sorted({(int(r["frames"]), int(r["streamvggt_bytes"]) / 2**20) for r in ours})
    ax.plot(*zip(*pts), "s--", color="tab:red", label="StreamVGGT-style cache (every token; formula)")
    checks = [(int(r["frames"]), int(r["cache_bytes"]) / 2**20) for r in rows if int(r["ratio"]) == 1]
    if checks:
        ax.plot(*zip(*checks), "x", color="black", markersize=9, label="r=1, p=1 stream, measured")
    ax.set_xlabel("frames streamed")
    ax.set_ylabel("cache size, MiB (all layers)")
    ax.set_yscale("log")
    ax.set_title(
        f"Streaming cache, reference VGGT (C={CONFIG['embed_dim']}, {CONFIG['depth']} layers, {SIZE}x{SIZE})",
        fontsize=9,
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    return True


ENDLESS = dict(img_size=112, embed_dim=128, depth=4, num_heads=4, init_values=1.0)
E_SIZE, E_CHUNK, E_RETAIN, E_RATIO, E_BUDGET = 112, 4, 1, 2, 400


def endless_child(n: int, budget: int | None) -> dict:
    """One endless-setting stream of n frames in this process: per chunk, its seconds and memory."""
    import torch
    from reference_vggt import VGGT

    from patch_vggt import stream_vggt

    torch.manual_seed(0)
    model = VGGT(**ENDLESS).eval()
    g = torch.Generator().manual_seed(0)

    def source():  # frames made chunk by chunk, as a camera would deliver them
        for start in range(0, n, E_CHUNK):
            s = min(E_CHUNK, n - start)
            coarse = torch.rand(s, 3, 8, 8, generator=g)
            yield torch.nn.functional.interpolate(coarse, size=(E_SIZE, E_SIZE), mode="bilinear")[None]

    rows, last = [], [time.perf_counter()]

    def consume(index, pred):
        now = time.perf_counter()
        rows.append(
            (pred.start + pred["depth"].shape[1], round(now - last[0], 5), pred.cache_bytes, pred.memory_tokens[0])
        )
        last[0] = now

    before = rss_mib()
    stream_vggt(
        model,
        source(),
        chunk_size=E_CHUNK,
        retain_every=E_RETAIN,
        ratio=E_RATIO,
        memory_budget=budget,
        on_chunk=consume,
        keep_outputs=False,
    )
    return dict(budget=budget, rows=rows, rss_before_mib=round(before, 1), peak_rss_mib=round(rss_mib(), 1))


def endless_plot(rows: list[dict], path: str) -> bool:
    """Time per chunk and the memory's bytes against frames streamed, with and without a budget."""
    plt = _common.pyplot()
    if plt is None:
        return False
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for label, colour in (("none", "tab:red"), (None, "tab:blue")):
        mine = [r for r in rows if (r["budget"] == "none") == (label == "none")]
        if not mine:
            continue
        name = "no budget" if label == "none" else f"memory_budget={mine[0]['budget']}"
        window = 25  # chunks: the median of each run of 100 frames
        frames = [int(r["frames"]) for r in mine]
        ms = [float(r["chunk_seconds"]) * 1000 for r in mine]
        medians = [
            (frames[min(i + window, len(frames)) - 1], statistics.median(ms[i : i + window]))
            for i in range(0, len(ms), window)
        ]
        left.plot(*zip(*medians), "-", color=colour, label=name)
        right.plot(frames, [int(r["cache_bytes"]) / 2**20 for r in mine], "-", color=colour, label=name)
    left.set_ylabel("time per chunk of 4 frames, ms (median of 25)")
    right.set_ylabel("memory, MiB (4 layers, store='tokens')")
    for ax in (left, right):
        ax.set_xlabel("frames streamed")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_ylim(bottom=0)
    fig.suptitle(
        f"Endless stream, reference VGGT (C={ENDLESS['embed_dim']}, {ENDLESS['depth']} layers, {E_SIZE}x{E_SIZE}, "
        f"chunks of {E_CHUNK}, retain_every={E_RETAIN}, ratio={E_RATIO})",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    return True


def endless(args) -> None:
    import torch

    if args.endless_from_csv:
        rows = _common.read_csv(args.endless_from_csv)
    else:
        print(
            f"reference VGGT {ENDLESS}, {E_SIZE}x{E_SIZE}, chunk_size={E_CHUNK}, retain_every={E_RETAIN},"
            f" ratio={E_RATIO}, {args.endless} frames, {torch.get_num_threads()} threads, {_common.cpu_model()}"
        )
        rows = []
        for budget in (None, args.budget):
            cmd = [sys.executable, __file__, "--endless-child", str(args.endless), str(budget)]
            out = json.loads(
                subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
            )
            print(
                f"budget={budget}: peak RSS {out['peak_rss_mib']:.0f} MiB "
                f"(before streaming {out['rss_before_mib']:.0f} MiB)"
            )
            rows += [
                dict(
                    budget="none" if budget is None else budget,
                    frames=f,
                    chunk_seconds=t,
                    cache_bytes=b,
                    memory_tokens=m,
                    peak_rss_mib=out["peak_rss_mib"],
                )
                for f, t, b, m in out["rows"]
            ]
        if args.csv:
            _common.write_csv(args.csv, rows)
            print(f"wrote {args.csv}")
    if args.plot and endless_plot(rows, args.plot):
        print(f"wrote {args.plot}")
    budgets = sorted({r["budget"] for r in rows}, key=lambda b: b != "none")
    marks = [m for m in (100, 500, 1000, 2000, 5000, 10000) if any(int(r["frames"]) == m for r in rows)]
    print("\n| frames | " + " | ".join(f"ms/chunk, budget {b} | memory, budget {b}" for b in budgets) + " |")
    print("| ---: |" + " ---: | ---: |" * len(budgets))
    for m in marks:
        cells = []
        for b in budgets:
            mine = [r for r in rows if r["budget"] == b]
            at = next(i for i, r in enumerate(mine) if int(r["frames"]) == m)
            ms = statistics.median(float(r["chunk_seconds"]) * 1000 for r in mine[max(0, at - 24) : at + 1])
            cells.append(
                f"{ms:.0f} | {int(mine[at]['cache_bytes']) / 2**20:.2f} MiB ({mine[at]['memory_tokens']} tokens/layer)"
            )
        print(f"| {m:,} | " + " | ".join(cells) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, nargs="+", default=[100, 200, 400, 800])
    ap.add_argument("--check-frames", type=int, default=100, help="N for the measured r=1, p=1 stream (0: skip)")
    ap.add_argument("--store-frames", type=int, default=200, help="N for timing kv vs tokens stores (0: skip)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--out", default=None, help="write stream_memory.csv and stream_memory.png into this folder (e.g. benchmarks)"
    )
    ap.add_argument("--csv", default=None, help="CSV output (default: none, or OUT/stream_memory.csv)")
    ap.add_argument("--plot", default=None, help="PNG, needs matplotlib (default: none, or OUT/stream_memory.png)")
    ap.add_argument("--from-csv", action="store_true", help="only redraw the plot from --csv")
    ap.add_argument(
        "--endless",
        type=int,
        default=0,
        metavar="N",
        help="instead: stream N frames without and with --budget, time and memory per chunk",
    )
    ap.add_argument("--budget", type=int, default=E_BUDGET, help="memory_budget for --endless (tokens a layer)")
    ap.add_argument("--endless-from-csv", default=None, help="with --endless: only redraw/print from this CSV")
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    ap.add_argument("--endless-child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.endless_child:
        n, budget = args.endless_child
        print(json.dumps(endless_child(int(n), None if budget == "None" else int(budget))))
        return
    if args.out:
        name = "stream_endless" if args.endless or args.endless_from_csv else "stream_memory"
        args.csv = args.csv or os.path.join(args.out, name + ".csv")
        args.plot = args.plot or os.path.join(args.out, name + ".png")
    if args.endless or args.endless_from_csv:
        endless(args)
        return
    if args.child:
        n, ratio, retain, store = args.child
        print(json.dumps(child(int(n), int(ratio), int(retain), store)))
        return

    if args.from_csv:
        if not (args.csv and args.plot):
            ap.error("--from-csv needs --csv and --plot (or --out)")
        if not plot(_common.read_csv(args.csv), args.plot):
            print("matplotlib is not installed (pip install matplotlib): no plot", file=sys.stderr)
            return
        print(f"wrote {args.plot}")
        return

    import torch

    print(f"reference VGGT {CONFIG}, {SIZE}x{SIZE}, chunk_size={CHUNK}, {torch.get_num_threads()} threads")
    rows = []
    for n in args.frames:
        for store in ("kv", "tokens"):
            row = run_child(n, RATIO, RETAIN, store)
            row["streamvggt_bytes"] = streamvggt_bytes(n)
            rows.append(row)
            print(json.dumps(row))
    if args.check_frames:
        row = run_child(args.check_frames, 1, 1, "kv")
        row["streamvggt_bytes"] = streamvggt_bytes(args.check_frames)
        rows.append(row)
        print(json.dumps(row))
        assert row["cache_bytes"] == row["streamvggt_bytes"], "the r=1, p=1 stream should keep every token"
    if args.csv:
        _common.write_csv(args.csv, rows)
        print(f"wrote {args.csv}")
    if args.plot:
        if plot(rows, args.plot):
            print(f"wrote {args.plot}")
        else:
            print("matplotlib is not installed (pip install matplotlib): no plot", file=sys.stderr)

    print(
        "\n| frames | cache, kv store | cache, tokens store | StreamVGGT-style cache (r=1, p=1) | kv / StreamVGGT "
        "| peak RSS kv / tokens | time kv / tokens |"
    )
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    mib = lambda b: f"{b / 2**20:.2f} MiB"  # noqa: E731
    for n in args.frames:
        kv = next(r for r in rows if r["frames"] == n and r["store"] == "kv" and r["ratio"] == RATIO)
        tok = next(r for r in rows if r["frames"] == n and r["store"] == "tokens" and r["ratio"] == RATIO)
        print(
            f"| {n} | {mib(kv['cache_bytes'])} | {mib(tok['cache_bytes'])} | {mib(kv['streamvggt_bytes'])} |"
            f" 1/{kv['streamvggt_bytes'] / kv['cache_bytes']:.0f} |"
            f" {kv['peak_rss_mib']:.0f} / {tok['peak_rss_mib']:.0f} MiB |"
            f" {kv['seconds']:.1f} / {tok['seconds']:.1f} s |"
        )
    ns = [n for n in args.frames]
    if len(ns) > 1:
        kv = {r["frames"]: r["cache_bytes"] for r in rows if r["store"] == "kv" and r["ratio"] == RATIO}
        growth = (kv[ns[-1]] - kv[ns[0]]) / (ns[-1] - ns[0])
        sv = streamvggt_bytes(2) - streamvggt_bytes(1)
        print(
            f"\ncache growth per frame: ours {growth:.0f} B, StreamVGGT-style {sv} B -> 1/{sv / growth:.1f}"
            f" (bound 1/(p r^2) = 1/{RETAIN * RATIO**2})"
        )
    if args.store_frames:
        t = time_stores(args.store_frames, args.repeats)
        print(
            f"\nstores side by side, {args.store_frames} frames, median of {args.repeats}: kv {t['kv']:.2f} s,"
            f" tokens {t['tokens']:.2f} s (tokens/kv = {t['tokens'] / t['kv']:.3f})"
        )


if __name__ == "__main__":
    main()
