r"""Export a patched VGGT as one ONNX file for any frame count, check it with onnxruntime, time it.

    python examples/export.py --preset release --frames 2..64 --keyframe-every 16 --out model.onnx
    python examples/export.py --vggt-checkpoint model.pt --width 518 --height 392 --out vggt.onnx

torch.export traces the patched model once (`export_vggt`) with the frame count S as a dynamic dimension;
torch.onnx.export(..., dynamo=True) writes that program as one ONNX file, which onnxruntime (CPU) then runs
on random frames at several frame counts: by default the smallest and largest count and both sides of the
first keyframe boundary. It prints, for each count, the number of keyframes and the largest difference from
PyTorch relative to each output's largest value; the file's size, opset and the ONNX ops the attention
became; and onnxruntime's time against PyTorch eager on this machine at the largest count: --repeats runs of
each, interleaved after a warm-up, with their medians, ranges and the ratio of each pair (one process on a
machine that may be shared: the range says how far to trust it). Exits 1 if a difference is above
--tolerance.

Without --vggt-checkpoint it exports the small reference VGGT from tests/ with random weights (the outputs
mean nothing; the export is the same code path). With it, upstream VGGT (`import vggt`) with VGGT-1B's
model.pt, and --flashvggt-checkpoint loads an official FlashVGGT checkpoint into it. Needs onnx,
onnxruntime and onnxscript (pip install onnx onnxruntime onnxscript).

The presets' keyframe_every is 200 (the release: none below 400 frames): within --frames 2..64 there is no
keyframe, and the file has no keyframe slots. --keyframe-every N puts keyframes inside the range.
"""

from __future__ import annotations

import argparse
import collections
import os
import statistics
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests"), os.path.dirname(os.path.abspath(__file__))]

from quickstart import timed  # noqa: E402
from reconstruct import check_checkpoint, check_vggt_1b  # noqa: E402

from flash_descriptor_attn import num_keyframes  # noqa: E402
from patch_vggt import OUTPUTS, PRESETS, export_vggt, get_aggregator, load_checkpoint, patch_vggt  # noqa: E402

COUNTED_OPS = ("Attention", "MatMul", "Softmax", "TopK")  # (attention: MatMul, Softmax, MatMul; k-means' sort: TopK)


def frame_range(text: str) -> tuple[int, int]:
    """'2..64' -> (2, 64)."""
    low, sep, high = text.partition("..")
    try:
        low, high = int(low), int(high)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--frames must be MIN..MAX (say 2..64), got {text!r}") from None
    if not sep or low < 2 or high < low:
        raise argparse.ArgumentTypeError(f"--frames must be MIN..MAX with 2 <= MIN <= MAX, got {text!r}")
    return low, high


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=sorted(PRESETS), default="release", help="patch_vggt preset (default release)")
    ap.add_argument("--frames", type=frame_range, default=(2, 64), help="the frame counts the file serves, MIN..MAX")
    ap.add_argument("--keyframe-every", type=int, help="one keyframe per this many frames (default: the preset's)")
    ap.add_argument("--out", default="model.onnx", help="the ONNX file to write (default model.onnx)")
    ap.add_argument("--width", type=int, default=112, help="frame width in pixels, a multiple of 14 (default 112)")
    ap.add_argument("--height", type=int, default=84, help="frame height in pixels, a multiple of 14 (default 84)")
    ap.add_argument("--layers", type=int, default=4, help="layers of the reference VGGT (default 4)")
    ap.add_argument("--check", type=int, nargs="*", help="frame counts to run in onnxruntime (default: see above)")
    ap.add_argument("--tolerance", type=float, default=1e-4, help="largest relative difference allowed (1e-4)")
    ap.add_argument(
        "--kmeans-dtype",
        choices=("float64", "float32"),
        default="float64",
        help="the keyframe k-means' arithmetic: float64 as in PyTorch (default), float32 for TensorRT (no float64)",
    )
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of each, interleaved (default 3)")
    ap.add_argument("--vggt-checkpoint", help="upstream VGGT-1B's model.pt (needs `import vggt`)")
    ap.add_argument("--flashvggt-checkpoint", help="an official FlashVGGT checkpoint to load into it")
    args = ap.parse_args(argv)
    for name, least in (("width", 14), ("height", 14), ("layers", 1), ("repeats", 1), ("keyframe_every", 1)):
        value = getattr(args, name)
        if value is not None and (value < least or (name in ("width", "height") and value % 14)):
            ap.error(
                f"--{name.replace('_', '-')} must be >= {least}{' and a multiple of 14' * (least == 14)}, got {value}"
            )
    low, high = args.frames
    if any(not low <= s <= high for s in args.check or ()):
        ap.error(f"--check frame counts must lie in --frames {low}..{high}, got {args.check}")
    if args.flashvggt_checkpoint and not args.vggt_checkpoint:
        ap.error("--flashvggt-checkpoint goes with --vggt-checkpoint (upstream VGGT)")
    return args


def build(args):
    """The patched model, as export_vggt takes it, saying which it is."""
    options = {} if args.keyframe_every is None else {"keyframe_every": args.keyframe_every}
    if args.vggt_checkpoint is None:
        from reference_vggt import tiny_vggt

        torch.manual_seed(0)
        model = tiny_vggt(depth=args.layers, img_size=args.width, embed_dim=64, init_values=1.0)
        print(
            f"the reference VGGT from tests/ ({args.layers} layers, C = 64) on RANDOM weights: the outputs mean nothing"
        )
        if PRESETS[args.preset]["layers"] is not None:  # the release's blocks 9..19 of 24: the same share of these
            first = round(9 * args.layers / 24)
            options["layers"] = range(first, max(round(20 * args.layers / 24), first + 1))
    else:
        check_vggt_1b(check_checkpoint(args.vggt_checkpoint, "--vggt-checkpoint"), args.vggt_checkpoint)
        from vggt.models.vggt import VGGT  # upstream VGGT, not a dependency

        model = VGGT()
        model.load_state_dict(torch.load(args.vggt_checkpoint, map_location="cpu", weights_only=True))
        print(f"upstream VGGT with {args.vggt_checkpoint}")
        if args.flashvggt_checkpoint:
            kept = load_checkpoint(model, args.flashvggt_checkpoint)
            print(f"loaded {args.flashvggt_checkpoint}; kept VGGT's weights in: {kept}")
    return patch_vggt(model.eval(), preset=args.preset, **options)


def check_counts(args, every: int, least: int) -> list[int]:
    """The frame counts to run: --check, or the range's ends and both sides of its first keyframe boundary."""
    if args.check:
        return sorted(set(args.check))
    low, high = args.frames
    counts = {low, (low + high) // 2, high}
    boundary = next((s for s in range(low, high + 1) if num_keyframes(s, every, least)), None)
    if boundary is not None:
        counts |= {max(low, boundary - 1), boundary}
    return sorted(counts)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        import onnx
        import onnxruntime
    except ImportError as err:
        print(f"error: export.py needs onnx, onnxruntime and onnxscript (pip install them): {err}", file=sys.stderr)
        return 2
    model = build(args)
    attn = next(b.attn for b in get_aggregator(model).global_blocks if b.attn.mode != "frame")
    every, least = attn.keyframe_every, attn.min_keyframes
    low, high = args.frames
    slots = num_keyframes(high, every, least) if attn.keyframes and attn.mode == "descriptor" else 0
    print(
        f"preset {args.preset}: r = {attn.ratio} ({attn.resize}), keyframe_every {every}, min_keyframes {least} "
        f"(keyframes from {max(2, least * every)} frames on): {slots} keyframe slots for {low}..{high} frames"
    )
    g = torch.Generator().manual_seed(0)
    example = torch.rand(1, low, 3, args.height, args.width, generator=g)

    start = time.perf_counter()
    kmeans = getattr(torch, args.kmeans_dtype)
    program = export_vggt(model, example, max_frames=high, min_frames=low, kmeans_dtype=kmeans)
    exported = time.perf_counter() - start
    (images,) = [n for n in program.graph.nodes if n.op == "placeholder" and n.name == "images"]
    frames = program.range_constraints[images.meta["val"].shape[1].node.expr]
    print(f"torch.export: {exported:.1f} s; the frame count ranges over [{frames.lower}, {frames.upper}], any batch")
    start = time.perf_counter()
    torch.onnx.export(program, (example,), args.out, dynamo=True, input_names=["images"], output_names=list(OUTPUTS))
    written = time.perf_counter() - start
    graph = onnx.load(args.out)
    onnx.checker.check_model(graph, full_check=True)
    dims = [d.dim_param or d.dim_value for d in graph.graph.input[0].type.tensor_type.shape.dim]
    opset = next(o.version for o in graph.opset_import if o.domain in ("", "ai.onnx"))
    ops = collections.Counter(n.op_type for n in graph.graph.node if n.op_type in COUNTED_OPS)
    doubles = sum(
        n.op_type == "Cast" and any(a.name == "to" and a.i == onnx.TensorProto.DOUBLE for a in n.attribute)
        for n in graph.graph.node
    )
    size = os.path.getsize(args.out) + sum(
        os.path.getsize(os.path.join(os.path.dirname(os.path.abspath(args.out)), t.external_data[0].value))
        for t in graph.graph.initializer
        if t.external_data
    )
    print(
        f"ONNX: {args.out}, {size / 2**20:.1f} MiB, opset {opset}, written in {written:.1f} s, checker passed; one "
        f"graph, input images {dims}; ops {', '.join(f'{op} {n}' for op, n in sorted(ops.items()))}; casts to float64 "
        f"{doubles}{' (the k-means: --kmeans-dtype float32 for TensorRT)' if doubles else ''}"
    )

    session = onnxruntime.InferenceSession(args.out, providers=["CPUExecutionProvider"])
    worst = 0.0
    for S in check_counts(args, every, least):
        images = torch.rand(1, S, 3, args.height, args.width, generator=g)
        with torch.no_grad():
            ref = model(images)
        got = session.run(None, {"images": images.numpy()})
        diffs = {k: float(abs(torch.from_numpy(o) - ref[k]).max() / ref[k].abs().max()) for k, o in zip(OUTPUTS, got)}
        worst = max(worst, *diffs.values())
        print(
            f"  S = {S:3d} (k = {num_keyframes(S, every, least) if slots else 0}): largest relative difference "
            f"{max(diffs.values()):.1e} ({max(diffs, key=diffs.get)})"
        )

    images = torch.rand(1, high, 3, args.height, args.width, generator=g)
    feed = {"images": images.numpy()}
    times = {"onnxruntime": [], "eager": []}
    with torch.no_grad():
        session.run(None, feed), model(images)  # a warm-up of each, not timed
        for _ in range(args.repeats):  # interleaved: both see the same load
            times["onnxruntime"] += timed(lambda: session.run(None, feed), 1)
            times["eager"] += timed(lambda: model(images), 1)
    ratios = [eager / ort for ort, eager in zip(times["onnxruntime"], times["eager"])]

    def spread(values: list[float], unit: str = " s") -> str:
        return f"{statistics.median(values):.3f}{unit} (range {min(values):.3f} to {max(values):.3f})"

    print(
        f"time at S = {high} ({args.repeats} interleaved runs, {torch.get_num_threads()} threads): onnxruntime "
        f"{spread(times['onnxruntime'])}, PyTorch eager {spread(times['eager'])}; eager's time over onnxruntime's, "
        f"run by run: {spread(ratios, '')}"
    )
    if worst > args.tolerance:
        print(f"error: a difference {worst:.1e} is above --tolerance {args.tolerance:g}", file=sys.stderr)
        return 1
    print(f"largest difference {worst:.1e} <= {args.tolerance:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
