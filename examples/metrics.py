"""Reconstruction metrics: cameras, depth and point clouds of a prediction against a reference.

The metrics of FlashVGGT's tables (its sec. 4 and supplementary), in the protocols they come from;
the paper names them without formulas, so each definition is written down here. numpy for the
arithmetic (float64), torch only for the chunked nearest-neighbour search. Copy this file freely:
it imports nothing else from this project.

Conventions. Extrinsics are camera-from-world [R | t] (S, 3, 4) or (S, 4, 4), OpenCV axes, as
VGGT's pose encoding gives them (examples/reconstruct.py's `cameras`); a camera's centre is
c = -R^T t. Angles are in degrees. Identical inputs give exactly 0 for every error and exactly 1
for every accuracy (the alignment of two identical sets is the identity, exactly).

Cameras (long sequences: the evo / CUT3R protocol; the prediction's scale and frame are arbitrary):
  - the prediction is aligned to the reference by the Sim(3) (s, Q, u) that best maps its camera
    centres onto the reference's in least squares (Umeyama 1991, with scale);
  - APE: root mean square of |c_ref - (s Q c_pred + u)| over frames (absolute trajectory error);
  - ARE: mean over frames of the angle between the reference's and the aligned prediction's
    camera-to-world rotations;
  - RPE-trans / RPE-rot: for consecutive frames, the relative motions (camera-to-world)
    A_i^-1 A_{i+1} of the reference and of the prediction (translations scaled by s); RPE-trans is
    the root mean square of the difference of their translations, RPE-rot the mean angle between
    their rotations.
Cameras (short sequences: VGGT's / PoseDiffusion's protocol, every pair i < j, no alignment needed:
both are invariant to a similarity of the world):
  - relative extrinsic E_j E_i^-1 of each pair (default, convention="i_to_j": the motion from camera
    i's coordinates to camera j's; its translation is camera i's centre seen from camera j), or
    E_i E_j^-1 (convention="vggt": what VGGT's released evaluation, evaluation/test_co3d.py's
    se3_to_relative_pose_error, computes for its pairs i < j: camera j's centre seen from camera i);
    rotation error: the angle between the reference's and the prediction's relative rotations;
    translation error: the angle between their relative translations' directions, folded to
    [0, 90] (the sign of a direction is ambiguous);
  - the two conventions give the same rotation error for every pair (the relative rotations are
    each other's transposes: R_j R_i^T and R_i R_j^T), hence the same RRA. Their translation errors
    are equal for a pair whose relative rotation is exact and otherwise differ by at most that
    pair's rotation error (|delta| <= rotation error), so RTA and AUC can differ. Expressing both
    trajectories with the first camera at the identity changes neither convention (both are
    invariant to a similarity of the world) and does not make them agree: pass convention="vggt"
    to compare with numbers from VGGT's evaluation;
  - RRA@t / RTA@t: the fraction of pairs whose rotation / translation error is below t degrees
    (t = 5, 15, 30);
  - AUC@30: the area under the accuracy-threshold curve of max(rotation, translation error) up to
    30 degrees: the mean over k = 1..30 of the fraction of pairs whose error is below k (one-degree
    bins, as VGGT's evaluation computes it).
Depth (video depth protocol: one scale per sequence):
  - the prediction is scaled by s = median(reference) / median(prediction) over the valid pixels of
    the whole sequence (valid: both finite and > 0);
  - Abs Rel: the mean of |s d - d_ref| / d_ref; tau < 1.25: the fraction of pixels with
    max(s d / d_ref, d_ref / (s d)) < 1.25.
Point clouds (the DUSt3R / Spann3R / CUT3R protocol):
  - the prediction is aligned to the reference by the Sim(3) that maps its points onto the
    reference's corresponding points (same pixel) in least squares, on the sample below; the
    published protocols align unordered clouds with Umeyama and ICP, pixel correspondences make
    ICP unnecessary here;
  - Acc: the mean distance from each predicted point to the nearest reference point; Comp: the
    mean distance from each reference point to the nearest predicted point; Chamfer: (Acc + Comp) / 2;
  - NC (normal consistency): the mean of |n . n_nearest| taken both ways (prediction to reference and
    back), averaged; normals from the point maps' pixel grid (the cross product of the right and the
    lower neighbour's differences);
  - NC over the sampled pixels whose normal is defined in both maps (its neighbours valid);
  - on a sample: at most `max_points` pixels valid in both (a seeded uniform draw, the same pixels in
    both clouds), searched in chunks of `chunk` queries, so a 1000-frame sequence takes memory for
    the sample only.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = [
    "umeyama",
    "rotation_angle",
    "camera_centres",
    "pose_metrics",
    "pair_metrics",
    "depth_metrics",
    "point_metrics",
    "point_normals",
    "unproject",
    "nearest_distances",
]


def _array(x, name: str, shape_tail: tuple | None = None) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().double().numpy()
    x = np.asarray(x, dtype=np.float64)
    if shape_tail is not None and (
        x.ndim < len(shape_tail)
        or any(t is not None and a != t for a, t in zip(x.shape[-len(shape_tail) :], shape_tail))
    ):
        raise ValueError(
            f"{name} must have shape (..., {', '.join('*' if t is None else str(t) for t in shape_tail)}), "
            f"got {x.shape}"
        )
    return x


def _same_shape(a: np.ndarray, b: np.ndarray, what: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{what}: the prediction has shape {a.shape}, the reference {b.shape}")


# -- alignment and angles --------------------------------------------------------------------------


def umeyama(src, dst, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising sum_i |dst_i - (s R src_i + t)|^2 over (N, 3) point sets (Umeyama 1991).
    Identical sets give the identity exactly; fewer than 3 points, or points on one line, keep R
    determined only up to what they constrain (the SVD's choice)."""
    src, dst = _array(src, "src", (3,)), _array(dst, "dst", (3,))
    _same_shape(src, dst, "umeyama")
    src, dst = src.reshape(-1, 3), dst.reshape(-1, 3)
    if np.array_equal(src, dst):
        return 1.0, np.eye(3), np.zeros(3)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        sign[2, 2] = -1.0
    R = U @ sign @ Vt
    var = (xs * xs).sum() / len(src)
    s = float((D * np.diag(sign)).sum() / var) if with_scale and var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def rotation_angle(A, B) -> np.ndarray:
    """Angle in degrees between rotations A and B (..., 3, 3): 2 asin(|A - B|_F / sqrt 8), which is
    exact at 0 and precise for small angles (unlike acos of the trace)."""
    A, B = _array(A, "A", (3, 3)), _array(B, "B", (3, 3))
    norm = np.sqrt(((A - B) ** 2).sum(axis=(-2, -1)))
    return np.degrees(2.0 * np.arcsin(np.minimum(1.0, norm / math.sqrt(8.0))))


def _vector_angle(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle in degrees between (..., 3) vectors: 2 atan2(|u' - v'|, |u' + v'|) of the unit vectors."""
    u = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-300)
    v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)
    return np.degrees(2.0 * np.arctan2(np.linalg.norm(u - v, axis=-1), np.linalg.norm(u + v, axis=-1)))


def _extrinsics(E, name: str) -> tuple[np.ndarray, np.ndarray]:
    E = _array(E, name)
    if E.ndim != 3 or E.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"{name} must be camera-from-world extrinsics (S, 3, 4) or (S, 4, 4), got {E.shape}")
    return E[:, :3, :3], E[:, :3, 3]


def camera_centres(extrinsics) -> np.ndarray:
    """(S, 3) camera centres c = -R^T t of camera-from-world extrinsics (S, 3, 4) or (S, 4, 4)."""
    R, t = _extrinsics(extrinsics, "extrinsics")
    return -np.einsum("sji,sj->si", R, t)


# -- cameras -------------------------------------------------------------------------------------


def pose_metrics(pred, ref) -> dict:
    """APE, ARE, RPE-trans, RPE-rot of camera-from-world extrinsics `pred` against `ref` (S, 3|4, 4),
    after the Sim(3) alignment of camera centres (module docstring); with per-frame APE / ARE
    (`ape_per_frame`, `are_per_frame`) and the alignment (`sim3`: s, R, t)."""
    Rp, _ = _extrinsics(pred, "pred")
    Rr, _ = _extrinsics(ref, "ref")
    _same_shape(Rp, Rr, "pose_metrics")
    cp, cr = camera_centres(pred), camera_centres(ref)
    s, Q, u = umeyama(cp, cr) if len(cp) >= 2 else (1.0, np.eye(3), cr[0] - cp[0])
    # camera-to-world rotations and centres, the prediction's aligned; the reference through the same arithmetic (with
    # the identity), so that identical inputs give identical arrays and exactly zero errors
    aligned, cr = s * cp @ Q.T + u, 1.0 * cr @ np.eye(3) + np.zeros(3)
    Wp, Wr = np.einsum("ab,scb->sac", Q, Rp), np.einsum("ab,scb->sac", np.eye(3), Rr)
    ape_frame = np.linalg.norm(cr - aligned, axis=-1)
    are_frame = rotation_angle(Wp, Wr)
    out = dict(
        ape=float(np.sqrt((ape_frame**2).mean())),
        are=float(are_frame.mean()),
        rpe_trans=0.0,
        rpe_rot=0.0,
        ape_per_frame=ape_frame.tolist(),
        are_per_frame=are_frame.tolist(),
        sim3=dict(s=s, R=Q.tolist(), t=u.tolist()),
    )
    if len(cp) >= 2:
        # relative motion A_i^-1 A_{i+1} (camera-to-world A = [W | c]):
        # rotation W_i^T W_{i+1}, translation W_i^T (c_{i+1} - c_i)
        dWp = np.einsum("sji,sjk->sik", Wp[:-1], Wp[1:])
        dWr = np.einsum("sji,sjk->sik", Wr[:-1], Wr[1:])
        dtp = np.einsum("sji,sj->si", Wp[:-1], aligned[1:] - aligned[:-1])
        dtr = np.einsum("sji,sj->si", Wr[:-1], cr[1:] - cr[:-1])
        out["rpe_trans"] = float(np.sqrt((np.linalg.norm(dtp - dtr, axis=-1) ** 2).mean()))
        out["rpe_rot"] = float(rotation_angle(dWp, dWr).mean())
    return out


PAIR_CONVENTIONS = ("i_to_j", "vggt")


def pair_metrics(pred, ref, thresholds=(5, 15, 30), auc_max: int = 30, convention: str = "i_to_j") -> dict:
    """RRA@t, RTA@t (fractions in [0, 1]) and AUC@auc_max over every pair of frames i < j (module
    docstring), with the pair count and the convention. convention: "i_to_j" (default) compares the
    pairs' E_j E_i^-1, "vggt" their E_i E_j^-1 as VGGT's released evaluation does (same RRA; RTA and
    AUC may differ: module docstring)."""
    if convention not in PAIR_CONVENTIONS:
        raise ValueError(f"pair_metrics: convention must be one of {', '.join(PAIR_CONVENTIONS)}, got {convention!r}")
    Rp, tp = _extrinsics(pred, "pred")
    Rr, tr = _extrinsics(ref, "ref")
    _same_shape(Rp, Rr, "pair_metrics")
    S = len(Rp)
    if S < 2:
        raise ValueError(f"pair_metrics needs at least 2 frames, got {S}")
    i, j = np.triu_indices(S, k=1)
    if convention == "vggt":  # E_i E_j^-1: the same formula with the pair's roles swapped
        i, j = j, i

    def relative(R, t):  # E_j E_i^-1: rotation R_j R_i^T, translation t_j - R_j R_i^T t_i
        Rij = np.einsum("pab,pcb->pac", R[j], R[i])
        return Rij, t[j] - np.einsum("pab,pb->pa", Rij, t[i])

    Rij_p, tij_p = relative(Rp, tp)
    Rij_r, tij_r = relative(Rr, tr)
    r_err = rotation_angle(Rij_p, Rij_r)
    t_err = _vector_angle(tij_p, tij_r)
    t_err = np.minimum(t_err, 180.0 - t_err)
    out = {}
    for t in thresholds:
        out[f"rra@{t}"] = float((r_err < t).mean())
        out[f"rta@{t}"] = float((t_err < t).mean())
    worst = np.maximum(r_err, t_err)
    hist, _ = np.histogram(worst, bins=np.arange(auc_max + 1))  # bins [0, 1), ..., [auc_max - 1, auc_max]
    out[f"auc@{auc_max}"] = float(np.cumsum(hist / len(worst)).mean())
    out["pairs"] = int(len(worst))
    out["convention"] = convention
    return out


# -- depth -----------------------------------------------------------------------------------------


def depth_metrics(pred, ref, valid=None) -> dict:
    """Abs Rel and tau < 1.25 of depth maps `pred` against `ref` (S, H, W), the prediction scaled by
    one median ratio for the whole sequence (module docstring); with `scale` and `abs_rel_per_frame`
    (NaN for a frame without valid pixels). `valid` (S, H, W) bool narrows the pixels further (e.g.
    a ground truth's own mask)."""
    pred, ref = _array(pred, "pred"), _array(ref, "ref")
    _same_shape(pred, ref, "depth_metrics")
    if pred.ndim != 3:
        raise ValueError(f"depth maps must be (S, H, W), got {pred.shape}")
    mask = np.isfinite(pred) & np.isfinite(ref) & (pred > 0) & (ref > 0)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        _same_shape(valid, mask, "depth_metrics valid")
        mask &= valid
    if not mask.any():
        raise ValueError("depth_metrics: no pixel is valid (finite and > 0) in both depth maps")
    p, r = pred[mask], ref[mask]
    s = 1.0 if np.array_equal(p, r) else float(np.median(r) / np.median(p))
    rel = np.abs(s * p - r) / r
    ratio = np.maximum(s * p / r, r / (s * p))
    per_frame = []
    counts = mask.reshape(len(mask), -1).sum(1)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    for k in range(len(mask)):
        per_frame.append(float(rel[offsets[k] : offsets[k + 1]].mean()) if counts[k] else float("nan"))
    return dict(abs_rel=float(rel.mean()), tau_1_25=float((ratio < 1.25).mean()), scale=s, abs_rel_per_frame=per_frame)


# -- point clouds ------------------------------------------------------------------------------------


def unproject(depth, extrinsics, intrinsics) -> np.ndarray:
    """Depth (S, H, W), camera-from-world extrinsics (S, 3|4, 4), intrinsics (S, 3, 3) -> world
    points (S, H, W, 3) of the pixel grid u = 0..W-1, v = 0..H-1 (reconstruct.py's), computed in
    float64 a frame at a time and returned in the depth's floating dtype (float32 stays float32)."""
    if isinstance(depth, torch.Tensor):
        depth = depth.detach().cpu().numpy()
    depth = np.asarray(depth)
    if depth.ndim != 3:
        raise ValueError(f"depth must be (S, H, W), got {depth.shape}")
    R, t = _extrinsics(extrinsics, "extrinsics")
    K = _array(intrinsics, "intrinsics", (3, 3))
    S, H, W = depth.shape
    if len(R) != S or len(K) != S:
        raise ValueError(f"unproject: {S} depth maps, {len(R)} extrinsics, {len(K)} intrinsics")
    v, u = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    out = np.empty((S, H, W, 3), dtype=depth.dtype if np.issubdtype(depth.dtype, np.floating) else np.float64)
    for k in range(S):
        cam = pix @ np.linalg.inv(K[k]).T * depth[k].reshape(-1, 1).astype(np.float64)
        out[k] = ((cam - t[k]) @ R[k]).reshape(H, W, 3)  # R^T (x - t), as row vectors
    return out


def point_normals(points, index: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Normals (N, 3), not normalised, at flat pixel indices `index` of point maps (S, H, W, 3), and
    whether each is defined (N,): the cross product of the differences to the right and to the
    lower neighbour (the last column / row uses the left / upper one); undefined where a neighbour
    is not `valid` (default: finite), the map is one pixel wide or high, or the cross product is 0."""
    S, H, W, _ = points.shape
    flat = points.reshape(-1, 3)
    ok_flat = np.isfinite(flat).all(-1) if valid is None else np.asarray(valid, dtype=bool).reshape(-1)
    s, rem = np.divmod(index, H * W)
    y, x = np.divmod(rem, W)
    dx = np.where(x + 1 < W, 1, -1)
    dy = np.where(y + 1 < H, 1, -1)
    right, down = np.clip(index + dx, 0, len(flat) - 1), np.clip(index + dy * W, 0, len(flat) - 1)
    defined = (W > 1) & (H > 1) & ok_flat[index] & ok_flat[right] & ok_flat[down]
    at = index[defined]
    p = flat[at].astype(np.float64)
    a = (flat[right[defined]].astype(np.float64) - p) * dx[defined, None]
    b = (flat[down[defined]].astype(np.float64) - p) * dy[defined, None]
    n = np.zeros((len(index), 3))
    n[defined] = np.cross(a, b)
    return n, defined & (n != 0).any(-1)


def _abs_cos(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|cos| of the angle between rows of a and b: |a.b| / sqrt((a.a)(b.b)) (exactly 1 for a == b);
    0 where either is 0."""
    den = np.sqrt((a * a).sum(-1) * (b * b).sum(-1))
    return np.where(den > 0, np.abs((a * b).sum(-1)) / np.where(den > 0, den, 1.0), 0.0)


def nearest_distances(query: np.ndarray, target: np.ndarray, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """For each query point (N, 3), the distance to and the index of its nearest target point
    (M, 3), in chunks of `chunk` queries (memory chunk * M)."""
    q = torch.from_numpy(np.ascontiguousarray(query, dtype=np.float64))
    t = torch.from_numpy(np.ascontiguousarray(target, dtype=np.float64))
    dist, idx = [], []
    for start in range(0, len(q), chunk):
        d = torch.cdist(
            q[start : start + chunk], t, compute_mode="donot_use_mm_for_euclid_dist"
        )  # exact: 0 for equal points
        m, k = d.min(dim=1)
        dist.append(m)
        idx.append(k)
    if not dist:
        return np.zeros(0), np.zeros(0, dtype=np.int64)
    return torch.cat(dist).numpy(), torch.cat(idx).numpy()


def point_metrics(
    pred, ref, valid=None, *, align: bool = True, max_points: int = 20000, seed: int = 0, chunk: int = 2048
) -> dict:
    """Acc, Comp, Chamfer and NC of point maps `pred` against `ref` (S, H, W, 3) (module docstring),
    on at most `max_points` pixels valid in both (finite, and `valid` where given); `align=False`
    compares them as given. NC counts the sampled pixels whose normal is defined in both maps
    (point_normals). Only the sample is converted to float64: the maps stay as they are."""
    pred = pred.detach().cpu().numpy() if isinstance(pred, torch.Tensor) else np.asarray(pred)
    ref = ref.detach().cpu().numpy() if isinstance(ref, torch.Tensor) else np.asarray(ref)
    _same_shape(pred, ref, "point_metrics")
    if pred.ndim != 4 or pred.shape[-1] != 3:
        raise ValueError(f"point maps must be (S, H, W, 3), got {pred.shape}")
    mask = np.isfinite(pred).all(-1) & np.isfinite(ref).all(-1)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        _same_shape(valid, mask, "point_metrics valid")
        mask &= valid
    index = np.flatnonzero(mask)
    if len(index) < 3:
        raise ValueError(f"point_metrics needs at least 3 pixels valid in both point maps, got {len(index)}")
    if len(index) > max_points:
        index = np.sort(np.random.default_rng(seed).choice(index, size=max_points, replace=False))
    p = pred.reshape(-1, 3)[index].astype(np.float64)
    r = ref.reshape(-1, 3)[index].astype(np.float64)
    n_p, ok_p = point_normals(pred, index, mask)
    n_r, ok_r = point_normals(ref, index, mask)
    s = 1.0
    if align:
        s, Q, u = umeyama(p, r)
        p = s * p @ Q.T + u
        n_p = n_p @ Q.T
    d_acc, k_acc = nearest_distances(p, r, chunk)
    d_comp, k_comp = nearest_distances(r, p, chunk)
    both_acc, both_comp = ok_p & ok_r[k_acc], ok_r & ok_p[k_comp]
    nc_acc = _abs_cos(n_p, n_r[k_acc])[both_acc].mean() if both_acc.any() else float("nan")
    nc_comp = _abs_cos(n_r, n_p[k_comp])[both_comp].mean() if both_comp.any() else float("nan")
    acc, comp = float(d_acc.mean()), float(d_comp.mean())
    return dict(
        acc=acc, comp=comp, chamfer=(acc + comp) / 2, nc=float((nc_acc + nc_comp) / 2), points=int(len(index)), scale=s
    )
