r"""Reconstruct a scene from your own images: a folder of frames (or a video) in, a coloured point
cloud, the cameras and depth maps out.

    python3 examples/reconstruct.py --images frames/ --out scene/ \
        --vggt-checkpoint model.pt --flashvggt-checkpoint flashvggt.pt --preset release

Without --vggt-checkpoint it runs the small reference VGGT from tests/ on random weights (the
outputs are then meaningless; it is how the script is tested, in seconds) and says so. With it,
upstream VGGT must be importable (`pip install git+https://github.com/facebookresearch/vggt`,
with huggingface_hub, einops, pillow and torchvision); model.pt is VGGT-1B's state dict:
`huggingface_hub.hf_hub_download("facebook/VGGT-1B", "model.pt")`; flashvggt.pt /
flashvggt_stream.pt are the official FlashVGGT checkpoints (ZipW/FlashVGGT on the hub).

Frames are read in natural order (f2.png before f10.png; with Pillow when it is installed, any
format it reads; else PNG, PPM/PGM and .npy with numpy alone); a video's frames with PyAV or
OpenCV, whichever is installed (or extract them first: `ffmpeg -i video.mp4 -vf fps=2
frames/%05d.png`). Each frame is sized as upstream VGGT's load_and_preprocess_images sizes it, with
--width for its 518:
  --mode crop (default): --width wide, the height scaled with it and rounded to a multiple of 14,
    centre-cropped to --width if it comes out taller;
  --mode pad: the longer side --width, the other scaled with it and rounded to a multiple of 14,
    padded with white to a --width square, centred.
Frames that come out of different sizes are padded with white, centred, to the largest height and
width (and the script says so). Pixels are resampled with torch's antialiased bicubic (upstream:
Pillow's bicubic), so sizes, crops and padding are upstream's and pixel values nearly so. Options,
inputs and checkpoints are checked before any frame is decoded or a model is built: a mistake is
one `error:` line, exit 2.

--run infer (default): infer_vggt, one full-context forward in bounded memory, frames_per_chunk
at a time; forward: model(images); stream: stream_vggt, chunk-recursive (for the stream
checkpoint, --preset release-stream). On CUDA the forward runs under bfloat16 autocast.

Written to --out (default: outside the repository, in the system's temp dir): points.ply (binary,
x y z + colour, the points whose depth confidence is at or above --conf-percentile), cameras.json
(per frame: the camera-from-world extrinsic [R | t] (OpenCV axes), the intrinsics, the raw
pose_enc, the image and its depth map; and what produced it: the options, checkpoints and source),
depth/<frame>.png, each named after its source frame (f10.png -> depth/f10.png; 16-bit, depth =
value * depth_png_scale from cameras.json). Long work says the time so far and an estimate of the
time left: per chunk, and while reading a folder of 50 frames or more.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

import numpy as np
import torch
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests"), os.path.join(ROOT, "examples")]

from _images import VIDEO_HELP, image_names, image_size, read_frames, video_reader, write_png  # noqa: E402  (examples/_images.py)
from _progress import Progress  # noqa: E402  (examples/_progress.py)

from flash_descriptor_attn import DescriptorAttention, DescriptorCache, FrameLayout  # noqa: E402
from patch_vggt import PRESETS, STREAM_CHUNK_SIZE, infer_vggt, load_checkpoint, patch_vggt, stream_vggt  # noqa: E402

PATCH = 14
DEFAULT_OUT = os.path.join(tempfile.gettempdir(), "flash_descriptor_attn", "reconstruction")


# -- frames in -----------------------------------------------------------------------------------


class UserError(ValueError):
    """A mistake in the options or inputs: one `error:` line, exit 2."""


MODES = ("crop", "pad")


def add_sizing_arguments(ap) -> None:
    """--width and --mode, as reconstruct.py and evaluate.py take them."""
    ap.add_argument(
        "--width",
        type=int,
        default=518,
        help="frame width in pixels (--mode pad: the longer side), a multiple of 14 (default 518, "
        "as upstream: minutes on a CPU; 112 finishes in seconds)",
    )
    ap.add_argument(
        "--mode",
        choices=MODES,
        default="crop",
        help="crop (default): --width wide, centre-cropped to --width if taller; pad: the longer side "
        "--width, padded with white to a square (upstream's two modes)",
    )


def resized_size(h0: int, w0: int, width: int, mode: str = "crop") -> tuple[int, int]:
    """(height, width) a h0 x w0 frame is resized to, before the crop or the padding (upstream's sizing, --width for its
    518): crop: `width` wide, the height scaled and rounded to a multiple of 14; pad: the longer side `width`, the other
    scaled and rounded to a multiple of 14. Never below 14."""
    if mode == "pad" and h0 > w0:
        return width, max(PATCH, round(w0 * (width / h0) / PATCH) * PATCH)
    return max(PATCH, round(h0 * (width / w0) / PATCH) * PATCH), width


def frame_size(h0: int, w0: int, width: int, mode: str = "crop") -> tuple[int, int]:
    """(height, width) of one frame after its crop (crop: at most `width` high) or its padding (pad: `width` square)."""
    H, W = resized_size(h0, w0, width, mode)
    if mode == "pad":
        return width, width
    return min(H, width), W


def batch_size_of(sizes, width: int, mode: str = "crop") -> tuple[int, int]:
    """(height, width) of the frames together: the largest of each frame's (the smaller ones are padded to it)."""
    shapes = [frame_size(h, w, width, mode) for h, w in sizes]
    return max(h for h, _ in shapes), max(w for _, w in shapes)


def source_sizes(args) -> list[tuple[int, int]] | None:
    """(height, width) of every frame, read from the files' headers (None for a video whose reader gives no size)."""
    if args.images is not None:
        return [image_size(os.path.join(args.images, name)) for name in image_names(args.images)]
    if video_reader() is None:
        raise UserError(VIDEO_HELP)
    if not os.path.isfile(args.video):
        raise UserError(f"--video {args.video!r} is not a file")
    if video_reader() == "av":
        import av

        with av.open(args.video) as container:
            stream = container.streams.video[0]
            return [(stream.codec_context.height, stream.codec_context.width)]
    return None


def check_checkpoint(path: str, flag: str) -> dict:
    """The checkpoint's keys and shapes (torch.load(weights_only=True), memory-mapped where torch can): a UserError
    if it cannot be read."""
    if not os.path.isfile(path):
        raise UserError(f"{flag} {path!r} is not a file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as err:  # noqa: BLE001  (not a torch checkpoint, or not plain data)
        raise UserError(
            f"{flag} {path!r} cannot be read as a checkpoint: "
            f"{str(err).splitlines()[0] if str(err) else type(err).__name__}"
        ) from None
    state = state.get("model", state) if isinstance(state, dict) else state
    if not isinstance(state, dict):
        raise UserError(f"{flag} {path!r} holds a {type(state).__name__}, not a state dict")
    return {k: tuple(v.shape) for k, v in state.items() if isinstance(v, torch.Tensor)}


def check_vggt_1b(shapes: dict, path: str) -> None:
    """A --vggt-checkpoint must be VGGT-1B's (what upstream's VGGT() builds): width 1024, 24 global blocks."""
    token = shapes.get("aggregator.camera_token")
    blocks = len({k.split(".")[2] for k in shapes if k.startswith("aggregator.global_blocks.")})
    if token != (1, 2, 1, 1024) or blocks != 24:
        raise UserError(
            f"--vggt-checkpoint {path!r} is not VGGT-1B's model.pt (aggregator.camera_token {token}, expected "
            f"(1, 2, 1, 1024); {blocks} global blocks, expected 24): get it with "
            "huggingface_hub.hf_hub_download('facebook/VGGT-1B', 'model.pt')"
        )


def check_before_work(args) -> None:
    """Everything that can be checked before a frame is decoded or a model built."""
    if args.images is not None:
        image_names(args.images)
    if args.images is None or (args.run == "stream" and args.memory_budget is not None):
        sizes = source_sizes(args)  # (a video: its reader is there and the file exists)
    else:
        sizes = None
    if args.vggt_checkpoint is None and args.flashvggt_checkpoint:
        raise UserError("--flashvggt-checkpoint goes with --vggt-checkpoint (upstream VGGT)")
    if args.vggt_checkpoint is not None:
        check_vggt_1b(check_checkpoint(args.vggt_checkpoint, "--vggt-checkpoint"), args.vggt_checkpoint)
        try:
            import vggt  # noqa: F401
        except ImportError:
            raise UserError(
                "--vggt-checkpoint needs upstream VGGT: pip install git+https://github.com/facebookresearch/vggt "
                "(and huggingface_hub einops pillow torchvision)"
            ) from None
    if args.flashvggt_checkpoint:
        shapes = check_checkpoint(args.flashvggt_checkpoint, "--flashvggt-checkpoint")
        if shapes.get("aggregator.camera_token", (1024,))[-1] != 1024:
            raise UserError(
                f"--flashvggt-checkpoint {args.flashvggt_checkpoint!r} is not for VGGT-1B "
                f"(aggregator.camera_token {shapes.get('aggregator.camera_token')})"
            )
    if args.run == "stream" and args.memory_budget is not None and sizes is not None:
        H, W = batch_size_of(sizes, args.width, getattr(args, "mode", "crop"))
        layout = FrameLayout(1, H // PATCH, W // PATCH, 5)
        chunk = args.chunk_size or PRESETS[args.preset].get("chunk_size") or STREAM_CHUNK_SIZE
        options = {
            k: v for k, v in PRESETS[args.preset].items() if k in DescriptorAttention.OPTIONS and k != "chunk_size"
        }
        attn = DescriptorAttention(64, num_heads=1, **options)
        floor = DescriptorCache.smallest_budget(attn, layout, chunk, options.get("retain_every", attn.retain_every))
        if args.memory_budget < floor:
            raise UserError(
                f"--memory-budget {args.memory_budget} is below one chunk's memory at {W}x{H} "
                f"({floor} tokens: frame 0's anchor and the units a chunk of "
                f"{chunk} frames retains); pass --memory-budget {floor} or more"
            )


def _pad(x: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """(3, h, w) padded with white (1.0) to (3, H, W), centred (the odd pixel at the bottom / right)."""
    top, left = (H - x.shape[1]) // 2, (W - x.shape[2]) // 2
    return F.pad(x, (left, W - x.shape[2] - left, top, H - x.shape[1] - top), value=1.0)


def preprocess(frames: list[np.ndarray], width: int, mode: str = "crop") -> torch.Tensor:
    """(S, 3, H, W) in [0, 1], sized as upstream VGGT's load_and_preprocess_images sizes frames (`width` for its 518):
    each frame resized to resized_size, then crop: centre-cropped to at most `width` high; pad: padded with white to a
    `width` square, centred. Frames of different sizes then are padded with white, centred, to the largest."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    out = []
    for img in frames:
        H, W = resized_size(img.shape[0], img.shape[1], width, mode)
        x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float() / 255.0
        x = F.interpolate(x, size=(H, W), mode="bicubic", align_corners=False, antialias=True).clamp(0, 1)[0]
        if mode == "crop" and H > width:  # portrait: keep the centre
            top = (H - width) // 2
            x = x[:, top : top + width]
        elif mode == "pad":
            x = _pad(x, width, width)
        out.append(x)
    H = max(x.shape[1] for x in out)
    W = max(x.shape[2] for x in out)
    return torch.stack([_pad(x, H, W) if x.shape[1:] != (H, W) else x for x in out])


def size_note(frames: list[np.ndarray], width: int, mode: str) -> str | None:
    """A line saying that frames of different sizes were padded, or None when they all come out alike."""
    sizes = sorted({img.shape[:2] for img in frames})
    shapes = {frame_size(h, w, width, mode) for h, w in sizes}
    if len(shapes) < 2:
        return None
    H, W = batch_size_of(sizes, width, mode)
    listed = ", ".join(f"{w}x{h}" for h, w in sizes[:4]) + (", ..." if len(sizes) > 4 else "")
    return (
        f"frames of {len(sizes)} sizes ({listed}): each sized by --mode {mode}, then padded with white, centred, "
        f"to {W}x{H} (as upstream VGGT does); --mode pad gives every frame the same square"
    )


def depth_names(names: list[str]) -> list[str]:
    """Each frame's depth map file: its source name with .png (f10.jpg -> f10.png); the whole name + .png where two
    frames share a stem (a.png and a.npy)."""
    stems = [os.path.splitext(n)[0] for n in names]
    unique = len(set(stems)) == len(stems)
    return [f"{stem}.png" if unique else f"{name}.png" for stem, name in zip(stems, names)]


# -- cameras and points out ------------------------------------------------------------------------


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternions (x, y, z, w), real part last -> (..., 3, 3) rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z, w = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def cameras(pose_enc: torch.Tensor, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """VGGT's pose encoding (S, 9) = translation (3), rotation quaternion (4, real last), field of
    view (height, width) -> camera-from-world extrinsics (S, 3, 4) and intrinsics (S, 3, 3)."""
    t, q, fov_h, fov_w = pose_enc[:, :3], pose_enc[:, 3:7], pose_enc[:, 7], pose_enc[:, 8]
    extrinsic = torch.cat([quaternion_to_matrix(q), t[:, :, None]], dim=2)
    K = torch.zeros(pose_enc.shape[0], 3, 3, dtype=pose_enc.dtype)
    K[:, 0, 0] = (W / 2) / torch.tan(fov_w / 2).clamp_min(1e-6)
    K[:, 1, 1] = (H / 2) / torch.tan(fov_h / 2).clamp_min(1e-6)
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = W / 2, H / 2, 1.0
    return extrinsic, K


def unproject(depth: torch.Tensor, extrinsic: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """depth (S, H, W) -> world points (S, H, W, 3): x_world = R^T (d K^-1 [u, v, 1] - t)."""
    S, H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype), torch.arange(W, dtype=depth.dtype), indexing="ij")
    pixels = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(1, -1, 3)  # (1, H*W, 3)
    rays = pixels @ torch.linalg.inv(K).transpose(1, 2)  # (S, H*W, 3)
    cam = rays * depth.reshape(S, -1, 1)
    R, t = extrinsic[:, :, :3], extrinsic[:, :, 3]
    return ((cam - t[:, None]) @ R).reshape(S, H, W, 3)  # (R^T x) as row vectors: x @ R


def write_ply(path: str, points: np.ndarray, colours: np.ndarray) -> None:
    """Binary little-endian PLY: float x, y, z and uchar red, green, blue per vertex."""
    vertex = np.empty(
        len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")]
    )
    vertex["x"], vertex["y"], vertex["z"] = points[:, 0], points[:, 1], points[:, 2]
    vertex["r"], vertex["g"], vertex["b"] = colours[:, 0], colours[:, 1], colours[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())


# -- the model -------------------------------------------------------------------------------------


def dense_model(vggt_checkpoint: str | None, width: int, layers: int, purpose: str = "reconstruction"):
    """The dense model: upstream VGGT with `vggt_checkpoint`, else the reference VGGT from tests/ (seed 0, random
    weights, `layers` global blocks, frames `width` wide), saying which."""
    if vggt_checkpoint is None:
        from reference_vggt import tiny_vggt

        torch.manual_seed(0)
        model = tiny_vggt(depth=layers, img_size=width)
        print(
            "no --vggt-checkpoint: the small reference VGGT from tests/ on RANDOM weights (the outputs mean nothing; "
            f"pass --vggt-checkpoint model.pt for a real {purpose})"
        )
        return model
    from vggt.models.vggt import VGGT

    model = VGGT()
    model.load_state_dict(torch.load(vggt_checkpoint, map_location="cpu", weights_only=True))
    print(f"upstream VGGT with {vggt_checkpoint}")
    return model


def build_model(args, device: torch.device):
    model = dense_model(args.vggt_checkpoint, args.width, 24 if PRESETS[args.preset]["layers"] else 2)
    if args.vggt_checkpoint is not None and args.flashvggt_checkpoint:
        kept = load_checkpoint(model, args.flashvggt_checkpoint)
        print(f"loaded {args.flashvggt_checkpoint}; kept VGGT's weights in: {kept}")
    if args.run != "stream":  # stream_vggt takes the preset itself and leaves the model as it is
        patch_vggt(model, preset=args.preset)
    return model.to(device).eval()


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
        "--vggt-checkpoint", help="upstream VGGT's state dict (VGGT-1B's model.pt); default: the reference model"
    )
    ap.add_argument(
        "--flashvggt-checkpoint",
        help="an official FlashVGGT checkpoint loaded on top (flashvggt.pt, flashvggt_stream.pt)",
    )
    ap.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="paper",
        help="patch_vggt preset (default paper; release for flashvggt.pt, release-stream for flashvggt_stream.pt)",
    )
    ap.add_argument(
        "--run",
        choices=("infer", "forward", "stream"),
        default="infer",
        help="infer: infer_vggt, bounded memory (default); forward: model(images); stream: stream_vggt",
    )
    ap.add_argument("--frames-per-chunk", type=int, default=32, help="--run infer: frames per chunk (default 32)")
    ap.add_argument(
        "--intermediates",
        choices=("device", "cpu", "recompute"),
        default="recompute",
        help="--run infer: where the heads' layer outputs live (default recompute: nowhere)",
    )
    ap.add_argument(
        "--chunk-size", type=int, default=None, help="--run stream: frames per chunk (default: the preset's, 10)"
    )
    ap.add_argument(
        "--memory-budget",
        type=int,
        default=None,
        help="--run stream: at most this many memory tokens per layer (default: none, the memory keeps growing)",
    )
    add_sizing_arguments(ap)
    ap.add_argument(
        "--conf-percentile",
        type=float,
        default=50.0,
        help="keep the points whose depth confidence is at or above this percentile (default 50)",
    )
    ap.add_argument("--device", default=None, help="cuda or cpu (default: cuda when available)")
    args = ap.parse_args(argv)
    if args.width < PATCH or args.width % PATCH:
        ap.error(f"--width must be a positive multiple of {PATCH}, got {args.width}")
    if args.frames_per_chunk < 1 or args.every < 1 or (args.chunk_size is not None and args.chunk_size < 1):
        ap.error("--frames-per-chunk, --every and --chunk-size must be >= 1")
    if not 0 <= args.conf_percentile <= 100:
        ap.error(f"--conf-percentile must lie in [0, 100], got {args.conf_percentile}")
    if args.memory_budget is not None and args.memory_budget < 1:
        ap.error(f"--memory-budget must be >= 1, got {args.memory_budget}")
    if args.images is not None and not os.path.isdir(args.images):
        ap.error(f"--images {args.images!r} is not a folder")
    return args


def pick_device(name: str | None) -> torch.device:
    """--device (default: cuda when available), checked by making a tensor there; a UserError if it is not usable."""
    try:
        device = torch.device(name or ("cuda" if torch.cuda.is_available() else "cpu"))
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError) as err:
        raise UserError(f"--device {name!r} is not usable here: {str(err).splitlines()[0]}") from None
    return device


READ_PROGRESS_FROM = 50  # frames: a folder of more says how its reading goes


def reading_progress():
    """on_frame for read_frames: about 10 lines with the time so far and left, for a folder of many frames."""
    state, start = {}, time.perf_counter()

    def on_frame(done: int, total: int) -> None:
        if total < READ_PROGRESS_FROM:
            return
        if "progress" not in state:
            print(f"reading {total} frames", flush=True)
            state["progress"] = Progress(total, "frame", start=start, lines=10)
        state["progress"].step(done)
        if done == total:
            state["progress"].close()

    return on_frame


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        device = pick_device(args.device)
        check_before_work(args)
        frames, names = read_frames(args.images, args.video, args.every, on_frame=reading_progress())
    except (ValueError, OSError) as err:  # (UserError; the readers: a file that is not an image, no frames)
        print(f"error: {err}", file=sys.stderr)
        return 2
    images = preprocess(frames, args.width, args.mode)  # (S, 3, H, W) on the host
    S, _, H, W = images.shape
    note = size_note(frames, args.width, args.mode)
    frames = None
    print(f"{S} frames at {W}x{H} from {args.images or args.video}; {device}")
    if note:
        print(note)
    model = build_model(args, device)

    chunk = (
        args.frames_per_chunk
        if args.run == "infer"
        else (args.chunk_size or PRESETS[args.preset].get("chunk_size") or STREAM_CHUNK_SIZE)
    )
    chunks = -(-S // chunk) if args.run != "forward" else 1
    if args.run == "infer":
        print(
            f"infer_vggt: the aggregator over all {S} frames first, then the heads {chunks} chunk(s) of {chunk} "
            "frames; the estimate of the time left starts with the first chunk",
            flush=True,
        )
    elif args.run == "stream":
        print(f"stream_vggt: {chunks} chunk(s) of {chunk} frames", flush=True)
    else:
        print(
            f"model(images): one forward over all {S} frames (no progress until it ends: --run infer or stream "
            "shows it per chunk)",
            flush=True,
        )
    start = time.perf_counter()
    progress = Progress(chunks, "chunk", start=start, after_first=args.run == "infer")

    def on_chunk(index, predictions):
        progress.step(index + 1, f"chunk {index}: frames up to {min(S, (index + 1) * chunk)} of {S}")

    amp = (
        torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else torch.autocast("cpu", enabled=False)
    )
    with torch.no_grad(), amp:
        if args.run == "infer":
            out = infer_vggt(
                model,
                images[None],
                frames_per_chunk=args.frames_per_chunk,
                intermediates=args.intermediates,
                output_device="cpu",
                on_chunk=on_chunk,
            )
        elif args.run == "stream":
            out = stream_vggt(
                model,
                images[None].to(device),
                preset=args.preset,
                chunk_size=args.chunk_size,
                memory_budget=args.memory_budget,
                output_device="cpu",
                on_chunk=on_chunk,
            )
        else:
            out = {k: v.cpu() for k, v in model(images[None].to(device)).items() if isinstance(v, torch.Tensor)}
    progress.close()
    print(f"forward done in {time.perf_counter() - start:.1f} s")

    pose = out["pose_enc"][0].double()
    depth, conf = out["depth"][0, ..., 0].double(), out["depth_conf"][0].double()
    extrinsic, K = cameras(pose, H, W)
    points = unproject(depth, extrinsic, K)  # (S, H, W, 3), from depth and the predicted cameras
    keep = torch.isfinite(points).all(-1) & torch.isfinite(conf)
    threshold = float(np.percentile(conf[keep].numpy(), args.conf_percentile)) if keep.any() else math.inf
    keep &= conf >= threshold
    colours = (images.permute(0, 2, 3, 1) * 255).round().to(torch.uint8)  # (S, H, W, 3)

    os.makedirs(os.path.join(args.out, "depth"), exist_ok=True)
    write_ply(os.path.join(args.out, "points.ply"), points[keep].float().numpy(), colours[keep].numpy())
    finite = depth[torch.isfinite(depth)]
    top = float(finite.max()) if finite.numel() else 1.0
    scale = (top if top > 0 else 1.0) / 65535.0
    depth_files = [f"depth/{name}" for name in depth_names(names)]
    for i in range(S):
        d = (depth[i].nan_to_num(0.0).clamp(0, top) / scale).round().to(torch.int64).numpy().astype(np.uint16)
        write_png(os.path.join(args.out, depth_files[i]), d)
    record = dict(
        width=W,
        height=H,
        depth_png_scale=scale,
        conf_threshold=threshold,
        preset=args.preset,
        run=args.run,
        produced_by=dict(
            source=os.path.abspath(args.images or args.video),
            every=args.every,
            preset=args.preset,
            run=args.run,
            frames_per_chunk=args.frames_per_chunk if args.run == "infer" else None,
            intermediates=args.intermediates if args.run == "infer" else None,
            chunk_size=args.chunk_size if args.run == "stream" else None,
            memory_budget=args.memory_budget if args.run == "stream" else None,
            width=args.width,
            mode=args.mode,
            conf_percentile=args.conf_percentile,
            vggt_checkpoint=args.vggt_checkpoint,
            flashvggt_checkpoint=args.flashvggt_checkpoint,
            device=str(device),
            torch=torch.__version__,
        ),
        frames=[
            dict(
                image=names[i],
                depth=depth_files[i],
                extrinsic=extrinsic[i].tolist(),
                intrinsic=K[i].tolist(),
                pose_enc=pose[i].tolist(),
            )
            for i in range(S)
        ],
    )
    with open(os.path.join(args.out, "cameras.json"), "w") as f:
        json.dump(record, f, indent=1)
    print(
        f"wrote {os.path.join(args.out, 'points.ply')} ({int(keep.sum())} points, confidence >= {threshold:.3g}), "
        f"{os.path.join(args.out, 'cameras.json')}, {S} depth maps in {os.path.join(args.out, 'depth')}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
