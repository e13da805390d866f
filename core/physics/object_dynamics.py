"""Rigid-object Newton-Euler dynamics: the object wrench of paper Eq. (wrench).

Glossary: `...` any leading batch dims; T frames; world = the trajectory frame (camera or world, whichever the
trajectory uses; gravity must be given in that frame).

Conventions:
- Pose `(R, t)` maps the object's *mesh* frame to the world: x_world = R x_mesh + t. The centre of mass sits at
  `com_body` in the mesh frame, so its world position is c = R com_body + t (mesh origin != com in general).
- `inertia_body (3, 3)` [kg m^2] is about the com, with axes parallel to the mesh frame's axes.
  The world-frame inertia is I_w = R I_body R^T.
- The wrench `w = [f; tau] (..., 6)` is the net *non-gravitational* external force [N] and torque about the com
  [N m], both in world coordinates, needed to produce the motion:
      f = m (a_com - g),  tau = I_w wdot + w x (I_w w)            (paper Eq. wrench)
  with `g` the gravity vector (e.g. (0, 0, -9.81)), `w` the world angular velocity and `wdot = dw/dt`.

Finite-difference scheme (`object_kinematics`, dt = 1 / fps, needs T >= 3):
- Midpoint (between-frame) quantities, exact for constant velocity over a step:
      v_{t+1/2} = (c_{t+1} - c_t) / dt
      w_{t+1/2} = R_t log(R_t^T R_{t+1}) / dt      (body-frame log rotated to world; R_t or R_{t+1} give the same)
- Frame velocities: central average of the two adjacent midpoints for interior frames,
      w_t = (w_{t-1/2} + w_{t+1/2}) / 2,  and one-sided w_0 = w_{1/2}, w_{T-1} = w_{T-3/2} at the ends.
- Frame accelerations: compact central second difference for interior frames,
      a_t = (v_{t+1/2} - v_{t-1/2}) / dt = (c_{t+1} - 2 c_t + c_{t-1}) / dt^2,  wdot_t = (w_{t+1/2} - w_{t-1/2}) / dt,
  and at the ends the one-sided second difference over the first / last three frames, which equals the value at
  the neighbouring interior frame (a_0 = a_1, a_{T-1} = a_{T-2}; same for wdot).
  Interior frames are second-order accurate (error O(dt^2)); end frames are first-order.
Everything is vectorised over frames and batch dims and differentiable (float32 or float64).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from dhoi_bench.core.errors import ShapeError, ValidationError, check_shape
from dhoi_bench.core.rotations import so3_log

__all__ = ["ObjectKinematics", "object_kinematics", "newton_euler_wrench", "object_wrench", "mass_properties"]


class ObjectKinematics(NamedTuple):
    """Per-frame kinematics of the object's centre of mass, all in world coordinates.

    com (..., T, 3) [m]; com_acc (..., T, 3) [m/s^2]; ang_vel (..., T, 3) [rad/s]; ang_acc (..., T, 3) [rad/s^2].
    """

    com: torch.Tensor
    com_acc: torch.Tensor
    ang_vel: torch.Tensor
    ang_acc: torch.Tensor


def _as_like(x, ref: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(x, dtype=ref.dtype, device=ref.device)


def _check_fps(fps: float) -> float:
    fps = float(fps)
    if not np.isfinite(fps) or fps <= 0:
        raise ValidationError(f"fps must be a positive finite number, got {fps}")
    return fps


def _pad_ends(mid_diff: torch.Tensor) -> torch.Tensor:
    """(..., T-2, 3) interior values -> (..., T, 3) by repeating the first and last interior frame."""
    return torch.cat([mid_diff[..., :1, :], mid_diff, mid_diff[..., -1:, :]], dim=-2)


def object_kinematics(R: torch.Tensor, t: torch.Tensor, com_body, fps: float) -> ObjectKinematics:
    """Centre-of-mass position/acceleration and angular velocity/acceleration by finite differences.

    Args:
        R: (..., T, 3, 3) mesh-to-world rotations.
        t: (..., T, 3) [m] mesh-origin positions in the world.
        com_body: (3,) [m] centre of mass in the mesh frame (tensor or array).
        fps: frames per second [1/s].
    Returns:
        `ObjectKinematics`; see the module docstring for the exact scheme.
    """
    check_shape("R", R.shape, (None, 3, 3))
    check_shape("t", t.shape, (None, 3))
    if R.shape[:-2] != t.shape[:-1]:
        raise ShapeError(f"R {tuple(R.shape)} and t {tuple(t.shape)} disagree on (..., T)")
    T = t.shape[-2]
    if T < 3:
        raise ShapeError(f"object_kinematics needs at least 3 frames for second differences, got T={T}")
    dt = 1.0 / _check_fps(fps)
    com_body = _as_like(com_body, t)
    check_shape("com_body", com_body.shape, (3,))

    com = torch.einsum("...ij,j->...i", R, com_body) + t  # (..., T, 3)
    v_mid = (com[..., 1:, :] - com[..., :-1, :]) / dt  # (..., T-1, 3)
    rel = R[..., :-1, :, :].transpose(-1, -2) @ R[..., 1:, :, :]  # (..., T-1, 3, 3) body-frame step
    w_mid = torch.einsum("...ij,...j->...i", R[..., :-1, :, :], so3_log(rel)) / dt  # (..., T-1, 3) world

    ang_vel = torch.cat([w_mid[..., :1, :], 0.5 * (w_mid[..., 1:, :] + w_mid[..., :-1, :]), w_mid[..., -1:, :]],
                        dim=-2)
    com_acc = _pad_ends((v_mid[..., 1:, :] - v_mid[..., :-1, :]) / dt)
    ang_acc = _pad_ends((w_mid[..., 1:, :] - w_mid[..., :-1, :]) / dt)
    return ObjectKinematics(com=com, com_acc=com_acc, ang_vel=ang_vel, ang_acc=ang_acc)


def newton_euler_wrench(R: torch.Tensor, ang_vel: torch.Tensor, ang_acc: torch.Tensor, com_acc: torch.Tensor,
                        mass, inertia_body, gravity) -> torch.Tensor:
    """Newton-Euler wrench from given kinematics (no finite differences).

    Args:
        R: (..., 3, 3) mesh-to-world rotation.
        ang_vel, ang_acc: (..., 3) world angular velocity [rad/s] and its time derivative [rad/s^2].
        com_acc: (..., 3) [m/s^2] world acceleration of the centre of mass.
        mass: scalar [kg] (float or 0-d tensor, may require grad).
        inertia_body: (3, 3) [kg m^2] about the com, mesh-frame axes.
        gravity: (3,) [m/s^2] gravity vector in the world frame.
    Returns:
        (..., 6) wrench [f (N), tau (N m) about the com], world coordinates.
    """
    check_shape("R", R.shape, (3, 3))
    for name, x in (("ang_vel", ang_vel), ("ang_acc", ang_acc), ("com_acc", com_acc)):
        check_shape(name, x.shape, (3,))
    inertia_body = _as_like(inertia_body, com_acc)
    gravity = _as_like(gravity, com_acc)
    mass = _as_like(mass, com_acc)
    check_shape("inertia_body", inertia_body.shape, (3, 3))
    check_shape("gravity", gravity.shape, (3,))
    if mass.ndim != 0:
        raise ShapeError(f"mass: got shape {tuple(mass.shape)}, expected a scalar")

    force = mass * (com_acc - gravity)
    # I_w x = R I (R^T x): two mat-vecs instead of forming I_w.
    def inertia_world(x: torch.Tensor) -> torch.Tensor:
        xb = torch.einsum("...ji,...j->...i", R, x)
        return torch.einsum("...ij,...j->...i", R, torch.einsum("ij,...j->...i", inertia_body, xb))

    torque = inertia_world(ang_acc) + torch.cross(ang_vel, inertia_world(ang_vel), dim=-1)
    return torch.cat([force, torque], dim=-1)


def object_wrench(R: torch.Tensor, t: torch.Tensor, mass, inertia_body, com_body, fps: float,
                  gravity) -> torch.Tensor:
    """Object wrench trajectory of paper Eq. (wrench) from a pose trajectory.

    Args:
        R: (..., T, 3, 3) mesh-to-world rotations; t: (..., T, 3) [m] mesh-origin positions.
        mass: [kg]; inertia_body: (3, 3) [kg m^2] about the com (mesh axes); com_body: (3,) [m] mesh frame.
        fps: [1/s]; gravity: (3,) [m/s^2] world frame.
    Returns:
        (..., T, 6) [f (N), tau (N m) about the com], world coordinates. Kinematics per `object_kinematics`.
    """
    kin = object_kinematics(R, t, com_body, fps)
    return newton_euler_wrench(R, kin.ang_vel, kin.ang_acc, kin.com_acc, mass, inertia_body, gravity)


def mass_properties(mesh, mass: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass and inertia of a solid, uniform-density mesh of the given mass.

    Args:
        mesh: `trimesh.Trimesh` in metres, watertight with consistent outward winding.
        mass: [kg] > 0; density = mass / volume.
    Returns:
        com_body (3,) [m] in the mesh frame; inertia_body (3, 3) [kg m^2] about the com, mesh-frame axes.
    Raises:
        ValidationError: the mesh is not watertight, has non-positive volume (inverted winding), or mass <= 0.
    """
    mass = float(mass)
    if not np.isfinite(mass) or mass <= 0:
        raise ValidationError(f"mass must be positive and finite, got {mass}")
    if not mesh.is_watertight:
        raise ValidationError(
            f"mass_properties needs a watertight mesh (got {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, "
            "not watertight): repair it (e.g. trimesh.repair.fill_holes) or use its convex hull")
    volume = float(mesh.volume)
    if not np.isfinite(volume) or volume <= 0:
        raise ValidationError(f"mesh volume is {volume} m^3; expected > 0 (inverted faces? try mesh.invert())")
    props = mesh.mass_properties  # computed at the mesh's own density
    density = mass / volume
    com_body = np.asarray(props["center_mass"], dtype=np.float64)
    # trimesh's inertia is about the com for its density; rescale to ours.
    inertia_body = np.asarray(props["inertia"], dtype=np.float64) * (density / float(props["density"]))
    return com_body, 0.5 * (inertia_body + inertia_body.T)
