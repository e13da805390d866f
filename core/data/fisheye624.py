"""The Fisheye624 camera model of Project Aria (HOT3D's RGB stream): projection of camera-frame points
[m] to pixels, as projectaria_tools defines it (6 radial, 2 tangential and 4 thin-prism coefficients).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dhoi_bench.core.errors import ShapeError

__all__ = ["fisheye624_project", "Fisheye624"]


def fisheye624_project(points_cam: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Project camera-frame points with the Fisheye624 model (projectaria_tools' FISHEYE624 reading).

    params: (15,) [f, cx, cy, k0..k5, p0, p1, s0..s3] (projectaria single focal) or (16,)
    [fx, fy, cx, cy, k0..k5, p0, p1, s0..s3] (HOT3D-Clips `projection_params`, as hand_tracking_toolkit reads it).
    With r = |(x, y)|, theta = atan2(r, z):
        theta_d = theta (1 + k0 theta^2 + k1 theta^4 + ... + k5 theta^12)
        (u, v) = theta_d / r (x, y)                       (-> (x, y) / z as r -> 0)
        r2 = u^2 + v^2
        u_d = u + p0 (r2 + 2 u^2) + 2 p1 u v + s0 r2 + s1 r2^2
        v_d = v + p1 (r2 + 2 v^2) + 2 p0 u v + s2 r2 + s3 r2^2
        pixel = (fx u_d + cx, fy v_d + cy)
    Zero distortion is the equidistant model: pixel = c + f theta (x, y) / r.
    points_cam: (..., 3) [m] -> (..., 2) [px].
    """
    p = np.asarray(points_cam, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ShapeError(f"fisheye624_project points: got shape {p.shape}, expected (..., 3)")
    fx, fy, cx, cy, k, tan, prism = _split_params(params)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    r = np.hypot(x, y)
    theta = np.arctan2(r, z)
    t2 = theta * theta
    poly = np.zeros_like(theta)
    for kk in k[::-1]:  # Horner: k0 t2 + k1 t2^2 + ... + k5 t2^6
        poly = (poly + kk) * t2
    small = r < 1e-12
    scale = np.where(small, 1.0 / np.where(small, z, 1.0), theta * (1.0 + poly) / np.where(small, 1.0, r))
    u, v = scale * x, scale * y
    r2 = u * u + v * v
    ud = u + tan[0] * (r2 + 2 * u * u) + 2 * tan[1] * u * v + prism[0] * r2 + prism[1] * r2 * r2
    vd = v + tan[1] * (r2 + 2 * v * v) + 2 * tan[0] * u * v + prism[2] * r2 + prism[3] * r2 * r2
    return np.stack([fx * ud + cx, fy * vd + cy], axis=-1)


def _split_params(params: Any) -> tuple[float, float, float, float, np.ndarray, np.ndarray, np.ndarray]:
    q = np.asarray(params, dtype=np.float64).ravel()
    if q.size == 15:
        fx = fy = q[0]
        cx, cy, rest = q[1], q[2], q[3:]
    elif q.size == 16:
        fx, fy, cx, cy, rest = q[0], q[1], q[2], q[3], q[4:]
    else:
        raise ShapeError(f"Fisheye624 params: got {q.size} values, expected 15 [f, cx, cy, k0..k5, p0, p1, "
                         f"s0..s3] or 16 [fx, fy, cx, cy, ...]")
    return float(fx), float(fy), float(cx), float(cy), rest[:6], rest[6:8], rest[8:12]


@dataclass(frozen=True)
class Fisheye624:
    """A Fisheye624 camera: params (15,) or (16,) (`fisheye624_project`), image width and height [px]."""

    params: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "params", np.asarray(self.params, dtype=np.float64).ravel())
        _split_params(self.params)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points [m] -> (..., 2) pixels."""
        return fisheye624_project(points_cam, self.params)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) pinhole part [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (not a projection model for this camera)."""
        fx, fy, cx, cy, *_ = _split_params(self.params)
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
