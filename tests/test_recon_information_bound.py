"""The oracle corrections of `benchmarks/recon_information_bound.py`: the 2D fit recovers a known pose from exact
projections, the ideal smoother keeps slow error and removes fast error, and the shape shrinkage has the stated
factors. The script is loaded from its path (the suite runs with --import-mode=importlib)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def bound(repo_script):
    with repo_script("benchmarks/recon_information_bound.py") as mod:
        yield mod


def _project(p: np.ndarray) -> np.ndarray:
    u = p @ K.T
    return u[..., :2] / u[..., 2:]


def test_fit_2d_recovers_rotation_about_the_wrist_and_shift(bound):
    rng = np.random.default_rng(0)
    F = 8
    rel = rng.normal(0.0, 0.04, (F, 21, 3))
    rel[:, 0] = 0.0
    wrist = np.stack([rng.uniform(-0.1, 0.1, F), rng.uniform(-0.1, 0.1, F), rng.uniform(0.5, 0.8, F)], 1)[:, None]
    truth = wrist + rel
    R = Rotation.from_rotvec(rng.normal(0.0, 0.08, (F, 3))).as_matrix()
    start = wrist + rng.normal(0.0, 0.004, (F, 1, 3)) + np.einsum("fij,fkj->fki", R, rel)
    fitted = bound.fit_2d(start, _project(truth), K, iters=30)
    assert np.abs(_project(fitted) - _project(truth)).max() < 1e-6
    assert np.abs(fitted - truth).max() < 1e-6  # 21 non-coplanar points fix all 6 parameters
    np.testing.assert_allclose(bound.fit_2d(truth, _project(truth), K), truth, atol=1e-9)  # at the optimum: stays


def test_lowpass_keeps_slow_and_removes_fast_error(bound):
    T = 120
    t = np.arange(T)
    slow = np.stack([np.full(T, 0.003), 0.002 * np.sin(2 * np.pi * t / T)], 1)
    fast = 0.002 * (-1.0) ** t
    np.testing.assert_allclose(bound.lowpass(slow, 31)[:, 0], 0.003, rtol=1e-12)  # clip ends included
    out = bound.lowpass(slow + fast[:, None], 31)
    assert np.abs(out[15:-15] - slow[15:-15]).max() < 1e-4  # away from the ends, where the window is whole
    assert np.abs(bound.lowpass(np.tile(fast[:, None], (1, 2)), 31)[15:-15]).max() < 1e-4


def test_shrink_betas_factors(bound):
    u = np.zeros(10)
    u[0] = 1.0
    mean = np.full(10, 0.1)
    var, size_std, betas_std = 0.64, 1.0, 0.3
    assert np.allclose(bound.shrink_betas(mean, mean, var, u, size_std, betas_std), mean)
    est = mean + np.arange(1.0, 11.0)
    out = bound.shrink_betas(est, mean, var, u, size_std, betas_std) - mean
    assert out[0] == pytest.approx(var / (var + size_std ** 2 + betas_std ** 2) * 1.0)
    np.testing.assert_allclose(out[1:], var / (var + betas_std ** 2) * np.arange(2.0, 11.0))


def test_fit_2d_pose_fits_exact_2d_joints_and_keeps_a_pose_that_already_fits(bound):
    import torch

    from dhoi_bench.core.hand.mano import ManoLayer, load_mano

    layer = ManoLayer(load_mano(None, "right")).double()
    rng = np.random.default_rng(1)
    F = 3
    gt_rot = Rotation.from_rotvec(rng.normal(0.0, 0.2, (F * 16, 3))).as_matrix().reshape(F, 16, 3, 3)
    trans = np.tile([0.0, 0.0, 0.6], (F, 1)) + rng.normal(0.0, 0.02, (F, 3))
    betas = rng.normal(0.0, 0.5, 10)
    with torch.no_grad():
        gt = layer.forward_rotmats(torch.as_tensor(gt_rot), torch.as_tensor(betas).expand(F, 10),
                                   torch.as_tensor(trans)).joints.numpy()
    uv = _project(gt)
    est_rot = gt_rot.copy()
    est_rot[:, 1:] = Rotation.from_rotvec(rng.normal(0.0, 0.08, (F * 15, 3))).as_matrix().reshape(F, 15, 3, 3) \
        @ gt_rot[:, 1:]
    with torch.no_grad():
        start = layer.forward_rotmats(torch.as_tensor(est_rot), torch.as_tensor(betas).expand(F, 10),
                                      torch.as_tensor(trans)).joints.numpy()
    eye, zero = np.eye(3), np.zeros(3)
    fitted = bound.fit_2d_pose(layer, est_rot, betas, trans, eye, zero, uv, K)
    before, after = (np.linalg.norm(_project(j) - uv, axis=-1).mean() for j in (start, fitted))
    assert before > 1.0 and after < 0.05 * before, (before, after)
    kept = bound.fit_2d_pose(layer, gt_rot, betas, trans, eye, zero, uv, K)
    np.testing.assert_allclose(kept, gt, atol=1e-9)


def test_robust_pose_fit_discounts_an_outlying_keypoint(bound):
    """One keypoint 25 px off per frame: the Huber-reweighted fit lands nearer the true pose than least squares,
    and a zero weight removes that keypoint from the fit altogether."""
    import torch

    from dhoi_bench.core.hand.mano import ManoLayer, load_mano

    layer = ManoLayer(load_mano(None, "right")).double()
    rng = np.random.default_rng(2)
    F = 3
    rot = Rotation.from_rotvec(rng.normal(0.0, 0.2, (F * 16, 3))).as_matrix().reshape(F, 16, 3, 3)
    trans = np.tile([0.0, 0.0, 0.6], (F, 1))
    betas = np.zeros(10)
    with torch.no_grad():
        gt = layer.forward_rotmats(torch.as_tensor(rot), torch.as_tensor(betas).expand(F, 10),
                                   torch.as_tensor(trans)).joints.numpy()
    uv = _project(gt)
    uv[:, 8] += 25.0  # the index tip
    eye, zero = np.eye(3), np.zeros(3)
    plain = bound.fit_2d_pose(layer, rot, betas, trans, eye, zero, uv, K, reg=1.0)
    robust = bound.fit_2d_pose_robust(layer, rot, betas, trans, eye, zero, uv, K, reg=1.0, rounds=2)
    w = np.ones((F, 21))
    w[:, 8] = 0.0
    dropped = bound.fit_2d_pose(layer, rot, betas, trans, eye, zero, uv, K, reg=1.0, weights=w)
    err = {k: np.linalg.norm(j - gt, axis=-1).mean() for k, j in (("plain", plain), ("robust", robust),
                                                                   ("dropped", dropped))}
    assert err["robust"] < 0.5 * err["plain"] and err["dropped"] < 1e-6, err
