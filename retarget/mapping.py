"""From MANO keypoints in a clip's frame to IK targets on the Adroit hand in the simulator table frame.

Three steps, each a pure function on arrays:

1. `table_transform`: an affine map A (4x4, a rotation, possibly a reflection, and a translation) from the
   clip's frame (camera or world) into the table frame of the relocate tasks:
   - z up = -gravity (the gravity vector is given in the clip's frame; camera clips with `T_world_cam` are
     first taken to the world frame and gravity with them);
   - yaw (`yaw_mode="forearm"`, the default): the horizontal direction of the human forearm (middle MCP ->
     wrist) at the grasp - the frame whose palm centre is nearest the object's centre - becomes -y, the side the
     Adroit forearm comes from (it is mounted at y = -0.7 m pointing +y), so the robot's forearm lines up with
     the human's where it matters (a side grasp of a box otherwise needs the forearm yawed 75-80 degrees);
     `yaw_mode="approach"`: the horizontal direction from the object to the wrist at the first frame becomes
     -y (before issue 12); `yaw_mode="keep"` keeps the clip's own heading;
   - left-hand clips are mirrored across the sagittal (y-z) plane through the object's start, hand and object
     together, onto the right-handed Adroit (`mirror_clip`);
   - translation: the object's mesh origin at the first frame lands at `object_start_xy` (x = -0.06, y = 0, as
     the relocate tasks expect) and the table top (z = 0) is the object's lowest mesh vertex at the first frame
     (the object rests on the table before it is grasped), raised by `table_clearance`.
   Object poses map as T' = A T M, with M = diag(-1, 1, 1, 1) when mirrored, so R' stays a proper rotation and
   the object's mesh must be mirrored in its own frame (v' = M v) - `RobotReference.object_mirrored` says so.
2. `hand_frame`: a right-handed palm frame from 4 palm-rigid keypoints (wrist w, index MCP i, middle MCP m,
   little MCP l): z = (m - w)/|m - w| (along the fingers), x = the part of (i - l) orthogonal to z (across the
   knuckles, towards the index), y = z cross x (the back of a right hand); origin c = w + alpha (m - w).
   The fixed rotation between the MANO wrist frame and the Adroit palm frame is obtained by applying the same
   estimator to the Adroit's own analogue points (palm origin, ffknuckle, mfknuckle, lfknuckle at rest), which
   are rigid in the `palm` body: R_palm_H (and c in palm coordinates) are constants of the robot, and the palm
   target is T_world_palm = [R_H R_palm_H^T, c_H - R_H R_palm_H^T c_palm]. For robot-generated keypoints this
   reduces to the identity mapping.
3. `ik_targets`: keypoints are scaled about the palm centre c by the human-to-robot scale s (robot palm-to-
   middle-tip chain length / the subject's, a per-clip median of bone lengths, or a config value), then each
   correspondence pair gives a position target for a robot site.

Glossary: T frames, K = 21 keypoints (common order), P position pairs, V mesh vertices.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import mujoco
import numpy as np

from dhoi_bench.core.errors import ShapeError, ValidationError
import dhoi_bench.retarget.constants as C
from dhoi_bench.retarget.adroit import keypoint_site_name

MIRROR_X = np.diag([-1.0, 1.0, 1.0])


@dataclass(frozen=True)
class PositionPair:
    """One MANO keypoint driving one Adroit site by a position task.

    Attributes:
        keypoint: index in the 21-keypoint common order.
        site: Adroit site name.
        cost: task weight [1/m].
    """

    keypoint: int
    site: str
    cost: float = 1.0

    def __post_init__(self) -> None:
        if not 0 <= self.keypoint < C.N_KEYPOINTS:
            raise ValidationError(f"PositionPair.keypoint: got {self.keypoint}, expected 0..{C.N_KEYPOINTS - 1}")
        if not (np.isfinite(self.cost) and self.cost >= 0):
            raise ValidationError(f"PositionPair.cost: got {self.cost}, expected a finite value >= 0")


def default_pairs(distal_cost: float = 0.5) -> tuple[PositionPair, ...]:
    """The 5 fingertips (cost 1) and, if distal_cost > 0, the 5 last joints before them (thumb IP, DIPs)."""
    pairs = [PositionPair(k, s, 1.0) for k, s in zip(C.KP_TIPS, C.TIP_SITES)]
    if distal_cost > 0:
        pairs += [PositionPair(k, keypoint_site_name(k), distal_cost) for k in C.KP_DISTALS]
    return tuple(pairs)


@dataclass(frozen=True)
class Correspondence:
    """Keypoint correspondence between MANO and the Adroit hand.

    Attributes:
        pairs: position pairs (fingertips and optional distal joints).
        frame_keypoints: (wrist, index MCP, middle MCP, little MCP) indices for the palm frame.
        palm_alpha: palm centre c = wrist + alpha (middle MCP - wrist); also the centre of the scaling.
        palm_position_cost: [1/m]; palm_orientation_cost: [1/rad] of the palm FrameTask.
    """

    pairs: tuple[PositionPair, ...] = field(default_factory=default_pairs)
    frame_keypoints: tuple[int, int, int, int] = (C.KP_WRIST, C.KP_INDEX_MCP, C.KP_MIDDLE_MCP, C.KP_LITTLE_MCP)
    palm_alpha: float = 0.5
    palm_position_cost: float = 1.0
    palm_orientation_cost: float = 0.2

    def __post_init__(self) -> None:
        if len(self.pairs) == 0:
            raise ValidationError("Correspondence.pairs: empty, give at least the fingertips")
        if len(set(self.frame_keypoints)) != 4 or not all(0 <= k < C.N_KEYPOINTS for k in self.frame_keypoints):
            raise ValidationError(f"Correspondence.frame_keypoints: got {self.frame_keypoints}, expected 4 distinct indices")
        if not 0.0 <= self.palm_alpha <= 1.0:
            raise ValidationError(f"Correspondence.palm_alpha: got {self.palm_alpha}, expected in [0, 1]")
        for name in ("palm_position_cost", "palm_orientation_cost"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValidationError(f"Correspondence.{name}: got {v}, expected a finite value >= 0")


@dataclass(frozen=True)
class MappingConfig:
    """How a clip is placed into the table frame and scaled onto the robot.

    Attributes:
        correspondence: keypoint correspondence.
        scale: human-to-robot scale; None = robot middle-finger chain length / the subject's (median over frames).
        place_on_table: False keeps the gravity-aligned clip frame (no yaw, mirror offset or translation) - for
            keypoints already in the simulator frame.
        yaw_mode: "forearm" (the forearm direction at the grasp becomes -y), "approach" (wrist-from-object
            direction at frame 0 becomes -y) or "keep".
        object_start_xy: where the object's mesh origin sits at frame 0 [m].
        table_clearance: extra height of the object's lowest point above the table at frame 0 [m].
    """

    correspondence: Correspondence = field(default_factory=Correspondence)
    scale: float | None = None
    place_on_table: bool = True
    yaw_mode: Literal["forearm", "approach", "keep"] = "forearm"
    object_start_xy: tuple[float, float] = (-0.06, 0.0)
    table_clearance: float = 0.0

    def __post_init__(self) -> None:
        if self.scale is not None and not (np.isfinite(self.scale) and 0.2 < self.scale < 5.0):
            raise ValidationError(f"MappingConfig.scale: got {self.scale}, expected None or in (0.2, 5)")
        if self.yaw_mode not in ("forearm", "approach", "keep"):
            raise ValidationError(f"MappingConfig.yaw_mode: got {self.yaw_mode!r}, expected 'forearm', 'approach' or 'keep'")
        if len(self.object_start_xy) != 2 or not np.isfinite(self.object_start_xy).all():
            raise ValidationError(f"MappingConfig.object_start_xy: got {self.object_start_xy}, expected 2 finite floats")


@dataclass(frozen=True)
class FrameInfo:
    """The frame a clip is expressed in.

    Attributes:
        frame: "camera" or "world".
        gravity: (3,) gravity [m/s^2] in the clip's frame.
        T_world_cam: (4,4) camera-to-world transform, or None (then the camera frame is used as is).
    """

    frame: Literal["camera", "world"]
    gravity: np.ndarray
    T_world_cam: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.frame not in ("camera", "world"):
            raise ValidationError(f"FrameInfo.frame: got {self.frame!r}, expected 'camera' or 'world'")
        g = np.asarray(self.gravity, dtype=np.float64)
        if g.shape != (3,) or not np.isfinite(g).all() or np.linalg.norm(g) < 1e-6:
            raise ValidationError(f"FrameInfo.gravity: got {self.gravity!r}, expected a finite non-zero (3,) vector")
        if self.T_world_cam is not None:
            T = np.asarray(self.T_world_cam, dtype=np.float64)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise ShapeError(f"FrameInfo.T_world_cam: got shape {T.shape}, expected finite (4, 4)")
            if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5):
                raise ValidationError("FrameInfo.T_world_cam: rotation part is not orthonormal")


@dataclass(frozen=True)
class TableTransform:
    """Affine map from the clip frame into the table frame.

    Attributes:
        A: (4,4) [L | t]; det(L) = -1 when mirrored.
        mirrored: the clip was mirrored (left hand onto the right-handed Adroit).
    """

    A: np.ndarray
    mirrored: bool

    def points(self, p: np.ndarray) -> np.ndarray:
        """(..., 3) clip-frame points -> table frame."""
        return p @ self.A[:3, :3].T + self.A[:3, 3]

    def poses(self, T: np.ndarray) -> np.ndarray:
        """(..., 4, 4) object poses -> table frame, T' = A T M (M mirrors the object frame when mirrored)."""
        out = np.array(T, dtype=np.float64, copy=True)
        R = self.A[:3, :3] @ T[..., :3, :3]
        out[..., :3, :3] = R @ MIRROR_X if self.mirrored else R
        out[..., :3, 3] = self.points(T[..., :3, 3])
        return out


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3,3) the smallest rotation taking unit vector a to unit vector b."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1 + 1e-9:  # opposite: rotate by pi about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def mirror_clip(keypoints: np.ndarray, object_pose: np.ndarray, plane_x: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Mirror hand keypoints and object poses together across the plane x = plane_x.

    Args:
        keypoints: (T, K, 3) [m]; object_pose: (T, 4, 4). Returns the mirrored pair; the object rotation stays
        proper (R' = M R M), the object mesh is mirrored in its own frame. Applying it twice is the identity.
    """
    kp = np.array(keypoints, dtype=np.float64, copy=True)
    kp[..., 0] = 2 * plane_x - kp[..., 0]
    pose = np.array(object_pose, dtype=np.float64, copy=True)
    pose[..., :3, :3] = MIRROR_X @ pose[..., :3, :3] @ MIRROR_X
    pose[..., 0, 3] = 2 * plane_x - pose[..., 0, 3]
    return kp, pose


def grasp_frame(keypoints: np.ndarray, object_pose: np.ndarray, object_vertices: np.ndarray) -> int:
    """The frame whose palm centre (midway wrist - middle MCP) is nearest the centre of the object's bounding box.

    Args:
        keypoints: (T, 21, 3), object_pose: (T, 4, 4) in one frame; object_vertices: (V, 3) object frame [m].
    """
    c_local = 0.5 * (object_vertices.min(axis=0) + object_vertices.max(axis=0))
    centre = np.einsum("tij,j->ti", object_pose[:, :3, :3], c_local) + object_pose[:, :3, 3]
    palm = 0.5 * (keypoints[:, C.KP_WRIST] + keypoints[:, C.KP_MIDDLE_MCP])
    return int(np.argmin(np.linalg.norm(palm - centre, axis=1)))


def table_transform(
    keypoints: np.ndarray,
    object_pose: np.ndarray,
    object_vertices: np.ndarray,
    side: Literal["right", "left"],
    frame_info: FrameInfo,
    config: MappingConfig,
) -> TableTransform:
    """The clip-frame -> table-frame map (see the module docstring for every choice).

    Args:
        keypoints: (T, 21, 3) clip frame [m]; object_pose: (T, 4, 4) clip frame;
        object_vertices: (V, 3) object mesh in its own frame [m] (for the table height).
    """
    L = np.eye(3)
    t = np.zeros(3)
    g = np.asarray(frame_info.gravity, dtype=np.float64)
    if frame_info.frame == "camera" and frame_info.T_world_cam is not None:
        L = np.asarray(frame_info.T_world_cam, dtype=np.float64)[:3, :3].copy()
        t = np.asarray(frame_info.T_world_cam, dtype=np.float64)[:3, 3].copy()
        g = L @ g
    R_up = _rotation_between(-g / np.linalg.norm(g), np.array([0.0, 0.0, 1.0]))
    L, t = R_up @ L, R_up @ t

    def apply(p: np.ndarray) -> np.ndarray:
        return L @ p + t

    if config.place_on_table:
        if config.yaw_mode in ("approach", "forearm"):
            if config.yaw_mode == "approach":
                d = apply(keypoints[0, C.KP_WRIST]) - apply(object_pose[0, :3, 3])
            else:
                g = grasp_frame(keypoints, object_pose, object_vertices)
                d = L @ (keypoints[g, C.KP_WRIST] - keypoints[g, C.KP_MIDDLE_MCP])
            d[2] = 0.0
            if np.linalg.norm(d) > 1e-6:
                R_yaw = _rotation_between(d / np.linalg.norm(d), np.array([0.0, -1.0, 0.0]))
                L, t = R_yaw @ L, R_yaw @ t
        mirrored = side == "left"
        if mirrored:
            L, t = MIRROR_X @ L, MIRROR_X @ t
        obj0 = apply(object_pose[0, :3, 3])
        verts0 = (object_vertices @ object_pose[0, :3, :3].T + object_pose[0, :3, 3]) @ L.T + t
        t = t + np.array([config.object_start_xy[0] - obj0[0], config.object_start_xy[1] - obj0[1],
                          config.table_clearance - verts0[:, 2].min()])
    else:
        mirrored = side == "left"
        if mirrored:
            L, t = MIRROR_X @ L, MIRROR_X @ t
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = L, t
    return TableTransform(A=A, mirrored=mirrored)


def hand_frame(keypoints: np.ndarray, frame_keypoints: tuple[int, int, int, int], alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Palm frame from 4 palm-rigid keypoints (module docstring, step 2).

    Args:
        keypoints: (..., K, 3) [m].
    Returns:
        R: (..., 3, 3) columns x, y, z of the frame in the keypoints' frame; c: (..., 3) origin [m].
    """
    w, i, m, l = (keypoints[..., k, :] for k in frame_keypoints)
    z = m - w
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    a = i - l
    x = a - np.sum(a * z, axis=-1, keepdims=True) * z
    nx = np.linalg.norm(x, axis=-1, keepdims=True)
    if np.any(nx < 1e-9):
        raise ValidationError("hand_frame: index and little MCP are collinear with the wrist-middle axis")
    x = x / nx
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1), w + alpha * (m - w)


def middle_chain_length(keypoints: np.ndarray) -> np.ndarray:
    """(...,) wrist -> middle MCP -> PIP -> DIP -> tip bone-length sum [m] of (..., 21, 3) keypoints."""
    chain = keypoints[..., list(C.KP_MIDDLE_CHAIN), :]
    return np.linalg.norm(np.diff(chain, axis=-2), axis=-1).sum(axis=-1)


@dataclass(frozen=True)
class RobotHandGeometry:
    """Constants of the Adroit hand used by the mapping, computed once from the hand model.

    Attributes:
        R_palm_H: (3,3) the keypoint-estimated hand frame in `palm` body coordinates.
        c_palm: (3,) the palm centre in `palm` body coordinates [m].
        chain_length: the robot's palm-origin -> middle-tip chain length [m].
    """

    R_palm_H: np.ndarray
    c_palm: np.ndarray
    chain_length: float

    @staticmethod
    def from_model(model: mujoco.MjModel, correspondence: Correspondence) -> "RobotHandGeometry":
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        kp = np.stack([data.site(keypoint_site_name(k)).xpos for k in range(C.N_KEYPOINTS)])
        palm = data.body(C.PALM_BODY)
        R_wp, p_wp = palm.xmat.reshape(3, 3), palm.xpos
        kp_palm = (kp - p_wp) @ R_wp  # palm coordinates
        R, c = hand_frame(kp_palm, correspondence.frame_keypoints, correspondence.palm_alpha)
        return RobotHandGeometry(R_palm_H=R, c_palm=c, chain_length=float(middle_chain_length(kp)))


@dataclass(frozen=True)
class IKTargets:
    """Per-frame IK targets in the table frame.

    Attributes:
        palm_pose: (T, 4, 4) target pose of the `palm` body.
        positions: (T, P, 3) [m] targets of the correspondence's sites, in `pairs` order.
        sites: (P,) site names; costs: (P,) task weights.
    """

    palm_pose: np.ndarray
    positions: np.ndarray
    sites: tuple[str, ...]
    costs: tuple[float, ...]


def human_to_robot_scale(keypoints: np.ndarray, geometry: RobotHandGeometry, config: MappingConfig) -> float:
    """The config's scale, or robot chain length / the median of the subject's over frames."""
    if config.scale is not None:
        return float(config.scale)
    human = float(np.median(middle_chain_length(keypoints)))
    if not human > 1e-3:
        raise ValidationError(f"human middle-finger chain length {human:.4g} m: keypoints degenerate")
    return geometry.chain_length / human


def ik_targets(keypoints: np.ndarray, geometry: RobotHandGeometry, correspondence: Correspondence, scale: float) -> IKTargets:
    """IK targets from (T, 21, 3) table-frame keypoints (module docstring, steps 2-3)."""
    R_H, c = hand_frame(keypoints, correspondence.frame_keypoints, correspondence.palm_alpha)  # (T,3,3), (T,3)
    R = R_H @ geometry.R_palm_H.T
    palm = np.zeros((keypoints.shape[0], 4, 4))
    palm[:, :3, :3] = R
    palm[:, :3, 3] = c - R @ geometry.c_palm
    palm[:, 3, 3] = 1.0
    idx = [p.keypoint for p in correspondence.pairs]
    positions = c[:, None, :] + scale * (keypoints[:, idx, :] - c[:, None, :])
    return IKTargets(
        palm_pose=palm, positions=positions,
        sites=tuple(p.site for p in correspondence.pairs), costs=tuple(p.cost for p in correspondence.pairs),
    )
