"""Rotations against scipy (independent oracle), round trips, singular cases and float64 gradchecks."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dhoi_bench.core import rotations as rot
from dhoi_bench.core.errors import ShapeError

TOL = 1e-6


def _random_rotvecs(n: int, seed: int = 0) -> np.ndarray:
    """Random axis-angles plus the hard cases: angle ~0, exactly 0, ~pi and exactly pi."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([
        rng.uniform(0, math.pi, n - 8),
        [0.0, 1e-9, 1e-6, 1e-4, math.pi - 1e-9, math.pi - 1e-6, math.pi - 1e-3, math.pi],
    ])
    return axes * angles[:, None]


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(x, dtype=torch.float64)


def test_axis_angle_matrix_against_scipy():
    aa = _random_rotvecs(200)
    R = rot.axis_angle_to_matrix(_t(aa)).numpy()
    np.testing.assert_allclose(R, Rotation.from_rotvec(aa).as_matrix(), atol=TOL)
    back = rot.matrix_to_axis_angle(_t(R)).numpy()
    # Axis-angle is unique except at exactly pi, where +-axis are the same rotation.
    np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), R, atol=TOL)
    not_pi = np.linalg.norm(aa, axis=1) < math.pi - 1e-3
    np.testing.assert_allclose(back[not_pi], aa[not_pi], atol=TOL)
    assert np.all(np.linalg.norm(back, axis=1) <= math.pi + 1e-9)


def test_quaternion_against_scipy():
    aa = _random_rotvecs(200, seed=1)
    R = Rotation.from_rotvec(aa).as_matrix()
    q = rot.matrix_to_quat(_t(R)).numpy()
    q_sp = Rotation.from_matrix(R).as_quat(scalar_first=True)
    q_sp = np.where(q_sp[:, :1] < 0, -q_sp, q_sp)
    # At w = 0 (angle pi) the sign is ambiguous: compare up to sign.
    sign = np.sign(np.sum(q * q_sp, axis=1, keepdims=True))
    np.testing.assert_allclose(q, sign * q_sp, atol=TOL)
    np.testing.assert_allclose(rot.quat_to_matrix(_t(q)).numpy(), R, atol=TOL)
    assert np.all(q[:, 0] >= 0)


def test_rot6d_round_trip_and_gram_schmidt():
    R = Rotation.random(100, random_state=2).as_matrix()
    r6 = rot.matrix_to_rot6d(_t(R))
    np.testing.assert_allclose(r6.numpy()[:, :3], R[:, :, 0], atol=0)
    np.testing.assert_allclose(rot.rot6d_to_matrix(r6).numpy(), R, atol=TOL)
    noisy = r6 * 3.0 + 0.01 * torch.randn(100, 6, dtype=torch.float64)
    Rn = rot.rot6d_to_matrix(noisy)
    eye = torch.eye(3, dtype=torch.float64).expand(100, 3, 3)
    torch.testing.assert_close(Rn.transpose(-1, -2) @ Rn, eye, atol=1e-9, rtol=0)
    assert torch.all(torch.linalg.det(Rn) > 0)


def test_euler_zxy_against_scipy():
    rng = np.random.default_rng(3)
    e = rng.uniform([-math.pi, -math.pi / 2 + 1e-3, -math.pi], [math.pi, math.pi / 2 - 1e-3, math.pi], (300, 3))
    R = rot.euler_zxy_to_matrix(_t(e)).numpy()
    np.testing.assert_allclose(R, Rotation.from_euler("ZXY", e).as_matrix(), atol=TOL)
    back = rot.matrix_to_euler_zxy(_t(R)).numpy()
    np.testing.assert_allclose(back, e, atol=TOL)
    np.testing.assert_allclose(back, Rotation.from_matrix(R).as_euler("ZXY"), atol=TOL)


@pytest.mark.parametrize("b", [math.pi / 2, -math.pi / 2, math.pi / 2 - 1e-7, -math.pi / 2 + 1e-7])
def test_euler_zxy_near_gimbal_lock(b):
    rng = np.random.default_rng(4)
    e = np.stack([rng.uniform(-3, 3, 50), np.full(50, b), rng.uniform(-3, 3, 50)], axis=1)
    R = Rotation.from_euler("ZXY", e).as_matrix()
    back = rot.matrix_to_euler_zxy(_t(R))
    np.testing.assert_allclose(rot.euler_zxy_to_matrix(back).numpy(), R, atol=TOL)
    np.testing.assert_allclose(back[:, 1].numpy(), b, atol=1e-6)


def test_geodesic_angle_small_and_pi():
    aa = _random_rotvecs(100, seed=5)
    R = rot.axis_angle_to_matrix(_t(aa))
    eye = torch.eye(3, dtype=torch.float64).expand(R.shape)
    ang = rot.geodesic_angle(eye, R).numpy()
    np.testing.assert_allclose(ang, np.linalg.norm(aa, axis=1), atol=TOL)
    R2 = Rotation.random(100, random_state=6).as_matrix()
    expect = (Rotation.from_matrix(R.numpy()).inv() * Rotation.from_matrix(R2)).magnitude()
    np.testing.assert_allclose(rot.geodesic_angle(R, _t(R2)).numpy(), expect, atol=TOL)


def test_so3_exp_log_are_the_axis_angle_maps():
    aa = _t(_random_rotvecs(50, seed=7))
    torch.testing.assert_close(rot.so3_exp(aa), rot.axis_angle_to_matrix(aa))
    torch.testing.assert_close(rot.so3_log(rot.so3_exp(aa))[:-1], aa[:-1], atol=TOL, rtol=0)


def test_unwrap_angles_matches_numpy():
    rng = np.random.default_rng(8)
    smooth = np.cumsum(rng.normal(0, 0.3, (2, 100, 5)), axis=1)
    wrapped = np.angle(np.exp(1j * smooth))
    out = rot.unwrap_angles(_t(wrapped), dim=-2).numpy()
    np.testing.assert_allclose(out, np.unwrap(wrapped, axis=-2), atol=1e-12)
    np.testing.assert_allclose(out - out[:, :1] , smooth - smooth[:, :1], atol=1e-9)


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(0)
    aa = (torch.rand(6, 3, generator=g, dtype=torch.float64) - 0.5) * 4
    aa[0] = torch.tensor([1e-7, -2e-7, 1e-7], dtype=torch.float64)
    aa.requires_grad_(True)
    assert torch.autograd.gradcheck(rot.axis_angle_to_matrix, (aa,))
    R = rot.axis_angle_to_matrix(aa[1:].detach()).requires_grad_(True)
    assert torch.autograd.gradcheck(rot.matrix_to_axis_angle, (R,))
    assert torch.autograd.gradcheck(rot.matrix_to_quat, (R,))
    assert torch.autograd.gradcheck(rot.matrix_to_euler_zxy, (R,))
    e = torch.tensor([[0.3, 0.2, -1.0], [2.0, -1.2, 0.5]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rot.euler_zxy_to_matrix, (e,))
    r6 = torch.randn(4, 6, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rot.rot6d_to_matrix, (r6,))
    q = torch.randn(4, 4, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rot.quat_to_matrix, (q,))
    R2 = rot.axis_angle_to_matrix(torch.randn(5, 3, generator=g, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(rot.geodesic_angle, (R, R2))


def test_batched_leading_dims_and_float32():
    aa = torch.randn(2, 3, 4, 3)
    R = rot.axis_angle_to_matrix(aa)
    assert R.shape == (2, 3, 4, 3, 3) and R.dtype == torch.float32
    assert rot.matrix_to_euler_zxy(R).shape == (2, 3, 4, 3)
    assert rot.matrix_to_rot6d(R).shape == (2, 3, 4, 6)


def test_bad_shape_raises_clear_error():
    with pytest.raises(ShapeError, match=r"got shape \(4, 2\), expected \(\.\.\., 3\)"):
        rot.axis_angle_to_matrix(torch.zeros(4, 2))


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("angle", [0.3, math.pi / 2, 2.5])
def test_so3_log_gradient_is_finite_at_exact_axis_rotations(axis, angle):
    """A rotation exactly about a coordinate axis has two Shepperd candidates at exactly 0; their sqrt once gave
    NaN gradients (0 / 0), which turned a physics training step non-finite. The gradient now passes gradcheck."""
    R = torch.as_tensor(Rotation.from_rotvec(angle * np.eye(3)[axis]).as_matrix(), dtype=torch.float64)
    for i in range(3):  # make the axis row / column exact, as a hand-built rotation has them
        if i != axis:
            R[axis, i] = R[i, axis] = 0.0
    R[axis, axis] = 1.0
    R.requires_grad_(True)
    rot.so3_log(R).sum().backward()
    assert torch.isfinite(R.grad).all(), R.grad
    assert torch.autograd.gradcheck(rot.so3_log, (R.detach().clone().requires_grad_(True),))
