"""GPU benchmark: dense vs descriptor attention on the VGGT-1B-sized reference model, in bf16.

For S = 200, 400, 1000 frames at 392x518 and each variant -- dense; patched = the paper's preset,
patch_vggt(model, ratio=4, keyframe_every=200); release = patch_vggt(model, preset="release") (the
official flashvggt.pt); release-stream = stream_vggt(model, images, preset="release-stream") (the
official flashvggt_stream.pt: chunks of 10, a memory in layers 9..19); and in bounded memory, with
the paper's options and frames in chunks of --chunk (32): drop-in = patch_vggt(model, ...,
frames_per_chunk=32), model(images); infer-device / infer-cpu / infer-recompute =
infer_vggt(model, images, frames_per_chunk=32, intermediates=...) -- on the same model (undone
with unpatch_vggt; the stream and infer_vggt leave the model as it is) it times full forwards
(no_grad, eval, random weights) with CUDA events after a warm-up and records
torch.cuda.max_memory_allocated (peak stats reset per measurement, after the warm-up; the peak
includes the weights and the input). One JSON line per measurement on stdout, progress on stderr.

--check (the first run on a GPU): SDPA pinned to the flash and memory-efficient kernels
(torch.nn.attention.sdpa_kernel) for every forward: a refused kernel is an error, never a silent
fall-back to the math kernel; and before timing, one forward of each variant at the warm-up size
under torch.cuda.set_sync_debug_mode("error") (a host sync in the forward is an error), reporting
the RoPE calls per forward (rope_calls): each one a host sync with upstream's RoPE, which reads
int(positions.max()). The warm-up size (--warmup-frames, default max(2 * --chunk + 1,
--keyframe-every)) runs chunking and k-means. Each record has time, peak device memory and the peak
page-locked host memory; --out PATH writes every record as one JSON.

Page-locked host memory (pinned_host_peak_bytes, on CUDA): the peak of PyTorch's pinned allocator
over the timed forwards (torch.cuda.host_memory_stats, where this torch has it), plus, for
infer-cpu, whose intermediates the library keeps in host buffers page-locked at their exact size,
the peak bytes of the host tensors that one untimed forward makes (counted by
benchmarks/_memory.py's LiveBytes; that forward is infer-cpu's warm-up, and it has one even where
--long would give it none).

    python benchmarks/gpu.py --check --out gpu.json   # the first GPU run: under 8 minutes on one H100

Precision: --precision bf16 (default) casts the model with model.to(torch.bfloat16) and feeds
bf16 images (weights 2 bytes a parameter; attention runs in bf16, so SDPA can use its flash
kernel); --precision autocast keeps float32 weights and runs under torch.autocast(bfloat16), as
upstream VGGT's demo does.

Time limit: the whole run aims to stay under --budget seconds of measuring (default 360: under 8
minutes on an H100 with model construction). The forward time of S frames is estimated from the
same variant at the previous S (times (S/S')^2, an over-estimate for the patched model); a
measurement that would not fit is skipped and reported (status "skipped"). A forward estimated
over --long seconds gets no warm-up of its own (the shapes before it warmed the kernels; the line
says warmup=0). Repeats: as many as fit in --per-measurement seconds, at most --repeats, at least
one. Out of memory: reported as status "oom"; that variant is then skipped at larger S.

    python benchmarks/gpu.py                         # H100, S = 200 400 1000 at 392x518
    python benchmarks/gpu.py --meta-estimate         # also the meta-device peak-memory count (benchmarks/_memory.py)
    python benchmarks/gpu.py --device cpu --tiny     # smoke test: tiny model, 2 and 4 frames, seconds
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import math
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402  (sets up import paths)
import _memory  # noqa: E402
import torch  # noqa: E402

from flash_descriptor_attn import DescriptorAttention, FrameLayout  # noqa: E402
from patch_vggt import PRESETS, patch_vggt, unpatch_vggt  # noqa: E402

VARIANTS = _common.variants("dense", "patched", "release", "release-stream", *_common.CHUNKED)
CHUNKED = _common.CHUNKED  # the paper's options, frames in chunks of --chunk
HOST_BUFFERS = ("infer-cpu",)  # the calls that keep host buffers: infer_vggt(..., intermediates="cpu")


def log(msg: str) -> None:
    print(f"[gpu.py {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


RECORDS: list = []  # every record emitted (for --out)


def emit(record: dict) -> None:
    RECORDS.append(record)
    print(json.dumps(record), flush=True)


def host_tensor_bytes(fn) -> int:
    """Peak bytes of the host tensors that fn() makes, while they live: on CUDA, the library's host buffers (page-locked
    at their exact size) and anything taken from PyTorch's pinned allocator."""
    count = _memory.LiveBytes(device="cpu")
    with count:
        fn()
    return count.peak


def reset_pinned_pool() -> None:
    """Reset the peak of PyTorch's pinned (page-locked host) allocator, where this torch keeps one."""
    if hasattr(torch.cuda, "reset_peak_host_memory_stats"):
        torch.cuda.reset_peak_host_memory_stats()


def pinned_pool_peak() -> int:
    """The peak bytes of PyTorch's pinned allocator since its reset (0 where this torch has no host_memory_stats)."""
    if not hasattr(torch.cuda, "host_memory_stats"):
        return 0
    stats = torch.cuda.host_memory_stats()
    return int(stats.get("allocated_bytes.peak", stats.get("allocated_bytes.all.peak", 0)) or 0)


def attention_kernels(cuda: bool, check: bool):
    """SDPA pinned to the flash and memory-efficient kernels (--check on CUDA): a refused kernel raises."""
    if not (cuda and check):
        return contextlib.nullcontext()
    from torch.nn.attention import SDPBackend, sdpa_kernel

    return sdpa_kernel([SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION])


@contextlib.contextmanager
def sync_errors(cuda: bool):
    """torch.cuda.set_sync_debug_mode("error") for the block (CUDA): a host sync raises."""
    if cuda:
        torch.cuda.set_sync_debug_mode("error")
    try:
        yield
    finally:
        if cuda:
            torch.cuda.set_sync_debug_mode(0)


def first_line(err: BaseException, limit: int = 500) -> str:
    lines = str(err).splitlines()
    return f"{type(err).__name__}: {lines[0] if lines else ''}"[:limit]


def is_oom(err: BaseException) -> bool:
    oom = getattr(torch, "OutOfMemoryError", None) or getattr(torch.cuda, "OutOfMemoryError", None)
    return (oom is not None and isinstance(err, oom)) or (
        isinstance(err, RuntimeError) and "out of memory" in str(err).lower()
    )


class Timer:
    """Wall time of one call: CUDA events on a GPU, perf_counter elsewhere."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"

    def __call__(self, fn) -> float:  # seconds
        if self.cuda:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            torch.cuda.synchronize()
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize()
            return start.elapsed_time(end) / 1e3
        t = time.perf_counter()
        fn()
        return time.perf_counter() - t


def parse_args(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu (default cuda)")
    ap.add_argument("--tiny", action="store_true", help="tiny model (C=64, depth 2, 112x112) for smoke tests")
    ap.add_argument("--frames", type=int, nargs="+", default=None, help="default 200 400 1000 (tiny: 2 4)")
    ap.add_argument("--height", type=int, default=None, help="default 392 (tiny: 112)")
    ap.add_argument("--width", type=int, default=None, help="default 518 (tiny: 112)")
    ap.add_argument(
        "--variants",
        nargs="+",
        choices=VARIANTS,
        default=["patched", "release", "release-stream", *CHUNKED, "dense"],
        help="measured in this order at each S "
        "(default: all, dense last, so a long dense run cannot starve the others)",
    )
    ap.add_argument("--chunk", type=int, default=32, help="frames_per_chunk of drop-in and infer-* (default 32)")
    ap.add_argument(
        "--precision",
        choices=("bf16", "autocast", "fp32"),
        default="bf16",
        help="bf16: model.to(bfloat16) (default); autocast: fp32 weights + torch.autocast(bfloat16); fp32",
    )
    ap.add_argument("--ratio", type=int, default=4)
    ap.add_argument("--keyframe-every", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=1, help="warm-up forwards per measurement (default 1)")
    ap.add_argument(
        "--warmup-frames",
        type=int,
        default=None,
        help="frames of the first warm-up (default max(2 * --chunk + 1, --keyframe-every))",
    )
    ap.add_argument(
        "--check", action="store_true", help="SDPA pinned to flash / memory-efficient; sync-debug forwards first"
    )
    ap.add_argument("--out", default=None, help="also write every record to this file as one JSON list")
    ap.add_argument("--repeats", type=int, default=3, help="at most this many timed forwards per measurement")
    ap.add_argument(
        "--per-measurement", type=float, default=60.0, help="seconds of timed forwards to aim for per measurement"
    )
    ap.add_argument("--budget", type=float, default=360.0, help="seconds for all measurements (default 360)")
    ap.add_argument("--long", type=float, default=20.0, help="no own warm-up for forwards estimated over this (s)")
    ap.add_argument(
        "--meta-estimate", action="store_true", help="add the meta-device peak-memory estimate (benchmarks/_memory.py)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--threads", type=int, default=None, help="torch.set_num_threads for CPU runs (default: leave torch's)"
    )
    ap.add_argument("--fail-at", default=None, help=argparse.SUPPRESS)  # "variant:frames": raise an OOM there (tests)
    args = ap.parse_args(argv)
    H0, W0 = _common.TINY_IMAGE if args.tiny else _common.VGGT_1B_IMAGE
    args.frames = args.frames or ([2, 4] if args.tiny else [200, 400, 1000])
    args.height = args.height or H0
    args.width = args.width or W0
    if any(s < 1 for s in args.frames):
        ap.error(f"--frames must be >= 1, got {args.frames}")
    if args.height % 14 or args.width % 14 or args.height < 14 or args.width < 14:
        ap.error(
            f"--height and --width must be positive multiples of the patch size 14, got {args.height}x{args.width}"
        )
    args.warmup_frames = args.warmup_frames or max(2 * args.chunk + 1, args.keyframe_every)  # chunks, and k-means
    if (
        args.warmup < 0
        or args.repeats < 1
        or args.ratio < 1
        or args.keyframe_every < 1
        or args.chunk < 1
        or args.warmup_frames < 1
    ):
        ap.error(
            "need --warmup >= 0, --repeats >= 1, --ratio >= 1, --keyframe-every >= 1, --chunk >= 1, "
            "--warmup-frames >= 1"
        )
    if args.budget < 0 or args.per_measurement <= 0:
        ap.error("need --budget >= 0 and --per-measurement > 0")
    if args.threads is not None and args.threads < 1:
        ap.error(f"--threads must be >= 1, got {args.threads}")
    args.frames = sorted(set(args.frames))
    args.fail = None
    if args.fail_at:
        variant, _, frames = args.fail_at.partition(":")
        if variant not in VARIANTS or not frames.isdigit():
            ap.error(f"--fail-at must be VARIANT:FRAMES, got {args.fail_at!r}")
        args.fail = (variant, int(frames))
    return args


def resolve_device(name: str) -> tuple[torch.device | None, str | None]:
    """The torch.device, or None and why it cannot be used."""
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError) as err:
        return None, f"invalid --device {name!r}: {err}"
    if device.type == "cuda":
        if not torch.cuda.is_available():
            return (
                None,
                "CUDA is not available (torch.cuda.is_available() is False); use --device cpu --tiny for a smoke test",
            )
        index = 0 if device.index is None else device.index
        if index >= torch.cuda.device_count():
            return None, f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)"
        return torch.device("cuda", index), None
    if device.type != "cpu":
        return None, f"--device {name!r}: only cuda and cpu are supported"
    return device, None


def paper_options(args) -> dict:
    """patch_vggt's options of patched, drop-in and infer-*: the paper's, with --ratio and --keyframe-every."""
    return dict(ratio=args.ratio, keyframe_every=args.keyframe_every)


def meta_estimate(cfg: dict, variant: str, S: int, H: int, W: int, args) -> int:
    """The meta-device count of benchmarks/_memory.py for this variant (weights and input included)."""
    if variant == "release-stream":
        raise ValueError("no meta estimate for streaming")
    model = _common.build_vggt(cfg, "meta")
    if args.precision == "bf16":
        model = model.to(torch.bfloat16)
    dtype = torch.bfloat16 if args.precision == "bf16" else torch.float32
    images = torch.empty(1, S, 3, H, W, device="meta", dtype=dtype)
    return _memory.count_variant(model, images, variant, paper_options(args), args.chunk)["total"]


def kv_length(model, variant: str, layout: FrameLayout, args) -> int:
    """Keys/values a descriptor layer's query sees (one forward; a stream's last chunk for release-stream)."""
    if variant == "dense":
        return layout.frames * layout.tokens_per_frame
    if variant == "release-stream":  # the stream's last chunk: frame 0's patches + every frame's unit (retain_every=1)
        options = {k: v for k, v in PRESETS["release-stream"].items() if k in DescriptorAttention.OPTIONS}
        return _common.kv_length(layout.frames, layout.height, layout.width, layout.patch_start_idx, **options)
    return next(b.attn for b in model.aggregator.global_blocks if b.attn.mode == "descriptor").kv_length(layout)


def main(argv=None) -> int:
    args = parse_args(argv)
    base = dict(
        bench="vggt_forward",
        model="tiny" if args.tiny else "vggt-1b-ref",
        device=args.device,
        precision=args.precision,
        torch=torch.__version__,
    )
    device, problem = resolve_device(args.device)
    if device is None:
        emit(dict(base, status="error", error=problem))
        log(problem)
        return 2
    cuda = device.type == "cuda"
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    base["threads"] = torch.get_num_threads()
    base["device"] = str(device)
    base["device_name"] = torch.cuda.get_device_name(device) if cuda else _common.cpu_model()
    if cuda:
        torch.cuda.set_device(device)
    cfg = _common.TINY if args.tiny else _common.VGGT_1B
    H, W = args.height, args.width
    g = (H // cfg["patch_size"], W // cfg["patch_size"])
    dtype = torch.bfloat16 if args.precision == "bf16" else torch.float32
    base.update(
        dtype=str(dtype).replace("torch.", ""), height=H, width=W, ratio=args.ratio, keyframe_every=args.keyframe_every
    )

    t_start = time.perf_counter()
    torch.manual_seed(args.seed)
    try:
        with torch.device(device):
            model = _common.build_vggt(cfg)
        model = model.to(dtype).eval()
    except Exception as err:  # noqa: BLE001  (an OOM or a broken build: say so as JSON)
        emit(dict(base, status="oom" if is_oom(err) else "error", error=first_line(err)))
        return 1
    weights = sum(p.numel() * p.element_size() for p in model.parameters())
    log(
        f"{base['model']} on {base['device_name']}: "
        f"{sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters, "
        f"{args.precision}, built in {time.perf_counter() - t_start:.1f} s"
    )
    timer = Timer(device)
    use_amp = args.precision == "autocast"

    current = {"variant": "dense"}
    ropes = _common.RopeCalls(model)  # (a global hook: removed when main returns)
    try:

        def forward(images):
            amp = torch.autocast(device.type, dtype=torch.bfloat16, enabled=use_amp)
            with torch.no_grad(), amp, attention_kernels(cuda, args.check):
                out = _common.run_variant(model, current["variant"], images, args.chunk)
            del out

        def set_variant(variant):
            _common.apply_variant(model, variant, paper_options(args), args.chunk)
            current["variant"] = variant

        # one forward per variant that runs chunking and k-means: CUDA context, cuBLAS handles, lazily loaded kernels;
        # with --check under sync debugging (then each variant's RoPE calls: upstream's RoPE syncs at each)
        checks = {}
        try:
            small = torch.rand(1, args.warmup_frames, 3, H, W, device=device, dtype=dtype)
            for variant in args.variants:
                set_variant(variant)
                ropes.count = 0
                if args.check:
                    try:
                        with sync_errors(cuda):
                            forward(small)
                        checks[variant] = dict(sync_check="ok", rope_calls=ropes.count, check_frames=args.warmup_frames)
                    except Exception as err:  # noqa: BLE001  (a sync, or a refused kernel: the record says which)
                        checks[variant] = dict(
                            sync_check=first_line(err), rope_calls=None, check_frames=args.warmup_frames
                        )
                        log(f"check {variant}: {first_line(err)}")
                forward(small)
            if args.check:  # a bad user-given keyframe index: a ValueError from the host check, not a device assert
                unpatch_vggt(model)
                patch_vggt(
                    model,
                    ratio=args.ratio,
                    keyframe_every=1,
                    keyframe_selector=lambda f, k: torch.full(
                        (f.shape[0], k), f.shape[1], dtype=torch.long, device=f.device
                    ),
                )
                try:
                    forward(small)
                    checks["bad keyframe"] = "not refused"
                except ValueError as err:
                    checks["bad keyframe"] = (
                        "ok" if "keyframe_selector output must lie in" in str(err) else first_line(err)
                    )
                log(f"check bad keyframe: {checks['bad keyframe']}")
                emit(dict(base, status="check", variant="bad keyframe", keyframe_check=checks.pop("bad keyframe")))
            del small
        except Exception as err:  # noqa: BLE001
            emit(dict(base, status="oom" if is_oom(err) else "error", error=f"initial warm-up: {first_line(err)}"))
            return 1
        t_bench = time.perf_counter()
        last: dict[str, tuple[int, float]] = {}  # variant -> (frames, seconds per forward)
        failed: dict[str, int] = {}  # variant -> frames at which it ran out of memory
        errors = 0

        for S in args.frames:
            for variant in args.variants:
                set_variant(variant)
                rec = dict(
                    base,
                    variant=variant,
                    frames=S,
                    tokens=S * (model.aggregator.patch_start_idx + g[0] * g[1]),
                    kv_len=None,
                    time_ms=None,
                    time_ms_all=[],
                    repeats=0,
                    warmup=0,
                    weights_bytes=weights,
                    max_memory_allocated_bytes=None,
                    max_memory_reserved_bytes=None,
                    pinned_host_peak_bytes=None,
                    sdpa_pinned=bool(cuda and args.check),
                    **checks.get(variant, {}),
                )
                layout = FrameLayout(S, g[0], g[1], model.aggregator.patch_start_idx)
                rec["kv_len"] = kv_length(model, variant, layout, args)
                rec["preset"] = {"dense": None, "release": "release", "release-stream": "release-stream"}.get(
                    variant, "paper"
                )
                rec["frames_per_chunk"] = args.chunk if variant in CHUNKED else None
                rec["ratio"] = None if variant == "dense" else 3 if variant.startswith("release") else args.ratio
                if args.meta_estimate and args.precision != "autocast":
                    try:
                        rec["est_peak_bytes"] = meta_estimate(cfg, variant, S, H, W, args)
                    except Exception as err:  # noqa: BLE001  (the estimate must not cost the measurement)
                        rec["est_error"] = first_line(err, 300)
                elapsed = time.perf_counter() - t_bench
                est = None
                if variant in last:
                    s0, t0 = last[variant]
                    est = t0 * (S / s0) ** 2
                rec["est_forward_s"] = est
                warmup = args.warmup if est is None or est <= args.long else 0
                counted = cuda and variant in HOST_BUFFERS  # its first warm-up forward counts its host tensors
                if counted:
                    warmup = max(warmup, 1)
                if variant in failed:
                    emit(
                        dict(
                            rec, status="skipped", reason=f"failed (out of memory or error) at {failed[variant]} frames"
                        )
                    )
                    continue
                if elapsed >= args.budget:
                    emit(dict(rec, status="skipped", reason=f"time budget of {args.budget:.0f} s spent"))
                    continue
                if est is not None and elapsed + est * (warmup + 1) > args.budget:
                    emit(
                        dict(
                            rec,
                            status="skipped",
                            reason=f"estimated {est * (warmup + 1):.0f} s would exceed the time budget "
                            f"({args.budget - elapsed:.0f} s left)",
                        )
                    )
                    continue
                log(f"{variant} S={S}: estimated {'?' if est is None else f'{est:.1f}'} s a forward, warm-up {warmup}")
                images = None
                try:
                    torch.manual_seed(args.seed + S)
                    images = torch.rand(1, S, 3, H, W, device=device, dtype=dtype)
                    if args.fail == (variant, S):
                        raise (getattr(torch, "OutOfMemoryError", None) or torch.cuda.OutOfMemoryError)(
                            "simulated out of memory (--fail-at)"
                        )
                    host = 0
                    for i in range(warmup):
                        if counted and i == 0:
                            host = host_tensor_bytes(lambda images=images: forward(images))
                        else:
                            forward(images)
                    rec["warmup"] = warmup
                    if cuda:
                        torch.cuda.synchronize()
                        torch.cuda.reset_peak_memory_stats(device)
                        reset_pinned_pool()
                    times = [timer(lambda images=images: forward(images))]
                    fit = args.per_measurement / times[0]
                    left = args.budget - (time.perf_counter() - t_bench)
                    n = max(1, min(args.repeats, math.floor(fit), math.floor(left / times[0]) if left > 0 else 1))
                    times += [timer(lambda images=images: forward(images)) for _ in range(n - 1)]
                    rec.update(
                        status="ok",
                        time_ms=statistics.median(times) * 1e3,
                        time_ms_all=[t * 1e3 for t in times],
                        repeats=len(times),
                    )
                    if cuda:
                        rec["max_memory_allocated_bytes"] = torch.cuda.max_memory_allocated(device)
                        rec["max_memory_reserved_bytes"] = torch.cuda.max_memory_reserved(device)
                        rec["pinned_host_peak_bytes"] = host + pinned_pool_peak()
                    last[variant] = (S, statistics.median(times))
                except Exception as err:  # noqa: BLE001  (report it and go on with the next measurement)
                    failed[variant] = S
                    rec.update(status="oom" if is_oom(err) else "error", error=first_line(err))
                    errors += rec["status"] == "error"
                    if cuda:
                        rec["max_memory_allocated_bytes"] = torch.cuda.max_memory_allocated(device)
                finally:
                    images = None
                    gc.collect()
                    if cuda:
                        torch.cuda.empty_cache()
                emit(rec)
        unpatch_vggt(model)
        log(f"done in {time.perf_counter() - t_start:.0f} s")
        if args.out:
            with open(args.out, "w") as f:
                json.dump(RECORDS, f, indent=1)
        failed_checks = [v for v, c in checks.items() if c["sync_check"] != "ok"]
        failed_checks += [r for r in RECORDS if r.get("keyframe_check", "ok") != "ok"]
        return 1 if errors or failed_checks else 0

    finally:
        ropes.remove()


if __name__ == "__main__":
    sys.exit(main())
