"""Per-episode reference plan: randomised placement, cut at the lift, straight line to the goal, servo targets;
and where the object rests at the start (`stable_faces`, `rest_on_table`).

Pure functions on arrays (no simulator state beyond FK constants of the forearm).

Forearm kinematics of the Adroit (checked against MuJoCo FK in tests/test_envs.py): the 3 arm slides act along
the forearm's rest axes R0 and the 3 hinges rotate about its rest x, then y, then z (intrinsic XYZ):
    p_forearm = p0 + R0 [ARTx, ARTy, ARTz],   R_forearm = R0 Rx(ARRx) Ry(ARRy) Rz(ARRz).
A world transform G = (R_g, t_g) of the whole hand therefore maps to new arm joints in closed form.

Resting pose of the object at the start (the reference's frame 0 may be tilted, floating or sunken when it comes
from an estimate): among the faces of the object's convex hull on which it can rest (the centre of mass projects
inside the face), take the one whose outward normal is nearest to pointing down in the frame-0 pose, turn the
object by the smallest rotation that makes that normal point straight down (about its centre of mass), and lift
or lower it until its lowest point touches the table (z = 0). `scene.settle_on_table` then lets physics settle it.

Glossary: T reference frames, L planned frames (cut + line to goal), J = 30 joints, V hull vertices, N faces.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.transform import Rotation

import dhoi_bench.retarget.constants as C

ARM_SLIDES = slice(0, 3)
ARM_HINGES = slice(3, 6)


@dataclass(frozen=True)
class ForearmRest:
    """p0 (3,) [m] and R0 (3, 3) of the forearm body at qpos = 0 (world frame)."""

    p0: np.ndarray
    R0: np.ndarray


def transform_arm(
    qpos: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, rest: ForearmRest, hinge_ranges: np.ndarray | None = None,
) -> np.ndarray:
    """(T, J) joints of the hand moved rigidly by x -> R_g x + t_g in the world (fingers and wrist unchanged).

    The hinge angles are the Euler triple nearest the original ones, inside `hinge_ranges` (3, 2) when given
    (`nearest_euler_xyz`)."""
    q = np.array(qpos, dtype=np.float64, copy=True)
    p = rest.p0 + q[:, ARM_SLIDES] @ rest.R0.T
    R = rest.R0 @ Rotation.from_euler("XYZ", q[:, ARM_HINGES]).as_matrix()
    p_new = p @ R_g.T + t_g
    R_new = rest.R0.T @ R_g @ R
    q[:, ARM_SLIDES] = (p_new - rest.p0) @ rest.R0
    q[:, ARM_HINGES] = nearest_euler_xyz(Rotation.from_matrix(R_new).as_euler("XYZ"), np.asarray(qpos)[:, ARM_HINGES],
                                          hinge_ranges)
    return q


def nearest_euler_xyz(euler: np.ndarray, near: np.ndarray, ranges: np.ndarray | None = None) -> np.ndarray:
    """(T, 3) the intrinsic-XYZ angles of the same rotations as `euler` (T, 3) nearest to `near` (T, 3).

    Every rotation has two XYZ triples, (a, b, c) and (a + pi, pi - b, c + pi), each up to multiples of 2 pi;
    scipy returns the one with |b| <= pi / 2. The arm hinges range past pi / 2 (`constants.ARM_RANGES`), so the
    triple nearest the original joints - among those inside `ranges` (3, 2), if any - keeps a moved reference
    continuous and inside the ranges.
    """
    e = np.asarray(euler, dtype=np.float64)
    near = np.asarray(near, dtype=np.float64)
    alt = np.stack([e[:, 0] + np.pi, np.pi - e[:, 1], e[:, 2] + np.pi], axis=1)
    cands = []
    for base in (e, alt):
        base = base + 2 * np.pi * np.round((near - base) / (2 * np.pi))
        for k in np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1])).reshape(3, -1).T:
            cands.append(base + 2 * np.pi * k)
    cands = np.stack(cands, axis=1)  # (T, 54, 3)
    cost = np.linalg.norm(cands - near[:, None], axis=2)
    if ranges is not None:
        r = np.asarray(ranges, dtype=np.float64)
        outside = ((cands < r[:, 0] - 1e-9) | (cands > r[:, 1] + 1e-9)).any(axis=2)
        cost = cost + 1e3 * outside
    return cands[np.arange(len(e)), np.argmin(cost, axis=1)]


def yaw_matrix(yaw: float) -> np.ndarray:
    """(3, 3) rotation by `yaw` [rad] about the world z axis."""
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
    hinge_ranges: np.ndarray | None = None,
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
        hinge_ranges: (3, 2) ranges of the arm hinges, to pick their in-range Euler angles (`transform_arm`).
    """
    c = object_pose[0, :3, 3].copy()
    R_g = yaw_matrix(yaw)
    t_g = c + shift - R_g @ c
    q = transform_arm(qpos, R_g, t_g, rest, hinge_ranges)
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


@dataclass(frozen=True)
class RestFaces:
    """The faces of an object's convex hull it can rest on (object frame).

    Attributes:
        normals: (N, 3) outward unit normals; offsets: (N,) support distance max_v n . v [m];
        margins: (N,) distance of the centre of mass projection to the face's border [m] (how stable).
    """

    normals: np.ndarray
    offsets: np.ndarray
    margins: np.ndarray


def stable_faces(verts: np.ndarray, com: np.ndarray, min_margin: float = 1e-4) -> RestFaces:
    """Faces of the convex hull of `verts` (V, 3) [m] on which the object rests stably.

    A face (coplanar hull facets merged) is stable when the projection of the centre of mass `com` (3,) along its
    normal lies inside it by at least `min_margin` [m]. Falls back to the face with the largest (least negative)
    margin if none is (a degenerate hull).
    """
    verts = np.asarray(verts, dtype=np.float64)
    hull = ConvexHull(verts)
    groups: dict[tuple, list[int]] = {}
    for k, eq in enumerate(hull.equations):  # eq = [n, -offset], n outward unit
        key = tuple(np.round(eq[:3], 6)) + (round(float(eq[3]), 6),)
        groups.setdefault(key, []).append(k)
    normals, offsets, margins = [], [], []
    for ks in groups.values():
        n = hull.equations[ks[0], :3]
        pts = verts[np.unique(hull.simplices[ks].ravel())]
        u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        w = np.cross(n, u)
        xy = np.stack([pts @ u, pts @ w], axis=1)
        c = np.array([com @ u, com @ w])
        try:
            h2 = ConvexHull(xy)
        except QhullError:  # a sliver: fewer than 3 non-collinear points
            continue
        margin = float(np.min(-(h2.equations[:, :2] @ c + h2.equations[:, 2])))  # > 0 inside
        normals.append(n)
        offsets.append(float(np.max(pts @ n)))
        margins.append(margin)
    normals_a, offsets_a, margins_a = np.array(normals), np.array(offsets), np.array(margins)
    keep = margins_a >= min_margin
    if not keep.any():
        keep = margins_a == margins_a.max()
    return RestFaces(normals=normals_a[keep], offsets=offsets_a[keep], margins=margins_a[keep])


def rest_on_table(T_world_obj: np.ndarray, faces: RestFaces, verts: np.ndarray, com: np.ndarray) -> np.ndarray:
    """(4, 4) the object resting on the table (z = 0) on the stable face nearest to its pose `T_world_obj`.

    The object turns about its centre of mass by the smallest rotation that points the chosen face's normal
    straight down, then moves vertically until its lowest vertex (of `verts` (V, 3), object frame) is at z = 0;
    x, y of the centre of mass are kept. A pose already resting on a stable face is returned unchanged (up to
    rounding).
    """
    T = np.asarray(T_world_obj, dtype=np.float64)
    R, p = T[:3, :3], T[:3, 3]
    down = np.array([0.0, 0.0, -1.0])
    n_world = faces.normals @ R.T  # (N, 3)
    k = int(np.argmax(n_world @ down))
    R_fix = _rotation_between(n_world[k], down)
    R_new = R_fix @ R
    com_world = p + R @ com
    p_new = com_world - R_new @ com
    p_new[2] -= float(np.min(verts @ R_new.T + p_new, axis=0)[2])
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R_new, p_new
    return out


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking unit vector a to unit vector b."""
    a = a / np.linalg.norm(a)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-12:
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(np.pi * axis / np.linalg.norm(axis)).as_matrix()
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)
