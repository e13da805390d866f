"""Metrics against hand-computed cases and, for the alignment and ADD-S, against scipy."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.linalg import orthogonal_procrustes
from scipy.spatial.distance import cdist
from scipy.spatial.transform import Rotation

from dhoi_bench.core.eval import metrics as M
from dhoi_bench.core.eval import summary as S
from dhoi_bench.core.errors import ShapeError, ValidationError



def _rand_rot(n: int | None = None, seed: int = 1) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_matrix()


def _hand(n_frames: int = 1, seed: int = 0) -> np.ndarray:
    """Random 21-joint 'hands' (n_frames, 21, 3) [m], ~10 cm across."""
    return np.random.default_rng(seed).normal(scale=0.05, size=(n_frames, 21, 3))


# ----------------------------------------------------------------------------------------------- procrustes
def _scipy_similarity(X: np.ndarray, Y: np.ndarray, w: np.ndarray | None = None):
    """Independent reference: scipy's (proper) rotation between centred sets, then the closed-form s and t."""
    w = np.full(len(X), 1.0 / len(X)) if w is None else w / w.sum()
    mx, my = w @ X, w @ Y
    rot, _ = Rotation.align_vectors(Y - my, X - mx, weights=w)
    R = rot.as_matrix()
    Xr = (X - mx) @ R.T
    s = (w * ((Y - my) * Xr).sum(1)).sum() / (w * ((X - mx) ** 2).sum(1)).sum()
    return s, R, my - s * R @ mx


@pytest.mark.parametrize("seed", range(5))
def test_procrustes_matches_scipy_on_random_cases(seed):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(30, 3))
    R_true = _rand_rot(seed=seed)
    Y = 1.7 * X @ R_true.T + rng.normal(size=3) + 0.05 * rng.normal(size=X.shape)
    s, R, t = M.similarity_procrustes(X, Y)
    s_ref, R_ref, t_ref = _scipy_similarity(X, Y)
    np.testing.assert_allclose(R, R_ref, atol=1e-9)
    np.testing.assert_allclose(s, s_ref, rtol=1e-9)
    np.testing.assert_allclose(t, t_ref, atol=1e-9)
    # the rotation part equals the unguarded orthogonal Procrustes solution when that one is proper
    Xc, Yc = X - X.mean(0), Y - Y.mean(0)
    omega, _ = orthogonal_procrustes(Xc, Yc)  # Xc @ omega ~ Yc, i.e. R = omega.T
    assert np.linalg.det(omega) > 0
    np.testing.assert_allclose(R, omega.T, atol=1e-9)


def test_procrustes_guards_against_reflection():
    rng = np.random.default_rng(7)
    X = rng.normal(size=(40, 3))
    Y = X * np.array([1.0, 1.0, -1.0]) + 0.01 * rng.normal(size=X.shape)  # a mirror image
    Xc, Yc = X - X.mean(0), Y - Y.mean(0)
    omega, _ = orthogonal_procrustes(Xc, Yc)
    assert np.linalg.det(omega) < 0  # the unguarded solution is a reflection
    s, R, t = M.similarity_procrustes(X, Y)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    s_ref, R_ref, t_ref = _scipy_similarity(X, Y)
    np.testing.assert_allclose(R, R_ref, atol=1e-8)
    np.testing.assert_allclose(s, s_ref, rtol=1e-8)
    # the guarded fit cannot beat the reflection, but must beat every nearby proper rotation
    res = np.linalg.norm(M.apply_similarity(X, s, R, t) - Y)
    assert res > np.linalg.norm(Xc @ omega - Yc)
    for k in range(20):
        Rk = Rotation.from_rotvec(0.05 * rng.normal(size=3)).as_matrix() @ R
        assert np.linalg.norm(M.apply_similarity(X, s, Rk, t) - Y) >= res - 1e-12


def test_procrustes_batched_weighted_and_rigid():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(2, 3, 25, 3))
    Y = rng.normal(size=(2, 3, 25, 3))
    w = rng.uniform(0.1, 1.0, size=(2, 3, 25))
    s, R, t = M.similarity_procrustes(X, Y, w)
    for i in range(2):
        for j in range(3):
            s_ref, R_ref, t_ref = _scipy_similarity(X[i, j], Y[i, j], w[i, j])
            np.testing.assert_allclose(R[i, j], R_ref, atol=1e-9)
            np.testing.assert_allclose(s[i, j], s_ref, rtol=1e-9)
            np.testing.assert_allclose(t[i, j], t_ref, atol=1e-9)
    s1, R1, _ = M.similarity_procrustes(X, Y, with_scale=False)
    np.testing.assert_array_equal(s1, 1.0)
    np.testing.assert_allclose(R1, M.similarity_procrustes(X, Y)[1], atol=1e-12)  # rotation independent of s
    # zero weight removes a point: an outlier with weight 0 leaves an exact copy exactly aligned
    Z = 0.5 * X[0, 0] @ _rand_rot().T + 1.0
    Z[0] += 100.0
    w0 = np.ones(25)
    w0[0] = 0.0
    aligned = M.procrustes_align(X[0, 0], Z, w0)
    np.testing.assert_allclose(aligned[1:], Z[1:], atol=1e-10)


# --------------------------------------------------------------------------------------------- hand, frames
def test_mpjpe_constant_offset_and_pa_zero():
    gt = _hand(4)
    pred = gt + np.array([0.01, 0.0, 0.0])
    np.testing.assert_allclose(M.mpjpe_per_frame(pred, gt), 0.01, rtol=1e-12)
    np.testing.assert_allclose(M.mpjpe_per_frame(pred, gt, root_index=0), 0.0, atol=1e-15)
    np.testing.assert_allclose(M.pa_mpjpe_per_frame(pred, gt), 0.0, atol=1e-12)


def test_mpjpe_hand_computed_three_four_five():
    gt = np.zeros((1, 2, 3))
    pred = np.array([[[0.003, 0.004, 0.0], [0.0, 0.0, 0.0]]])  # errors 5 mm and 0
    assert M.mpjpe_per_frame(pred, gt)[0] == pytest.approx(0.0025)
    np.testing.assert_allclose(M.point_errors(pred, gt), [[0.005, 0.0]])
    # root-relative with the moved joint as root: both joints then differ by 5 mm from their gt offsets
    assert M.mpjpe_per_frame(pred, gt, root_index=0)[0] == pytest.approx(0.0025)


def test_pa_mpjpe_zero_for_scaled_rotated_copy():
    gt = _hand(6)
    R = _rand_rot(6)
    pred = 1.3 * gt @ np.swapaxes(R, -1, -2) + np.array([0.2, -0.1, 0.5])
    assert M.mpjpe_per_frame(pred, gt).min() > 0.01
    np.testing.assert_allclose(M.pa_mpjpe_per_frame(pred, gt), 0.0, atol=1e-12)
    np.testing.assert_allclose(M.pa_mpvpe_per_frame(pred, gt), 0.0, atol=1e-12)


def test_pck_auc_perfect_and_25mm():
    gt = _hand(10)
    assert M.pck_auc(M.point_errors(gt, gt)) == pytest.approx(1.0, abs=1e-15)
    errors = np.full((10, 21), 0.025)  # step at 25 mm on linspace(0, 50 mm, 100): area exactly half
    assert M.pck_auc(errors, M.DEXYCB_AUC_THRESHOLDS_M) == pytest.approx(0.5, abs=1e-12)
    assert M.pck_auc(errors, M.HO3D_AUC_THRESHOLDS_M) == pytest.approx(0.5, abs=1e-12)
    # per-joint curves, then the mean: one perfect joint and one far-off joint -> 0.5
    assert M.pck_auc(np.array([[0.0, 1.0], [0.0, 1.0]])) == pytest.approx(0.5)
    # a joint correct in half of the frames: PCK = 0.5 at every threshold
    assert M.pck_auc(np.array([[0.0], [1.0]])) == pytest.approx(0.5)
    np.testing.assert_allclose(M.pck_curve(np.array([[0.0], [1.0]]))[0], 0.5)


def test_f_score_on_known_sets():
    a, b, c, d = np.eye(4, 3) * 0.1  # (0.1,0,0), (0,0.1,0), (0,0,0.1), (0,0,0)
    gt = np.stack([a, b, c, d])[None]
    pred = np.stack([a, a, b, c])[None]  # precision 1, recall 3/4 at any threshold < 0.1 m
    f = M.f_score_per_frame(pred, gt, (0.005, 0.015), align=False)
    np.testing.assert_allclose(f, [[6.0 / 7.0, 6.0 / 7.0]])
    pred2 = gt.copy()
    pred2[0, 3] += np.array([0.0, 0.0, -0.010])  # 10 mm off: outside 5 mm, inside 15 mm
    np.testing.assert_allclose(M.f_score_per_frame(pred2, gt, (0.005, 0.015), align=False), [[0.75, 1.0]])
    far = gt + 1.0
    np.testing.assert_allclose(M.f_score_per_frame(far, gt, 0.005, align=False), [[0.0]])
    verts = np.random.default_rng(2).normal(scale=0.05, size=(3, 200, 3))
    moved = 0.8 * verts @ _rand_rot().T + 0.3  # alignment undoes a similarity
    np.testing.assert_allclose(M.f_score_per_frame(moved, verts), 1.0)


def test_f_score_matches_brute_force_nearest_neighbours():
    rng = np.random.default_rng(13)
    gt = rng.normal(scale=0.05, size=(2, 3, 120, 3))
    pred = gt + rng.normal(scale=0.006, size=gt.shape)  # all frames overlap in space: no cross-frame matches
    th = np.array([0.003, 0.005, 0.015])
    got = M.f_score_per_frame(pred, gt, th, align=False)
    assert got.shape == (2, 3, 3)
    for i in range(2):
        for j in range(3):
            d = cdist(pred[i, j], gt[i, j])
            prec, rec = (d.min(1)[:, None] < th).mean(0), (d.min(0)[:, None] < th).mean(0)
            np.testing.assert_allclose(got[i, j], 2 * prec * rec / (prec + rec), rtol=1e-12)


# -------------------------------------------------------------------------------------- hand, trajectories
def test_accel_linear_is_zero_and_quadratic_is_two():
    T = 10
    t = np.arange(T, dtype=float)[:, None, None]
    gt = np.broadcast_to(_hand(1), (T, 21, 3))
    linear = gt + t * np.array([0.3, -0.2, 0.1])
    np.testing.assert_allclose(M.accel_error_per_frame(linear, gt), 0.0, atol=1e-12)
    quad = gt + t**2 * np.array([1.0, 0.0, 0.0])
    acc = M.accel_error_per_frame(quad, gt)
    assert acc.shape == (T - 2,)
    np.testing.assert_allclose(acc, 2.0, rtol=1e-12)
    out = S.hand_metrics(gt + 1e-3 * t**2 * np.array([1.0, 0.0, 0.0]), gt)  # positions in metres
    assert out["accel_mm_per_frame2"] == pytest.approx(2.0, rel=1e-9)


def test_w_and_wa_mpjpe_hand_computed():
    T = 5
    gt = _hand(T, seed=4)
    pred = gt.copy()
    pred[2:] += np.array([0.0, 0.03, 0.04])  # 5 cm drift from frame 2 on
    w = M.w_mpjpe_per_frame(pred, gt)  # fitted on frames 0-1 where pred == gt -> identity
    np.testing.assert_allclose(w, [0, 0, 0.05, 0.05, 0.05], atol=1e-12)
    wa = M.wa_mpjpe_per_frame(pred, gt)
    assert 0 < wa.mean() < w.mean()
    # one similarity per window of 100 frames (the last window shorter) is undone exactly
    T = 150
    gt = _hand(T, seed=5)
    pred = gt.copy()
    pred[:100] = 1.2 * gt[:100] @ _rand_rot(seed=2).T + 0.5
    pred[100:] = 0.9 * gt[100:] @ _rand_rot(seed=3).T - 0.2
    np.testing.assert_allclose(M.w_mpjpe_per_frame(pred, gt), 0.0, atol=1e-11)
    np.testing.assert_allclose(M.wa_mpjpe_per_frame(pred, gt), 0.0, atol=1e-11)
    assert M.wa_mpjpe_per_frame(pred, gt, window=150).mean() > 0.01  # one window cannot fit both


def test_windowed_mpjpe_matches_explicit_loop_over_windows():
    rng = np.random.default_rng(6)
    gt = rng.normal(scale=0.1, size=(2, 23, 21, 3))
    pred = gt + rng.normal(scale=0.02, size=gt.shape)
    for fn, n_fit in ((M.w_mpjpe_per_frame, 2), (M.wa_mpjpe_per_frame, None)):
        got = fn(pred, gt, window=10)
        for b in range(2):
            for s0 in range(0, 23, 10):
                p, g = pred[b, s0 : s0 + 10], gt[b, s0 : s0 + 10]
                k = len(p) if n_fit is None else min(n_fit, len(p))
                s, R, t = M.similarity_procrustes(p[:k].reshape(-1, 3), g[:k].reshape(-1, 3))
                ref = np.linalg.norm(M.apply_similarity(p.reshape(-1, 3), s, R, t) - g.reshape(-1, 3), axis=-1)
                np.testing.assert_allclose(got[b, s0 : s0 + 10], ref.reshape(len(p), 21).mean(-1), atol=1e-12)


def test_rte_known_cases():
    gt = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    pred = 2.0 * gt  # after rigid alignment errors are 1, 0, 1 m; path length 2 m
    assert M.rte_per_sequence(pred, gt) == pytest.approx(100.0 / 3.0, rel=1e-9)
    square = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 1, 1]])
    moved = square @ _rand_rot().T + np.array([3.0, -1.0, 2.0])  # rigid motion: no error
    assert M.rte_per_sequence(moved, square) == pytest.approx(0.0, abs=1e-9)
    assert np.isnan(M.rte_per_sequence(gt, np.zeros((3, 3))))


# ------------------------------------------------------------------------------------------------- object
def _cylinder(n_ring: int = 36, radius: float = 0.04, height: float = 0.1) -> np.ndarray:
    ang = np.arange(n_ring) * 2 * np.pi / n_ring
    z = np.linspace(-height / 2, height / 2, 5)
    A, Z = np.meshgrid(ang, z)
    return np.stack([radius * np.cos(A), radius * np.sin(A), Z], -1).reshape(-1, 3)


def test_add_and_adds_on_symmetric_cylinder():
    pts = _cylinder()
    theta = 2 * np.pi / 36 * 5  # five ring steps about the symmetry axis
    Rp = Rotation.from_euler("z", theta).as_matrix()
    I, t = np.eye(3), np.array([0.1, 0.2, 0.5])
    add = M.add_per_frame(Rp, t, I, t, pts)
    adds = M.adds_per_frame(Rp, t, I, t, pts)
    assert add == pytest.approx(2 * 0.04 * np.sin(theta / 2), rel=1e-12)
    assert adds == pytest.approx(0.0, abs=1e-12)
    assert M.add_or_adds_per_frame(Rp, t, I, t, pts, symmetric=True) == pytest.approx(0.0, abs=1e-12)
    assert M.add_or_adds_per_frame(Rp, t, I, t, pts, symmetric=False) == pytest.approx(add)
    # a pure translation moves every point by the same vector
    assert M.add_per_frame(I, t + [0, 0, 0.003], I, t, pts) == pytest.approx(0.003)


def test_adds_matches_brute_force():
    rng = np.random.default_rng(8)
    pts = rng.normal(scale=0.05, size=(300, 3))
    Rp, Rg = _rand_rot(7, seed=4), _rand_rot(7, seed=5)
    tp, tg = rng.normal(scale=0.05, size=(7, 3)), rng.normal(scale=0.05, size=(7, 3))
    got = M.adds_per_frame(Rp, tp, Rg, tg, pts)
    Pp, Pg = M.pose_points(Rp, tp, pts), M.pose_points(Rg, tg, pts)
    ref = np.array([cdist(Pg[i], Pp[i]).min(1).mean() for i in range(7)])
    np.testing.assert_allclose(got, ref, rtol=1e-10)
    ref_add = np.array([np.linalg.norm(Pg[i] - Pp[i], axis=1).mean() for i in range(7)])
    np.testing.assert_allclose(M.add_per_frame(Rp, tp, Rg, tg, pts), ref_add, rtol=1e-12)


def test_accuracy_auc_hand_computed():
    assert M.accuracy_auc(np.zeros(5), 0.1) == pytest.approx(1.0)
    # 50.5 mm: accuracy 1 from the 51 mm threshold on -> (49 + 0.5) mm / 100 mm
    assert M.accuracy_auc(np.full(5, 0.0505), 0.1) == pytest.approx(0.495, abs=1e-9)
    assert M.accuracy_auc(np.full(5, 0.0505), 0.3) == pytest.approx((249 + 0.5) / 300, abs=1e-9)
    assert M.accuracy_auc(np.array([0.0, 1.0]), 0.1) == pytest.approx(0.5)
    assert M.accuracy_auc(np.array([0.5]), 0.1) == 0.0


def test_below_diameter_fraction_is_strict():
    got = M.below_diameter_fraction_per_frame(np.array([0.019, 0.0199999, 0.021]), 0.2)
    np.testing.assert_array_equal(got, [True, True, False])
    assert not M.below_diameter_fraction_per_frame(0.05, 0.5)  # exactly 0.1 d is not below
    with pytest.raises(ValidationError):
        M.below_diameter_fraction_per_frame(0.01, 0.0)


def test_five_deg_five_cm_boundaries():
    gt_R, gt_t = np.eye(3), np.zeros(3)
    x = np.array([1.0, 2.0, 2.0]) / 3.0
    cases = [(4.9, 0.049, True), (5.1, 0.0, False), (0.0, 0.051, False), (4.99, 0.0499, True), (0.0, 0.0, True)]
    R = np.stack([Rotation.from_rotvec(np.radians(d) * x).as_matrix() for d, _, _ in cases])
    t = np.stack([m * x for _, m, _ in cases])
    got = M.five_deg_five_cm_per_frame(R, t, np.broadcast_to(gt_R, R.shape), np.broadcast_to(gt_t, t.shape))
    np.testing.assert_array_equal(got, [c[2] for c in cases])
    Ra, Rb = _rand_rot(10, seed=9), _rand_rot(10, seed=10)
    ref = Rotation.from_matrix(np.swapaxes(Ra, -1, -2) @ Rb).magnitude()
    np.testing.assert_allclose(M.rotation_error_rad(Ra, Rb), ref, atol=1e-7)


def test_object_accel_on_model_points():
    T = 8
    t = np.arange(T, dtype=float)[:, None]
    pts = _cylinder(12)
    R = np.broadcast_to(_rand_rot(), (T, 3, 3))
    gt_t = np.zeros((T, 3))
    lin = M.object_accel_error_per_frame(R, t * [0.01, 0, 0], R, gt_t, pts)
    np.testing.assert_allclose(lin, 0.0, atol=1e-14)
    quad = M.object_accel_error_per_frame(R, t**2 * [0, 0, 1.0], R, gt_t, pts)
    np.testing.assert_allclose(quad, 2.0, rtol=1e-12)
    # a constant-rate spin about an off-centre axis is not zero on the points (it would be on the centroid)
    Rspin = Rotation.from_euler("x", 0.2 * t).as_matrix()
    assert M.object_accel_error_per_frame(Rspin, gt_t, R, gt_t, pts).min() > 1e-4


# ---------------------------------------------------------------------------------------- summaries, errors
def test_hand_metrics_keys_units_and_torch_input():
    T = 12
    gt = _hand(T, seed=11)
    verts = np.random.default_rng(12).normal(scale=0.05, size=(T, 50, 3))
    off = np.array([0.0, 0.0, 0.02])
    out = S.hand_metrics(torch.tensor(gt + off, dtype=torch.float32), gt, verts + off, verts)
    assert set(out) == {"mpjpe_mm", "pa_mpjpe_mm", "auc_j", "pa_auc_j", "pa_v_mm", "auc_v", "f_at_5mm",
                        "f_at_15mm", "accel_mm_per_frame2", "w_mpjpe_cm", "wa_mpjpe_cm", "rte_pct"}
    assert out["mpjpe_mm"] == pytest.approx(0.0, abs=1e-4)  # root-relative by default
    assert S.hand_metrics(gt + off, gt, root_relative=False, temporal=False)["mpjpe_mm"] == pytest.approx(20.0)
    assert out["pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-4)
    # float32 round-off (~1e-9 m) misses only the 0 mm threshold: 1 - half of one of 99 threshold steps
    assert out["pa_auc_j"] >= 1 - 0.5 / 99 - 1e-12 and out["auc_v"] >= 1 - 0.5 / 99 - 1e-12
    assert out["f_at_5mm"] == pytest.approx(1.0) and out["f_at_15mm"] == pytest.approx(1.0)
    assert out["w_mpjpe_cm"] == pytest.approx(0.0, abs=1e-4)
    assert out["rte_pct"] == pytest.approx(0.0, abs=1e-3)


def test_object_and_policy_metrics():
    T = 6
    pts = _cylinder()
    gt_R = np.broadcast_to(np.eye(3), (T, 3, 3))
    gt_t = np.zeros((T, 3))
    pred_R = np.broadcast_to(Rotation.from_euler("z", 2 * np.pi / 36 * 5).as_matrix(), (T, 3, 3))
    out = S.object_metrics(pred_R, gt_t, gt_R, gt_t, pts, diameter=0.1, symmetric=True)
    assert out["adds_mm"] == pytest.approx(0.0, abs=1e-9) and out["add_mm"] > 1.0
    assert out["add_s_auc_10cm_pct"] >= 99.5 - 1e-9  # round-off ADD-S ~1e-17 m misses only the 0 mm threshold
    assert out["add_0_1d_pct"] == 100.0
    assert out["five_deg_five_cm_pct"] == 0.0  # 50 degrees off
    assert out["rot_err_deg"] == pytest.approx(50.0)
    assert out["obj_accel_mm_per_frame2"] == pytest.approx(0.0, abs=1e-9)
    out_ns = S.object_metrics(pred_R, gt_t, gt_R, gt_t, pts, diameter=0.1, symmetric=False, temporal=False)
    assert out_ns["add_s_auc_10cm_pct"] == out_ns["add_auc_10cm_pct"] < 90.0  # ADD of a 50 deg spin: 34 mm
    final = np.array([[0.0, 0, 0], [0.04, 0, 0], [0.08, 0, 0], [0.2, 0, 0]])
    sr = S.policy_metrics(final, np.zeros((4, 3)))
    assert sr == {"sr_at_10cm_pct": 75.0, "sr_at_5cm_pct": 50.0, "sr_at_3cm_pct": 25.0}


def test_errors_name_the_problem():
    gt = _hand(2)
    with pytest.raises(ShapeError, match="expected"):
        M.mpjpe_per_frame(gt[..., :2], gt[..., :2])
    with pytest.raises(ShapeError, match="must match"):
        M.mpjpe_per_frame(gt[:, :20], gt)
    bad = gt.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValidationError, match="NaN"):
        M.pa_mpjpe_per_frame(bad, gt)
    with pytest.raises(ValidationError, match="3 frames"):
        M.accel_error_per_frame(gt, gt)
    with pytest.raises(ShapeError):
        M.add_per_frame(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros((5, 2)))


def test_hand_object_offset_error_hand_computed():
    wg = np.array([[0.0, 0.0, 0.5], [0.1, 0.0, 0.5]])
    tg = np.array([[0.05, 0.0, 0.5], [0.15, 0.0, 0.5]])
    # a depth error shared by hand and object leaves the offset intact: zero error
    shift = np.array([0.0, 0.0, 0.2])
    np.testing.assert_allclose(M.hand_object_offset_error_per_frame(wg + shift, tg + shift, wg, tg), 0.0, atol=1e-15)
    # the hand 3 cm and 4 cm off along two axes, the object exact: 5 cm
    wp = wg + np.array([0.03, 0.04, 0.0])
    np.testing.assert_allclose(M.hand_object_offset_error_per_frame(wp, tg, wg, tg), [0.05, 0.05])
    with pytest.raises(ShapeError):
        M.hand_object_offset_error_per_frame(wp[:, :2], tg, wg, tg)
