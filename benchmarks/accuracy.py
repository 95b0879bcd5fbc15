"""What descriptor attention does to a trained model: a small VGGT trained on rendered rooms.

Every other accuracy statement of the project is an equality with the official code or with dense
attention at r = 1. This benchmark measures what the patch *changes*: it renders synthetic scenes
with exact ground truth (numpy ray casting), trains the reference VGGT (tests/reference_vggt.py)
dense on them with supervised camera and depth losses, then measures, on held-out scenes, with the
metrics of examples/metrics.py:
  - dense: the trained model as it is;
  - zero-shot: the same weights patched with each variant (below), no training;
  - fine-tuned: each patched variant after a short fine-tune with examples/finetune.py's recipe
    (the dense model as the teacher, its distillation loss, AdamW, warm-up + cosine, clipping at
    1.0, encoder and heads frozen), once training the whole aggregator and once a PEFT LoRA
    (rank 16 on the qkv of every aggregator attention, the adapters alone train; skipped without peft).

    python benchmarks/accuracy.py --out benchmarks         # ~40 min on 2 cores: the committed figures
    python benchmarks/accuracy.py --quick --out /tmp/acc   # minutes: a smoke run (sizes below)

Scenes. A box-shaped room (half-extents 2-3.5 m, height 2.4-3.2 m) with 2-4 boxes standing on the
floor, every face with its own procedural texture (bilinear value noise and a grating in two random
colours), Lambertian shading from a fixed light; a camera on an arc inside the room (radius 0.25-0.45
of the room, 20-50 degrees of arc over the sequence, height and look-at point drifting), looking
towards the middle of the room, horizontal field of view 55-70 degrees, principal point at the image
centre (VGGT's pose encoding assumes it). Frames 112 x 84 pixels (an 8 x 6 patch grid), rendered
with 2 x 2 supersampling; depth along the optical axis at the pixel centres u = 0..W-1, v = 0..H-1.
Targets as VGGT's: extrinsics relative to the sequence's first camera, the scene scaled so that the
mean distance of the first-camera-frame points to the origin is 1; pose encoding (translation,
quaternion x y z w with w >= 0, field of view height and width).

Model and training. tiny_vggt(img_size=112, embed_dim=64, depth=8, num_heads=4, init_values=0.1,
conv patch embedding, no point head): 8 frame + 8 global blocks. Loss: L1 on the pose encoding (the
quaternion's sign ambiguity resolved to the nearer sign) + L1 on depth + VGGT's aleatoric confidence
term on the detached depth error (conf * |err| - 0.1 log conf), so the depth confidence the
fine-tune weights by means something. AdamW lr 1e-3, warm-up + cosine, clipping 1.0, 2-10 frames
drawn in order from a training scene's 12, batches of 4. Everything is seeded (--seed): the script
regenerates the same weights (saved to --work, reused when the configuration matches).

Variants (on 8 global blocks): paper (r = 4 bilinear, anchors: special tokens and the first frame;
its keyframes come one per 200 frames, so none in 12), paper r = 2 and r = 3, paper with a k-means
keyframe per 4 frames (3 in 12: keyframes on), release (r = 3 nearest, descriptor attention in
layers 3-6 and frame attention in the others: the release's layers 9-19 of 24 scaled to 8, as
benchmarks/_common.preset_options does; no keyframes in 12 frames either) and release with a
keyframe per 4 frames. A control: "no global attention" (every global block attends within its own
frame), how much the trained model uses other frames at all. Every metric is averaged over the
held-out scenes (12 frames each).

What it found (benchmarks/RESULTS.md, section 8): the model learns depth and point clouds in this
budget but not cameras, and uses no cross-frame information, so every variant stays next to dense;
more --steps and --train-scenes are what a model that needs its global attention would take.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import sys
import tempfile
import time

import numpy as np
import torch
from _common import REPO_ROOT, describe_machine, preset_options, pyplot, write_csv

sys.path.insert(0, os.path.join(REPO_ROOT, "examples"))

import finetune  # noqa: E402  (examples/finetune.py: the fine-tuning recipe)
import metrics  # noqa: E402  (examples/metrics.py)
from reconstruct import cameras  # noqa: E402  (examples/reconstruct.py: pose encoding -> extrinsics, intrinsics)
from reference_vggt import tiny_vggt  # noqa: E402

from patch_vggt import get_aggregator, patch_vggt  # noqa: E402

H, W = 84, 112
LR = 1e-3  # peak learning rate of the dense training
POSE_WEIGHT = 1.0  # the camera term's weight in the supervised loss
MODEL = dict(img_size=W, embed_dim=64, depth=8, num_heads=4, init_values=0.1, enable_point=False)
PATCH_OPTIONS = {  # name -> patch_vggt options on the 8-layer model
    "paper": preset_options("paper", 8),
    "paper r=2": dict(preset_options("paper", 8), ratio=2),
    "paper r=3": dict(preset_options("paper", 8), ratio=3),
    "paper keyframe_every=4": dict(preset_options("paper", 8), keyframe_every=4),
    "release": preset_options("release", 8),
    "release keyframe_every=4": dict(preset_options("release", 8), keyframe_every=4),
}


# -- scenes ----------------------------------------------------------------------------------------


def _texture(rng: np.random.Generator) -> dict:
    grid = rng.random((9, 9))
    angle = rng.uniform(0, math.pi)
    return dict(
        grid=grid,
        cell=rng.uniform(0.15, 0.6),
        freq=rng.uniform(3.0, 12.0),
        dir=(math.cos(angle), math.sin(angle)),
        mix=rng.uniform(0.2, 0.6),
        colours=rng.uniform(0.05, 0.95, size=(2, 3)),
    )


def _shade(tex: dict, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N, 3) colours of surface coordinates (u, v) in metres: value noise on a wrapped 9 x 9 grid + a grating."""
    gu, gv = u / tex["cell"], v / tex["cell"]
    i0, j0 = np.floor(gu).astype(np.int64), np.floor(gv).astype(np.int64)
    fu, fv = gu - i0, gv - j0
    g = tex["grid"]

    def at(i, j):
        return g[i % 9, j % 9]

    noise = (
        at(i0, j0) * (1 - fu) * (1 - fv)
        + at(i0 + 1, j0) * fu * (1 - fv)
        + at(i0, j0 + 1) * (1 - fu) * fv
        + at(i0 + 1, j0 + 1) * fu * fv
    )
    grating = 0.5 + 0.5 * np.sin(tex["freq"] * (tex["dir"][0] * u + tex["dir"][1] * v))
    t = (1 - tex["mix"]) * noise + tex["mix"] * grating
    c0, c1 = tex["colours"]
    return c0 + (c1 - c0) * t[:, None]


def make_scene(rng: np.random.Generator) -> dict:
    half = np.array([rng.uniform(2.0, 3.5), rng.uniform(1.2, 1.6), rng.uniform(2.0, 3.5)])  # x, y (up), z
    boxes = []
    for _ in range(int(rng.integers(2, 5))):
        size = rng.uniform(0.25, 0.6, size=3) * np.array([1.0, 1.4, 1.0])
        angle = rng.uniform(0, 2 * math.pi)
        dist = rng.uniform(0.6, 0.85)
        centre = np.array([dist * half[0] * math.cos(angle), -half[1] + size[1], dist * half[2] * math.sin(angle)])
        boxes.append((centre - size, centre + size))
    faces = 6 * (1 + len(boxes))
    return dict(half=half, boxes=boxes, textures=[_texture(rng) for _ in range(faces)])


def trajectory(rng: np.random.Generator, scene: dict, frames: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Camera-to-world rotations (S, 3, 3) (OpenCV axes: x right, y down, z forward), centres (S, 3), fov_x."""
    half = scene["half"]
    radius = rng.uniform(0.25, 0.45) * min(half[0], half[2])
    start, arc = rng.uniform(0, 2 * math.pi), math.radians(rng.uniform(20, 50)) * rng.choice([-1, 1])
    t = np.linspace(0, 1, frames)
    theta = start + arc * t
    height = rng.uniform(-0.3, 0.4) + rng.uniform(-0.15, 0.15) * t
    centres = np.stack([radius * np.cos(theta), height, radius * np.sin(theta)], -1)
    target0, target1 = rng.uniform(-0.3, 0.3, size=(2, 3)) * np.array([half[0], 0.4, half[2]])
    targets = target0 + (target1 - target0) * t[:, None]
    rotations = []
    for c, target in zip(centres, targets):
        f = target - c
        f /= np.linalg.norm(f)
        r = np.cross(f, [0.0, 1.0, 0.0])
        r /= np.linalg.norm(r)
        rotations.append(np.stack([r, np.cross(f, r), f], 1))  # columns: right, down, forward
    return np.stack(rotations), centres, math.radians(rng.uniform(55, 70))


def _intersect(scene: dict, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray parameters t (N,), face ids (N,) and normals (N, 3) of the first hit of rays
    origin + t * dirs (inside the room)."""
    half = scene["half"]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        wall = np.where(dirs > 0, (half - origin) * inv, (-half - origin) * inv)  # (N, 3): leaving through each axis
    wall = np.where(np.isfinite(wall), wall, np.inf)
    axis = wall.argmin(1)
    t = wall[np.arange(len(dirs)), axis]
    face = 2 * axis + (dirs[np.arange(len(dirs)), axis] > 0)
    for b, (lo, hi) in enumerate(scene["boxes"]):
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - origin) * inv, (hi - origin) * inv
        near = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
        far = np.where(np.isnan(t1), np.inf, np.maximum(t1, t2))
        tn, tf = near.max(1), far.min(1)
        a = near.argmax(1)
        hit = (tn < tf) & (tn > 1e-6) & (tn < t)
        t = np.where(hit, tn, t)
        face = np.where(hit, 6 * (b + 1) + 2 * a + (dirs[np.arange(len(dirs)), a] < 0), face)
    axis = (face % 6) // 2
    normals = np.zeros_like(dirs)
    normals[np.arange(len(dirs)), axis] = 1.0
    return t, face, normals


def render(
    scene: dict, rotation: np.ndarray, centre: np.ndarray, K: np.ndarray, supersample: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image (H, W, 3) in [0, 1], depth (H, W) and world points (H, W, 3) of one camera."""
    light = np.array([0.4, 0.8, 0.3]) / np.linalg.norm([0.4, 0.8, 0.3])
    Kinv = np.linalg.inv(K)
    n = supersample
    offsets = (np.arange(n) + 0.5) / n - 0.5
    v, u = np.meshgrid(
        (np.arange(H)[:, None] + offsets).ravel(), (np.arange(W)[:, None] + offsets).ravel(), indexing="ij"
    )
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], -1)
    dirs = (pix @ Kinv.T) @ rotation.T  # z = 1 in the camera: t is the depth
    t, face, normal = _intersect(scene, centre, dirs)
    points = centre + t[:, None] * dirs
    colour = np.empty_like(points)
    for f in np.unique(face):
        m = face == f
        axis = (f % 6) // 2
        a, b = [k for k in range(3) if k != axis]
        colour[m] = _shade(scene["textures"][f], points[m, a], points[m, b])
    colour *= (0.55 + 0.45 * np.abs(normal @ light))[:, None]
    image = colour.reshape(H, n, W, n, 3).mean((1, 3))
    # depth and points at the pixel centres: the supersampling offsets are symmetric, so render them apart
    v0, u0 = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    pix0 = np.stack([u0.ravel(), v0.ravel(), np.ones(u0.size)], -1)
    dirs0 = (pix0 @ Kinv.T) @ rotation.T
    t0, _, _ = _intersect(scene, centre, dirs0)
    return image.clip(0, 1), t0.reshape(H, W), (centre + t0[:, None] * dirs0).reshape(H, W, 3)


def render_sequence(seed: int, index: int, frames: int) -> dict:
    """One scene's sequence: images (S, 3, H, W) float32, depth (S, H, W), extrinsics (S, 3, 4) camera-from-world,
    intrinsics (3, 3), world points (S, H, W, 3), all in the scene's own metres."""
    rng = np.random.default_rng([seed, index])
    scene = make_scene(rng)
    rotations, centres, fov = trajectory(rng, scene, frames)
    f = (W / 2) / math.tan(fov / 2)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    images, depth, points = zip(*(render(scene, R, c, K) for R, c in zip(rotations, centres)))
    R = rotations.transpose(0, 2, 1)
    extrinsics = np.concatenate([R, -np.einsum("sab,sb->sa", R, centres)[:, :, None]], 2)
    return dict(
        images=np.stack(images).transpose(0, 3, 1, 2).astype(np.float32),
        depth=np.stack(depth),
        extrinsics=extrinsics,
        intrinsics=K,
        points=np.stack(points),
    )


# -- targets -------------------------------------------------------------------------------------------


def _quaternion(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions x, y, z, w with w >= 0."""
    m = R
    w = 0.5 * torch.sqrt((1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]).clamp_min(0))
    x = (
        0.5
        * torch.sqrt((1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2]).clamp_min(0))
        * torch.sign(m[..., 2, 1] - m[..., 1, 2])
    )
    y = (
        0.5
        * torch.sqrt((1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2]).clamp_min(0))
        * torch.sign(m[..., 0, 2] - m[..., 2, 0])
    )
    z = (
        0.5
        * torch.sqrt((1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]).clamp_min(0))
        * torch.sign(m[..., 1, 0] - m[..., 0, 1])
    )
    q = torch.stack([x, y, z, w], -1)
    return q / q.norm(dim=-1, keepdim=True)


def targets(seq: dict, index: torch.Tensor) -> dict:
    """VGGT's normalisation of the frames `index` of a sequence (tensors from render_sequence): relative to the first
    chosen camera, scaled to a mean point distance of 1. Returns images, depth, pose_enc, extrinsics (S, 3, 4)."""
    E = seq["extrinsics"][index]  # (S, 3, 4)
    R0, t0 = E[0, :, :3], E[0, :, 3]
    R = E[:, :, :3] @ R0.T  # E_i E_0^-1
    t = E[:, :, 3] - torch.einsum("sab,b->sa", R, t0)
    pts = torch.einsum("ab,shwb->shwa", R0, seq["points"][index]) + t0  # in the first camera's frame
    scale = pts.norm(dim=-1).mean()
    t = t / scale
    K = seq["intrinsics"]
    fov_h = 2 * torch.atan((H / 2) / K[1, 1])
    fov_w = 2 * torch.atan((W / 2) / K[0, 0])
    S = len(index)
    pose = torch.cat([t, _quaternion(R), fov_h.expand(S, 1), fov_w.expand(S, 1)], -1)
    return dict(
        images=seq["images"][index],
        depth=seq["depth"][index] / scale,
        pose_enc=pose.float(),
        extrinsics=torch.cat([R, t[:, :, None]], -1),
    )


def supervised_loss(pred: dict, batch: dict) -> torch.Tensor:
    """L1(pose_enc, the nearer quaternion sign) + L1(depth) + (conf * |err|.detach() - 0.1 log conf)."""
    p, g = pred["pose_enc"].float(), batch["pose_enc"]
    q_err = torch.minimum((p[..., 3:7] - g[..., 3:7]).abs().sum(-1), (p[..., 3:7] + g[..., 3:7]).abs().sum(-1))
    pose = ((p[..., :3] - g[..., :3]).abs().sum(-1) + q_err + (p[..., 7:] - g[..., 7:]).abs().sum(-1)).mean()
    err = (pred["depth"][..., 0].float() - batch["depth"]).abs()
    conf = pred["depth_conf"].float()
    return POSE_WEIGHT * pose + err.mean() + (conf * err.detach() - 0.1 * torch.log(conf)).mean()


# -- evaluation ---------------------------------------------------------------------------------------


@torch.no_grad()
def evaluate(model, scenes: list[dict]) -> dict:
    """Every metric of examples/metrics.py for `model` on each held-out sequence (all its frames), averaged."""
    model.eval()
    rows = []
    for seq in scenes:
        batch = targets(seq, torch.arange(len(seq["images"])))
        out = model(batch["images"][None])
        extr, K = cameras(out["pose_enc"][0].double(), H, W)
        depth = out["depth"][0, ..., 0].double()
        gt_K = seq["intrinsics"].expand(len(depth), 3, 3)
        row = {
            **metrics.pose_metrics(extr, batch["extrinsics"]),
            **metrics.pair_metrics(extr, batch["extrinsics"]),
            **metrics.depth_metrics(depth, batch["depth"]),
            **metrics.point_metrics(
                metrics.unproject(depth, extr, K),
                metrics.unproject(batch["depth"], batch["extrinsics"], gt_K),
                max_points=8000,
            ),
        }
        rows.append({k: v for k, v in row.items() if isinstance(v, (int, float))})
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


# -- training -----------------------------------------------------------------------------------------


def draw(scenes: list[dict], gen: torch.Generator, batch: int, lo: int, hi: int) -> dict:
    """A batch: `batch` scenes, the same random count of frames in lo..hi from each, in order."""
    S = int(torch.randint(lo, hi + 1, (1,), generator=gen))
    items = []
    for k in torch.randint(len(scenes), (batch,), generator=gen).tolist():
        n = len(scenes[k]["images"])
        index = torch.randperm(n, generator=gen)[:S].sort().values
        items.append(targets(scenes[k], index))
    return {key: torch.stack([it[key] for it in items]) for key in items[0]}


def train_dense(model, scenes: list[dict], steps: int, seed: int, log) -> list[float]:
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=LR, weight_decay=0.05)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, finetune.warmup_cosine(max(1, steps // 20), steps))
    model.train()
    losses, start = [], time.time()
    for step in range(steps):
        batch = draw(scenes, gen, 4, 2, 10)
        loss = supervised_loss(model(batch["images"]), batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if step % 100 == 0 or step == steps - 1:
            log(f"  dense step {step:5d}  loss {np.mean(losses[-100:]):.4f}  ({time.time() - start:.0f} s)")
    return losses


def fine_tune(teacher, options: dict, scenes: list[dict], steps: int, seed: int, lora: bool):
    """examples/finetune.py's recipe on the training scenes' frames: a patched copy learns the
    dense teacher's outputs."""
    student = patch_vggt(copy.deepcopy(teacher), **options)
    if lora:
        from peft import LoraConfig, inject_adapter_in_model

        agg = get_aggregator(student)  # adapters in the aggregator only: the recipe's heads stay frozen
        inject_adapter_in_model(LoraConfig(target_modules=["qkv"], r=16, lora_alpha=32), agg)
        for name, p in student.named_parameters():
            p.requires_grad = "lora_" in name
        finetune.set_train(student)
        params = [p for p in student.parameters() if p.requires_grad]
    else:
        params = finetune.freeze_all_but_aggregator(student)
    opt = torch.optim.AdamW(params, lr=1e-3 if lora else 3e-4, weight_decay=0.05)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, finetune.warmup_cosine(max(1, steps // 10), steps))
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        images = draw(scenes, gen, 4, 2, 10)["images"]
        with torch.no_grad():
            target = teacher(images)
        loss, _ = finetune.distill_loss(student(images), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
    return student.eval()


# -- main -----------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-scenes", type=int, default=320)
    ap.add_argument("--test-scenes", type=int, default=16)
    ap.add_argument("--frames", type=int, default=12, help="frames per scene (default 12)")
    ap.add_argument("--steps", type=int, default=3000, help="dense training steps (default 3000)")
    ap.add_argument(
        "--finetune-steps", type=int, default=100, help="fine-tuning steps per variant and mode (default 100)"
    )
    ap.add_argument("--variants", default=",".join(PATCH_OPTIONS), help="comma list of: " + ", ".join(PATCH_OPTIONS))
    ap.add_argument("--no-lora", action="store_true", help="skip the LoRA fine-tunes")
    ap.add_argument(
        "--quick", action="store_true", help="a smoke run: 24 scenes, 6 frames, 40 steps, 5 fine-tuning steps"
    )
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument(
        "--work",
        default=os.path.join(os.path.expanduser("~"), ".cache", "flash_descriptor_attn"),
        help="where the trained dense weights are kept and reused",
    )
    ap.add_argument(
        "--out",
        default=os.path.join(tempfile.gettempdir(), "flash_descriptor_attn", "accuracy"),
        help="folder for accuracy.csv / .png / .json (default: outside the repository, in the system's temp dir; "
        "the committed figures: --out benchmarks)",
    )
    args = ap.parse_args(argv)
    if args.quick:
        args.train_scenes, args.test_scenes, args.frames, args.steps, args.finetune_steps = 24, 3, 6, 40, 5
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in PATCH_OPTIONS]
    if unknown:
        ap.error(f"unknown variants {unknown}; expected some of {list(PATCH_OPTIONS)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    lora = not args.no_lora
    if lora:
        try:
            import peft  # noqa: F401
        except ImportError:
            print("peft is not installed (pip install peft): no LoRA rows", file=sys.stderr)
            lora = False
    log = lambda *a: print(*a, flush=True)  # noqa: E731
    t_start = time.time()

    def sequences(first: int, count: int) -> list[dict]:
        out = []
        for i in range(first, first + count):
            seq = render_sequence(args.seed, i, args.frames)
            out.append(
                {
                    k: torch.from_numpy(np.asarray(v)).float()
                    if k == "images"
                    else torch.from_numpy(np.asarray(v)).double()
                    for k, v in seq.items()
                }
            )
        return out

    log(
        f"rendering {args.train_scenes} training and {args.test_scenes} held-out scenes "
        f"of {args.frames} frames at {W}x{H}"
    )
    train = sequences(0, args.train_scenes)
    test = sequences(10**6, args.test_scenes)
    for seq in train:  # training tensors in float32 (targets() keeps the dtype it is given)
        for k in ("depth", "extrinsics", "intrinsics", "points"):
            seq[k] = seq[k].float()
    log(f"  done in {time.time() - t_start:.0f} s")

    # the cache key of the trained weights: bump `version` with any change to the scenes or to the training
    config = dict(
        MODEL, seed=args.seed, train_scenes=args.train_scenes, frames=args.frames, steps=args.steps, version=1
    )
    key = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:12]
    path = os.path.join(args.work, f"accuracy_dense_{key}.pt")
    torch.manual_seed(args.seed)
    dense = tiny_vggt(**MODEL)
    t_train = time.time()
    if os.path.exists(path):
        dense.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        with open(path + ".json") as f:
            trained = json.load(f)
        log(f"trained dense weights from {path} (trained in {trained['train_seconds']:.0f} s by an earlier run)")
    else:
        log(f"training the dense model ({sum(p.numel() for p in dense.parameters()):,} parameters, {args.steps} steps)")
        losses = train_dense(dense, train, args.steps, args.seed, log)
        trained = dict(
            train_seconds=time.time() - t_train,
            machine=describe_machine(),
            loss_first_100=float(np.mean(losses[:100])),
            loss_last_100=float(np.mean(losses[-100:])),
        )
        os.makedirs(args.work, exist_ok=True)
        torch.save(dense.state_dict(), path)
        with open(path + ".json", "w") as f:
            json.dump(trained, f)
        log(f"  trained in {trained['train_seconds']:.0f} s; saved to {path}")
    train_seconds = trained["train_seconds"]
    dense.eval().requires_grad_(False)

    rows = []

    def record(variant: str, mode: str, model) -> None:
        t0 = time.time()
        m = evaluate(model, test)
        rows.append(dict(variant=variant, mode=mode, **m, eval_seconds=time.time() - t0))
        log(
            f"  {variant:24s} {mode:10s} APE {m['ape']:.4f}  ARE {m['are']:6.2f}  AUC@30 {m['auc@30']:.3f}  "
            f"AbsRel {m['abs_rel']:.4f}  tau {m['tau_1_25']:.3f}  CD {m['chamfer']:.4f}  NC {m['nc']:.3f}"
        )

    log("held-out evaluation (mean over scenes)")
    torch.manual_seed(args.seed)
    record("untrained", "initial", tiny_vggt(**MODEL).eval())  # what the training bought: the same model before it
    record("dense", "trained", dense)
    # how much the model uses other frames at all: every global block attends within its own frame
    record("no global attention", "zero-shot", patch_vggt(copy.deepcopy(dense), layers=(), other_layers="frame").eval())
    for i, name in enumerate(names):
        zero = patch_vggt(copy.deepcopy(dense), **PATCH_OPTIONS[name]).eval()
        record(name, "zero-shot", zero)
        for mode in ("aggregator", "lora") if lora else ("aggregator",):
            student = fine_tune(
                dense, PATCH_OPTIONS[name], train, args.finetune_steps, args.seed + 1 + i, lora=mode == "lora"
            )
            record(name, f"ft-{mode}", student)
    total = time.time() - t_start

    os.makedirs(args.out, exist_ok=True)
    write_csv(os.path.join(args.out, "accuracy.csv"), rows)
    variants = {}  # each variant's patch_vggt options, as JSON has them (a range of layers as a list)
    for n in names:
        variants[n] = {k: list(v) if isinstance(v, range) else v for k, v in PATCH_OPTIONS[n].items()}
    with open(os.path.join(args.out, "accuracy.json"), "w") as f:
        json.dump(
            dict(
                machine=describe_machine(),
                seed=args.seed,
                config=config,
                trained=trained,
                variants=variants,
                train_seconds=train_seconds,
                total_seconds=total,
                finetune_steps=args.finetune_steps,
                rows=rows,
            ),
            f,
            indent=1,
        )
    plt = pyplot()
    if plt is not None:
        fig, axes = plt.subplots(1, 3, figsize=(15, 4))
        modes = sorted(
            {r["mode"] for r in rows if r["variant"] in names}, key=["zero-shot", "ft-aggregator", "ft-lora"].index
        )
        for ax, key, label in zip(
            axes, ("ape", "abs_rel", "chamfer"), ("APE (aligned)", "depth Abs Rel", "Chamfer distance")
        ):
            x = np.arange(len(names))
            for j, mode in enumerate(modes):
                ax.bar(
                    x + (j - (len(modes) - 1) / 2) * 0.25,
                    [next(r[key] for r in rows if r["variant"] == n and r["mode"] == mode) for n in names],
                    0.25,
                    label=mode,
                )
            ax.axhline(rows[1][key], color="k", ls="--", label="dense")
            ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
            ax.set_title(label)
        axes[0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(os.path.join(args.out, "accuracy.png"), dpi=110)
    log(f"wrote {os.path.join(args.out, 'accuracy.csv')} ({len(rows)} rows); total {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
