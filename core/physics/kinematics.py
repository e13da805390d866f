"""Hand generalized coordinates and their time derivatives (the inputs of `dhoi_bench.core.physics.dynamics`).

Glossary: `...` leading batch dims; T frames; D coordinates (51 for the hand); K points fixed on links.
Convention (CONTRACTS.md): q (..., T, 51) = [hand_trans (3) [m], Euler ZXY (a, b, c) [rad] of the 16 MANO joints,
joint j at q[3+3j : 6+3j]], R_j = Rz(a) Rx(b) Ry(c) (`dhoi_bench.core.rotations.matrix_to_euler_zxy`), unwrapped
over time so that q is continuous across the +-pi wrap.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch

from dhoi_bench.core.errors import ShapeError, ValidationError, check_shape
from dhoi_bench.core.rotations import matrix_to_euler_zxy, unwrap_angles

if TYPE_CHECKING:
    from dhoi_bench.core.trajectory import HOITrajectory

__all__ = ["generalized_coordinates", "finite_differences", "trajectory_state", "forward_kinematics", "point_positions",
           "point_jacobian"]


def generalized_coordinates(hand_rotmats, hand_trans) -> torch.Tensor:
    """q (..., T, 51) from hand_rotmats (..., T, 16, 3, 3) and hand_trans (..., T, 3) [m].

    numpy inputs are converted to torch (float64 stays float64). The Euler angles are unwrapped along T.
    """
    R = torch.as_tensor(hand_rotmats)
    t = torch.as_tensor(hand_trans).to(R.dtype)
    check_shape("hand_rotmats", tuple(R.shape), (None, 16, 3, 3))
    check_shape("hand_trans", tuple(t.shape), (None, 3))
    if R.shape[:-3] != t.shape[:-1]:
        raise ShapeError(f"hand_rotmats {tuple(R.shape)} and hand_trans {tuple(t.shape)}: leading (..., T) differ")
    e = matrix_to_euler_zxy(R).reshape(*R.shape[:-3], 48)  # (..., T, 48)
    return torch.cat([t, unwrap_angles(e, dim=-2)], -1)


def finite_differences(q, fps: float):
    """(qd, qdd), each shaped like q (..., T, D), by central differences along T.

    Interior frames: qd = (q[t+1] - q[t-1]) / 2dt, qdd = (q[t+1] - 2q[t] + q[t-1]) / dt^2. End frames use
    second-order one-sided stencils, qd = (-3q0 + 4q1 - q2) / 2dt and qdd = (2q0 - 5q1 + 4q2 - q3) / dt^2
    (mirrored at the last frame), so both are exact on quadratic trajectories. Needs T >= 4. Works on torch
    tensors (differentiable) and numpy arrays (returns numpy).
    """
    if not (np.isfinite(fps) and fps > 0):
        raise ValidationError(f"fps: got {fps!r}, expected a positive number")
    if q.ndim < 2 or q.shape[-2] < 4:
        raise ShapeError(f"q: got shape {tuple(q.shape)}, expected (..., T, D) with T >= 4")
    cat = (lambda xs: torch.cat(xs, -2)) if isinstance(q, torch.Tensor) else (lambda xs: np.concatenate(xs, -2))
    dt = 1.0 / float(fps)
    T = q.shape[-2]
    x = lambda i: q[..., i % T:i % T + 1, :]  # noqa: E731 - frame i (negative: from the end) as (..., 1, D)
    qd_mid = (q[..., 2:, :] - q[..., :-2, :]) / (2.0 * dt)
    qd0 = (-3.0 * x(0) + 4.0 * x(1) - x(2)) / (2.0 * dt)
    qdn = (3.0 * x(-1) - 4.0 * x(-2) + x(-3)) / (2.0 * dt)
    qdd_mid = (q[..., 2:, :] - 2.0 * q[..., 1:-1, :] + q[..., :-2, :]) / dt ** 2
    qdd0 = (2.0 * x(0) - 5.0 * x(1) + 4.0 * x(2) - x(3)) / dt ** 2
    qddn = (2.0 * x(-1) - 5.0 * x(-2) + 4.0 * x(-3) - x(-4)) / dt ** 2
    return cat([qd0, qd_mid, qdn]), cat([qdd0, qdd_mid, qddn])


def trajectory_state(traj: "HOITrajectory") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(q, qd, qdd) (T, 51) float64 of one clip, from its hand_rotmats, hand_trans and fps."""
    q = generalized_coordinates(torch.as_tensor(traj.hand_rotmats, dtype=torch.float64),
                                torch.as_tensor(traj.hand_trans, dtype=torch.float64))
    qd, qdd = finite_differences(q, traj.fps)
    return q, qd, qdd


# ---------------------------------------------------------------- forward kinematics of the link tree
def _elementary(axis: int, ang: torch.Tensor) -> torch.Tensor:
    """Rotation (..., 3, 3) by `ang (...)` [rad] about coordinate axis 0 = x, 1 = y, 2 = z."""
    c, s = torch.cos(ang), torch.sin(ang)
    o, z = torch.ones_like(ang), torch.zeros_like(ang)
    rows = {0: ((o, z, z), (z, c, -s), (z, s, c)), 1: ((c, z, s), (z, o, z), (-s, z, c)),
            2: ((c, -s, z), (s, c, z), (z, z, o))}[axis]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def forward_kinematics(q: torch.Tensor, parents, joints_rest) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Link frames of the 16-link tree at q (..., 51) (convention in the module docstring).

    Args:
        parents: (16,) with parents[j] < j; joints_rest: (16, 3) [m] rest joints (world-aligned rest frames).
    Returns:
        R_world (..., 16, 3, 3), origins (..., 16, 3) [m] (= posed joints), hinge axes in world
        (..., 16, 3 hinges z|x|y, 3).
    """
    check_shape("q", tuple(q.shape), (51,))
    e = q[..., 3:].reshape(*q.shape[:-1], 16, 3)
    J = torch.as_tensor(joints_rest).to(q.dtype).to(q.device)
    par = [int(p) for p in parents]
    rots: list[torch.Tensor] = []
    origins: list[torch.Tensor] = []
    axes = []
    for j in range(16):
        if par[j] < 0:
            Rp, x = torch.eye(3, dtype=q.dtype, device=q.device).expand(*q.shape[:-1], 3, 3), q[..., :3] + J[0]
        else:
            Rp = rots[par[j]]
            x = origins[par[j]] + (Rp @ (J[j] - J[par[j]]).unsqueeze(-1)).squeeze(-1)
        R1 = Rp @ _elementary(2, e[..., j, 0])
        R2 = R1 @ _elementary(0, e[..., j, 1])
        axes.append(torch.stack([Rp[..., :, 2], R1[..., :, 0], R2[..., :, 1]], -2))
        rots.append(R2 @ _elementary(1, e[..., j, 2]))
        origins.append(x)
    return torch.stack(rots, -3), torch.stack(origins, -2), torch.stack(axes, -3)


def _points(q, parents, joints_rest, link_ids, offsets):
    ids = torch.as_tensor(link_ids, dtype=torch.int64).reshape(-1)
    off = torch.as_tensor(offsets).to(q.dtype).to(q.device)
    if off.shape != (ids.shape[0], 3) or not bool(((ids >= 0) & (ids < 16)).all()):
        raise ShapeError(f"link_ids must be (K,) in [0, 16) and offsets (K, 3); got {ids.tolist()} and "
                         f"{tuple(off.shape)}")
    R, x, ax = forward_kinematics(q, parents, joints_rest)
    p = x[..., ids, :] + (R[..., ids, :, :] @ off.unsqueeze(-1)).squeeze(-1)
    return ids, p, x, ax


def point_positions(q: torch.Tensor, parents, joints_rest, link_ids, offsets) -> torch.Tensor:
    """World positions (..., K, 3) [m] of K points fixed in link frames.

    Args:
        link_ids: (K,) link of each point; offsets: (K, 3) [m] in the rest frame relative to that link's joint.
    """
    return _points(q, parents, joints_rest, link_ids, offsets)[1]


def point_jacobian(q: torch.Tensor, parents, joints_rest, link_ids, offsets) -> torch.Tensor:
    """Positional Jacobian d p / d q (..., 3K, 51) of the points of `point_positions`; rows 3k..3k+2 are point k's
    x, y, z. Slide columns: identity; hinge columns of the point's ancestors: axis_world x (p - joint origin)."""
    ids, p, x, ax = _points(q, parents, joints_rest, link_ids, offsets)
    par = [int(v) for v in parents]
    anc = torch.zeros(len(ids), 16, dtype=q.dtype, device=q.device)  # (K, 16) 1 where link j moves point k
    for k, j in enumerate(ids.tolist()):
        while j >= 0:
            anc[k, j] = 1.0
            j = par[j]
    lever = p.unsqueeze(-2) - x.unsqueeze(-3)  # (..., K, 16, 3)
    cols = torch.linalg.cross(ax.unsqueeze(-4), lever.unsqueeze(-2).expand(*ax.shape[:-3], len(ids), 16, 3, 3))
    cols = cols * anc[:, :, None, None]  # (..., K, 16, 3 hinges, 3 xyz)
    cols = cols.reshape(*cols.shape[:-3], 48, 3).transpose(-1, -2)  # (..., K, 3, 48)
    eye = torch.eye(3, dtype=q.dtype, device=q.device).expand(*cols.shape[:-2], 3, 3)
    jac = torch.cat([eye, cols], -1)
    return jac.reshape(*jac.shape[:-3], 3 * len(ids), 51)
