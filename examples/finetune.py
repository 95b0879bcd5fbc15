"""Fine-tune a VGGT for descriptor attention by distillation from its own dense self.

FlashVGGT (supplementary, "Implementation Details") starts from a pre-trained VGGT, swaps global
attention for compressed descriptor attention and fine-tunes the aggregator. This example does the
same without labels: the teacher is a frozen, unpatched deep copy of the dense model, the student is
the model itself patched with `patch_vggt(student, ratio=r, keyframe_every=k)`, and the student
learns to reproduce the teacher's depth, point map and camera on unlabelled frames.

    python examples/finetune.py --curve curve.csv        # reference model, CPU: ~1 min, loss -60 %
    torchrun --nproc_per_node=2 examples/finetune.py     # the same script under DDP (gloo / nccl)
    python examples/finetune.py --images DIR             # your own ordered frames
    python examples/finetune.py --vggt-checkpoint model.pt --lr 4e-6 --warmup 500 --steps 10000 \
        --image-size 518 --batch-size 1                  # upstream VGGT-1B (GPU)
    python examples/finetune.py --stage causal --init-student finetuned_vggt.pt   # second stage

What follows the paper (VGGT-1B, 4 H800s, 10k iterations):
  - only the aggregator trains: the encoder `aggregator.patch_embed` and every head are frozen
    (requires_grad=False, eval mode). Gradients still flow through the frozen heads.
  - AdamW, linear warm-up then cosine decay (a LambdaLR), gradient-norm clipping at 1.0.
  - bf16 autocast on CUDA (none on CPU), gradient checkpointing (the model is in train mode; the
    aggregator checkpoints each block when training, as upstream VGGT does).
  - a random number of frames per step, 2..24 (`--min-frames`, `--max-frames`), drawn from a seeded
    generator so that every rank uses the same count at the same step.
What differs: the paper uses VGGT's supervised losses on labelled data and lr 4e-6 for VGGT-1B; here
the target is the dense teacher, and the defaults are for the small random reference model: lr 3e-4
(1e-3 overshoots: the student starts at the teacher's weights, and large first steps move it away
faster than they close the gap), 300 steps with 30 of warm-up, 4 sequences per rank per step (less
gradient noise from the random frame counts), 56 x 56 frames (a 4 x 4 patch grid, so r=4 leaves one
descriptor per frame: the strongest compression, and a cheap step; at 112 px, 2 x 2 descriptors, the
loss fell more slowly in our runs). Use `--lr 4e-6` and a few hundred warm-up steps for VGGT-1B.

Loss (all terms against the teacher's outputs, computed in float32):
    L = L1_w(depth) + L1_w(world_points) + L1(pose_enc)
where L1_w is the per-pixel L1 error weighted by the teacher's confidence (depth_conf for depth,
world_points_conf for points) normalised to mean 1 over the batch: pixels the dense model is sure
about count more, and the weights are fixed targets, so the loss cannot be lowered by the student
lowering its own confidence and it is >= 0 with 0 meaning "the student equals the teacher" (so "the
loss halved" means something). VGGT's own `conf * |err| - alpha * log(conf)` form needs ground truth
and would let the (trainable-through-the-aggregator) confidence drift; it is not used here.

Data: by default synthetic clips, generated deterministically from (seed, step, rank): a smooth
random multi-octave texture seen by a camera that pans, rotates and zooms smoothly, so consecutive
frames overlap like a video. With `--images DIR`, frames are read from DIR in natural order
(f2.png before f10.png; any format Pillow reads, else .png, .ppm/.pgm, .npy with zlib + numpy),
each centre-cropped to a square (frames of any shapes, none stretched), and each step takes a
random window of consecutive frames; a folder or video needs at least 2 frames. Runtime
dependencies: torch and numpy.

`--clips N` cycles through N clips per rank instead of a fresh one per step (a memorisation smoke
test). On CPU, `--threads 1` (or OMP_NUM_THREADS=1) is as fast for the tiny model and much faster
when other processes share the cores.

The reference model (`tests/reference_vggt.py`, random weights) stands in for VGGT. It is built with
LayerScale `init_values=1.0` (`--init-values`) instead of VGGT's 0.01 initialisation: with 0.01 every
block adds only 1 % of its output to the residual stream, so the global attention (the only thing the
patch changes) hardly reaches the heads and the student starts almost equal to the teacher. A trained
VGGT has learned layer scales and its global attention matters; 1.0 mimics that on random weights.

`--vggt-checkpoint PATH` fine-tunes the real model instead: it needs upstream `vggt` importable
(`from vggt.models.vggt import VGGT`), builds `VGGT()` and loads PATH (a plain state dict, e.g. the
released `model.pt`) with strict=True. That path is not tested here (no weights, no GPU).

`--stage causal` trains the streaming-equivalent mode (the paper's second stage, ordered frames) by
calling `patch_vggt(student, ratio=r, chunk_size=c, retain_every=p)`, c = p = 1 by default (each
frame sees the descriptors of itself and every earlier frame); start it from the first stage with
`--init-student`. The teacher stays the dense model. A `patch_vggt` without that mode raises
TypeError and the script exits with a message saying so.

Distributed: under torchrun (RANK / WORLD_SIZE / LOCAL_RANK set) the student is wrapped in
DistributedDataParallel (gloo on CPU, nccl on CUDA); otherwise it runs in one process. Only rank 0
prints and writes files. At the end rank 0 saves `student.state_dict()` (unwrapped from DDP: the
patched model has exactly the dense keys) to `--out`, loads it into a plain, unpatched model with
strict=True and says so; `--curve PATH` writes the per-step loss curve as CSV. Rank 0 also reports
a held-out loss (fixed clips of 2, 6, 12 and 24 frames, teacher outputs computed once) every
`--eval-every` steps, a less noisy measure than the per-step loss of random-length clips (with
--images or --video, fixed windows of the same frames: a measure of the fit, not of unseen frames).
The summary compares the mean loss of the first n steps with the last n (n = 5, or half the steps
when fewer than 10 ran). A --warmup longer than --steps is said in one line (the learning rate
would never reach --lr).
"""

from __future__ import annotations

import argparse
import copy
import csv
import math
import os
import sys
import tempfile
import time
from contextlib import nullcontext

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for _p in (
    _ROOT,
    os.path.join(_ROOT, "tests"),
    os.path.join(_ROOT, "examples"),
):  # patch_vggt.py; tests/reference_vggt.py; _images.py
    if _p not in sys.path:
        sys.path.insert(0, _p)

from _images import VIDEO_HELP, image_names, read_frames, video_reader  # noqa: E402  (examples/_images.py)

from patch_vggt import PRESETS, get_aggregator, patch_vggt  # noqa: E402

# reference-model presets (tests/reference_vggt.py); all use patch_size 14
MODELS = {
    "tiny": dict(embed_dim=32, depth=2, num_heads=4),
    "small": dict(embed_dim=64, depth=4, num_heads=4),
    "base": dict(embed_dim=128, depth=8, num_heads=8),
}


class _Help(argparse.HelpFormatter):
    """Each option's default once: appended unless its help already says it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, argparse.SUPPRESS, False) or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=_Help)
    p.add_argument(
        "--model", default="tiny", choices=sorted(MODELS), help="reference VGGT preset (ignored with --vggt-checkpoint)"
    )
    p.add_argument(
        "--init-values",
        type=float,
        default=1.0,
        help="LayerScale init of the reference model (VGGT's is 0.01; see the docstring)",
    )
    p.add_argument("--vggt-checkpoint", default=None, help="state dict of upstream VGGT (needs `vggt` importable)")
    p.add_argument(
        "--stage",
        default="global",
        choices=["global", "causal"],
        help="global: descriptor attention; causal: streaming-equivalent mode",
    )
    p.add_argument(
        "--preset",
        default="paper",
        choices=sorted(PRESETS),
        help="patch_vggt preset: paper, release (flashvggt.pt), release-stream",
    )
    p.add_argument(
        "--ratio", type=int, default=None, help="descriptor compression r (default: the preset's; the paper's 4)"
    )
    p.add_argument(
        "--keyframe-every",
        type=int,
        default=None,
        help="one k-means keyframe per this many frames (default: the preset's 200: none for <= 24 frames)",
    )
    p.add_argument(
        "--chunk-size",
        type=int,
        default=None,
        help="frames per chunk (--stage causal; default the preset's, else 1: "
        "with --retain-every 1 the paper's causal stage)",
    )
    p.add_argument(
        "--retain-every",
        type=int,
        default=None,
        help="keep every p-th frame's descriptors in the memory (--stage causal; default the preset's, else 1)",
    )
    p.add_argument(
        "--init-student",
        default=None,
        help="plain state dict to start the student from (e.g. the global stage's --out before --stage causal)",
    )
    p.add_argument("--steps", type=int, default=300, help="optimizer steps")
    p.add_argument("--lr", type=float, default=3e-4, help="peak lr (paper: 4e-6 for VGGT-1B)")
    p.add_argument("--weight-decay", type=float, default=0.05, help="AdamW weight decay")
    p.add_argument("--warmup", type=int, default=30, help="linear warm-up steps, then cosine decay to 0 at --steps")
    p.add_argument("--clip", type=float, default=1.0, help="gradient-norm clipping threshold")
    p.add_argument("--min-frames", type=int, default=2, help="fewest frames in a training sequence")
    p.add_argument("--max-frames", type=int, default=24, help="most frames in a training sequence")
    p.add_argument("--batch-size", type=int, default=4, help="sequences per rank per step")
    p.add_argument("--image-size", type=int, default=56, help="square frames; a multiple of 14 (518 for VGGT-1B)")
    p.add_argument(
        "--clips",
        type=int,
        default=0,
        help="cycle through this many synthetic clips per rank (0: a fresh clip every step)",
    )
    p.add_argument(
        "--images",
        default=None,
        help="folder of ordered frames (any image Pillow reads; without it PNG, PPM/PGM, .npy) "
        "instead of synthetic clips",
    )
    p.add_argument("--video", default=None, help="a video's frames instead (needs PyAV or OpenCV: pip install av)")
    p.add_argument("--every", type=int, default=1, help="with --video: keep every N-th frame")
    p.add_argument("--seed", type=int, default=0, help="random seed (data, initialisation)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads per process (0: torch's default)")
    p.add_argument("--log-every", type=int, default=10, help="print the loss every N steps")
    p.add_argument(
        "--eval-every", type=int, default=25, help="held-out distillation loss every N steps on rank 0 (0: never)"
    )
    p.add_argument("--max-seconds", type=float, default=None, help="stop early after this many seconds of training")
    p.add_argument(
        "--out",
        default=os.path.join(tempfile.gettempdir(), "flash_descriptor_attn", "finetuned_vggt.pt"),
        help="where rank 0 saves the plain state dict (default: outside the repository, in the system's temp dir)",
    )
    p.add_argument("--curve", default=None, help="CSV of the per-step loss curve (rank 0)")
    args = p.parse_args(argv)
    if args.image_size % 14 or args.image_size < 14:
        p.error(f"--image-size must be a positive multiple of 14, got {args.image_size}")
    if not 1 <= args.min_frames <= args.max_frames:
        p.error(f"need 1 <= --min-frames <= --max-frames, got {args.min_frames}, {args.max_frames}")
    for name in ("steps", "ratio", "keyframe_every", "chunk_size", "retain_every", "batch_size", "log_every"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.eval_every < 0:
        p.error(f"--eval-every must be >= 0, got {args.eval_every}")
    if args.clips < 0:
        p.error(f"--clips must be >= 0, got {args.clips}")
    if args.threads < 0:
        p.error(f"--threads must be >= 0, got {args.threads}")
    if args.warmup < 0:
        p.error(f"--warmup must be >= 0, got {args.warmup}")
    if args.every < 1:
        p.error(f"--every must be >= 1, got {args.every}")
    if args.images and args.video:
        p.error("pass --images or --video, not both")
    try:  # the inputs, before any frame is decoded or a model built
        if args.images and len(names := image_names(args.images)) < 2:
            raise ValueError(
                f"--images {args.images!r} holds {len(names)} frame ({names[0]}): training needs at "
                "least 2 (and the held-out clips would be the training frame itself)"
            )
        if args.video and video_reader() is None:
            raise ValueError(VIDEO_HELP)
        if args.video and not os.path.isfile(args.video):
            raise ValueError(f"--video {args.video!r} is not a file")
    except ValueError as err:
        p.error(str(err))
    depth = None if args.vggt_checkpoint else MODELS[args.model]["depth"]
    if depth is not None and PRESETS[args.preset]["layers"] and max(PRESETS[args.preset]["layers"]) >= depth:
        p.error(
            f"--preset {args.preset} is for VGGT-1B's 24 layers (its layers {min(PRESETS[args.preset]['layers'])}.."
            f"{max(PRESETS[args.preset]['layers'])}); --model {args.model} has {depth}: "
            "pass --vggt-checkpoint model.pt, or --preset paper"
        )
    warning = warmup_warning(args.steps, args.warmup, args.lr)
    if warning and os.environ.get("RANK", "0") == "0":
        print(warning, file=sys.stderr)
    if args.vggt_checkpoint:  # its keys and shapes, before upstream's VGGT() is built
        from reconstruct import UserError, check_checkpoint, check_vggt_1b  # examples/reconstruct.py

        try:
            check_vggt_1b(check_checkpoint(args.vggt_checkpoint, "--vggt-checkpoint"), args.vggt_checkpoint)
        except UserError as err:
            p.error(str(err))
    return args


# -- distributed ---------------------------------------------------------------------------------


def setup_distributed() -> tuple[int, int, torch.device]:
    """(rank, world_size, device). Uses torchrun's env vars when present; single process otherwise."""
    if all(k in os.environ for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK")):
        rank, world, local = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), int(os.environ["LOCAL_RANK"])
        if torch.cuda.is_available():
            device = torch.device("cuda", local)
            torch.cuda.set_device(device)
            dist.init_process_group("nccl", device_id=device)
        else:
            device = torch.device("cpu")
            dist.init_process_group("gloo")
        return rank, world, device
    return 0, 1, torch.device("cuda" if torch.cuda.is_available() else "cpu")


# -- model -------------------------------------------------------------------------------------


def build_model(args: argparse.Namespace, load: bool = True) -> nn.Module:
    """The dense model: upstream VGGT (with --vggt-checkpoint; loaded if `load`), or a seeded reference VGGT."""
    if args.vggt_checkpoint:
        try:
            from vggt.models.vggt import VGGT as UpstreamVGGT
        except ImportError as e:
            raise SystemExit(
                f"error: --vggt-checkpoint needs upstream VGGT importable (`from vggt.models.vggt import VGGT`): {e}"
            ) from None
        model = UpstreamVGGT()
        if load:
            model.load_state_dict(torch.load(args.vggt_checkpoint, map_location="cpu", weights_only=True), strict=True)
        return model
    from reference_vggt import tiny_vggt

    with torch.random.fork_rng(devices=[]):  # same weights on every rank, global RNG untouched
        torch.manual_seed(args.seed)
        return tiny_vggt(img_size=args.image_size, init_values=args.init_values, **MODELS[args.model])


def frozen_modules(model: nn.Module) -> list[nn.Module]:
    """The encoder (aggregator.patch_embed) and every head: everything but the aggregator's own blocks and tokens."""
    agg = get_aggregator(model)
    return [agg.patch_embed] + [m for m in model.children() if m is not agg]


def freeze_all_but_aggregator(model: nn.Module) -> list[nn.Parameter]:
    """As in the paper: train the aggregator, freeze its encoder and all heads. Returns the trainable parameters."""
    get_aggregator(model).requires_grad_(True)
    for module in frozen_modules(model):
        module.requires_grad_(False)
    set_train(model)
    return [p for p in model.parameters() if p.requires_grad]


def set_train(model: nn.Module) -> nn.Module:
    """Train mode (the aggregator checkpoints its blocks), frozen modules in eval mode."""
    model.train()
    for module in frozen_modules(model):
        module.eval()
    return model


def make_student(model: nn.Module, args: argparse.Namespace) -> nn.Module:
    given = {k: v for k, v in (("ratio", args.ratio), ("keyframe_every", args.keyframe_every)) if v is not None}
    if args.stage == "global":
        return patch_vggt(model, preset=args.preset, **{**given, "chunk_size": None})
    preset = PRESETS[args.preset]
    streaming = preset["chunk_size"] is not None  # a streaming preset brings its chunk size and retention
    chunk = args.chunk_size or (preset["chunk_size"] if streaming else 1)
    retain = args.retain_every or (preset["retain_every"] if streaming else 1)
    try:
        return patch_vggt(model, preset=args.preset, **given, chunk_size=chunk, retain_every=retain)
    except TypeError as e:
        raise SystemExit(
            "error: --stage causal needs a patch_vggt with the streaming-equivalent mode "
            f"(patch_vggt(model, ratio=r, chunk_size=..., retain_every=...)); this patch_vggt rejected it: {e}"
        ) from None


# -- data ----------------------------------------------------------------------------------------


def step_generator(seed: int, *key: int) -> torch.Generator:
    """A torch generator seeded from (seed, *key) through numpy's SeedSequence (well mixed)."""
    state = np.random.SeedSequence([seed, *key]).generate_state(2, dtype=np.uint32)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


def synthetic_clip(batch: int, frames: int, size: int, gen: torch.Generator) -> Tensor:
    """(batch, frames, 3, size, size) in [0, 1]: a smooth random texture seen by a moving camera.

    The texture (on a canvas twice the frame size) is a sum of upsampled noise octaves; each frame
    is an affine crop of it whose centre, rotation and zoom move linearly from frame to frame.
    """
    B, S = batch, frames
    canvas = torch.zeros(B, 3, 2 * size, 2 * size)
    for res, amp in ((3, 1.0), (6, 0.6), (12, 0.35), (24, 0.2)):
        noise = torch.randn(B, 3, res, res, generator=gen)
        canvas += amp * F.interpolate(noise, size=(2 * size, 2 * size), mode="bicubic", align_corners=False)
    canvas = torch.sigmoid(1.5 * canvas)  # (B, 3, 2H, 2W) in (0, 1)

    def ramp(lo: float, hi: float) -> Tensor:  # (B, S): a linear path between two random values
        a, b = (lo + (hi - lo) * torch.rand(2, B, 1, generator=gen)).unbind(0)
        t = torch.linspace(0, 1, S)[None] if S > 1 else torch.zeros(1, 1)
        return a + (b - a) * t

    cx, cy = ramp(-0.45, 0.45), ramp(-0.45, 0.45)  # crop centre in canvas coordinates
    angle, zoom = ramp(-0.4, 0.4), ramp(0.35, 0.55)  # radians; crop size / canvas size
    cos, sin = torch.cos(angle) * zoom, torch.sin(angle) * zoom
    theta = torch.stack([torch.stack([cos, -sin, cx], -1), torch.stack([sin, cos, cy], -1)], -2)  # (B, S, 2, 3)
    grid = F.affine_grid(theta.view(B * S, 2, 3), [B * S, 3, size, size], align_corners=False)
    src = canvas[:, None].expand(B, S, *canvas.shape[1:]).reshape(B * S, *canvas.shape[1:])
    clip = F.grid_sample(src, grid, mode="bilinear", padding_mode="reflection", align_corners=False)
    return clip.view(B, S, 3, size, size).clamp(0, 1)


def load_frames(args: argparse.Namespace, size: int) -> Tensor:
    """The frames of --images (natural order) or --video, centre-cropped square and resized: (N, 3, size, size) in
    [0, 1]."""
    frames = []
    for img in read_frames(args.images, args.video, args.every)[0]:
        x = torch.from_numpy(img).permute(2, 0, 1).float() / 255.0  # (3, H, W)
        h, w = x.shape[1:]
        m = min(h, w)
        x = x[:, (h - m) // 2 : (h - m) // 2 + m, (w - m) // 2 : (w - m) // 2 + m]
        frames.append(
            F.interpolate(x[None], size=(size, size), mode="bilinear", antialias=True, align_corners=False)[0]
        )
    return torch.stack(frames).clamp(0, 1)


def real_clip(frames: Tensor, batch: int, count: int, gen: torch.Generator) -> Tensor:
    """(batch, count, 3, H, W): windows of consecutive frames (random start and stride 1..3)."""
    N = frames.shape[0]
    clips = []
    for _ in range(batch):
        stride = int(torch.randint(1, max(1, min(3, (N - 1) // max(1, count - 1))) + 1, (1,), generator=gen))
        start = int(torch.randint(0, N - (count - 1) * stride, (1,), generator=gen))
        clips.append(frames[start : start + (count - 1) * stride + 1 : stride])
    return torch.stack(clips)


# -- loss and schedule ---------------------------------------------------------------------------


def distill_loss(student: dict, teacher: dict) -> tuple[Tensor, dict[str, Tensor]]:
    """Teacher-confidence-weighted L1 on depth and world_points, plain L1 on pose_enc (float32)."""
    terms = {}
    for key, conf_key in (("depth", "depth_conf"), ("world_points", "world_points_conf")):
        if key in teacher:
            err = (student[key].float() - teacher[key].float()).abs().mean(dim=-1)  # (B, S, H, W)
            w = teacher[conf_key].float()
            terms[key] = (err * (w / w.mean())).mean()
    if "pose_enc" in teacher:
        terms["pose_enc"] = (student["pose_enc"].float() - teacher["pose_enc"].float()).abs().mean()
    return sum(terms.values()), terms


@torch.no_grad()
def heldout_loss(student: nn.Module, heldout: list[tuple[Tensor, dict]], amp) -> float:
    """Mean distillation loss over fixed held-out (clip, teacher outputs), the student in eval mode."""
    student.eval()
    losses = []
    for clip, target in heldout:
        with amp:
            losses.append(float(distill_loss(student(clip), target)[0]))
    set_train(student)
    return sum(losses) / len(losses)


def warmup_warning(steps: int, warmup: int, lr: float) -> str | None:
    """One line when the warm-up is longer than the run (the learning rate never reaches its peak), else None."""
    if warmup <= steps:
        return None
    reached = lr * steps / warmup
    return (
        f"warning: --warmup {warmup} is longer than --steps {steps}: the learning rate only reaches {reached:.2e} "
        f"of --lr {lr:.2e} and never decays; pass --warmup {steps} or less"
    )


def loss_summary(curve: list[dict]) -> tuple[str, float, float]:
    """The training loss's first steps against its last ones, each a mean over the same number n of steps, n = 5 or
    fewer so that the two never overlap: (the line, the first mean, the last mean)."""
    n = min(5, len(curve) // 2)
    if n == 0:
        loss = curve[0]["loss"]
        return f"training loss after its one step: {loss:.5f} (nothing to compare it with)", loss, loss
    first = sum(r["loss"] for r in curve[:n]) / n
    last = sum(r["loss"] for r in curve[-n:]) / n
    what = ("first step", "last step") if n == 1 else (f"mean of first {n} steps", f"mean of last {n} steps")
    line = f"training loss: {what[0]} {first:.5f} -> {what[1]} {last:.5f} ({100 * (1 - last / first):.1f} % lower)"
    return line, first, last


def warmup_cosine(warmup: int, total: int):
    """lr factor: linear warm-up over `warmup` steps to 1, then cosine decay to 0 at `total`."""

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return factor


# -- training --------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    rank, world, device = setup_distributed()
    is_main = rank == 0
    log = print if is_main else (lambda *a, **k: None)
    amp = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else nullcontext()

    dense = build_model(args)
    teacher = copy.deepcopy(dense).to(device).eval().requires_grad_(False)  # frozen, unpatched
    if args.init_student:
        dense.load_state_dict(torch.load(args.init_student, map_location="cpu", weights_only=True), strict=True)
    student = make_student(dense, args).to(device)
    params = freeze_all_but_aggregator(student)  # and train mode: gradient checkpointing
    model = student
    if world > 1:
        model = nn.parallel.DistributedDataParallel(
            student, device_ids=[device.index] if device.type == "cuda" else None
        )
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=args.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, warmup_cosine(args.warmup, args.steps))

    try:
        frames = load_frames(args, args.image_size) if args.images or args.video else None
    except ValueError as err:  # a file that is not an image, a video without frames
        raise SystemExit(f"error: {err}") from None
    if frames is not None and frames.shape[0] < 2:
        raise SystemExit(
            f"error: {args.images or args.video} gave {frames.shape[0]} frame: training needs at least 2 "
            "(and the held-out clips would be the training frame itself)"
        )
    max_frames = args.max_frames if frames is None else min(args.max_frames, frames.shape[0])
    min_frames = min(args.min_frames, max_frames)
    count_gen = torch.Generator().manual_seed(args.seed)  # same frame counts on every rank

    def batch_for(step: int, S: int) -> Tensor:
        gen = step_generator(args.seed, step % args.clips if args.clips else step, rank)  # per step and per rank
        if frames is None:
            clip = synthetic_clip(args.batch_size, S, args.image_size, gen)
        else:
            clip = real_clip(frames, args.batch_size, S, gen)
        return clip.to(device)

    # held-out clips (rank 0): fixed seeds no training step uses, lengths spread over the range
    lengths = sorted({min(max(n, min_frames), max_frames) for n in (2, 6, 12, 24)})
    evaluate = is_main and args.eval_every > 0
    heldout = []
    for n in lengths if evaluate else ():
        gen = step_generator(args.seed, 2**32 - 1, n)
        clip = (synthetic_clip(2, n, args.image_size, gen) if frames is None else real_clip(frames, 2, n, gen)).to(
            device
        )
        with torch.no_grad(), amp:
            heldout.append((clip, teacher(clip)))

    n_train = sum(p.numel() for p in params)
    n_all = sum(p.numel() for p in student.parameters())
    name = (
        "upstream VGGT" if args.vggt_checkpoint else f"reference VGGT '{args.model}' (init_values={args.init_values})"
    )
    log(
        f"{name}: {n_train:,} of {n_all:,} parameters train (the aggregator); stage={args.stage} preset={args.preset}"
        f" ratio={get_aggregator(student).global_blocks[-1].attn.ratio}"
        f" world_size={world} device={device} amp={'bf16' if device.type == 'cuda' else 'none'}"
    )

    curve, start = [], time.time()
    initial = heldout_loss(student, heldout, amp) if evaluate else None
    if evaluate:
        log(f"held-out loss before training {initial:.5f} (frames {lengths})")
        if frames is not None:
            log(
                "(the held-out clips are fixed windows of the same frames the steps train on: they show the fit to "
                "these frames, not to frames never seen)"
            )
    for step in range(args.steps):
        S = int(torch.randint(min_frames, max_frames + 1, (1,), generator=count_gen))
        images = batch_for(step, S)  # (B, S, 3, H, W)
        with torch.no_grad(), amp:
            target = teacher(images)
        with amp:
            pred = model(images)
        loss, terms = distill_loss(pred, target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, args.clip)
        lr = sched.get_last_lr()[0]
        opt.step()
        sched.step()

        elapsed = time.time() - start
        stop = args.max_seconds is not None and elapsed >= args.max_seconds
        stats = torch.stack(
            [
                loss.detach().float(),
                *[t.detach().float() for t in terms.values()],
                torch.tensor(float(stop), device=loss.device),
            ]
        )
        if world > 1:  # mean loss over ranks; stop when any rank is out of time (all ranks agree)
            stats = stats.to(device)
            dist.all_reduce(stats)
            stats[:-1] /= world
        stats = stats.cpu().tolist()
        row = dict(
            step=step,
            frames=S,
            loss=stats[0],
            **{k: v for k, v in zip(terms, stats[1:-1])},
            lr=lr,
            grad_norm=float(grad_norm),
            elapsed=elapsed,
        )
        stop = stats[-1] > 0
        last_step = stop or step == args.steps - 1
        row["heldout"] = (
            heldout_loss(student, heldout, amp) if evaluate and (step % args.eval_every == 0 or last_step) else ""
        )
        curve.append(row)
        if step % args.log_every == 0 or last_step:
            ev = f"  heldout {row['heldout']:.5f}" if row["heldout"] != "" else ""
            log(f"step {step:5d}  frames {S:2d}  loss {row['loss']:.5f}  lr {lr:.2e}  elapsed {elapsed:7.1f}s{ev}")
        if stop:
            log(f"stopping early: --max-seconds {args.max_seconds} reached after {step + 1} steps")
            break

    result = dict(curve=curve, steps=len(curve), seconds=time.time() - start, out=args.out)
    if world > 1:  # DDP keeps the replicas identical: check it with a checksum of the trained weights
        flat = torch.cat([p.detach().double().flatten() for p in params])
        check = torch.stack(
            [
                flat.sum(),
                (flat * flat).sum(),
                (flat * torch.arange(flat.numel(), dtype=flat.dtype, device=flat.device)).sum(),
            ]
        )
        gathered = [torch.zeros_like(check) for _ in range(world)]
        dist.all_gather(gathered, check)
        spread = max(float((g - gathered[0]).abs().max()) for g in gathered)
        log(
            f"DDP: trained parameters {'identical' if spread == 0 else f'differ by {spread:.3g}'} "
            f"on all {world} ranks (checksum)"
        )
        result["rank_spread"] = spread
    if is_main:
        if args.curve:
            os.makedirs(os.path.dirname(os.path.abspath(args.curve)), exist_ok=True)
            with open(args.curve, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=list(curve[0]))
                writer.writeheader()
                writer.writerows(curve)
        state = {k: v.detach().cpu() for k, v in student.state_dict().items()}  # unwrapped: dense keys
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        torch.save(state, args.out)
        plain = build_model(args, load=False)  # a plain, unpatched model of the same configuration
        plain.load_state_dict(torch.load(args.out, map_location="cpu", weights_only=True), strict=True)
        summary, first, last = loss_summary(curve)
        log(summary)
        if evaluate:
            final = curve[-1]["heldout"]
            log(f"held-out loss: {initial:.5f} -> {final:.5f} ({100 * (1 - final / initial):.1f} % lower)")
            result.update(heldout_before=initial, heldout_after=final)
        log(f"saved {len(state)} tensors to {args.out}; verified: a plain, unpatched model loads it with strict=True")
        result.update(first=first, last=last, verified=True)
    if world > 1:
        dist.barrier()
        if tuple(int(v) for v in torch.__version__.split("+")[0].split(".")[:2]) >= (2, 4):
            dist.destroy_process_group()  # (torch 2.3.1's gloo can deadlock tearing a group down: see below)
    return result


if __name__ == "__main__":
    main()
    if dist.is_initialized():
        # torch 2.3.1's gloo can deadlock while a process group is torn down at exit (its worker
        # thread waits for the GIL, which the group's destructor holds while joining it): the
        # checkpoint is saved, so leave without the interpreter's teardown
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
