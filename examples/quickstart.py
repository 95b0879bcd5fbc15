r"""Quickstart: dense VGGT vs descriptor attention on the same frames.

Default (no arguments): builds the small reference VGGT from tests/ (random weights) and synthetic
frames, runs the dense model and the patched one, and prints the output difference at r=1 (~0) and
with the chosen preset (the paper's by default: r=4), the key/value sizes, and the measured speed
ratio. Under a minute on 2 CPU cores.

    python examples/quickstart.py
    python examples/quickstart.py --frames 64 --ratio 4
    python examples/quickstart.py --preset release   # blocks 9..19 of 24; on fewer layers, the same share

With upstream VGGT installed (`import vggt` works) and its weights on disk, it patches the real
model and runs it on your images instead:

    python examples/quickstart.py --vggt-checkpoint model.pt --images path/to/frames/
    python examples/quickstart.py --vggt-checkpoint model.pt --images frames/ --preset release \
        --flashvggt-checkpoint flashvggt.pt
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]

from flash_descriptor_attn import FrameLayout  # noqa: E402
from patch_vggt import PRESETS, load_checkpoint, patch_vggt, unpatch_vggt  # noqa: E402

KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


def synthetic_frames(frames: int, size: int, seed: int = 0) -> torch.Tensor:
    """A camera panning over a smooth random texture: (1, S, 3, size, size) in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 3, 16, 16 + frames, generator=g)
    texture = torch.nn.functional.interpolate(
        coarse, size=(size, size + 4 * frames), mode="bicubic", align_corners=False
    )
    views = [texture[..., 4 * s : 4 * s + size] for s in range(frames)]
    return torch.stack(views, dim=1).clamp(0, 1)


def timed(fn, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def rel_diff(a: dict, b: dict) -> dict:
    return {k: ((a[k] - b[k]).norm() / b[k].norm()).item() for k in KEYS if k in a and k in b}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=48, help="number of synthetic frames (default 48)")
    ap.add_argument("--size", type=int, default=224, help="synthetic image size in pixels (default 224: 16x16 patches)")
    ap.add_argument("--preset", choices=sorted(PRESETS), default="paper", help="patch_vggt preset (default paper)")
    ap.add_argument(
        "--ratio", type=int, default=None, help="descriptor compression r (default: the preset's, 4 for the paper)"
    )
    ap.add_argument(
        "--keyframe-every",
        type=int,
        default=None,
        help="one k-means keyframe per this many frames (default: the preset's, 200: none below 200 frames)",
    )
    ap.add_argument("--depth", type=int, default=4, help="layers of the reference model (default 4)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per model, interleaved (default 3)")
    ap.add_argument("--vggt-checkpoint", help="path to an upstream VGGT state dict (needs `import vggt`)")
    ap.add_argument("--flashvggt-checkpoint", help="an official FlashVGGT checkpoint to load into it (load_checkpoint)")
    ap.add_argument("--images", help="folder of images for the upstream model")
    args = ap.parse_args()
    for name in ("frames", "depth", "repeats", "ratio", "keyframe_every"):
        value = getattr(args, name)
        if value is not None and value < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.size < 14 or args.size % 14:
        ap.error(f"--size must be a positive multiple of the patch size 14, got {args.size}")
    options = {k: v for k, v in (("ratio", args.ratio), ("keyframe_every", args.keyframe_every)) if v is not None}

    torch.manual_seed(0)
    if args.vggt_checkpoint or args.images:
        if not (args.vggt_checkpoint and args.images):
            ap.error("--vggt-checkpoint and --images go together")
        model, images = load_upstream(args.vggt_checkpoint, args.images)
        print(f"upstream VGGT from {args.vggt_checkpoint}; {images.shape[1]} frames from {args.images}")
        if args.flashvggt_checkpoint:
            kept = load_checkpoint(model, args.flashvggt_checkpoint)
            print(f"loaded {args.flashvggt_checkpoint}; modules that kept VGGT's weights: {kept}")
    else:
        if args.flashvggt_checkpoint:
            ap.error("--flashvggt-checkpoint goes with --vggt-checkpoint (upstream VGGT)")
        from reference_vggt import VGGT

        model = VGGT(img_size=args.size, embed_dim=128, depth=args.depth, num_heads=4, init_values=1.0).eval()
        images = synthetic_frames(args.frames, args.size)  # (1, S, 3, H, W)
        print(
            f"reference VGGT (C=128, {args.depth} layers, random weights); "
            f"{args.frames} synthetic frames at {args.size}x{args.size}"
        )
        if PRESETS[args.preset]["layers"] is not None and args.depth != 24:  # the release's 9..19 are of 24 layers
            options["layers"] = tuple(
                range(round(9 * args.depth / 24), max(round(20 * args.depth / 24), round(9 * args.depth / 24) + 1))
            )
            print(
                f"preset {args.preset!r} uses global blocks 9..19 of VGGT's 24; on {args.depth} layers the same share: "
                f"blocks {list(options['layers'])}"
            )

    agg = model.aggregator
    S, H, W = images.shape[1], images.shape[-2], images.shape[-1]
    layout = FrameLayout(S, H // agg.patch_size, W // agg.patch_size, agg.patch_start_idx)
    run = lambda: model(images)  # noqa: E731

    with torch.no_grad():
        dense = run()
        patch_vggt(model, ratio=1)
        exact = run()
        patch_vggt(model, preset=args.preset, **options)
        patched = run()
        attn = next(b.attn for b in agg.global_blocks if b.attn.mode == "descriptor")  # a descriptor layer
        dense_kv, kv = S * layout.tokens_per_frame, attn.kv_length(layout)

        print(f"\nr=1 vs dense, relative difference per output: {fmt(rel_diff(exact, dense))}")
        print(
            f"{args.preset} (r={attn.ratio}) vs dense, relative difference per output: {fmt(rel_diff(patched, dense))}"
        )
        print(
            f"\nkeys/values per descriptor layer: dense {dense_kv}, descriptor {kv} ({dense_kv / kv:.1f}x fewer);"
            f" queries {S * layout.tokens_per_frame}"
        )

        times = {"dense": [], "patched": []}
        for _ in range(args.repeats):  # interleaved, so both see the same machine load
            unpatch_vggt(model)
            times["dense"] += timed(run, 1)
            patch_vggt(model, preset=args.preset, **options)
            times["patched"] += timed(run, 1)
    td, tp = statistics.median(times["dense"]), statistics.median(times["patched"])
    print(
        f"\nforward time (median of {args.repeats}, {torch.get_num_threads()} threads):"
        f" dense {td:.3f} s, patched {tp:.3f} s -> {verdict(td, tp)}"
    )


def verdict(dense: float, patched: float) -> str:
    """ "speed-up 1.23 (1.23x faster)" or "speed-up 0.81 (1.23x slower)": decided on the printed
    speed-up (dense / patched, rounded), so the words never disagree with the number shown."""
    speedup = round(dense / patched, 2)
    if speedup >= 1:
        return f"speed-up {speedup:.2f} ({speedup:.2f}x faster)"
    return f"speed-up {speedup:.2f} ({patched / dense:.2f}x slower)"


def fmt(d: dict) -> str:
    return ", ".join(f"{k} {v:.2e}" for k, v in d.items())


def load_upstream(checkpoint: str, folder: str):
    """Upstream VGGT (not a dependency of this project): its model class and image loader."""
    try:
        from vggt.models.vggt import VGGT
        from vggt.utils.load_fn import load_and_preprocess_images
    except ImportError as e:  # pragma: no cover - needs upstream installed
        raise SystemExit(
            f"--vggt-checkpoint needs upstream VGGT importable (pip install it from its repository): {e}"
        ) from None
    model = VGGT()
    model.load_state_dict(torch.load(checkpoint, map_location="cpu", weights_only=True), strict=True)
    paths = sorted(os.path.join(folder, f) for f in os.listdir(folder) if f.lower().endswith((".png", ".jpg", ".jpeg")))
    if not paths:
        raise SystemExit(f"no .png/.jpg images in {folder}")
    device = "cuda" if torch.cuda.is_available() else "cpu"
    images = load_and_preprocess_images(paths).to(device)[None]  # (1, S, 3, H, W)
    return model.to(device).eval(), images


if __name__ == "__main__":
    main()
