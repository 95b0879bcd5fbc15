"""examples/metrics.py on inputs with known answers."""

import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples"))

import metrics  # noqa: E402


def rotation(axis, degrees) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    a = math.radians(degrees)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * Kx + (1 - math.cos(a)) * Kx @ Kx


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def trajectory(rng, S=10) -> np.ndarray:
    """Camera-from-world extrinsics (S, 3, 4) of a camera moving and turning."""
    E = []
    for i in range(S):
        R = rotation([0.2, 1, 0.1], 8 * i) @ rotation([1, 0, 0], 3 * math.sin(i))
        c = np.array([0.3 * i, 0.1 * math.sin(i), 0.05 * i * i]) + rng.normal(scale=0.01, size=3)
        E.append(np.concatenate([R, (-R @ c)[:, None]], 1))
    return np.stack(E)


def moved(E, s, Q, u):
    """The same cameras in a world moved by x -> s Q x + u (the cameras' frames scaled with it)."""
    R = E[:, :, :3]
    c = metrics.camera_centres(E)
    R2 = R @ Q.T
    c2 = s * c @ Q.T + u
    return np.concatenate([R2, -np.einsum("sab,sb->sa", R2, c2)[:, :, None]], 2)


def scene(rng, S=4, H=12, W=16):
    depth = 2.0 + rng.random((S, H, W))
    E = trajectory(rng, S)
    K = np.broadcast_to(np.array([[20.0, 0, W / 2], [0, 20.0, H / 2], [0, 0, 1]]), (S, 3, 3))
    return depth, E, K


@pytest.mark.quick
def test_identical_inputs_give_exactly_zero_errors_and_full_accuracies():
    rng = np.random.default_rng(0)
    depth, E, K = scene(rng)
    pose = metrics.pose_metrics(E, E.copy())
    assert (pose["ape"], pose["are"], pose["rpe_trans"], pose["rpe_rot"]) == (0.0, 0.0, 0.0, 0.0)
    pairs = metrics.pair_metrics(E, E.copy())
    assert all(pairs[k] == 1.0 for k in ("rra@5", "rra@15", "rra@30", "rta@5", "rta@15", "rta@30", "auc@30"))
    d = metrics.depth_metrics(depth, depth.copy())
    assert (d["abs_rel"], d["tau_1_25"], d["scale"]) == (0.0, 1.0, 1.0)
    pts = metrics.unproject(depth, E, K)
    p = metrics.point_metrics(pts, pts.copy())
    assert (p["acc"], p["comp"], p["chamfer"], p["nc"]) == (0.0, 0.0, 0.0, 1.0)
    holes = pts.copy()
    holes[0, 3, 4] = np.nan  # a hole, and a pixel whose right and lower neighbours are both holes
    holes[1, 5, 6] = holes[1, 6, 5] = np.inf
    p = metrics.point_metrics(holes, holes.copy())
    assert (p["acc"], p["comp"], p["nc"]) == (0.0, 0.0, 1.0) and p["points"] == pts[..., 0].size - 3
    masked = np.ones(pts.shape[:3], dtype=bool)
    masked[2, :, 7] = False  # pixels left out by a mask: their neighbours' normals are not made from them
    assert metrics.point_metrics(pts, pts.copy(), valid=masked)["nc"] == 1.0


def test_umeyama_recovers_a_similarity_and_a_moved_trajectory_aligns_back_to_zero():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(50, 3))
    Q, s, u = random_rotation(rng), 2.7, np.array([1.0, -3.0, 0.5])
    s_, Q_, u_ = metrics.umeyama(x, s * x @ Q.T + u)
    assert s_ == pytest.approx(s, rel=1e-12) and np.allclose(Q_, Q, atol=1e-12) and np.allclose(u_, u, atol=1e-11)
    E = trajectory(rng)
    pose = metrics.pose_metrics(moved(E, 0.37, random_rotation(rng), np.array([4.0, 1.0, -2.0])), E)
    scale = np.linalg.norm(metrics.camera_centres(E), axis=1).max()
    assert pose["ape"] < 1e-12 * scale and pose["rpe_trans"] < 1e-12 * scale
    assert pose["are"] < 1e-9 and pose["rpe_rot"] < 1e-9  # degrees
    pairs = metrics.pair_metrics(moved(E, 5.0, random_rotation(rng), np.zeros(3)), E)
    assert pairs["rra@5"] == 1.0 and pairs["rta@5"] == 1.0 and pairs["auc@30"] == 1.0


def test_rotation_angles_are_the_angles_given():
    for deg in (0.01, 1.0, 5.0, 42.0, 90.0, 170.0):
        R = rotation([1, 2, 3], deg)
        assert metrics.rotation_angle(R, np.eye(3)) == pytest.approx(deg, rel=1e-9)
    rng = np.random.default_rng(2)
    E = trajectory(rng)
    # every camera turned by 10 degrees about its own optical axis: ARE 10
    # (the alignment cannot undo it: it moves no centre)
    T = rotation([0, 0, 1], 10.0)
    E2 = np.concatenate([T @ E[:, :, :3], (T @ E[:, :, 3:])], 2)
    pose = metrics.pose_metrics(E2, E)
    assert pose["ape"] < 1e-12 and pose["are"] == pytest.approx(10.0, rel=1e-9)
    assert pose["rpe_rot"] > 1.0  # the relative motions turn about another axis


@pytest.mark.quick
def test_rpe_and_rra_see_one_wrong_relative_rotation():
    rng = np.random.default_rng(3)
    E = trajectory(rng, S=6)
    E2 = E.copy()
    E2[3:, :, :3] = E[3:, :, :3] @ rotation([0, 1, 0], 20.0).T  # frames 3.. turned by 20 degrees in place
    pose = metrics.pose_metrics(E2, E)
    assert pose["rpe_rot"] == pytest.approx(20.0 / 5, rel=1e-9)  # one of the 5 consecutive pairs is off by 20 degrees
    pairs = metrics.pair_metrics(E2, E)
    wrong = 3 * 3  # pairs (i < 3, j >= 3)
    assert pairs["rra@15"] == pytest.approx(1 - wrong / 15) and pairs["rra@30"] == 1.0


def test_translation_directions_fold_their_sign_and_auc_bins_degrees():
    E = np.stack([np.eye(4)[:3], np.eye(4)[:3]])
    E[1, :, 3] = [1.0, 0.0, 0.0]
    flipped = E.copy()
    flipped[1, :, 3] = [-2.0, 0.0, 0.0]  # the opposite direction: an error of 0 once the sign is folded
    assert metrics.pair_metrics(flipped, E)["rta@5"] == 1.0
    tilted = E.copy()
    a = math.radians(12.5)
    tilted[1, :, 3] = [math.cos(a), math.sin(a), 0.0]
    out = metrics.pair_metrics(tilted, E)
    assert out["rta@5"] == 0.0 and out["rta@15"] == 1.0
    # one pair with a 12.5 degree error: below k for k = 13..30, i.e. 18 of the 30 one-degree thresholds
    assert out["auc@30"] == pytest.approx(18 / 30)


@pytest.mark.quick
def test_pair_conventions_share_the_rotation_errors_and_differ_in_translation_as_derived():
    """convention="i_to_j" compares E_j E_i^-1, "vggt" (VGGT's released evaluation) E_i E_j^-1: one known pair where
    only the relative rotation is wrong, and random trajectories (same RRA at every threshold)."""
    ref = np.stack([np.eye(4)[:3], np.eye(4)[:3]])
    ref[1, :, 3] = [1.0, 0.0, 0.0]  # camera 1: no turn, translation (1, 0, 0)
    pred = ref.copy()
    pred[1, :, :3] = rotation([0, 0, 1], 90.0)  # turned by 90 degrees about z, the same translation
    ours = metrics.pair_metrics(pred, ref)
    theirs = metrics.pair_metrics(pred, ref, convention="vggt")
    # E_1 E_0^-1 = E_1: the translations are (1, 0, 0) in both, no translation error
    assert ours["convention"] == "i_to_j" and ours["rta@5"] == 1.0 and ours["rra@30"] == 0.0
    # E_0 E_1^-1: -R_1^T t_1 = (-1, 0, 0) in the reference, (0, 1, 0) in the prediction: 90 degrees apart
    assert theirs["convention"] == "vggt" and theirs["rta@30"] == 0.0 and theirs["rra@30"] == 0.0
    rng = np.random.default_rng(5)
    for _ in range(3):
        E = trajectory(rng, S=7)
        noisy = np.concatenate(
            [
                np.stack([random_rotation(rng) for _ in range(7)]) @ E[:, :, :3],
                E[:, :, 3:] + rng.normal(scale=0.3, size=(7, 3, 1)),
            ],
            2,
        )
        a = metrics.pair_metrics(noisy, E, thresholds=(5, 15, 30, 60, 90))
        b = metrics.pair_metrics(noisy, E, thresholds=(5, 15, 30, 60, 90), convention="vggt")
        assert all(a[f"rra@{t}"] == b[f"rra@{t}"] for t in (5, 15, 30, 60, 90))
        assert a["pairs"] == b["pairs"] == 21
    same = metrics.pair_metrics(E, E.copy(), convention="vggt")
    assert same["rra@5"] == same["rta@5"] == same["auc@30"] == 1.0
    with pytest.raises(ValueError, match="convention must be one of i_to_j, vggt, got 'colmap'"):
        metrics.pair_metrics(E, E, convention="colmap")


def test_depth_metrics_are_scale_free_and_measure_a_known_error():
    rng = np.random.default_rng(4)
    ref = 1.0 + rng.random((3, 8, 10))
    d = metrics.depth_metrics(7.5 * ref, ref)
    assert d["abs_rel"] < 1e-15 and d["tau_1_25"] == 1.0 and d["scale"] == pytest.approx(1 / 7.5)
    ref = np.full((3, 8, 10), 2.0)
    pred = ref.copy()
    pred[0] = 3.0  # one frame of three 50 % too far: the medians stay 2, the scale 1
    d = metrics.depth_metrics(pred, ref)
    assert d["scale"] == 1.0 and d["abs_rel"] == pytest.approx(0.5 / 3)
    assert d["tau_1_25"] == pytest.approx(2 / 3) and d["abs_rel_per_frame"] == pytest.approx([0.5, 0.0, 0.0])
    invalid = ref.copy()
    invalid[1, 0, 0] = 0.0
    invalid[2, 0, 0] = np.nan
    assert metrics.depth_metrics(ref, invalid)["abs_rel"] == 0.0  # non-positive and non-finite pixels are left out


def test_a_cloud_shifted_by_d_gives_acc_and_comp_of_d_and_alignment_undoes_a_similarity():
    rng = np.random.default_rng(5)
    ref = rng.uniform(-1, 1, size=(2, 20, 20, 3)) * 10.0  # points ~1 apart
    shift = np.array([0.03, -0.04, 0.0])  # |d| = 0.05, far below the spacing: every point's nearest is its own copy
    out = metrics.point_metrics(ref + shift, ref, align=False)
    assert out["acc"] == pytest.approx(0.05, rel=1e-9) and out["comp"] == pytest.approx(0.05, rel=1e-9)
    assert out["chamfer"] == pytest.approx(0.05, rel=1e-9) and out["nc"] == pytest.approx(1.0, rel=1e-12)
    Q = random_rotation(rng)
    aligned = metrics.point_metrics(3.0 * ref @ Q.T + 2.0, ref)
    assert aligned["acc"] < 1e-9 and aligned["comp"] < 1e-9 and aligned["nc"] == pytest.approx(1.0, rel=1e-9)


def test_normal_consistency_of_a_plane_against_a_tilted_plane():
    v, u = np.meshgrid(np.arange(30.0), np.arange(30.0), indexing="ij")
    plane = np.stack([u, v, np.zeros_like(u)], -1)[None] * 0.1
    a = math.radians(30.0)
    tilted = plane.copy()
    tilted[..., 2] = plane[..., 0] * math.tan(a)  # z = x tan 30: normals 30 degrees off
    out = metrics.point_metrics(tilted, plane, align=False)
    assert out["nc"] == pytest.approx(math.cos(a), rel=1e-9)


def test_point_metrics_sample_at_most_max_points_and_search_in_chunks():
    rng = np.random.default_rng(6)
    ref = rng.normal(size=(3, 40, 50, 3))
    pred = ref + rng.normal(scale=0.01, size=ref.shape)
    full = metrics.point_metrics(pred, ref, align=False, max_points=10**9, chunk=10**9)
    chunked = metrics.point_metrics(pred, ref, align=False, max_points=10**9, chunk=37)
    assert full["points"] == 6000 and chunked == full
    sample = metrics.point_metrics(pred, ref, align=False, max_points=500, seed=1)
    assert sample["points"] == 500 and sample == metrics.point_metrics(pred, ref, align=False, max_points=500, seed=1)
    line = metrics.point_metrics(ref[:, :1], ref[:, :1].copy())  # one pixel high: no normals, no NC; distances still
    assert line["acc"] == 0.0 and math.isnan(line["nc"])
    assert (
        metrics.unproject(np.ones((2, 3, 4), dtype=np.float32), trajectory(rng, 2), np.stack([np.eye(3)] * 2)).dtype
        == np.float32
    )
    d, k = metrics.nearest_distances(
        np.array([[0.0, 0, 0], [5.0, 0, 0]]), np.array([[1.0, 0, 0], [4.0, 0, 0], [9.0, 0, 0]]), chunk=1
    )
    assert d.tolist() == [1.0, 1.0] and k.tolist() == [0, 1]


@pytest.mark.quick
def test_bad_input_is_refused_with_what_was_expected():
    E = trajectory(np.random.default_rng(7), S=4)
    with pytest.raises(ValueError, match="extrinsics"):
        metrics.pose_metrics(E[:, :2], E)
    with pytest.raises(ValueError, match="shape"):
        metrics.pose_metrics(E[:3], E)
    with pytest.raises(ValueError, match="at least 2 frames"):
        metrics.pair_metrics(E[:1], E[:1])
    with pytest.raises(ValueError, match="no pixel is valid"):
        metrics.depth_metrics(np.zeros((1, 2, 2)), np.ones((1, 2, 2)))
    with pytest.raises(ValueError, match=r"\(S, H, W, 3\)"):
        metrics.point_metrics(np.zeros((4, 3)), np.zeros((4, 3)))
