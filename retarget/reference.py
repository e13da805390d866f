"""The retargeted robot reference of one clip, and the pipeline that makes it.

`retarget_trajectory` = validate -> `mapping.table_transform` (clip frame -> table frame, left hands mirrored)
-> `mapping.ik_targets` -> `ik.solve_ik` (coupling tendons respected) -> kinematic replay with MuJoCo collision
checks between the hand geoms and the object's collision geometry (`pregrasp_step`) -> the staged closure
(`closure`: contact targets at the grasp frame, an opened pre-shape, all fingers closing together; contacts
replayed again) -> forward kinematics of the solution (`robot_keypoints` are always FK of `robot_qpos`, never
the targets) -> the realizability report (`realizability`).

Glossary: T frames, J = 30 joints, K = 21 keypoints.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

import mujoco
import numpy as np

from dhoi_bench.core.files import read_npz
from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError, ValidationError
import dhoi_bench.retarget.constants as C
from dhoi_bench.retarget.adroit import (
    forward_sites, hand_model, hand_object_distance, hand_object_model, joint_ranges, site_ids,
)
from dhoi_bench.retarget.closure import (
    Clearances, ClosureConfig, complete_grasp, limit_penetration, grasp_step, preshape, staged_closure,
)
from dhoi_bench.retarget.ik import IKConfig, solve_ik
from dhoi_bench.retarget.realizability import Realizability, realizability
from dhoi_bench.retarget.mapping import (
    FrameInfo, MappingConfig, RobotHandGeometry, human_to_robot_scale, ik_targets, table_transform,
)

FORMAT_VERSION = 2
#: Formats `RobotReference.load` still reads (1: before the staged closure; loads with closure_start = None).
READABLE_VERSIONS = (1, 2)
#: Version of the retargeting pipeline beyond its config (the robot model, the IK's constraints, the closure):
#: part of `RetargetConfig.hash`, so references cached by an older pipeline are never reused.
#: 2: floating-base ranges widened (`constants.ARM_RANGES`), coupling tendons in the IK, yaw from the forearm,
#: staged closure (issue 12).
PIPELINE_VERSION = 4


@dataclass(frozen=True)
class RetargetConfig:
    """Everything that decides a retargeting result (hashed into the provenance).

    Attributes:
        mapping: clip placement, scale and correspondence.
        ik: the IK settings.
        contact_distance: a hand geom touches the object when their signed distance is <= this [m].
        closure: the staged closure (`closure.staged_closure`: pre-shape, then all fingers closing together);
            None = the retargeted human fingers as they are.
    """

    mapping: MappingConfig = field(default_factory=MappingConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    contact_distance: float = 0.0
    closure: ClosureConfig | None = field(default_factory=ClosureConfig)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.contact_distance) and abs(self.contact_distance) < 0.05):
            raise ValidationError(f"RetargetConfig.contact_distance: got {self.contact_distance}, expected |d| < 0.05 m")

    def hash(self) -> str:
        """Short sha256 of the config's JSON form and `PIPELINE_VERSION`."""
        blob = json.dumps({"config": dataclasses.asdict(self), "pipeline": PIPELINE_VERSION}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class RobotReference:
    """A kinematic Adroit reference for one clip, in the table frame (z up, table top z = 0).

    Attributes:
        robot_qpos: (T, 30) joint positions, `constants.ADROIT_JOINTS` order [m, rad].
        robot_keypoints: (T, 6, 3) FK of robot_qpos at `constants.ROBOT_KEYPOINT_SITES` (S_grasp, then the
            tips T, I, M, R, L) [m].
        object_pose: (T, 4, 4) T_table_obj of the object mesh origin.
        pregrasp_step: the last frame before the replayed hand first touches the object (0 if it touches at
            frame 0; T - 1 if it never does - see `contact`).
        contact: (T,) bool, hand touches the object in the kinematic replay.
        fps: frames per second.
        object_mirrored: the clip was a left hand, mirrored: the object's mesh must be mirrored in its own
            frame (v -> diag(-1, 1, 1) v) to match object_pose.
        table_from_clip: (4, 4) the affine clip-frame -> table-frame map used.
        scale: the human-to-robot scale used.
        source, clip_id, config_hash: provenance.
        closure_start, grasp_step: the fingers close together from the pre-shape (held up to closure_start) to
            the grasp (reached at grasp_step), `closure.staged_closure`; None for a reference without a staged
            closure (format 1 files, `RetargetConfig.closure = None`).
        realizability: the realizability report (`realizability.Realizability`: fingertip FK error, penetration,
            coupling, fingertips in contact at the grasp frame); None in files written before it existed.
    """

    robot_qpos: np.ndarray
    robot_keypoints: np.ndarray
    object_pose: np.ndarray
    pregrasp_step: int
    contact: np.ndarray
    fps: float
    object_mirrored: bool
    table_from_clip: np.ndarray
    scale: float
    source: str
    clip_id: str
    config_hash: str
    closure_start: int | None = None
    grasp_step: int | None = None
    realizability: Realizability | None = None

    def __post_init__(self) -> None:
        T = self.robot_qpos.shape[0]
        expect = {
            "robot_qpos": (T, C.N_JOINTS), "robot_keypoints": (T, len(C.ROBOT_KEYPOINT_SITES), 3),
            "object_pose": (T, 4, 4), "contact": (T,), "table_from_clip": (4, 4),
        }
        for name, shape in expect.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ShapeError(f"RobotReference.{name}: got shape {got}, expected {shape}")
        if not 0 <= self.pregrasp_step < max(T, 1):
            raise ValidationError(f"RobotReference.pregrasp_step: got {self.pregrasp_step}, expected 0..{T - 1}")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValidationError(f"RobotReference.fps: got {self.fps}, expected > 0")
        if (self.closure_start is None) != (self.grasp_step is None) or (
                self.closure_start is not None and not 0 <= self.closure_start <= self.grasp_step < max(T, 1)):
            raise ValidationError(f"RobotReference closure_start {self.closure_start} / grasp_step {self.grasp_step}: "
                                  f"expected both None or 0 <= closure_start <= grasp_step <= {T - 1}")

    @property
    def num_frames(self) -> int:
        return int(self.robot_qpos.shape[0])

    def save(self, path: str | Path) -> None:
        """Write an .npz (arrays plus the scalar fields)."""
        np.savez(
            Path(path), format_version=FORMAT_VERSION, robot_qpos=self.robot_qpos,
            robot_keypoints=self.robot_keypoints, object_pose=self.object_pose,
            pregrasp_step=self.pregrasp_step, contact=self.contact, fps=self.fps,
            object_mirrored=self.object_mirrored, table_from_clip=self.table_from_clip, scale=self.scale,
            source=self.source, clip_id=self.clip_id, config_hash=self.config_hash,
            joint_names=np.array(C.ADROIT_JOINTS),
            closure_start=-1 if self.closure_start is None else self.closure_start,
            grasp_step=-1 if self.grasp_step is None else self.grasp_step,
            **({} if self.realizability is None else {"realizability": self.realizability.to_array()}),
        )

    @staticmethod
    def load(path: str | Path) -> "RobotReference":
        path = Path(path)
        if not path.is_file():
            raise MissingFileError(f"robot reference {path} does not exist")
        with read_npz(path, "robot reference") as z:
            missing = [k for k in ("format_version", "robot_qpos", "robot_keypoints", "object_pose", "pregrasp_step",
                                   "contact", "fps", "object_mirrored", "table_from_clip", "scale", "source",
                                   "clip_id", "config_hash", "joint_names") if k not in z.files]
            if missing:
                raise FormatError(f"{path}: not a RobotReference, missing keys {missing}")
            version = int(z["format_version"])
            if version not in READABLE_VERSIONS:
                raise FormatError(f"{path}: format_version {version}, expected one of {READABLE_VERSIONS}; "
                                  "re-run `dhoi-bench retarget` to rebuild it")
            closure = (None, None)
            if version >= 2:
                if "closure_start" not in z.files or "grasp_step" not in z.files:
                    raise FormatError(f"{path}: format 2 RobotReference without closure_start / grasp_step")
                cs, gs = int(z["closure_start"]), int(z["grasp_step"])
                closure = (None, None) if cs < 0 else (cs, gs)
            if tuple(str(n) for n in z["joint_names"]) != C.ADROIT_JOINTS:
                raise FormatError(f"{path}: joint order differs from constants.ADROIT_JOINTS")
            return RobotReference(
                robot_qpos=z["robot_qpos"].astype(np.float64), robot_keypoints=z["robot_keypoints"].astype(np.float64),
                object_pose=z["object_pose"].astype(np.float64), pregrasp_step=int(z["pregrasp_step"]),
                contact=z["contact"].astype(bool), fps=float(z["fps"]), object_mirrored=bool(z["object_mirrored"]),
                table_from_clip=z["table_from_clip"].astype(np.float64), scale=float(z["scale"]),
                source=str(z["source"]), clip_id=str(z["clip_id"]), config_hash=str(z["config_hash"]),
                closure_start=closure[0], grasp_step=closure[1],
                realizability=Realizability.from_array(z["realizability"]) if "realizability" in z.files else None,
            )


def _mesh_parts(object_mesh: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """A trimesh.Trimesh, a sequence of them (convex parts) or of (vertices, faces) -> [(V,3), (F,3)] parts."""
    if object_mesh is None:
        raise ValidationError("object_mesh is None: the retargeting needs the object mesh (a trimesh.Trimesh in metres)")
    items = object_mesh if isinstance(object_mesh, (list, tuple)) and not (
        len(object_mesh) == 2 and isinstance(object_mesh[0], np.ndarray)) else [object_mesh]
    parts = []
    for it in items:
        if hasattr(it, "vertices") and hasattr(it, "faces"):
            parts.append((np.asarray(it.vertices, dtype=np.float64), np.asarray(it.faces, dtype=np.int64)))
        else:
            v, f = it
            parts.append((np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)))
    if not parts:
        raise ValidationError("object_mesh: no parts")
    extent = np.ptp(np.concatenate([p[0] for p in parts]), axis=0).max()
    if extent > 2.0:
        raise ValidationError(f"object_mesh spans {extent:.3g} m: expected metres (is it in millimetres?)")
    return parts


def contact_replay(
    robot_qpos: np.ndarray, object_pose: np.ndarray, parts: Sequence[tuple[np.ndarray, np.ndarray]], contact_distance: float = 0.0,
    ho: Any = None,
) -> np.ndarray:
    """(T,) bool: does the kinematically replayed hand touch the object at each frame (MuJoCo collision).

    `ho`: the `adroit.hand_object_model(parts)` if already compiled (None = compile it)."""
    ho = hand_object_model(parts) if ho is None else ho
    return hand_object_distance(ho, robot_qpos, object_pose) <= contact_distance


def _validate_inputs(keypoints21: np.ndarray, object_pose: np.ndarray | None, side: str) -> tuple[np.ndarray, np.ndarray]:
    kp = np.asarray(keypoints21, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[1:] != (C.N_KEYPOINTS, 3) or kp.shape[0] < 1:
        raise ShapeError(f"keypoints21: got shape {kp.shape}, expected (T>=1, {C.N_KEYPOINTS}, 3)")
    if object_pose is None:
        raise ValidationError("object_pose is None: the retargeting needs the object's trajectory (T, 4, 4)")
    pose = np.asarray(object_pose, dtype=np.float64)
    if pose.shape != (kp.shape[0], 4, 4):
        raise ShapeError(f"object_pose: got shape {pose.shape}, expected ({kp.shape[0]}, 4, 4)")
    bad = ~np.isfinite(kp).all(axis=(1, 2))
    if bad.any():
        raise ValidationError(
            f"keypoints21: NaN/inf in {int(bad.sum())} frames (first {int(np.argmax(bad))}); fill or cut invalid frames first"
        )
    bad = ~np.isfinite(pose).all(axis=(1, 2))
    if bad.any():
        raise ValidationError(f"object_pose: NaN/inf in {int(bad.sum())} frames (first {int(np.argmax(bad))})")
    R = pose[:, :3, :3]
    if not np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-4) or not np.allclose(np.linalg.det(R), 1.0, atol=1e-4):
        raise ValidationError("object_pose: rotation parts are not proper rotations")
    if side not in ("right", "left"):
        raise ValidationError(f"side: got {side!r}, expected 'right' or 'left'")
    return kp, pose


def retarget_trajectory(
    keypoints21: np.ndarray,
    object_pose: np.ndarray | None,
    side: Literal["right", "left"],
    frame_info: FrameInfo,
    object_mesh: Any,
    fps: float,
    config: RetargetConfig = RetargetConfig(),
    source: str = "",
    clip_id: str = "",
    model: mujoco.MjModel | None = None,
    collision_parts: Any = None,
) -> RobotReference:
    """Retarget one clip onto the Adroit hand.

    Args:
        keypoints21: (T, 21, 3) MANO keypoints in the common order, clip frame [m].
        object_pose: (T, 4, 4) T_clip_obj of the object mesh origin.
        side: the hand's side; left clips are mirrored onto the right-handed Adroit.
        frame_info: the clip's frame and gravity.
        object_mesh: trimesh.Trimesh in metres (or a sequence of convex parts) in the object frame.
        fps: frames per second of the clip.
        model: the hand-only model (None = `adroit.hand_model()`).
        collision_parts: the object's collision geometry in the simulator (e.g. its convex decomposition, same
            forms as object_mesh) for the kinematic contact labels (`contact`, `pregrasp_step`), so that they
            mean what the simulated contacts mean; None = object_mesh (whose parts collide as convex hulls).
    Raises:
        ShapeError, ValidationError: wrong shapes, NaNs, missing object or mesh.
    """
    kp, pose = _validate_inputs(keypoints21, object_pose, side)
    parts = _mesh_parts(object_mesh)
    if not (np.isfinite(fps) and fps > 0):
        raise ValidationError(f"fps: got {fps}, expected > 0")
    if model is None:
        model, _ = hand_model()
    mp = config.mapping
    tt = table_transform(kp, pose, np.concatenate([p[0] for p in parts]), side, frame_info, mp)
    kp_table = tt.points(kp)
    pose_table = tt.poses(pose)
    hulls = parts if collision_parts is None else _mesh_parts(collision_parts)
    if tt.mirrored:
        parts = [(v * np.array([-1.0, 1.0, 1.0]), f[:, ::-1].copy()) for v, f in parts]
        hulls = [(v * np.array([-1.0, 1.0, 1.0]), f[:, ::-1].copy()) for v, f in hulls]
    geometry = RobotHandGeometry.from_model(model, mp.correspondence)
    scale = human_to_robot_scale(kp_table, geometry, mp)
    targets = ik_targets(kp_table, geometry, mp.correspondence, scale)
    qpos = solve_ik(model, targets, fps, config.ik, mp.correspondence.palm_position_cost, mp.correspondence.palm_orientation_cost)
    ik_qpos = qpos
    ho = hand_object_model(hulls)
    distance = hand_object_distance(ho, qpos, pose_table)
    contact, pregrasp = _contacts(distance, config.contact_distance)
    closure_start = grasp = None
    if config.closure is not None:
        cc = config.closure
        grasp = grasp_step(pose_table, pregrasp, cc.closure_steps, cc.move_threshold)
        cl = Clearances(ho)
        floor = cc.contact_depth - cc.contact_band
        q_close = qpos[grasp]
        if cc.contact_reach is not None:
            q_close, _, _ = complete_grasp(cl, q_close, pose_table[grasp], cc)
        q_close = limit_penetration(cl, q_close[None], pose_table[grasp][None], range(1), floor, cc)[0]
        q_pre, _ = preshape(cl, q_close, pose_table[grasp], cc)
        qpos, closure_start = staged_closure(qpos, q_pre, q_close, grasp, cc.closure_steps, joint_ranges(model))
        qpos = limit_penetration(cl, qpos, pose_table, [t for t in range(closure_start + 1, qpos.shape[0]) if t != grasp],
                                 floor, cc)
        distance = hand_object_distance(ho, qpos, pose_table)
        contact, pregrasp = _contacts(distance, config.contact_distance)
    robot_kp = forward_sites(model, qpos, site_ids(model, C.ROBOT_KEYPOINT_SITES))
    tip_sites = tuple(s for s in C.TIP_SITES if s in targets.sites)
    report = realizability(model, ik_qpos, tip_sites, targets.positions[:, [targets.sites.index(s) for s in tip_sites]],
                           qpos, pose_table, hulls,
                           grasp if grasp is not None else min(pregrasp + 1, qpos.shape[0] - 1), ho, distance)
    return RobotReference(
        robot_qpos=qpos, robot_keypoints=robot_kp, object_pose=pose_table, pregrasp_step=pregrasp, contact=contact,
        fps=float(fps), object_mirrored=tt.mirrored, table_from_clip=tt.A, scale=float(scale), source=source,
        clip_id=clip_id, config_hash=config.hash(), closure_start=closure_start, grasp_step=grasp,
        realizability=report,
    )


def _contacts(distance: np.ndarray, contact_distance: float) -> tuple[np.ndarray, int]:
    """(contact (T,) bool, pre-grasp frame) of a kinematic replay (`RobotReference.pregrasp_step`) from its
    hand-object distances (T,) [m] (`adroit.hand_object_distance`, as `contact_replay`)."""
    contact = distance <= contact_distance
    first = int(np.argmax(contact)) if contact.any() else -1
    return contact, (max(first - 1, 0) if first >= 0 else distance.shape[0] - 1)


def retarget_hoi_trajectory(
    traj: Any, object_mesh: Any, config: RetargetConfig = RetargetConfig(), source: str = "", collision_parts: Any = None,
) -> RobotReference:
    """Glue for a `dhoi_bench.core.trajectory.HOITrajectory`: MANO forward kinematics, then `retarget_trajectory`.

    Frames with `traj.valid == False` (e.g. an estimator's missed frames) hold the finite filled values the
    `HOITrajectory` contract requires (hold / interpolation, as pipelines fill them) and are retargeted as they are,
    like every other frame: a downstream user of a reconstruction sees the same filled trajectory.
    """
    import torch

    from dhoi_bench.core.hand.mano import ManoLayer, load_mano

    layer = ManoLayer(load_mano(side=traj.side))
    T = traj.hand_rotmats.shape[0]
    with torch.no_grad():
        out = layer.forward_rotmats(
            torch.as_tensor(traj.hand_rotmats, dtype=torch.float64),
            torch.as_tensor(np.repeat(np.asarray(traj.betas, dtype=np.float64)[None], T, axis=0)),
            torch.as_tensor(traj.hand_trans, dtype=torch.float64),
        )
    kp = out.joints.cpu().numpy()
    pose = np.zeros((T, 4, 4))
    pose[:, :3, :3], pose[:, :3, 3], pose[:, 3, 3] = traj.obj_rotmat, traj.obj_trans, 1.0
    info = FrameInfo(frame=traj.frame, gravity=np.asarray(traj.gravity), T_world_cam=traj.T_world_cam)
    return retarget_trajectory(kp, pose, traj.side, info, object_mesh, float(traj.fps), config, source=source, clip_id=traj.clip_id,
                               collision_parts=collision_parts)
