"""benchmarks/figure.png from the CSVs of flops.py and cpu_speed.py (needs matplotlib).

Left: PFLOPs vs frames, dense vs patched (counted), the paper's tab:resources figures as crosses.
Right: CPU wall time of the whole reference aggregator vs frames, dense vs patched.

    python benchmarks/plot.py --out benchmarks/figure.png   # from benchmarks/{flops,cpu_speed}.csv
    python benchmarks/plot.py --out /tmp/fig.png
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flops-csv", default=os.path.join(_common.BENCH_DIR, "flops.csv"))
    ap.add_argument("--cpu-csv", default=os.path.join(_common.BENCH_DIR, "cpu_speed.csv"))
    ap.add_argument("--out", required=True, help="the PNG to write (benchmarks/figure.png is the committed one)")
    args = ap.parse_args(argv)
    plt = _common.pyplot()
    if plt is None:
        return 0
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.8))
    if os.path.exists(args.flops_csv):
        _common.plot_flops(ax1, _common.read_csv(args.flops_csv))
    else:
        ax1.text(0.5, 0.5, f"no {os.path.basename(args.flops_csv)}", ha="center", transform=ax1.transAxes)

    rows = []
    if os.path.exists(args.cpu_csv):
        rows = [r for r in _common.read_csv(args.cpu_csv) if r["bench"] == "aggregator"]
    if rows:
        S = [r["frames"] for r in rows]
        ax2.plot(S, [r["dense_ms"] / 1e3 for r in rows], "o-", color="tab:red", label="dense aggregator")
        ax2.plot(S, [r["patched_ms"] / 1e3 for r in rows], "o-", color="tab:blue", label="patched (r=4)")
        for r in rows:
            ax2.annotate(
                f"{r['speedup']:.1f}x",
                (r["frames"], r["patched_ms"] / 1e3),
                textcoords="offset points",
                xytext=(0, 8),
                ha="center",
                fontsize=8,
                color="tab:blue",
            )
        ax2.set_xscale("log", base=2)
        ax2.set_yscale("log")
        ax2.set_xticks(S, [str(s) for s in S])
        r0 = rows[0]
        ax2.set_title(
            f"CPU wall time, reference aggregator\n(C={r0.get('dim', '?')}, depth {r0.get('depth', '?')}, "
            f"224x224, {r0.get('threads')} thread(s); labels: speed-up)",
            fontsize=10,
        )
        ax2.set_xlabel("frames S")
        ax2.set_ylabel("seconds per forward (median)")
        ax2.grid(True, which="both", alpha=0.3)
        ax2.legend(fontsize=8)
    else:
        ax2.text(
            0.5, 0.5, f"no aggregator rows in {os.path.basename(args.cpu_csv)}", ha="center", transform=ax2.transAxes
        )
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
