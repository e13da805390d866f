"""Physically plausible synthetic grasp-and-relocate sequences (the built-in HOI world).

Glossary: F frames, V hand vertices, J = 16 MANO joints, C cameras. World frame: table top at z = 0, z up,
gravity (0, 0, -9.81) m/s^2, metres.

One sequence: a subject (betas, side) approaches an object resting on the table, closes the fingers until each
finger touches the object (or the table), lifts and moves it along a minimum-jerk path with some rotation, then
either holds it in the air until the end or places it back on the table (yaw-only rotation, so its lowest point
is at z = 0 again), releases and retreats. While grasped the object moves rigidly with the wrist link (the
finger pose is frozen during transport, so contact geometry is preserved); otherwise it rests on the table, so
every object motion is one the hand causes. Finger closing uses an approximate signed distance to the object
(nearest of dense surface samples, sign from the sample normal) and stops each finger at first contact
(`dhoi_bench.core.world.grasp`).

Object assignment: sequences are ranked within their DexYCB s0 split (train: index % 5 != 4; val: subjects 0-1
with index % 5 == 4; test: subjects >= 2 with index % 5 == 4) and split rank k grasps catalog object k % 20, so
with at least 20 sequences in a split every object appears in it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from dhoi_bench.core.errors import ValidationError
from dhoi_bench.core.world.grasp import OPEN_FLEX, HandPoser, SurfaceSDF, fit_grasp
from dhoi_bench.core.trajectory import HOITrajectory

GRAVITY = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True)
class SynthConfig:
    """Size and variety of the built-in dataset.

    The default (10 subjects x 15 sequences, 4 cameras at 320x240) has 24 test and 120 train sequences, so every
    one of the 20 objects is in both the s0 train and test splits.
    """

    subjects: int = 10
    sequences: int = 15
    seed: int = 0
    min_frames: int = 60
    max_frames: int = 150
    fps: float = 30.0
    num_cameras: int = 4
    width: int = 320
    height: int = 240
    left_fraction: float = 0.3

    def __post_init__(self) -> None:
        if self.subjects < 1 or self.sequences < 1:
            raise ValidationError(f"SynthConfig: subjects and sequences must be >= 1, got {self.subjects}, {self.sequences}")
        if not 30 <= self.min_frames <= self.max_frames:
            raise ValidationError(f"SynthConfig: need 30 <= min_frames <= max_frames, got {self.min_frames}, {self.max_frames}")
        if self.num_cameras < 1 or self.width < 16 or self.height < 16:
            raise ValidationError("SynthConfig: need >= 1 camera and images of at least 16x16 pixels")


@dataclass(frozen=True)
class SynthCamera:
    """A calibrated camera: intrinsics K (3, 3) [px] for width x height, T_world_cam (4, 4) OpenCV camera->world."""

    serial: str
    K: np.ndarray
    T_world_cam: np.ndarray
    width: int
    height: int


@dataclass(frozen=True)
class SynthSequence:
    """One generated sequence in the world frame (see module docstring and notes/CONTRACTS.md)."""

    subject: int
    sequence_index: int
    subject_dir: str
    name: str
    side: str
    betas: np.ndarray          # (10,)
    mano_pose: np.ndarray      # (F, 48) axis-angle, flat-hand convention
    mano_trans: np.ndarray     # (F, 3) [m]
    object_name: str
    ycb_id: int
    object_pose: np.ndarray    # (F, 4, 4) T_world_obj
    contact: np.ndarray        # (F,) bool
    fps: float
    cameras: tuple[SynthCamera, ...]
    grasp_type: str
    ending: str

    @property
    def num_frames(self) -> int:
        return int(self.mano_pose.shape[0])


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk time scaling 10 s^3 - 15 s^4 + 6 s^5 of s in [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s * s)


def _interp_pose(Ra: np.ndarray, pa: np.ndarray, Rb: np.ndarray, pb: np.ndarray, n: int):
    """n frames from (Ra, pa) to (Rb, pb), minimum-jerk in position and geodesic rotation; includes both ends."""
    s = min_jerk(np.linspace(0.0, 1.0, n))
    rel = Rotation.from_matrix(Ra.T @ Rb).as_rotvec()
    R = Ra @ Rotation.from_rotvec(s[:, None] * rel).as_matrix()
    p = pa + s[:, None] * (pb - pa)
    return R, p


def rest_pose_on_table(mesh, xy: np.ndarray, yaw: float) -> np.ndarray:
    """T_world_obj (4, 4) with the object's canonical z up, rotated by yaw, lowest point on z = 0."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    lowest = (np.asarray(mesh.vertices) @ T[:3, :3].T)[:, 2].min()
    T[:3, 3] = [xy[0], xy[1], -lowest]
    return T


def make_camera_rig(cfg: SynthConfig, rng: np.random.Generator) -> tuple[SynthCamera, ...]:
    """Cameras on a ring around the table, 0.7-1.0 m from the workspace, 35-60 degrees elevation (DexYCB-like)."""
    cams = []
    target = np.array([0.0, 0.0, 0.12])
    scale = cfg.width / 640.0
    K = np.array([[615.0 * scale, 0.0, cfg.width / 2.0], [0.0, 615.0 * scale, cfg.height / 2.0], [0.0, 0.0, 1.0]])
    for c in range(cfg.num_cameras):
        az = 2 * np.pi * c / cfg.num_cameras + rng.uniform(-0.2, 0.2)
        el = rng.uniform(np.radians(35), np.radians(60))
        dist = rng.uniform(0.7, 1.0)
        eye = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        z = (target - eye) / np.linalg.norm(target - eye)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z], axis=1)
        T[:3, 3] = eye
        cams.append(SynthCamera(serial=f"{836212060000 + 17 * c + 125}", K=K.copy(), T_world_cam=T,
                                width=cfg.width, height=cfg.height))
    return tuple(cams)


def s0_split(subject: int, index: int) -> str:
    """DexYCB s0 split of sequence `index` of `subject` (0-based)."""
    if index % 5 != 4:
        return "train"
    return "val" if subject < 2 else "test"


def object_assignment(cfg: SynthConfig) -> dict[tuple[int, int], str]:
    """Object name per (subject, index): split rank k grasps catalog object k % 20 (see module docstring)."""
    from dhoi_bench.core.world.objects import OBJECT_NAMES

    names = OBJECT_NAMES
    out, rank = {}, {"train": 0, "val": 0, "test": 0}
    offset = {"train": 0, "val": 7, "test": 13}
    for s in range(cfg.subjects):
        for i in range(cfg.sequences):
            split = s0_split(s, i)
            out[(s, i)] = names[(rank[split] + offset[split]) % len(names)]
            rank[split] += 1
    return out


def sequence_names(subject: int, index: int) -> tuple[str, str]:
    """DexYCB-style folder names (subject_dir "YYYYMMDD-subject-NN", sequence "YYYYMMDD_HHMMSS") of a sequence."""
    day = f"202001{subject % 28 + 1:02d}"
    return f"{day}-subject-{subject + 1:02d}", f"{day}_{9 + index // 60:02d}{index % 60:02d}00"


def subject_betas(cfg: SynthConfig, subject: int) -> np.ndarray:
    """Deterministic betas of a subject (shape varies between subjects, fixed within one)."""
    return np.random.default_rng([cfg.seed, 1000 + subject]).normal(0.0, 0.8, 10).clip(-2.0, 2.0)


def _segment_lengths(rng: np.random.Generator, cfg: SynthConfig, ending: str) -> dict[str, int]:
    speed = rng.uniform(0.75, 1.35)
    L = {"approach": 30, "close": 6, "settle": 4, "lift": 32, "hold": 10}
    if ending == "place":
        L.update(place=30, release=6, retreat=14)
    L = {k: max(3, int(round(v / speed * rng.uniform(0.85, 1.15)))) for k, v in L.items()}
    total = sum(L.values())
    if total > cfg.max_frames:      # too slow for the clip budget: shorten every segment proportionally
        L = {k: max(3, int(v * cfg.max_frames / total)) for k, v in L.items()}
        total = sum(L.values())
    L["hold"] += max(0, cfg.min_frames - total)
    return L


def make_sequence(cfg: SynthConfig, layer_for, subject: int, index: int, object_name: str,
                  cameras: tuple[SynthCamera, ...], max_attempts: int = 60) -> SynthSequence:
    """Generate one sequence deterministically from (cfg.seed, subject, index)."""
    from dhoi_bench.core.world.objects import get_spec, load_object

    rng = np.random.default_rng([cfg.seed, subject, index])
    side = "left" if rng.random() < cfg.left_fraction else "right"
    betas = subject_betas(cfg, subject)
    poser = HandPoser(layer_for(side), betas, side)
    mesh = load_object(object_name)
    sdf = SurfaceSDF(mesh, seed=int(rng.integers(1 << 31)))
    lo, hi = np.asarray(mesh.bounds)
    extent = hi - lo
    grasp, T0 = None, None
    for attempt in range(max_attempts):
        T0 = rest_pose_on_table(mesh, rng.uniform(-0.05, 0.05, 2), rng.uniform(-np.pi, np.pi))
        height = (np.asarray(mesh.vertices) @ T0[:3, :3].T + T0[:3, 3])[:, 2].max()
        kind = "top" if height < 0.07 else ("side" if height > 0.12 else ("top", "side")[attempt % 2])
        grasp = fit_grasp(poser, sdf, T0, np.array([0, 0, height]), rng, kind)
        if grasp is not None:
            break
    if grasp is None:
        raise NoGraspError(f"no acceptable grasp found for {object_name} (subject {subject}, seq {index})")
    ending = "place" if rng.random() < 0.5 else "hold"
    L = _segment_lengths(rng, cfg, ending)

    # Key poses of the palm (rotation R_g, palm-centre position).
    R_grasp, p_grasp = grasp.R_g, grasp.palm_pos
    back = -grasp.approach
    p_start = p_grasp + back * rng.uniform(0.15, 0.25) + np.array([0, 0, rng.uniform(0.04, 0.1)])
    R_start = Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix() @ R_grasp
    p_pre = p_grasp + back * 0.02
    move = np.array([*rng.uniform(-0.12, 0.12, 2), rng.uniform(0.12, 0.2)])
    yaw = Rotation.from_euler("z", rng.uniform(-0.5, 0.5)).as_matrix()
    tilt_axis = np.array([*rng.normal(size=2), 0.0])
    tilt = Rotation.from_rotvec(tilt_axis / np.linalg.norm(tilt_axis) * rng.uniform(-0.3, 0.3)).as_matrix()
    R_top = (yaw @ tilt if ending == "hold" else yaw) @ R_grasp
    p_top = p_grasp + move
    R_list, p_list, flex_list = [], [], []

    def add(R, p, flex):
        R_list.append(R)
        p_list.append(p)
        flex_list.append(flex)

    open_f = np.full((5, 3), OPEN_FLEX)
    R, p = _interp_pose(R_start, p_start, R_grasp, p_pre, L["approach"])
    add(R, p, np.repeat(open_f[None], len(p), 0))
    s = np.linspace(0, 1, L["close"] + 1)[1:, None]
    add(np.repeat(R_grasp[None], L["close"], 0), p_pre + min_jerk(s) * (p_grasp - p_pre),
        open_f + s[:, :, None] * (grasp.flex - open_f))
    contact_start = sum(len(x) for x in p_list)
    add(np.repeat(R_grasp[None], L["settle"], 0), np.repeat(p_grasp[None], L["settle"], 0),
        np.repeat(grasp.flex[None], L["settle"], 0))
    R, p = _interp_pose(R_grasp, p_grasp, R_top, p_top, L["lift"] + 1)
    add(R[1:], p[1:], np.repeat(grasp.flex[None], L["lift"], 0))
    add(np.repeat(R_top[None], L["hold"], 0), np.repeat(p_top[None], L["hold"], 0),
        np.repeat(grasp.flex[None], L["hold"], 0))
    contact_end = None
    if ending == "place":
        p_place = np.array([p_grasp[0] + rng.uniform(-0.12, 0.12), p_grasp[1] + rng.uniform(-0.12, 0.12), p_grasp[2]])
        R, p = _interp_pose(R_top, p_top, R_top, p_place, L["place"] + 1)
        # Descend with the final yaw-only orientation so the object lands flat.
        add(R[1:], p[1:], np.repeat(grasp.flex[None], L["place"], 0))
        contact_end = sum(len(x) for x in p_list)
        s = np.linspace(0, 1, L["release"] + 1)[1:, None]
        add(np.repeat(R_top[None], L["release"], 0), np.repeat(p_place[None], L["release"], 0),
            grasp.flex + s[:, :, None] * (open_f - grasp.flex))
        p_away = p_place + (R_top @ R_grasp.T @ back) * 0.15 + np.array([0, 0, 0.05])
        R, p = _interp_pose(R_top, p_place, R_top, p_away, L["retreat"] + 1)
        add(R[1:], p[1:], np.repeat(open_f[None], L["retreat"], 0))
    R_all = np.concatenate(R_list)
    p_all = np.concatenate(p_list)
    flex_all = np.concatenate(flex_list)
    F = len(p_all)
    poser = poser.opposed(grasp.thumb_opposition)
    _, _, pose, trans = poser.forward(R_all, p_all, flex_all)

    # Object: at rest until grasped, then rigid with the wrist link, at rest again after the release.
    j0 = poser.rest_joints[0]
    T_root = np.tile(np.eye(4), (F, 1, 1))
    T_root[:, :3, :3] = R_all
    T_root[:, :3, 3] = j0 + trans - np.einsum("nij,j->ni", R_all, j0)
    T_obj = np.repeat(T0[None], F, 0)
    hold_end = F if contact_end is None else contact_end
    attach = np.linalg.inv(T_root[contact_start]) @ T0
    T_obj[contact_start:hold_end] = T_root[contact_start:hold_end] @ attach
    if contact_end is not None:
        T_obj[hold_end:] = T_obj[hold_end - 1]
        T_obj[hold_end:, 2, 3] -= (np.asarray(mesh.vertices) @ T_obj[hold_end - 1, :3, :3].T
                                   + T_obj[hold_end - 1, :3, 3])[:, 2].min()
    contact = np.zeros(F, bool)
    contact[contact_start:hold_end] = True
    subject_dir, name = sequence_names(subject, index)
    return SynthSequence(
        subject=subject, sequence_index=index, subject_dir=subject_dir, name=name, side=side, betas=betas,
        mano_pose=pose, mano_trans=trans, object_name=object_name, ycb_id=get_spec(object_name).ycb_id,
        object_pose=T_obj, contact=contact, fps=cfg.fps, cameras=cameras, grasp_type=grasp.grasp_type, ending=ending)


class NoGraspError(ValidationError):
    """No acceptable grasp of the object was found for this subject's hand."""


def make_sequence_or_fallback(cfg: SynthConfig, layer_for, subject: int, index: int, object_name: str,
                              cameras: tuple[SynthCamera, ...]) -> SynthSequence:
    """`make_sequence`, falling back to the next catalog objects (deterministically) when no grasp is found.

    Thin flat objects (scissors, gelatin box) have a low grasp success rate with some hand sizes.
    """
    from dhoi_bench.core.world.objects import OBJECT_NAMES

    start = OBJECT_NAMES.index(object_name)
    for k in range(len(OBJECT_NAMES)):
        try:
            return make_sequence(cfg, layer_for, subject, index, OBJECT_NAMES[(start + k) % len(OBJECT_NAMES)], cameras)
        except NoGraspError:
            continue
    raise NoGraspError(f"no object could be grasped in sequence {index} of subject {subject}")


def generate(cfg: SynthConfig, layer_for=None) -> Iterator[SynthSequence]:
    """All sequences of the dataset in (subject, index) order. `layer_for(side)` gives a ManoLayer."""
    if layer_for is None:
        from dhoi_bench.core.hand.mano import ManoLayer, load_mano

        layers = {}

        def layer_for(side: str):
            if side not in layers:
                layers[side] = ManoLayer(load_mano(None, side=side)).double()
            return layers[side]
    cameras = make_camera_rig(cfg, np.random.default_rng([cfg.seed, 7]))
    objects = object_assignment(cfg)
    for s in range(cfg.subjects):
        for i in range(cfg.sequences):
            yield make_sequence_or_fallback(cfg, layer_for, s, i, objects[(s, i)], cameras)


def sequence_to_trajectory(seq: SynthSequence) -> HOITrajectory:
    """The ground truth of a sequence as a world-frame HOITrajectory (clip id = subject_dir/name)."""
    F = seq.num_frames
    rot = Rotation.from_rotvec(seq.mano_pose.reshape(F * 16, 3)).as_matrix().reshape(F, 16, 3, 3)
    return HOITrajectory(hand_rotmats=rot, hand_trans=seq.mano_trans, betas=seq.betas, side=seq.side,
                         obj_rotmat=seq.object_pose[:, :3, :3], obj_trans=seq.object_pose[:, :3, 3],
                         object_name=seq.object_name, fps=seq.fps, frame="world", gravity=GRAVITY,
                         contact=seq.contact, clip_id=f"{seq.subject_dir}_{seq.name}")
