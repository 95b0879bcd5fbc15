"""What descriptor attention costs a trained model that needs the other views, and what fine-tuning recovers.

Every other accuracy statement of the project is an equality with the official code or with dense
attention at r = 1. This benchmark measures what the patch *changes*, on scenes whose depth exists
only across views: it renders them with exact ground truth (numpy), trains the reference VGGT
(tests/reference_vggt.py) dense on them, then measures on held-out scenes:
  - dense: the trained model as it is; a control: every global block restricted to its own frame
    (what the model can do without the other views);
  - zero-shot: the same weights patched with each variant (below), no training;
  - fine-tuned: each patched variant after a fixed budget of steps of examples/finetune.py's recipe
    (the dense model as the teacher, its distillation loss, AdamW, warm-up + cosine, clipping at
    1.0, encoder and heads frozen), once training the whole aggregator and once a PEFT LoRA (rank 16
    on the qkv of every aggregator attention, the adapters alone train; skipped without peft), with
    the held-out error every --curve-every steps (the learning curve).

    python benchmarks/accuracy.py --out benchmarks         # 40 min on 2 cores (24 of them training): the figures
    python benchmarks/accuracy.py --quick --out /tmp/acc   # 2 minutes: a smoke run (sizes below)

Scenes: random-dot planes. Each sequence is one plane at depth d, uniform in [1, 3] metres, along
the first camera's optical axis, tilted by up to TILT degrees about a random axis (0: fronto-parallel,
what the committed model learns). Its texture is painted in the first camera's image space (value
noise: random colours on a grid of CELL = 14 pixels there, one patch, bilinear between) and projected
onto the plane, so that every frame, on its own, is the same kind of noise at every depth and slant:
no scale, shading, perspective or texture-gradient cue. The camera translates sideways by a fixed
BASELINE (0.16 m) per frame, without rotating (focal 112 px at 112 x 84 pixels: a disparity of 6 to
18 pixels per frame step), so depth follows only from how the texture moves between views.
Rendered with 2 x 2 supersampling; depth (along the optical axis) at the pixel centres. Targets are
metric (no normalisation: the baseline fixes the scale), and the error this benchmark is built on is
metric depth Abs Rel, mean |d - d*| / d* with no median scaling (a single frame cannot do better
than the constant prediction, about 0.28); VGGT's median-scaled Abs Rel (examples/metrics.py) is
reported beside it and measures the slant alone.

Model and training. tiny_vggt(img_size=112, embed_dim=64, depth=4, num_heads=4, init_values=0.1,
conv patch embedding, depth head only): 4 frame + 4 global blocks, 14-pixel patches (an 8 x 6 patch
grid). Loss: L1 on log depth + VGGT's aleatoric confidence term on the detached error (conf * |err|
- 0.1 log conf), so the depth confidence the fine-tune weights by means something. AdamW lr 1e-3,
warm-up + cosine, clipping 1.0, batches of 4 sequences of FRAMES frames. Everything is seeded
(--seed): the script regenerates the same weights (saved to --work with their training record,
reused when the configuration matches).

Variants (patch_vggt options on the 4 global blocks; at 3 frames the paper's keyframe rule, one per
200 frames, gives none, so the paper rows have no keyframes):
  paper r=2 / r=4 / r=8: the paper preset at three ratios (r = 8 leaves one descriptor per frame);
  paper r=4 nearest / area: other resizes at r = 4 (area is average pooling);
  full: the paper preset with keyframes on (a k-means keyframe per 2 frames), the paper's
      full model of its auxiliary-token ablation (1 of 3 frames); full w/o first frame / w/o special tokens: one
      anchor removed; full w/o keyframes is the paper r=4 row;
  release: r = 3, nearest, descriptor attention in global block 2 and frame attention in the
      others (the release's blocks 9-19 of 24 scaled to 4: block 2, as benchmarks/_common.preset_options does);
  release-stream: the streaming-equivalent training mode (chunks of 2 frames attend to their own
      and the earlier chunks' descriptors; the release's other options).

What it found (benchmarks/RESULTS.md, section 8): dense 0.028 metric Abs Rel against 0.260 for the
control; the paper preset at r = 4 0.167 zero-shot, 0.15 after 120 fine-tuning steps; with a
full-resolution keyframe 0.036 zero-shot, dense's error after fine-tuning.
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
from _common import REPO_ROOT, VGGT_1B, VGGT_1B_IMAGE, describe_machine, preset_options, pyplot, write_csv

sys.path.insert(0, os.path.join(REPO_ROOT, "examples"))

import finetune  # noqa: E402  (examples/finetune.py: the fine-tuning recipe)
import flops  # noqa: E402  (benchmarks/flops.py: the FLOP count of the plot's second axis)
import metrics  # noqa: E402  (examples/metrics.py)
from reference_vggt import tiny_vggt  # noqa: E402

from patch_vggt import get_aggregator, patch_vggt  # noqa: E402

H, W = 84, 112
FOCAL = 112.0  # pixels; the principal point is the image centre
BASELINE = 0.16  # metres the camera moves sideways per frame
CELL = 14.0  # the texture's cell size (value noise: colours at the corners, bilinear between) in frame 0's pixels
TILT = 0.0  # the plane's largest tilt from fronto-parallel, degrees
FRAMES = 3  # frames per sequence
DEPTHS = (1.0, 3.0)  # the plane's depth on the first camera's optical axis, uniform in this range
LR = 1e-3  # peak learning rate of the dense training
DEPTH = 4  # frame + global blocks
MODEL = dict(
    img_size=W, embed_dim=64, depth=DEPTH, num_heads=4, init_values=0.1, enable_camera=False, enable_point=False
)
_PAPER = dict(preset="paper")
_FULL = dict(preset="paper", keyframe_every=2)
VARIANTS = {  # name -> patch_vggt options on the DEPTH-layer model
    "no global attention": dict(layers=(), other_layers="frame"),  # the control
    "paper r=2": dict(_PAPER, ratio=2),
    "paper r=4": _PAPER,
    "paper r=8": dict(_PAPER, ratio=8),
    "paper r=4 nearest": dict(_PAPER, resize="nearest"),
    "paper r=4 area": dict(_PAPER, resize="area"),
    "full": _FULL,
    "full w/o first frame": dict(_FULL, first_frame=False),
    "full w/o special tokens": dict(_FULL, special_tokens=False),
    "release": preset_options("release", DEPTH),
    "release-stream": dict(preset_options("release-stream", DEPTH), chunk_size=2),
}
CONTROL = "no global attention"


# -- scenes ----------------------------------------------------------------------------------------


def render_sequence(seed: int, index: int, frames: int = FRAMES, tilt: float = TILT, plane=None) -> dict:
    """One sequence of a random-dot plane (module docstring): images (S, 3, H, W) float32 in [0, 1], depth (S, H, W),
    the plane (normal n, offset c: n . X = c in the first camera's frame), the camera centres (S, 3). plane: (depth,
    unit normal) instead of the drawn ones (the same texture: the tests)."""
    rng = np.random.default_rng([seed, index])
    d = rng.uniform(*DEPTHS)
    axis = rng.uniform(0, 2 * math.pi)
    theta = math.radians(rng.uniform(0, tilt))
    normal = np.array([math.sin(theta) * math.cos(axis), math.sin(theta) * math.sin(axis), math.cos(theta)])
    if plane is not None:
        d, normal = plane[0], np.asarray(plane[1], dtype=np.float64)
    offset = normal[2] * d  # the plane holds (0, 0, d)
    texture = rng.random((96, 96, 3))  # cells, wrapped
    centres = np.stack([np.arange(frames) * BASELINE, np.zeros(frames), np.zeros(frames)], -1)

    def cast(centre, u, v):
        """Depth and first-camera pixel coordinates of the plane point seen at pixels (u, v) from `centre`."""
        rays = np.stack([(u - W / 2) / FOCAL, (v - H / 2) / FOCAL, np.ones_like(u)], -1)  # z = 1: t is the depth
        t = (offset - centre @ normal) / (rays @ normal)
        X = centre + t[..., None] * rays
        return t, FOCAL * X[..., 0] / X[..., 2] + W / 2, FOCAL * X[..., 1] / X[..., 2] + H / 2

    offsets = (np.arange(2) + 0.5) / 2 - 0.5
    vs, us = np.meshgrid(
        (np.arange(H)[:, None] + offsets).ravel(), (np.arange(W)[:, None] + offsets).ravel(), indexing="ij"
    )
    v0, u0 = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    images, depth = [], []
    for c in centres:
        _, pu, pv = cast(c, us, vs)
        gu, gv = pu / CELL, pv / CELL
        i, j = np.floor(gu).astype(np.int64), np.floor(gv).astype(np.int64)
        fu, fv = (gu - i)[..., None], (gv - j)[..., None]

        def at(a, b):
            return texture[b % 96, a % 96]

        colour = (at(i, j) * (1 - fu) + at(i + 1, j) * fu) * (1 - fv) + (
            at(i, j + 1) * (1 - fu) + at(i + 1, j + 1) * fu
        ) * fv
        images.append(colour.reshape(H, 2, W, 2, 3).mean((1, 3)))
        depth.append(cast(c, u0, v0)[0])
    return dict(
        images=np.stack(images).transpose(0, 3, 1, 2).astype(np.float32),
        depth=np.stack(depth),
        normal=normal,
        offset=offset,
        centres=centres,
    )


def supervised_loss(pred: dict, depth: torch.Tensor) -> torch.Tensor:
    """L1 on log depth + VGGT's confidence term (conf * |err|.detach() - 0.1 log conf)."""
    err = (torch.log(pred["depth"][..., 0].float()) - torch.log(depth)).abs()
    conf = pred["depth_conf"].float()
    return err.mean() + (conf * err.detach() - 0.1 * torch.log(conf)).mean()


# -- evaluation ---------------------------------------------------------------------------------------


@torch.no_grad()
def evaluate(model, scenes: list[dict]) -> dict:
    """Metric Abs Rel (no scaling), tau < 1.25 (metric) and VGGT's median-scaled Abs Rel of `model` on the held-out
    sequences, averaged over them."""
    model.eval()
    rows = []
    for seq in scenes:
        pred = model(seq["images"][None])["depth"][0, ..., 0].double()
        ref = seq["depth"]
        ratio = torch.maximum(pred / ref, ref / pred)
        rows.append(
            dict(
                abs_rel=float(((pred - ref).abs() / ref).mean()),
                tau_1_25=float((ratio < 1.25).double().mean()),
                abs_rel_median_scaled=metrics.depth_metrics(pred, ref)["abs_rel"],
            )
        )
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


# -- training -----------------------------------------------------------------------------------------


def draw(scenes: list[dict], gen: torch.Generator, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A batch of `batch` training sequences: images (B, S, 3, H, W), depth (B, S, H, W)."""
    picks = torch.randint(len(scenes), (batch,), generator=gen).tolist()
    return torch.stack([scenes[k]["images"] for k in picks]), torch.stack([scenes[k]["depth"] for k in picks])


def train_dense(model, scenes: list[dict], steps: int, seed: int, log) -> list[float]:
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=LR, weight_decay=0.05)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, finetune.warmup_cosine(max(1, steps // 20), steps))
    model.train()
    losses, start = [], time.time()
    for step in range(steps):
        images, depth = draw(scenes, gen, 4)
        loss = supervised_loss(model(images), depth)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if step % 100 == 0 or step == steps - 1:
            log(f"  dense step {step:5d}  loss {np.mean(losses[-100:]):.4f}  ({time.time() - start:.0f} s)")
    return losses


def fine_tune(teacher, options: dict, scenes: list[dict], test: list[dict], steps: int, seed: int, lora: bool, every):
    """examples/finetune.py's recipe on the training scenes: a patched copy learns the dense teacher's outputs.
    Returns the student and its learning curve (held-out metric Abs Rel every `every` steps, step 0 included). Seeded
    by `seed` alone (the LoRA initialisation and the batches), so that a run of some variants repeats their rows."""
    torch.manual_seed(seed)
    student = patch_vggt(copy.deepcopy(teacher), **options)
    if lora:
        from peft import LoraConfig, inject_adapter_in_model

        agg = get_aggregator(student)  # adapters in the aggregator only: the recipe's heads stay frozen
        inject_adapter_in_model(LoraConfig(target_modules=["qkv"], r=16, lora_alpha=32), agg)
        for name, p in student.named_parameters():
            p.requires_grad = "lora_" in name
        params = [p for p in student.parameters() if p.requires_grad]
    else:
        params = finetune.freeze_all_but_aggregator(student)
    opt = torch.optim.AdamW(params, lr=1e-3 if lora else 3e-4, weight_decay=0.05)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, finetune.warmup_cosine(max(1, steps // 10), steps))
    gen = torch.Generator().manual_seed(seed)
    curve = []
    for step in range(steps + 1):
        if step % every == 0 or step == steps:
            curve.append(dict(step=step, abs_rel=evaluate(student, test)["abs_rel"]))
            finetune.set_train(student)
        if step == steps:
            break
        images, _ = draw(scenes, gen, 4)
        with torch.no_grad():
            target = teacher(images)
        loss, _ = finetune.distill_loss(student(images), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
    return student.eval(), curve


# -- what the rows say -----------------------------------------------------------------------------------


def recovered(rows: list[dict], key: str = "abs_rel") -> list[dict]:
    """For every variant with a zero-shot row: its gap to dense and the fraction of it each fine-tune recovers,
    (zero-shot - fine-tuned) / (zero-shot - dense); None where the gap is below a tenth of dense's error (nothing to
    recover: the fraction would be noise over noise)."""
    dense = next(r[key] for r in rows if r["variant"] == "dense")
    out = []
    for zero in (r for r in rows if r["mode"] == "zero-shot"):
        gap = zero[key] - dense
        row = dict(variant=zero["variant"], dense=dense, zero_shot=zero[key], gap=gap)
        for ft in (r for r in rows if r["variant"] == zero["variant"] and r["mode"].startswith("ft-")):
            row[ft["mode"]] = ft[key]
            row[f"{ft['mode']} recovered"] = (zero[key] - ft[key]) / gap if gap > 0.1 * dense else None
        out.append(row)
    return out


def flop_ratio(ratio: int) -> float:
    """Dense VGGT-1B's FLOPs over the paper preset's at ratio r, 1000 frames of 392 x 518 (benchmarks/flops.py)."""
    H1, W1 = VGGT_1B_IMAGE
    dense = flops.analytic(VGGT_1B, 1000, H1, W1)["total"]
    patched = flops.analytic(VGGT_1B, 1000, H1, W1, modes=["descriptor"] * VGGT_1B["depth"], ratio=ratio)["total"]
    return dense / patched


def plot(rows: list[dict], curves: list[dict], path: str) -> bool:
    """Left: metric Abs Rel against r (dense at r = 1, zero-shot and fine-tuned), the FLOP ratio on a second axis, like
    the paper's Fig. 9; right: the fine-tuning curves."""
    plt = pyplot()
    if plt is None:
        return False

    def value(variant, mode):
        return next(r["abs_rel"] for r in rows if r["variant"] == variant and r["mode"] == mode)

    fig, (ax, ax_c) = plt.subplots(1, 2, figsize=(13, 4.5))
    ratios = [2, 4, 8]
    modes = sorted(
        {r["mode"] for r in rows if r["variant"] == "paper r=4"}, key=["zero-shot", "ft-aggregator", "ft-lora"].index
    )
    dense = value("dense", "trained")
    for mode, marker in zip(modes, "osd"):
        ax.plot([1] + ratios, [dense] + [value(f"paper r={r}", mode) for r in ratios], marker=marker, label=mode)
    ax.axhline(value(CONTROL, "zero-shot"), color="grey", ls=":", label="control (own frame only)")
    ax.set_xscale("log", base=2)
    ax.set_xticks([1] + ratios, ["1 (dense)"] + [str(r) for r in ratios])
    ax.set_xlabel("compression ratio r (paper preset)")
    ax.set_ylabel("held-out depth Abs Rel (metric)")
    ax.legend(fontsize=8, loc="upper left")
    twin = ax.twinx()
    twin.plot([1] + ratios, [1.0] + [flop_ratio(r) for r in ratios], color="k", ls="--", marker="x")
    twin.set_ylabel("FLOP reduction vs dense (VGGT-1B, 1000 frames)", fontsize=8)
    colours = plt.get_cmap("tab20").colors
    for k, name in enumerate(dict.fromkeys(c["variant"] for c in curves)):  # a colour per variant, a style per mode
        for mode, ls in (("ft-aggregator", "-"), ("ft-lora", "--")):
            pts = [c for c in curves if c["variant"] == name and c["mode"] == mode]
            if pts:
                label = name if mode == "ft-aggregator" else None
                ax_c.plot([p["step"] for p in pts], [p["abs_rel"] for p in pts], ls=ls, color=colours[k], label=label)
    ax_c.axhline(dense, color="k", ls=":", label="dense")
    ax_c.set_xlabel("fine-tuning step (solid: whole aggregator, dashed: LoRA)")
    ax_c.set_ylabel("held-out depth Abs Rel (metric)")
    ax_c.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return True


# -- main -----------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-scenes", type=int, default=400)
    ap.add_argument("--test-scenes", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5000, help="dense training steps (default 5000)")
    ap.add_argument("--finetune-steps", type=int, default=120, help="fine-tuning steps per variant and mode")
    ap.add_argument("--curve-every", type=int, default=20, help="held-out error every N fine-tuning steps")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma list of: " + ", ".join(VARIANTS))
    ap.add_argument("--no-lora", action="store_true", help="skip the LoRA fine-tunes")
    ap.add_argument("--quick", action="store_true", help="a smoke run: 8 scenes, 20 steps, 4 fine-tuning steps")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument(
        "--work",
        default=os.path.join(os.path.expanduser("~"), ".cache", "flash_descriptor_attn"),
        help="where the trained dense weights are kept and reused",
    )
    ap.add_argument(
        "--out",
        default=os.path.join(tempfile.gettempdir(), "flash_descriptor_attn", "accuracy"),
        help="folder for accuracy.csv, accuracy_curves.csv, accuracy.json, accuracy.png (default: the system's temp "
        "dir; the committed figures: --out benchmarks)",
    )
    args = ap.parse_args(argv)
    if args.quick:
        args.train_scenes, args.test_scenes, args.steps, args.finetune_steps, args.curve_every = 8, 2, 20, 4, 2
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; expected some of {list(VARIANTS)}")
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

    def sequences(first: int, count: int, dtype) -> list[dict]:
        out = []
        for i in range(first, first + count):
            seq = render_sequence(args.seed, i)
            out.append(dict(images=torch.from_numpy(seq["images"]), depth=torch.from_numpy(seq["depth"]).to(dtype)))
        return out

    log(f"rendering {args.train_scenes} training and {args.test_scenes} held-out scenes of {FRAMES} frames at {W}x{H}")
    train = sequences(0, args.train_scenes, torch.float32)
    test = sequences(10**6, args.test_scenes, torch.float64)
    log(f"  done in {time.time() - t_start:.0f} s")

    # the cache key of the trained weights: bump `version` with any change to the scenes or to the training
    scenes = dict(focal=FOCAL, baseline=BASELINE, cell=CELL, tilt=TILT, frames=FRAMES, depths=DEPTHS, lr=LR)
    config = dict(MODEL, **scenes, seed=args.seed, train_scenes=args.train_scenes, steps=args.steps, version=2)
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
            loss_curve=[float(np.mean(losses[i : i + 100])) for i in range(0, len(losses), 100)],
        )
        os.makedirs(args.work, exist_ok=True)
        torch.save(dense.state_dict(), path)
        with open(path + ".json", "w") as f:
            json.dump(trained, f)
        log(f"  trained in {trained['train_seconds']:.0f} s; saved to {path}")
    dense.eval().requires_grad_(False)

    rows, curves = [], []

    def record(variant: str, mode: str, model) -> None:
        t0 = time.time()
        m = evaluate(model, test)
        rows.append(dict(variant=variant, mode=mode, **m, eval_seconds=time.time() - t0))
        log(
            f"  {variant:24s} {mode:14s} Abs Rel {m['abs_rel']:.4f}  tau {m['tau_1_25']:.3f}  "
            f"median-scaled Abs Rel {m['abs_rel_median_scaled']:.4f}"
        )

    def seed(name: str) -> int:  # a variant's fine-tuning seed: the same whichever variants run with it
        return args.seed + 1 + list(VARIANTS).index(name)

    log("held-out evaluation (mean over scenes)")
    torch.manual_seed(args.seed)
    record("untrained", "initial", tiny_vggt(**MODEL).eval())  # what the training bought: the same model before it
    record("dense", "trained", dense)
    for name in names:
        record(name, "zero-shot", patch_vggt(copy.deepcopy(dense), **VARIANTS[name]).eval())
        for mode in ("aggregator", "lora") if lora else ("aggregator",):
            student, curve = fine_tune(
                dense,
                VARIANTS[name],
                train,
                test,
                args.finetune_steps,
                seed(name),
                mode == "lora",
                args.curve_every,
            )
            curves += [dict(variant=name, mode=f"ft-{mode}", **point) for point in curve]
            record(name, f"ft-{mode}", student)
    total = time.time() - t_start
    summary = recovered(rows)
    for s in summary:
        fts = "  ".join(
            f"{m} {s[m]:.4f} (recovers {s[m + ' recovered']:.0%})"
            if s[m + " recovered"] is not None
            else f"{m} {s[m]:.4f}"
            for m in ("ft-aggregator", "ft-lora")
            if m in s
        )
        log(f"  {s['variant']:24s} zero-shot {s['zero_shot']:.4f} (gap {s['gap']:+.4f})  {fts}")

    os.makedirs(args.out, exist_ok=True)
    write_csv(os.path.join(args.out, "accuracy.csv"), rows)
    write_csv(os.path.join(args.out, "accuracy_curves.csv"), curves)
    variants = {n: {k: list(v) if isinstance(v, range) else v for k, v in VARIANTS[n].items()} for n in names}
    record_ = dict(
        machine=describe_machine(),
        seed=args.seed,
        config=config,
        trained=trained,
        variants=variants,
        train_seconds=trained["train_seconds"],
        total_seconds=total,
        finetune_steps=args.finetune_steps,
        rows=rows,
        recovered=summary,
    )
    with open(os.path.join(args.out, "accuracy.json"), "w") as f:
        json.dump(record_, f, indent=1)
    if "paper r=2" in names and "paper r=4" in names and "paper r=8" in names:
        plot(rows, curves, os.path.join(args.out, "accuracy.png"))
    log(f"wrote {os.path.join(args.out, 'accuracy.csv')} ({len(rows)} rows); total {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
