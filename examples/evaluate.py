r"""Compare variants of a VGGT run on the same frames: each preset's cameras, depth maps and point
clouds against dense VGGT's (or against a ground truth), with its time and peak memory.

    python3 examples/evaluate.py --images frames/ --presets dense,paper,release --width 112
    python3 examples/evaluate.py --images frames/ --presets dense,release --run infer \
        --vggt-checkpoint model.pt --flashvggt-checkpoint flashvggt.pt
    python3 examples/evaluate.py --images frames/ --ground-truth scene/ --presets dense,paper

The reference is dense VGGT: the unpatched model, run first as model(images); every variant is
compared with its outputs, so the dense row is exactly 0 for every error and 1 for every
accuracy. With --ground-truth DIR (reconstruct.py's output format: cameras.json with each frame's
camera-from-world extrinsic, intrinsic and depth map file, 16-bit PNGs with depth = value *
depth_png_scale, 0 = no depth; a frame without a "depth" entry: depth/NNNNN.png, its index), every
listed variant, dense included, is compared with it instead, frame i with the i-th frame read (in
natural order; a frame whose "image" name differs is said); a ground truth of another size is
resized to the frames' with nearest neighbour, its intrinsics scaled with it.

Variants: `dense` or a patch_vggt preset, each run on its own copy of the model (patched with the
preset; for --run stream the preset goes to stream_vggt). Frames (--mode crop or pad), models and
checkpoints as in reconstruct.py: without --vggt-checkpoint the small reference VGGT from tests/ on
random weights; a --flashvggt-checkpoint is loaded into the preset variants only (dense keeps
VGGT's weights). After each variant it says the time so far and an estimate of the time left. The
default --width 518 is upstream's and slow on a CPU; --width 112 is far quicker there.

Metrics (defined in examples/metrics.py): cameras from the pose encoding: APE, ARE, RPE-t, RPE-r
after a Sim(3) alignment, RRA/RTA@5/15/30 and AUC@30 over every pair of frames (--pair-convention: each
pair's E_j E_i^-1, or VGGT's E_i E_j^-1); depth: Abs Rel and
tau < 1.25 after one median scale; points (depth unprojected through the cameras): Acc, Comp,
Chamfer (CD) and NC after a Sim(3) alignment, on the pixels valid in both. Time: wall-clock seconds
of the run, after an untimed one-frame run (start-up costs). Memory: on CUDA the peak allocated
(peak alloc, the model's weights included); elsewhere the peak resident memory above the level
before the run (peak RSS+, sampled every 2 ms, after glibc's malloc_trim hands back what earlier
runs freed; without glibc a run after a larger one may read low).

Written to --out: metrics.json (every metric with its per-frame lists, time, memory, and what
produced it) and errors.svg (per-frame APE and depth Abs Rel of every variant).
"""

from __future__ import annotations

import argparse
import copy
import ctypes
import functools
import gc
import html
import json
import math
import os
import struct
import sys
import tempfile
import threading
import time
import zlib

import numpy as np
import torch
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests"), os.path.join(ROOT, "examples")]

import _images  # noqa: E402  (examples/_images.py)
from _progress import Progress  # noqa: E402  (examples/_progress.py)
from metrics import PAIR_CONVENTIONS, depth_metrics, pair_metrics, point_metrics, pose_metrics, unproject  # noqa: E402
from reconstruct import (  # noqa: E402  (examples/reconstruct.py)
    PATCH,
    UserError,
    add_sizing_arguments,
    cameras,
    check_before_work,
    dense_model,
    pick_device,
    preprocess,
    reading_progress,
    size_note,
)

from patch_vggt import PRESETS, infer_vggt, load_checkpoint, patch_vggt, stream_vggt  # noqa: E402

DEFAULT_OUT = os.path.join(tempfile.gettempdir(), "flash_descriptor_attn", "evaluation")
VARIANTS = ("dense", *sorted(PRESETS))
COLUMNS = (
    ("APE", "pose", "ape"),
    ("ARE", "pose", "are"),
    ("RPE-t", "pose", "rpe_trans"),
    ("RPE-r", "pose", "rpe_rot"),
    ("RRA@30", "pairs", "rra@30"),
    ("RTA@30", "pairs", "rta@30"),
    ("AUC@30", "pairs", "auc@30"),
    ("AbsRel", "depth", "abs_rel"),
    ("tau", "depth", "tau_1_25"),
    ("Acc", "points", "acc"),
    ("Comp", "points", "comp"),
    ("CD", "points", "chamfer"),
    ("NC", "points", "nc"),
)


# -- the ground truth ------------------------------------------------------------------------------


def read_png16(path: str) -> np.ndarray:
    """A grey PNG's values (H, W) int64 with all 16 bits (_images.read_image keeps the high byte only): with Pillow when
    it is installed, else zlib and _images' row unfiltering (which works on bytes, 2 per 16-bit pixel)."""
    Image = _images._pillow()
    if Image is not None:
        with Image.open(path) as im:
            if im.mode not in ("I;16", "I;16B", "I", "L"):
                raise UserError(f"{path}: a depth map must be a grey PNG, got mode {im.mode}")
            return np.array(im).astype(np.int64)
    data = open(path, "rb").read()
    pos, idat, head = 8, [], None
    while data[:8] == b"\x89PNG\r\n\x1a\n" and pos + 8 <= len(data):
        n, kind = int.from_bytes(data[pos : pos + 4], "big"), data[pos + 4 : pos + 8]
        head = struct.unpack(">IIBBBBB", data[pos + 8 : pos + 21]) if kind == b"IHDR" else head
        idat += [data[pos + 8 : pos + 8 + n]] if kind == b"IDAT" else []
        pos = len(data) if kind == b"IEND" else pos + 12 + n
    if head is None or head[2] not in (8, 16) or head[3] != 0 or head[6]:
        raise UserError(f"{path}: a depth map must be an 8- or 16-bit grey PNG, not interlaced")
    w, h, bpp = head[0], head[1], head[2] // 8
    try:
        raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(h, 1 + w * bpp)
    except (zlib.error, ValueError) as err:
        raise UserError(f"{path}: a broken PNG ({err})") from None
    img = _images._unfilter(raw[:, 1:].reshape(h, w, bpp), raw[:, 0], path).astype(np.int64)
    return (img[..., 0] << 8 | img[..., 1]) if bpp == 2 else img[..., 0]


def read_ground_truth(folder: str) -> dict:
    """reconstruct.py's output folder: extrinsic (S, 3, 4), K (S, 3, 3), the depth values (S, h, w), their scale and the
    frames' image names (None where cameras.json gives none)."""
    flag = f"--ground-truth {folder!r}"
    if not os.path.isdir(folder):
        raise UserError(f"{flag} is not a folder")
    path = os.path.join(folder, "cameras.json")
    if not os.path.isfile(path):
        raise UserError(
            f"{flag} has no cameras.json (the format of reconstruct.py's output: cameras.json, depth/NNNNN.png)"
        )
    try:
        with open(path) as f:
            record = json.load(f)
        frames = record["frames"]
        E = np.array([fr["extrinsic"] for fr in frames], dtype=np.float64)
        K = np.array([fr["intrinsic"] for fr in frames], dtype=np.float64)
        scale, w, h = float(record["depth_png_scale"]), int(record["width"]), int(record["height"])
    except (ValueError, KeyError, TypeError, IndexError) as err:  # (json.JSONDecodeError is a ValueError)
        raise UserError(
            f"{path} is not a cameras.json with frames[i].extrinsic (3x4), frames[i].intrinsic (3x3), "
            f"depth_png_scale, width and height: {type(err).__name__}: {err}"
        ) from None
    E = E[:, :3] if E.ndim == 3 and E.shape[1:] == (4, 4) else E
    if (
        not frames
        or E.shape != (len(frames), 3, 4)
        or K.shape != (len(frames), 3, 3)
        or not np.isfinite(E).all()
        or not np.isfinite(K).all()
        or not (math.isfinite(scale) and scale > 0)
    ):
        raise UserError(
            f"{path}: want frames[i].extrinsic 3x4 and intrinsic 3x3 (finite, at least one frame) and "
            f"depth_png_scale > 0; got extrinsics {E.shape}, intrinsics {K.shape}, depth_png_scale {scale}"
        )
    values, images = [], []
    for i, frame in enumerate(frames):
        depth_file = frame.get("depth") if isinstance(frame, dict) else None
        if depth_file is not None and not isinstance(depth_file, str):
            raise UserError(f"{path}: frames[{i}].depth must be a file name, got {depth_file!r}")
        png = os.path.join(folder, depth_file if depth_file is not None else os.path.join("depth", f"{i:05d}.png"))
        image = frame.get("image") if isinstance(frame, dict) else None
        images.append(image if isinstance(image, str) else None)
        if not os.path.isfile(png):
            raise UserError(f"{flag} has no depth map {png} (cameras.json lists {len(frames)} frames)")
        values.append(read_png16(png))
        if values[-1].shape != (h, w):
            raise UserError(f"{png} is {values[-1].shape[1]}x{values[-1].shape[0]}, cameras.json says {w}x{h}")
    values = np.stack(values)
    if not (values > 0).any():
        raise UserError(f"{flag}: every depth value is 0 (no depth)")
    return dict(extrinsic=E, K=K, values=values, scale=scale, images=images)


def fit_ground_truth(gt: dict, H: int, W: int) -> dict:
    """The ground truth at the frames' (H, W) (nearest neighbour, intrinsics scaled), with depth, valid and points."""
    values, K = gt["values"], gt["K"].copy()
    h, w = values.shape[1:]
    if (h, w) != (H, W):
        values = F.interpolate(torch.from_numpy(values).double()[:, None], size=(H, W), mode="nearest-exact")[
            :, 0
        ].numpy()
        K[:, 0] *= W / w
        K[:, 1] *= H / h
        odd = abs(w / h - W / H) > 0.05 * W / H
        print(
            f"ground truth {w}x{h} resized to {W}x{H} (nearest neighbour), its intrinsics scaled"
            + ("; its aspect ratio differs from the frames' (cropped frames, or another camera?)" if odd else "")
        )
    depth = (values * gt["scale"]).astype(np.float32)
    return dict(
        extrinsic=gt["extrinsic"], K=K, depth=depth, valid=values > 0, points=unproject(depth, gt["extrinsic"], K)
    )


# -- running and measuring -------------------------------------------------------------------------


def resident_bytes() -> int | None:
    """The process's resident memory from /proc/self/statm (Linux), or None."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


def run_variant(model, images: torch.Tensor, name: str, args, device: torch.device) -> dict:
    """One run's predictions on the host: dense always as model(images), a preset as --run says."""
    amp = (
        torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else torch.autocast("cpu", enabled=False)
    )
    with torch.no_grad(), amp:
        if name == "dense" or args.run == "forward":
            return {k: v.cpu() for k, v in model(images[None].to(device)).items() if k in ("pose_enc", "depth")}
        if args.run == "infer":
            return infer_vggt(model, images[None], frames_per_chunk=args.frames_per_chunk, output_device="cpu")
        return stream_vggt(model, images[None].to(device), preset=name, chunk_size=args.chunk_size, output_device="cpu")


def measure(run, device: torch.device) -> tuple[dict, float, int | None]:
    """run()'s result, its wall-clock seconds and its peak memory: on CUDA the peak allocated; elsewhere the peak
    resident memory above the level before the run, sampled every 2 ms by a thread (None without /proc/self/statm)."""
    if device.type != "cuda":  # hand the memory earlier runs freed back to the system, so this run's peak shows in RSS
        gc.collect()
        try:
            ctypes.CDLL("libc.so.6").malloc_trim(0)  # glibc; elsewhere the figure may read low after a larger run
        except (OSError, AttributeError):
            pass
    cuda, base, done = device.type == "cuda", resident_bytes(), threading.Event()
    peak = [base]

    def sample():
        while not done.wait(0.002):
            peak[0] = max(peak[0], resident_bytes() or 0)

    sampler = threading.Thread(target=sample, daemon=True)
    if cuda:
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    elif base is not None:
        sampler.start()
    start = time.perf_counter()
    try:
        out = run()
        if cuda:
            torch.cuda.synchronize(device)
        seconds = time.perf_counter() - start
    finally:
        done.set()
    if cuda or base is None:
        return out, seconds, torch.cuda.max_memory_allocated(device) if cuda else None
    sampler.join()
    return out, seconds, max(peak[0], resident_bytes() or 0) - base


def predictions(out: dict, H: int, W: int) -> dict:
    extrinsic, K = (x.numpy() for x in cameras(out["pose_enc"][0].double(), H, W))
    depth = out["depth"][0, ..., 0].float().numpy()  # float32 maps (the metrics sample them in float64)
    return dict(
        extrinsic=extrinsic,
        K=K,
        depth=depth,
        valid=np.isfinite(depth) & (depth > 0),
        points=unproject(depth, extrinsic, K),
    )


def compare(pred: dict, ref: dict, convention: str = "i_to_j") -> dict:
    """metrics.py's dicts of a prediction against the reference (a group that cannot be computed: its error); the pairs
    in `convention` (metrics.pair_metrics)."""

    def pairs():
        if len(pred["depth"]) < 2:
            return None
        return pair_metrics(pred["extrinsic"], ref["extrinsic"], convention=convention)

    groups = dict(
        pose=lambda: pose_metrics(pred["extrinsic"], ref["extrinsic"]),
        pairs=pairs,
        depth=lambda: depth_metrics(pred["depth"], ref["depth"], valid=ref["valid"]),
        points=lambda: point_metrics(pred["points"], ref["points"], valid=pred["valid"] & ref["valid"]),
    )
    out = {}
    for group, compute in groups.items():
        try:
            out[group] = compute()
        except ValueError as err:  # e.g. no valid pixel in both
            print(f"  {group} metrics: {err}")
            out[group] = dict(error=str(err))
    return out


# -- reporting -------------------------------------------------------------------------------------


def compact(v) -> str:
    return "-" if v is None else "0" if v == 0 else "1" if v == 1 else f"{v:.3g}"


def size(n: int | None) -> str:
    return (
        "-"
        if n is None
        else next(
            f"{n / 2**e:.3g} {u}" for e, u in ((30, "GiB"), (20, "MiB"), (10, "KiB"), (0, "B")) if n >= 2**e or e == 0
        )
    )


def table(rows: dict, memory_kind: str) -> str:
    lines = [["variant", "time s", memory_kind, *(c[0] for c in COLUMNS)]]
    for name, r in rows.items():
        lines.append(
            [
                name,
                compact(r["time_s"]),
                size(r["memory_bytes"]),
                *(compact((r[group] or {}).get(key)) for _, group, key in COLUMNS),
            ]
        )
    widths = [max(len(line[i]) for line in lines) for i in range(len(lines[0]))]
    return "\n".join(
        "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(line, widths))) for line in lines
    )


def plain(x):
    """JSON-ready: NaN and infinities as null."""
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


def write_svg(path: str, series: dict) -> None:
    """Two panels, per-frame APE and depth Abs Rel against the frame index: a polyline per variant, a legend."""
    colours = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")
    Wd, Ph, L, R, T, gap = 770, 220, 70, 150, 30, 60
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{Wd}" height="{T + 2 * Ph + gap + 40}" '
        'font-family="sans-serif" font-size="11"><rect width="100%" height="100%" fill="white"/>'
    ]
    for p, title in enumerate(
        ("APE per frame (camera position error after Sim(3) alignment)", "depth Abs Rel per frame")
    ):
        top = T + p * (Ph + gap)
        finite = [v for s in series.values() for v in s[p] if v is not None and math.isfinite(v)]
        ymax, n = max(finite, default=0.0) or 1.0, max(len(s[p]) for s in series.values())
        # a frame index and a value to page coordinates in this panel (its n, top and ymax bound now)
        x = lambda i, n=n: L + (Wd - L - R) * i / max(1, n - 1)  # noqa: E731
        y = lambda v, top=top, ymax=ymax: top + Ph * (1 - v / ymax)  # noqa: E731
        out.append(
            f'<text x="{L}" y="{top - 10}" font-size="13">{title}</text>'
            f'<rect x="{L}" y="{top}" width="{Wd - L - R}" height="{Ph}" fill="none" stroke="#888"/>'
        )
        for v in (0, ymax / 2, ymax):
            out.append(f'<text x="{L - 5}" y="{y(v) + 4:.1f}" text-anchor="end">{compact(v)}</text>')
        for i in sorted({0, (n - 1) // 2, n - 1}):
            out.append(f'<text x="{x(i):.1f}" y="{top + Ph + 15}" text-anchor="middle">{i}</text>')
        out.append(f'<text x="{(L + Wd - R) / 2}" y="{top + Ph + 30}" text-anchor="middle">frame</text>')
        for k, values in enumerate(s[p] for s in series.values()):
            colour, segment = colours[k % len(colours)], []
            for i, v in enumerate([*values, None]):  # a frame without a value breaks the line
                if v is not None and math.isfinite(v):
                    segment.append(f"{x(i):.1f},{y(v):.1f}")
                    out.append(f'<circle cx="{x(i):.1f}" cy="{y(v):.1f}" r="2" fill="{colour}"/>')
                elif segment:
                    out.append(
                        f'<polyline points="{" ".join(segment)}" fill="none" stroke="{colour}" stroke-width="1.5"/>'
                    )
                    segment = []
    for k, name in enumerate(series):
        yk = T + 10 + 18 * k
        out.append(
            f'<line x1="{Wd - R + 15}" y1="{yk}" x2="{Wd - R + 40}" y2="{yk}" stroke="{colours[k % len(colours)]}" '
            f'stroke-width="2"/><text x="{Wd - R + 46}" y="{yk + 4}">{html.escape(name)}</text>'
        )
    with open(path, "w") as f:
        f.write("\n".join(out + ["</svg>\n"]))


# -- the command -----------------------------------------------------------------------------------


def build_model(args, names: list[str]):
    """The dense model, on the host (each run gets its own copy on the device): reconstruct.py's."""
    layers = 24 if any(PRESETS[p]["layers"] for p in names if p != "dense") else 2
    return dense_model(args.vggt_checkpoint, args.width, layers, purpose="evaluation").eval()


def parse_args(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", help="folder of frames, read in natural order (f2 before f10)")
    src.add_argument("--video", help="a video file (needs PyAV or OpenCV: pip install av)")
    ap.add_argument("--every", type=int, default=1, help="with --video: keep every N-th frame (default 1)")
    ap.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default: {DEFAULT_OUT})")
    ap.add_argument(
        "--presets",
        default="dense,paper",
        help=f"comma-separated variants, each of {', '.join(VARIANTS)} (default dense,paper); without "
        "--ground-truth, dense (the reference) runs first even when left out",
    )
    ap.add_argument(
        "--run",
        choices=("forward", "infer", "stream"),
        default="forward",
        help="how the presets run: forward: model(images) (default); infer: infer_vggt; stream: stream_vggt. "
        "Dense always runs as model(images): infer_vggt equals it, stream_vggt needs a preset",
    )
    ap.add_argument("--frames-per-chunk", type=int, default=32, help="--run infer: frames per chunk (default 32)")
    ap.add_argument(
        "--chunk-size", type=int, default=None, help="--run stream: frames per chunk (default: the preset's, 10)"
    )
    ap.add_argument(
        "--ground-truth",
        help="compare with this folder (reconstruct.py's format: cameras.json, depth/NNNNN.png), "
        "resized to the frames' size with nearest neighbour (intrinsics scaled)",
    )
    ap.add_argument(
        "--pair-convention",
        choices=PAIR_CONVENTIONS,
        default="i_to_j",
        help="RRA/RTA/AUC pairs: i_to_j (default) compares each pair's E_j E_i^-1, vggt its E_i E_j^-1 as "
        "VGGT's released evaluation does (same RRA; RTA and AUC can differ: examples/metrics.py)",
    )
    ap.add_argument(
        "--vggt-checkpoint", help="upstream VGGT's state dict (VGGT-1B's model.pt); default: the reference model"
    )
    ap.add_argument("--flashvggt-checkpoint", help="an official FlashVGGT checkpoint loaded into the preset variants")
    add_sizing_arguments(ap)
    ap.add_argument("--device", default=None, help="cuda or cpu (default: cuda when available)")
    return ap.parse_args(argv)


def check_options(args) -> list[str]:
    """The variants asked for, in order; a UserError for a value no run can take."""
    names = list(dict.fromkeys(p.strip() for p in args.presets.split(",") if p.strip()))
    if not names or (bad := [p for p in names if p not in VARIANTS]):
        unknown = f"unknown {', '.join(map(repr, bad))}" if names else "no variant"
        raise UserError(
            f"--presets {args.presets!r}: {unknown}; choose a comma-separated list of {', '.join(VARIANTS)}"
        )
    if args.width < PATCH or args.width % PATCH:
        raise UserError(f"--width must be a positive multiple of {PATCH}, got {args.width}")
    if args.frames_per_chunk < 1 or args.every < 1 or (args.chunk_size is not None and args.chunk_size < 1):
        raise UserError("--frames-per-chunk, --every and --chunk-size must be >= 1")
    if args.images is not None and not os.path.isdir(args.images):
        raise UserError(f"--images {args.images!r} is not a folder")
    return names


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        device = pick_device(args.device)
        names = check_options(args)
        check_before_work(
            argparse.Namespace(**vars(args), memory_budget=None)
        )  # reconstruct.py's checks (frames, checkpoints)
        gt = read_ground_truth(args.ground_truth) if args.ground_truth is not None else None
        frames, frame_names = _images.read_frames(args.images, args.video, args.every, on_frame=reading_progress())
        if gt is not None and len(gt["values"]) != len(frames):
            raise UserError(
                f"--ground-truth {args.ground_truth!r} has {len(gt['values'])} frames, {len(frames)} were read"
            )
    except (ValueError, OSError) as err:  # (UserError; the readers: a file that is not an image, no frames)
        print(f"error: {err}", file=sys.stderr)
        return 2
    images = preprocess(frames, args.width, args.mode)  # (S, 3, H, W) on the host
    S, _, H, W = images.shape
    note = size_note(frames, args.width, args.mode)
    frames = None
    reference = "dense" if gt is None else os.path.abspath(args.ground_truth)
    print(f"{S} frames at {W}x{H} from {args.images or args.video}; {device}; reference: {reference}")
    if note:
        print(note)
    if gt is not None:
        differ = [i for i, name in enumerate(gt["images"]) if name is not None and name != frame_names[i]]
        if differ:
            i = differ[0]
            print(
                f"note: {len(differ)} ground-truth frame(s) name another image than the frame compared with them "
                f"(frame {i}: {frame_names[i]}, the ground truth's {gt['images'][i]}); frames pair up by their order"
            )
    ref = fit_ground_truth(gt, H, W) if gt is not None else None
    dense = build_model(args, names)
    flash = dense
    if args.flashvggt_checkpoint and any(p != "dense" for p in names):
        flash = copy.deepcopy(dense)
        print(
            f"loaded {args.flashvggt_checkpoint} into the preset variants; kept VGGT's weights in: "
            f"{load_checkpoint(flash, args.flashvggt_checkpoint)}"
        )
    runs = (["dense"] if "dense" in names or gt is None else []) + [p for p in names if p != "dense"]
    memory_kind = "peak alloc" if device.type == "cuda" else "peak RSS+"
    how = dict(forward="model(images)", infer="infer_vggt", stream="stream_vggt")[args.run]
    rows, reference_run, series = {}, None, {}
    progress = Progress(len(runs), "variant")
    for i, name in enumerate(runs, 1):
        model = copy.deepcopy(dense if name == "dense" else flash)
        if name != "dense" and args.run != "stream":
            patch_vggt(model, preset=name)
        model = model.to(device).eval()
        label = name if name in names else f"{name} (reference)"
        print(
            f"[{i}/{len(runs)}] {label}: running {'model(images)' if name == 'dense' else how} ...", end=" ", flush=True
        )
        run_variant(model, images[:1], name, args, device)  # untimed: start-up costs
        out, took, memory = measure(functools.partial(run_variant, model, images, name, args, device), device)
        model = None  # (its memory back before the next variant's copy)
        if device.type == "cuda":
            torch.cuda.empty_cache()
        print(f"done in {took:.2f} s ({memory_kind} {size(memory)})", flush=True)
        pred = predictions(out, H, W)
        if name == "dense" and ref is None:
            ref = pred  # the reference: its own row is its outputs against themselves
        metrics_row = compare(pred, ref, args.pair_convention)
        row = dict(time_s=took, memory_bytes=memory, memory_kind=memory_kind, **metrics_row)
        if name in names:
            rows[name] = row
            series[name] = (
                (row["pose"] or {}).get("ape_per_frame", []),
                (row["depth"] or {}).get("abs_rel_per_frame", []),
            )
        else:
            reference_run = dict(time_s=took, memory_bytes=memory, memory_kind=memory_kind)
        progress.step(i)  # (after its metrics: on a CPU they can take longer than the run)
    progress.close()
    print()
    print(table(rows, memory_kind))
    if reference_run is not None:
        print(
            f"(reference dense: {compact(reference_run['time_s'])} s, "
            f"{memory_kind} {size(reference_run['memory_bytes'])})"
        )
    os.makedirs(args.out, exist_ok=True)
    record = dict(
        reference=reference,
        variants=rows,
        reference_run=reference_run,
        produced_by=dict(
            source=os.path.abspath(args.images or args.video),
            every=args.every,
            frames=S,
            width=W,
            height=H,
            mode=args.mode,
            run=args.run,
            presets=names,
            pair_convention=args.pair_convention,
            frames_per_chunk=args.frames_per_chunk if args.run == "infer" else None,
            chunk_size=args.chunk_size if args.run == "stream" else None,
            ground_truth=args.ground_truth and os.path.abspath(args.ground_truth),
            vggt_checkpoint=args.vggt_checkpoint,
            flashvggt_checkpoint=args.flashvggt_checkpoint,
            device=str(device),
            torch=torch.__version__,
        ),
    )
    with open(os.path.join(args.out, "metrics.json"), "w") as f:
        json.dump(plain(record), f, indent=1, allow_nan=False)
    write_svg(os.path.join(args.out, "errors.svg"), series)
    print(f"wrote {os.path.join(args.out, 'metrics.json')} and {os.path.join(args.out, 'errors.svg')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
