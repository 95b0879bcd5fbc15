"""One long sequence across several processes (sequence parallelism), with torch.distributed.

    torchrun --nproc_per_node=2 examples/multi_gpu.py                    # random frames, reference VGGT
    torchrun --nproc_per_node=8 examples/multi_gpu.py --images DIR --vggt-checkpoint model.pt
    OMP_NUM_THREADS=1 torchrun --nproc_per_node=2 examples/multi_gpu.py --frames 16 --check   # CPU, gloo

Each rank takes a contiguous slice of the frames (ranks in frame order; the slices differ by at
most one frame), runs `patch_vggt(model, process_group=group)` on its slice, and gets its own
frames' outputs; rank 0 gathers every rank's outputs and saves them (torch.save of a dict of
tensors, default in the system's temp dir). NCCL on CUDA (one GPU per rank: LOCAL_RANK), gloo on
CPU. With --check, rank 0 also runs the whole sequence in one process and prints the largest
relative difference per output (small sizes only: that single process holds everything).

The reference VGGT from tests/ (random weights) is used unless --vggt-checkpoint points to an
upstream VGGT state dict (needs `import vggt`); --flashvggt-checkpoint loads an official
FlashVGGT checkpoint on top of it (load_checkpoint) and --preset picks the semantics.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import torch
import torch.distributed as dist

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]

from flash_descriptor_attn import SequenceShard, gather_frames  # noqa: E402
from patch_vggt import PRESETS, load_checkpoint, patch_vggt, unpatch_vggt  # noqa: E402

KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


def split(total: int, ranks: int) -> list[int]:
    """Contiguous slices of `total` frames, as even as possible, every rank at least one."""
    if total < ranks:
        raise SystemExit(f"need at least one frame per rank: {total} frames for {ranks} ranks")
    return [total // ranks + (r < total % ranks) for r in range(ranks)]


def load_images(folder: str, device) -> torch.Tensor:
    from vggt.utils.load_fn import load_and_preprocess_images  # upstream VGGT, not a dependency

    paths = sorted(os.path.join(folder, f) for f in os.listdir(folder) if f.lower().endswith((".png", ".jpg", ".jpeg")))
    if not paths:
        raise SystemExit(f"no .png/.jpg images in {folder}")
    return load_and_preprocess_images(paths).to(device)[None]  # (1, S, 3, H, W)


def build_model(args, device):
    if args.vggt_checkpoint:
        from vggt.models.vggt import VGGT  # upstream VGGT, not a dependency

        model = VGGT()
        model.load_state_dict(torch.load(args.vggt_checkpoint, map_location="cpu", weights_only=True), strict=True)
        if args.flashvggt_checkpoint:
            kept = load_checkpoint(model, args.flashvggt_checkpoint)
            print(f"[rank {dist.get_rank()}] loaded {args.flashvggt_checkpoint}; kept VGGT-1B's {kept}", flush=True)
    else:
        from reference_vggt import VGGT

        torch.manual_seed(0)  # the same random weights on every rank
        model = VGGT(img_size=args.size, embed_dim=args.dim, depth=args.depth, num_heads=4, init_values=1.0)
    return model.to(device).eval()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--images", help="folder of frames (needs upstream VGGT's loader); default: random frames")
    ap.add_argument("--frames", type=int, default=24, help="random frames (default 24)")
    ap.add_argument(
        "--size", type=int, default=112, help="random frames' side in pixels, a multiple of 14 (default 112)"
    )
    ap.add_argument("--dim", type=int, default=64, help="reference model width (default 64)")
    ap.add_argument("--depth", type=int, default=4, help="reference model layers (default 4; 24 for --preset release)")
    ap.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="paper",
        help="patch_vggt preset: paper (default), release (flashvggt.pt), release-stream",
    )
    ap.add_argument("--vggt-checkpoint", help="upstream VGGT state dict (needs `import vggt`)")
    ap.add_argument("--flashvggt-checkpoint", help="official FlashVGGT checkpoint to load on top (load_checkpoint)")
    ap.add_argument(
        "--out",
        default=os.path.join(tempfile.gettempdir(), "flash_descriptor_attn", "multi_gpu_outputs.pt"),
        help="where rank 0 saves every rank's outputs (default: outside the repository, in the system's temp dir: "
        "%(default)s)",
    )
    ap.add_argument(
        "--check", action="store_true", help="rank 0 also runs the whole sequence in one process and compares"
    )
    args = ap.parse_args(argv)

    cuda = torch.cuda.is_available()
    if cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
    dist.init_process_group("nccl" if cuda else "gloo")
    group, rank, world = dist.group.WORLD, dist.get_rank(), dist.get_world_size()
    device = torch.device("cuda", torch.cuda.current_device()) if cuda else torch.device("cpu")

    model = build_model(args, device)
    if args.images:
        images = load_images(args.images, device)
    else:
        g = torch.Generator().manual_seed(1)  # the same sequence on every rank; each keeps its slice
        images = torch.rand(1, args.frames, 3, args.size, args.size, generator=g).to(device)
    counts = split(images.shape[1], world)
    first = sum(counts[:rank])
    mine = images[:, first : first + counts[rank]]
    patch_vggt(model, preset=args.preset, process_group=group)

    if cuda:
        torch.cuda.reset_peak_memory_stats()
    dist.barrier()
    t = time.perf_counter()
    with torch.no_grad():
        out = {k: v for k, v in model(mine).items() if k in KEYS}
    if cuda:
        torch.cuda.synchronize()
    seconds = time.perf_counter() - t
    memory = f", peak {torch.cuda.max_memory_allocated() / 2**30:.2f} GiB" if cuda else ""
    print(
        f"[rank {rank}] frames {first}..{first + counts[rank] - 1} of {images.shape[1]}: "
        f"forward {seconds:.2f} s{memory}",
        flush=True,
    )

    shard = SequenceShard(group, rank, tuple(counts))
    every = {k: gather_frames(v.contiguous(), shard) for k, v in out.items()}  # every rank's frames, in order
    if rank == 0:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        torch.save({k: v.cpu() for k, v in every.items()}, args.out)
        print(f"saved {sorted(every)} for {images.shape[1]} frames to {args.out}", flush=True)
        if args.check:
            unpatch_vggt(model)
            patch_vggt(model, preset=args.preset)
            with torch.no_grad():
                single = model(images)
            diffs = {k: ((every[k] - single[k]).norm() / single[k].norm()).item() for k in every}
            print(
                "one process vs",
                world,
                "ranks, relative difference per output: " + ", ".join(f"{k} {v:.2e}" for k, v in diffs.items()),
                flush=True,
            )
    dist.barrier()
    if tuple(int(v) for v in torch.__version__.split("+")[0].split(".")[:2]) >= (2, 4):
        dist.destroy_process_group()  # (torch 2.3.1 can deadlock here: there the group stays up until os._exit)
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # torch 2.3.1's gloo can deadlock while a process group is torn down at exit (its worker thread
    # waits for the GIL, which the group's destructor holds while joining it): the work is done and
    # saved, so leave without the interpreter's teardown
    os._exit(code)
