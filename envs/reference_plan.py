"""Per-episode reference plan: randomised placement, cut at the lift, straight line to the goal, servo targets.

Pure functions on arrays (no simulator state beyond FK constants of the forearm).

Forearm kinematics of the Adroit (checked against MuJoCo FK in tests/test_envs.py): the 3 arm slides act along
the forearm's rest axes R0 and the 3 hinges rotate about its rest x, then y, then z (intrinsic XYZ):
    p_forearm = p0 + R0 [ARTx, ARTy, ARTz],   R_forearm = R0 Rx(ARRx) Ry(ARRy) Rz(ARRz).
A world transform G = (R_g, t_g) of the whole hand therefore maps to new arm joints in closed form.

Glossary: T reference frames, L planned frames (cut + line to goal), J = 30 joints.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

import dhoi_bench.retarget.constants as C

ARM_SLIDES = slice(0, 3)
ARM_HINGES = slice(3, 6)


@dataclass(frozen=True)
class ForearmRest:
    """p0 (3,) [m] and R0 (3, 3) of the forearm body at qpos = 0 (world frame)."""

    p0: np.ndarray
    R0: np.ndarray


def transform_arm(qpos: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, rest: ForearmRest) -> np.ndarray:
    """(T, J) joints of the hand moved rigidly by x -> R_g x + t_g in the world (fingers and wrist unchanged)."""
    q = np.array(qpos, dtype=np.float64, copy=True)
    p = rest.p0 + q[:, ARM_SLIDES] @ rest.R0.T
    R = rest.R0 @ Rotation.from_euler("XYZ", q[:, ARM_HINGES]).as_matrix()
    p_new = p @ R_g.T + t_g
    R_new = rest.R0.T @ R_g @ R
    q[:, ARM_SLIDES] = (p_new - rest.p0) @ rest.R0
    q[:, ARM_HINGES] = Rotation.from_matrix(R_new).as_euler("XYZ")
    return q


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Plan:
    """The reference of one episode (all world/table frame).

    Attributes:
        qpos: (L, J) reference joint positions; keypoints: (L, 6, 3) palm + tips T, I, M, R, L [m].
        obj_com: (L, 3) reference object centre of mass [m]; obj_R: (L, 3, 3) object rotation.
        obj_origin0: (3,) object mesh origin at frame 0; obj_R0 as obj_R[0].
        pregrasp: the pre-grasp frame (<= cut); cut: the last human frame kept; goal: (3,) [m].
    """

    qpos: np.ndarray
    keypoints: np.ndarray
    obj_com: np.ndarray
    obj_R: np.ndarray
    obj_origin0: np.ndarray
    pregrasp: int
    cut: int
    goal: np.ndarray

    @property
    def length(self) -> int:
        return int(self.qpos.shape[0])


def make_plan(
    qpos: np.ndarray, keypoints: np.ndarray, object_pose: np.ndarray, pregrasp: int, com_local: np.ndarray,
    rest: ForearmRest, yaw: float, shift: np.ndarray, goal: np.ndarray, lift_cut: float, goal_step: float,
) -> Plan:
    """Place, cut and complete a reference.

    Args:
        qpos: (T, J), keypoints: (T, 6, 3), object_pose: (T, 4, 4) T_table_obj of the RobotReference.
        com_local: (3,) centre of mass in the object frame.
        yaw: rotation [rad] about the vertical axis through the object's start; shift: (3,) translation added
            after it (object start moves by `shift`).
        goal: (3,) goal of the object's centre of mass [m].
        lift_cut: cut the reference after the first frame where the object origin has risen this much [m]
            (at its highest frame if it never does).
        goal_step: length of each straight-line step to the goal [m].
    """
    c = object_pose[0, :3, 3].copy()
    R_g = yaw_matrix(yaw)
    t_g = c + shift - R_g @ c
    q = transform_arm(qpos, R_g, t_g, rest)
    kp = keypoints @ R_g.T + t_g
    obj_R = np.einsum("ij,tjk->tik", R_g, object_pose[:, :3, :3])
    obj_o = object_pose[:, :3, 3] @ R_g.T + t_g
    rise = object_pose[:, 2, 3] - object_pose[0, 2, 3]
    above = np.nonzero(rise >= lift_cut)[0]
    cut = int(above[0]) if len(above) else int(np.argmax(rise))
    q, kp, obj_R, obj_o = q[: cut + 1], kp[: cut + 1], obj_R[: cut + 1], obj_o[: cut + 1]
    com = obj_o + np.einsum("tij,j->ti", obj_R, com_local)
    delta = np.asarray(goal, dtype=np.float64) - com[-1]
    n = int(np.ceil(np.linalg.norm(delta) / goal_step))
    if n > 0:
        s = (np.arange(1, n + 1) / n)[:, None]
        d = s * delta  # (n, 3)
        q_line = np.repeat(q[-1:], n, axis=0)
        q_line[:, ARM_SLIDES] += d @ rest.R0
        q = np.concatenate([q, q_line])
        kp = np.concatenate([kp, kp[-1][None] + d[:, None, :]])
        com = np.concatenate([com, com[-1] + d])
        obj_R = np.concatenate([obj_R, np.repeat(obj_R[-1:], n, axis=0)])
    return Plan(qpos=q, keypoints=kp, obj_com=com, obj_R=obj_R, obj_origin0=obj_o[0], pregrasp=min(int(pregrasp), cut),
                cut=cut, goal=np.asarray(goal, dtype=np.float64))


def closing_direction(jac_tips: np.ndarray, tips: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(J,) in {-1, 0, 1}: the sign that moves each flexion joint's fingertips towards the object centre.

    Args:
        jac_tips: (5, 3, J) positional Jacobians of the fingertip sites; tips: (5, 3); centre: (3,) [m].
    Only finger flexion joints get a sign (not the arm, wrist, FF/MF/RF/LF J3 abduction or LFJ4).
    """
    u = tips - centre
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-9)
    grad = np.einsum("ki,kij->j", u, jac_tips)
    mask = np.zeros(C.N_JOINTS, dtype=bool)
    for i, name in enumerate(C.ADROIT_JOINTS):
        mask[i] = name in C.FINGER_JOINTS and name not in ("FFJ3", "MFJ3", "RFJ3", "LFJ3", "LFJ4")
    return np.where(mask & (np.abs(grad) > 1e-3), -np.sign(grad), 0.0)
