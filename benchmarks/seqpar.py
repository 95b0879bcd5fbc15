"""Sequence parallelism: bytes communicated per forward, and CPU wall time and memory per rank.

(1) Bytes, counted: the collectives the library calls (torch.distributed's all_gather_into_tensor,
    reduce_scatter_tensor, all_reduce, broadcast) are wrapped and what each rank receives from the
    others is added up over one forward (all-gather: the other ranks' parts; ring all-reduce:
    2 (n-1)/n of the tensor; broadcast: the tensor, on the ranks that are not its source). Run
    with gloo on CPU for small models, sequences and 2 / 3 ranks, and checked against the closed
    form `bytes_per_forward`, byte for byte.
(2) Bytes, computed: the same closed form at VGGT-1B size (392x518: a 28x37 grid, 24 global
    layers, C = 1024, bf16) for 200 ... 3000 frames and 2 ... 8 ranks, beside a dense
    sequence-parallel baseline that all-gathers every token's keys and values in every global
    layer; and an estimate of the peak memory per rank (the single-process meta-device estimate of
    benchmarks/flops.py at S/n frames, plus the gathered key/value set of one layer).
(3) Time and memory, measured: on CPU with gloo, 2 processes x 1 thread against 1 process x 1
    thread on the same whole sequence (S = 32, 64; the reference model with C = 128, 4 layers,
    224x224), median of --repeats forwards; per rank, the peak bytes of the tensors one forward
    creates (its activations: benchmarks/_memory.py's LiveBytes on real tensors) and the peak RSS.

    python benchmarks/seqpar.py                 # all three, prints tables (a few minutes)
    python benchmarks/seqpar.py --only bytes    # (1) and (2)
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import resource
import socket
import statistics
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402  (sets up import paths)
import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402

from flash_descriptor_attn import num_keyframes  # noqa: E402
from patch_vggt import patch_vggt  # noqa: E402

PSI = 5
GB = 1e9


# -- the closed form -------------------------------------------------------------------------------


def bytes_per_forward(
    S,
    ranks,
    *,
    h,
    w,
    C,
    depth,
    ratio=4,
    keyframe_every=200,
    min_keyframes=1,
    batch=1,
    element=2,
    modes=None,
    dense_baseline=False,
    rank=1,
) -> int:
    """Bytes one rank receives in one forward of patch_vggt(model, process_group=...) with
    contiguous slices of at most ceil(S/n) frames (the all-gathers pad to that size).

    Per forward: the slice sizes (5 int64 per rank), the per-frame features for k-means when
    keyframes are due (C numbers a frame, float32 or wider) and the picks (broadcast), the camera
    head's frame counts (1 int64 per rank) and camera tokens (2C a frame). Per descriptor layer:
    every frame's unit (special tokens + h'w' descriptors, C numbers a token) and its positions
    (2 int64), and the anchors' patches (frame 0, keyframes: h*w tokens each, with positions) from
    their owners, by all-reduce. Per dense layer: every token (C numbers, 2 positions).
    Frame-local layers: nothing.
    dense_baseline: instead, every global layer all-gathers every token's keys and values (2C).
    rank: the keyframe picks are broadcast from rank 0, which receives them from nobody."""
    n, m, hw, P = ranks, math.ceil(S / ranks), h * w, PSI + h * w
    gather = (n - 1) * m * batch  # frames' worth received by one rank in an all-gather
    reduce = 2 * (n - 1) / n * batch  # ring all-reduce
    modes = modes or ["descriptor"] * depth
    if dense_baseline:
        return int(depth * gather * P * 2 * C * element)
    k = num_keyframes(S, keyframe_every, min_keyframes)
    total = (n - 1) * 5 * 8 + (n - 1) * 8  # slice sizes; the camera head's frame counts
    if k and "descriptor" in modes:
        total += gather * C * max(element, 4) + (
            k * 8 * batch if rank != 0 else 0
        )  # per-frame means (float32 or wider), picks
    total += gather * 2 * C * element  # the camera head's tokens
    U = _common.kv_length(S, h, w, PSI, unit=True, ratio=ratio)  # tokens of a frame's unit
    for mode in modes:
        if mode == "descriptor":
            total += gather * U * (C * element + 2 * 8)
            total += reduce * (1 + k) * hw * (C * element + 2 * 8)
        elif mode == "dense":
            total += gather * P * (C * element + 2 * 8)
    return int(round(total))


# -- counting on the real collectives ---------------------------------------------------------------------


class Counter:
    """Wraps torch.distributed's collectives; adds up the bytes this rank receives."""

    NAMES = ("all_gather_into_tensor", "reduce_scatter_tensor", "all_reduce", "broadcast")

    def __init__(self, group):
        self.n, self.rank = dist.get_world_size(group), dist.get_rank(group)
        self.bytes, self.calls = 0.0, 0
        self.originals = {}

    def __enter__(self):
        for name in self.NAMES:
            self.originals[name] = fn = getattr(dist, name)
            setattr(dist, name, self.wrap(name, fn))
        return self

    def __exit__(self, *exc):
        for name, fn in self.originals.items():
            setattr(dist, name, fn)

    def wrap(self, name, fn):
        def counted(*args, **kwargs):
            self.calls += 1
            t = args[1] if name in ("all_gather_into_tensor", "reduce_scatter_tensor") else args[0]
            size = t.numel() * t.element_size()
            if name == "all_gather_into_tensor":
                self.bytes += (self.n - 1) * size
            elif name == "reduce_scatter_tensor":
                self.bytes += (self.n - 1) * size / self.n
            elif name == "all_reduce":
                self.bytes += 2 * (self.n - 1) / self.n * size
            elif dist.get_rank() != (args[1] if len(args) > 1 else kwargs["src"]):
                self.bytes += size
            return fn(*args, **kwargs)

        return counted


COUNT_CASES = [  # (S, batch, grid, ratio, keyframe_every, preset)
    (7, 1, 4, 2, 100, None),
    (9, 2, 5, 2, 3, None),
    (10, 1, 6, 3, 2, "release"),
    (8, 1, 4, 4, 2, None),
]


def count_worker(rank, world, port):
    os.environ["MASTER_ADDR"], os.environ["MASTER_PORT"] = "127.0.0.1", str(port)
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world, timeout=datetime.timedelta(seconds=120))
    from reference_vggt import tiny_vggt

    rows = []
    for S, B, g, ratio, every, preset in COUNT_CASES:
        depth = 24 if preset else 3
        torch.manual_seed(0)
        model = tiny_vggt(depth=depth, img_size=14 * g).eval()
        counts = [S // world + (r < S % world) for r in range(world)]
        first = sum(counts[:rank])
        images = torch.rand(B, S, 3, 14 * g, 14 * g)[:, first : first + counts[rank]]
        options = dict(preset=preset, keyframe_every=every) if preset else dict(ratio=ratio, keyframe_every=every)
        patch_vggt(model, process_group=dist.group.WORLD, **options)
        modes = [b.attn.mode for b in model.aggregator.global_blocks]
        attn = next(b.attn for b in model.aggregator.global_blocks if b.attn.mode == "descriptor")
        with torch.no_grad(), Counter(dist.group.WORLD) as counter:
            model(images)
        formula = bytes_per_forward(
            S,
            world,
            h=g,
            w=g,
            C=32,
            depth=depth,
            ratio=attn.ratio,
            keyframe_every=every,
            min_keyframes=attn.min_keyframes,
            batch=B,
            element=4,
            modes=modes,
            rank=rank,
        )
        rows.append(
            dict(
                S=S,
                batch=B,
                grid=g,
                ratio=attn.ratio,
                preset=preset or "paper",
                world=world,
                rank=rank,
                counted=counter.bytes,
                formula=formula,
                calls=counter.calls,
            )
        )
    return rows  # the process group stays up: the worker leaves with os._exit


# -- time and memory on CPU ---------------------------------------------------------------------------------

TIME_MODEL = dict(img_size=224, patch_size=14, embed_dim=128, depth=4, num_heads=4)


def time_worker(rank, world, port, S, repeats):
    torch.set_num_threads(1)
    group = None
    if world > 1:
        os.environ["MASTER_ADDR"], os.environ["MASTER_PORT"] = "127.0.0.1", str(port)
        dist.init_process_group("gloo", rank=rank, world_size=world, timeout=datetime.timedelta(seconds=600))
        group = dist.group.WORLD
    torch.manual_seed(0)
    model = _common.build_vggt(TIME_MODEL)
    counts = [S // world + (r < S % world) for r in range(world)]
    first = sum(counts[:rank])
    images = torch.rand(1, S, 3, 224, 224, generator=torch.Generator().manual_seed(1))[
        :, first : first + counts[rank]
    ].clone()
    patch_vggt(model, ratio=4, process_group=group)
    from _memory import LiveBytes

    with torch.no_grad():
        model(images)  # warm-up
        live = LiveBytes([*model.parameters(), *model.buffers(), images])
        with live:  # peak bytes of the tensors one forward creates (its activations), measured
            model(images)
        peak_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        times = []
        for _ in range(repeats):
            if group is not None:
                dist.barrier()
            t = time.perf_counter()
            model(images)
            if group is not None:
                dist.barrier()  # the slowest rank decides
            times.append(time.perf_counter() - t)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return dict(
        rank=rank,
        world=world,
        frames=S,
        local_frames=counts[rank],
        seconds=statistics.median(times),
        activations_mib=live.peak / 2**20,
        peak_rss_mib=max(peak, peak_before),
    )


# -- driving ----------------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(world: int, *args) -> list[dict]:
    port = free_port()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    procs = [
        subprocess.Popen(
            [sys.executable, __file__, "--worker", *map(str, (r, world, port, *args))],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for r in range(world)
    ]
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=1800)
        if p.returncode:
            raise SystemExit(f"a rank failed:\n{stderr[-3000:]}")
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def fmt_bytes(b: float) -> str:
    return f"{b / GB:.2f} GB" if b >= 1e8 else f"{b / 1e6:.1f} MB"


def bytes_tables(frames, ranks) -> str:
    h, w, C, depth = 28, 37, 1024, 24
    lines = [
        "(2) computed: bytes one rank receives per forward, VGGT-1B size (392x518, 24 global layers, C=1024, bf16), "
        "B = 1; dense baseline = all-gather of every token's keys and values in every global layer",
        "",
        "| frames | ranks | paper preset (r=4, every layer) | release preset | dense SP baseline "
        "| baseline / paper | baseline / release |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    release_modes = ["frame"] * 9 + ["descriptor"] * 11 + ["frame"] * 4
    for S in frames:
        for n in ranks:
            paper = bytes_per_forward(S, n, h=h, w=w, C=C, depth=depth)
            release = bytes_per_forward(S, n, h=h, w=w, C=C, depth=depth, ratio=3, min_keyframes=2, modes=release_modes)
            dense = bytes_per_forward(S, n, h=h, w=w, C=C, depth=depth, dense_baseline=True)
            lines.append(
                f"| {S} | {n} | {fmt_bytes(paper)} | {fmt_bytes(release)} | {fmt_bytes(dense)} | "
                f"{dense / paper:.1f}x | {dense / release:.1f}x |"
            )
    return "\n".join(lines)


def memory_table(frames, ranks) -> str:
    """Estimated peak per rank: the single-process estimate at S/n frames + one layer's gathered set."""
    from _memory import peak_memory

    h, w, C = 28, 37, 1024
    model = _common.build_vggt(_common.VGGT_1B, "meta").to(torch.bfloat16)
    patch_vggt(model, ratio=4)
    cache = {}

    def single(frames_):
        if frames_ not in cache:
            images = torch.empty(1, frames_, 3, 392, 518, device="meta", dtype=torch.bfloat16)
            cache[frames_] = peak_memory(model, images)["total"]
        return cache[frames_]

    U, P = PSI + (h // 4) * (w // 4), PSI + h * w
    lines = [
        "(2') computed: estimated peak memory per rank, bf16 (meta-device estimate of benchmarks/flops.py for the "
        "rank's S/n frames, plus one layer's gathered units and their keys/values: 3 S U C bytes x 2; the dense "
        "baseline adds every token's keys and values, 2 S P C x 2 bytes, instead)",
        "",
        "| frames | one process | " + " | ".join(f"{n} ranks: ours / dense SP" for n in ranks) + " |",
        "|---:|---:|" + "---:|" * len(ranks),
    ]
    for S in frames:
        cells = []
        for n in ranks:
            local = single(math.ceil(S / n))
            ours = local + 3 * S * U * C * 2
            dense = local + 2 * S * P * C * 2
            cells.append(f"{ours / GB:.1f} / {dense / GB:.1f} GB")
        lines.append(f"| {S} | {single(S) / GB:.1f} GB | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--only", choices=("bytes", "time"), default=None)
    ap.add_argument("--frames", type=int, nargs="+", default=[200, 500, 1000, 2000, 3000])
    ap.add_argument("--ranks", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--time-frames", type=int, nargs="+", default=[32, 64])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-memory", dest="memory", action="store_false", help="skip the per-rank memory estimate")
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        rank, world, port, *rest = (int(a) for a in args.worker)
        out = count_worker(rank, world, port) if not rest else time_worker(rank, world, port, *rest)
        print(json.dumps(out), flush=True)
        # torch 2.3.1's gloo can deadlock while a process group is torn down (its worker thread
        # waits for the GIL, which the group's destructor holds while joining it): skip teardown
        os._exit(0)

    info = _common.describe_machine()
    print("machine: " + ", ".join(f"{k}={v}" for k, v in info.items()), flush=True)
    if args.only in (None, "bytes"):
        rows = [r for world in (2, 3) for ranks in [launch(world)] for rank in ranks for r in rank]
        print(
            "\n(1) counted on the collectives vs the closed form, gloo, bytes one rank receives per forward "
            "(reference VGGT, C=32, float32):\n"
        )
        print("| frames | batch | grid | preset | r | ranks | rank | counted | closed form | collectives |")
        print("|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            print(
                f"| {r['S']} | {r['batch']} | {r['grid']}x{r['grid']} | {r['preset']} | {r['ratio']} | "
                f"{r['world']} | {r['rank']} | {r['counted']:.0f} | {r['formula']} | {r['calls']} |"
            )
        bad = [r for r in rows if abs(r["counted"] - r["formula"]) > 0.5]
        print(f"\ncounted == closed form in {len(rows) - len(bad)} of {len(rows)} cases")
        print()
        print(bytes_tables(args.frames, args.ranks))
        if args.memory:
            print()
            print(memory_table(args.frames, args.ranks))
        if bad:
            return 1
    if args.only in (None, "time"):
        print(
            "\n(3) measured: CPU, gloo, reference VGGT (C=128, 4 layers, 224x224, r=4), 1 thread per process, "
            f"median of {args.repeats} forwards:\n"
        )
        print(
            "| frames | 1 process | 2 processes | speed-up | peak activations, 1 process | ... each rank of 2 "
            "| peak RSS, 1 process | ... each rank of 2 |"
        )
        print("|---:|---:|---:|---:|---:|---:|---:|---:|")
        for S in args.time_frames:
            one = launch(1, S, args.repeats)[0]
            two = launch(2, S, args.repeats)
            t2 = max(r["seconds"] for r in two)
            rises = " / ".join(f"{r['activations_mib']:.0f}" for r in two)
            peaks = " / ".join(f"{r['peak_rss_mib']:.0f}" for r in two)
            print(
                f"| {S} | {one['seconds']:.2f} s | {t2:.2f} s | {one['seconds'] / t2:.2f}x | "
                f"{one['activations_mib']:.0f} MiB | {rises} MiB | {one['peak_rss_mib']:.0f} MiB | {peaks} MiB |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
