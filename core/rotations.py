"""Batched, differentiable rotation conversions (torch).

Glossary: `...` any leading batch dims; T time.
Conventions:
- axis-angle `aa (..., 3)` [rad]: direction = axis, norm = angle; the exponential coordinates of SO(3).
- rotation matrix `R (..., 3, 3)` acts on column vectors: x_world = R x_body.
- quaternion `q_wxyz (..., 4)`: scalar first; conversions to quaternions return w >= 0.
- 6D `r6 (..., 6)`: the first two columns of R, flattened column after column [R00, R10, R20, R01, R11, R21].
- Euler ZXY `e (..., 3)` = (a, b, c) [rad]: intrinsic z, then x, then y, R = Rz(a) Rx(b) Ry(c); equal to
  scipy `Rotation.from_euler("ZXY", e)` and to three MuJoCo hinges declared z, x, y on one body. The
  singularity (gimbal lock) is at b = +-pi/2.

Every function is stable near angle 0 and angle pi (Taylor branches, Shepperd's quaternion extraction).
"""
from __future__ import annotations

import math

import torch

from dhoi_bench.core.errors import check_shape

__all__ = [
    "axis_angle_to_matrix", "matrix_to_axis_angle", "quat_to_matrix", "matrix_to_quat",
    "rot6d_to_matrix", "matrix_to_rot6d", "euler_zxy_to_matrix", "matrix_to_euler_zxy",
    "so3_exp", "so3_log", "geodesic_angle", "unwrap_angles", "skew",
]


def _small(dtype: torch.dtype) -> float:
    """Squared-angle threshold below which Taylor expansions replace closed forms."""
    return 1e-10 if dtype == torch.float64 else 1e-6


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix [v]x (..., 3, 3) of v (..., 3), so that [v]x u = v x u."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(v.shape[:-1] + (3, 3))


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula. aa (..., 3) [rad] -> R (..., 3, 3)."""
    check_shape("axis_angle", aa.shape, (3,))
    theta2 = (aa * aa).sum(-1)
    small = theta2 < _small(aa.dtype)
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(t2)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / t2)
    k = skew(aa)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand(k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def quat_to_matrix(q_wxyz: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w, x, y, z) (..., 4) -> R (..., 3, 3). The input is normalised first."""
    check_shape("quat_wxyz", q_wxyz.shape, (4,))
    q = q_wxyz / q_wxyz.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    r = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1)
    return r.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """R (..., 3, 3) -> unit quaternion (w, x, y, z) (..., 4) with w >= 0 (Shepperd's method, branch-free)."""
    check_shape("rotation matrix", R.shape, (3, 3))
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4 q_i^2 for i = w, x, y, z; the largest one gives a well-conditioned division.
    q2 = torch.stack([
        1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22,
    ], dim=-1)
    # floored at the smallest normal number, not 0: a rotation exactly about a coordinate axis has two candidates
    # at exactly 0, where sqrt's gradient 1 / (2 sqrt(0)) times their zero upstream gradient would be NaN
    q_abs = torch.sqrt(torch.clamp(q2, min=torch.finfo(q2.dtype).tiny))
    cands = torch.stack([
        torch.stack([q2[..., 0], m21 - m12, m02 - m20, m10 - m01], dim=-1),
        torch.stack([m21 - m12, q2[..., 1], m10 + m01, m02 + m20], dim=-1),
        torch.stack([m02 - m20, m10 + m01, q2[..., 2], m12 + m21], dim=-1),
        torch.stack([m10 - m01, m20 + m02, m21 + m12, q2[..., 3]], dim=-1),
    ], dim=-2)
    cands = cands / (2.0 * torch.clamp(q_abs, min=0.1))[..., None]
    best = q_abs.argmax(dim=-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def _quat_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """Quaternion (w >= 0) -> axis-angle, stable near 0 (Taylor) and pi (atan2)."""
    w, v = q[..., 0], q[..., 1:]
    n2 = (v * v).sum(-1)
    small = n2 < _small(q.dtype)
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    w_safe = torch.where(small, torch.clamp(w, min=0.5), w)
    exact = 2.0 * torch.atan2(n, w) / n
    taylor = 2.0 / w_safe - 2.0 * n2 / (3.0 * w_safe ** 3)
    return v * torch.where(small, taylor, exact)[..., None]


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """R (..., 3, 3) -> axis-angle (..., 3) with angle in [0, pi]."""
    return _quat_to_axis_angle(matrix_to_quat(R))


def rot6d_to_matrix(r6: torch.Tensor) -> torch.Tensor:
    """6D (..., 6) = two columns [c0, c1] -> R (..., 3, 3) by Gram-Schmidt (Zhou et al. 2019)."""
    check_shape("rot6d", r6.shape, (6,))
    a1, a2 = r6[..., :3], r6[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """R (..., 3, 3) -> 6D (..., 6), the first two columns."""
    check_shape("rotation matrix", R.shape, (3, 3))
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def euler_zxy_to_matrix(e: torch.Tensor) -> torch.Tensor:
    """Euler ZXY (a, b, c) (..., 3) [rad] -> R = Rz(a) Rx(b) Ry(c) (..., 3, 3)."""
    check_shape("euler_zxy", e.shape, (3,))
    ca, cb, cc = torch.cos(e).unbind(-1)
    sa, sb, sc = torch.sin(e).unbind(-1)
    r = torch.stack([
        ca * cc - sa * sb * sc, -sa * cb, ca * sc + sa * sb * cc,
        sa * cc + ca * sb * sc, ca * cb, sa * sc - ca * sb * cc,
        -cb * sc, sb, cb * cc,
    ], dim=-1)
    return r.reshape(e.shape[:-1] + (3, 3))


def matrix_to_euler_zxy(R: torch.Tensor) -> torch.Tensor:
    """R (..., 3, 3) -> Euler ZXY (a, b, c) (..., 3), b in [-pi/2, pi/2], a, c in (-pi, pi].

    At gimbal lock (|cos b| ~ 0) only a + c (b = +pi/2) or a - c (b = -pi/2) is defined: c is set to 0,
    as scipy does.
    """
    check_shape("rotation matrix", R.shape, (3, 3))
    r01, r11, r21 = R[..., 0, 1], R[..., 1, 1], R[..., 2, 1]
    r20, r22 = R[..., 2, 0], R[..., 2, 2]
    cb = torch.sqrt(r01 * r01 + r11 * r11)
    b = torch.atan2(r21, cb)
    lock = cb < (1e-9 if R.dtype == torch.float64 else 1e-5)
    a = torch.where(lock, torch.atan2(R[..., 1, 0], R[..., 0, 0]), torch.atan2(-r01, r11))
    c = torch.where(lock, torch.zeros_like(b), torch.atan2(-r20, r22))
    return torch.stack([a, b, c], dim=-1)


so3_exp = axis_angle_to_matrix
so3_log = matrix_to_axis_angle


def geodesic_angle(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Angle [rad] of R1^T R2, (...,), via atan2(|sin|, cos): accurate at 0 and at pi, finite gradients."""
    check_shape("R1", R1.shape, (3, 3))
    check_shape("R2", R2.shape, (3, 3))
    d = R1.transpose(-1, -2) @ R2
    cos = (d[..., 0, 0] + d[..., 1, 1] + d[..., 2, 2] - 1.0) / 2.0
    v = torch.stack([d[..., 2, 1] - d[..., 1, 2], d[..., 0, 2] - d[..., 2, 0], d[..., 1, 0] - d[..., 0, 1]], -1)
    sin = torch.sqrt(torch.clamp((v * v).sum(-1), min=1e-30)) / 2.0
    return torch.atan2(sin, cos)


def unwrap_angles(angles: torch.Tensor, dim: int = -2) -> torch.Tensor:
    """Remove 2 pi jumps along `dim` (time), like numpy.unwrap: angles (..., T, D) [rad] by default."""
    diff = angles.diff(dim=dim)
    wrapped = torch.remainder(diff + math.pi, 2.0 * math.pi) - math.pi
    # Keep +pi jumps as +pi (numpy's convention) instead of mapping them to -pi.
    wrapped = torch.where((wrapped == -math.pi) & (diff > 0), torch.full_like(wrapped, math.pi), wrapped)
    correction = torch.cumsum(wrapped - diff, dim=dim)
    first = angles.narrow(dim, 0, 1)
    return torch.cat([first, angles.narrow(dim, 1, angles.shape[dim] - 1) + correction], dim=dim)
