"""The Adroit hand (DAPG/ViViDex, 30 actuated DoF) as MuJoCo models for IK and contact checks.

The MJCF comes from the PyPI package `gymnasium-robotics` (`gymnasium_robotics/envs/assets/adroit_hand/`);
`adroit_relocate.xml` includes `adroit_model.xml` and `adroit_assets.xml`. We load it with `mujoco.MjSpec`,
which resolves the includes, strip what is not the hand (ball, target site, table, mocap tracker, ground), make
the mesh and texture directories absolute (so the flattened XML string compiles from anywhere, also with
dm_control's `mjcf.from_xml_string`), and add one site per MANO keypoint analogue (`KP_00` ... `KP_20`).

Glossary: T frames, J = 30 joints (`constants.ADROIT_JOINTS`), S sites, V vertices, F faces.
"""
from __future__ import annotations

import functools
import importlib.resources
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import mujoco
import numpy as np

from dhoi_bench.core.errors import MissingFileError, ShapeError, ValidationError
import dhoi_bench.retarget.constants as C

RELOCATE_XML = "adroit_relocate.xml"


def adroit_asset_dir() -> Path:
    """Directory of the Adroit MJCF inside the installed `gymnasium_robotics` package."""
    path = Path(str(importlib.resources.files("gymnasium_robotics"))) / "envs" / "assets" / "adroit_hand"
    if not (path / RELOCATE_XML).is_file():
        raise MissingFileError(
            f"Adroit assets not found at {path}: install gymnasium-robotics>=1.2 (`pip install gymnasium-robotics`)"
        )
    return path


def keypoint_site_name(k: int) -> str:
    """Name of the site added at the Adroit analogue of MANO keypoint k (common order)."""
    return f"{C.KEYPOINT_SITE_PREFIX}{k:02d}"


def _strip_to_hand(spec: mujoco.MjSpec) -> None:
    for name in C.NON_HAND_BODIES:
        body = spec.body(name)
        if body is not None:
            spec.delete(body)
    for name in C.NON_HAND_GEOMS:
        geom = spec.geom(name)
        if geom is not None:
            spec.delete(geom)
    for name in C.NON_HAND_SITES:
        site = spec.site(name)
        if site is not None:
            spec.delete(site)


def _widen_arm(spec: mujoco.MjSpec) -> None:
    """Set the floating base's ranges to `constants.ARM_RANGES` (the stock ones are too narrow for side grasps)."""
    for name, (lo, hi) in C.ARM_RANGES.items():
        spec.joint(name).range = [lo, hi]


def _add_keypoint_sites(spec: mujoco.MjSpec) -> None:
    """Add the palm-fixed little-MCP rest site and the 21 `KP_kk` sites (invisible, group 5)."""
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)  # qpos0: LFJ4 = 0
    palm = model.body(C.PALM_BODY)
    lfk = model.body("lfknuckle")
    R_world_palm = data.xmat[palm.id].reshape(3, 3)
    p_palm_lfk = R_world_palm.T @ (data.xpos[lfk.id] - data.xpos[palm.id])
    spec.body(C.PALM_BODY).add_site(name=C.LITTLE_MCP_REST_SITE, pos=p_palm_lfk, size=[0.004, 0, 0], group=5)
    model = spec.compile()
    for k, (kind, name) in enumerate(C.KEYPOINT_ANALOGUES):
        if kind == "body":
            body, pos = name, np.zeros(3)
        else:
            site = model.site(name)
            body, pos = model.body(int(site.bodyid[0])).name, np.array(model.site_pos[site.id])
        spec.body(body).add_site(name=keypoint_site_name(k), pos=pos, size=[0.004, 0, 0], group=5)


@functools.lru_cache(maxsize=1)
def hand_mjcf() -> str:
    """Flattened MJCF (absolute mesh paths) of the Adroit hand alone, with the KP_kk keypoint sites and the
    floating base's ranges widened to `constants.ARM_RANGES`: the one robot model of the IK and the scene."""
    asset_dir = adroit_asset_dir()
    spec = mujoco.MjSpec.from_file(str(asset_dir / RELOCATE_XML))
    _strip_to_hand(spec)
    _widen_arm(spec)
    spec.meshdir = str(asset_dir / spec.meshdir)
    spec.texturedir = str(asset_dir / spec.texturedir)
    spec.modelname = "adroit_hand"
    _add_keypoint_sites(spec)
    return spec.to_xml()


def hand_model() -> tuple[mujoco.MjModel, str]:
    """Compile the hand-only Adroit model for IK. Returns (model, MJCF string); model.nq == 30."""
    xml = hand_mjcf()
    model = mujoco.MjModel.from_xml_string(xml)
    check_joint_order(model)
    return model, xml


def check_joint_order(model: mujoco.MjModel) -> None:
    """Raise `ValidationError` unless the model's first 30 qpos entries are `constants.ADROIT_JOINTS` in order."""
    for i, name in enumerate(C.ADROIT_JOINTS):
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise ValidationError(f"Adroit model has no joint {name!r}; the gymnasium-robotics assets changed")
        if model.jnt_qposadr[jid] != i:
            raise ValidationError(f"joint {name!r} at qpos {model.jnt_qposadr[jid]}, expected {i}")


def joint_ranges(model: mujoco.MjModel) -> np.ndarray:
    """(J, 2) lower/upper limits of the 30 joints [m or rad], in `ADROIT_JOINTS` order."""
    return np.stack([model.joint(n).range for n in C.ADROIT_JOINTS])


def mid_range_qpos(model: mujoco.MjModel) -> np.ndarray:
    """(J,) the middle of every joint range with the coupling tendons exact (the IK start for the first frame;
    q = 0 sits on finger limits)."""
    r = joint_ranges(model)
    return Coupling.from_model(model).project(r.mean(axis=1), r)


@dataclass(frozen=True)
class Coupling:
    """The J0/J1 coupling tendons of the fingers (`constants.COUPLING_TENDONS`), read from the model.

    Attributes:
        j0, j1: (4,) qpos indices of each finger's distal (J0) and middle (J1) joint.
        ratio: (4,) J0 = ratio J1 when the tendon is exact (-coef1 / coef0 = 1.142).
        slack: (4,) half-width of the tendon's range in J0 units [rad] (0.001 / coef0 = 0.14).
    """

    j0: np.ndarray
    j1: np.ndarray
    ratio: np.ndarray
    slack: np.ndarray

    @staticmethod
    def from_model(model: mujoco.MjModel) -> "Coupling":
        j0, j1, ratio, slack = [], [], [], []
        for name in C.COUPLING_TENDONS:
            tid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, name)
            if tid < 0:
                raise ValidationError(f"Adroit model has no coupling tendon {name!r}; the gymnasium-robotics assets changed")
            adr, num = int(model.tendon_adr[tid]), int(model.tendon_num[tid])
            joints = [int(model.wrap_objid[adr + k]) for k in range(num)]
            coefs = [float(model.wrap_prm[adr + k]) for k in range(num)]
            names = [model.joint(j).name for j in joints]
            if num != 2 or not (names[0].endswith("J0") and names[1].endswith("J1")):
                raise ValidationError(f"coupling tendon {name!r} couples {names}, expected (xxJ0, xxJ1)")
            j0.append(int(model.jnt_qposadr[joints[0]]))
            j1.append(int(model.jnt_qposadr[joints[1]]))
            ratio.append(-coefs[1] / coefs[0])
            slack.append(float(model.tendon_range[tid, 1]) / abs(coefs[0]))
        return Coupling(np.array(j0), np.array(j1), np.array(ratio), np.array(slack))

    def violation(self, qpos: np.ndarray) -> np.ndarray:
        """(..., 4) J0 - ratio J1 [rad] of (..., J) joint positions (0 = exactly coupled)."""
        q = np.asarray(qpos, dtype=np.float64)
        return q[..., self.j0] - self.ratio * q[..., self.j1]

    def project(self, qpos: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        """(..., J) the nearest coupled joints (J0 = ratio J1, within both ranges): J1 is limited so that ratio J1
        stays in J0's range, then J0 is set from it. `ranges`: (J, 2)."""
        q = np.array(qpos, dtype=np.float64, copy=True)
        lo = np.maximum(ranges[self.j1, 0], ranges[self.j0, 0] / self.ratio)
        hi = np.minimum(ranges[self.j1, 1], ranges[self.j0, 1] / self.ratio)
        q[..., self.j1] = np.clip(q[..., self.j1], lo, hi)
        q[..., self.j0] = self.ratio * q[..., self.j1]
        return q


def site_ids(model: mujoco.MjModel, names: Sequence[str]) -> np.ndarray:
    """(S,) site ids of `names`; raises `ValidationError` naming a missing site."""
    ids = []
    for n in names:
        sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, n)
        if sid < 0:
            raise ValidationError(f"model has no site {n!r}")
        ids.append(sid)
    return np.asarray(ids, dtype=np.int64)


def forward_sites(model: mujoco.MjModel, qpos: np.ndarray, sids: np.ndarray, data: mujoco.MjData | None = None) -> np.ndarray:
    """Forward kinematics of sites over a trajectory.

    Args:
        qpos: (T, J) joint positions in `ADROIT_JOINTS` order (the model's first J qpos entries).
        sids: (S,) site ids.
    Returns:
        (T, S, 3) world positions [m].
    """
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != C.N_JOINTS:
        raise ShapeError(f"qpos: got shape {qpos.shape}, expected (T, {C.N_JOINTS})")
    data = mujoco.MjData(model) if data is None else data
    out = np.empty((qpos.shape[0], len(sids), 3))
    for t in range(qpos.shape[0]):
        data.qpos[: C.N_JOINTS] = qpos[t]
        mujoco.mj_kinematics(model, data)
        out[t] = data.site_xpos[sids]
    return out


def robot_keypoints21(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """(T, 21, 3) MANO-like keypoints of the robot itself: the positions of its keypoint analogues.

    Used to build exactly reachable targets (round-trip tests, the synthetic benchmark clips).
    """
    return forward_sites(model, qpos, site_ids(model, [keypoint_site_name(k) for k in range(C.N_KEYPOINTS)]))


@dataclass(frozen=True)
class HandObjectModel:
    """The hand plus a mocap-driven object for kinematic contact checks.

    Attributes:
        model: compiled model; qpos[:30] is the hand, the object pose is `mocap_pos/quat[mocap_id]`.
        spec: the spec it was compiled from (`xml` gives its MJCF, written on demand: it costs a third of the
            compile).
        object_geom_ids: (G,) geoms of the object.
        mocap_id: mocap index of the object body.
    """

    model: mujoco.MjModel
    spec: mujoco.MjSpec
    object_geom_ids: np.ndarray
    mocap_id: int

    @property
    def xml(self) -> str:
        """The MJCF string of the model."""
        return self.spec.to_xml()


# Collision margin of the object geoms in the kinematic hand+object model: MuJoCo reports a pair only within the
# sum of the two margins, so this bounds the `RetargetConfig.contact_distance` the labelling can honour (|d| < 5 cm).
OBJECT_CONTACT_MARGIN = 0.05


def hand_object_model(parts: Sequence[tuple[np.ndarray, np.ndarray]]) -> HandObjectModel:
    """Hand model plus a mocap object made of mesh parts (each collides through its convex hull).

    Args:
        parts: sequence of (vertices (V,3) [m] in the object frame, faces (F,3) int) - a whole mesh or the
            convex parts of a decomposition. Meshes get an explicit scale 1 1 1: Adroit's default mesh class
            scales by 0.001 (its STLs are in millimetres).
    """
    if len(parts) == 0:
        raise ValidationError("object mesh: no parts given")
    spec = mujoco.MjSpec.from_string(hand_mjcf())
    body = spec.worldbody.add_body(name="object", mocap=True)
    for i, (verts, faces) in enumerate(parts):
        verts = np.asarray(verts, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) < 4:
            raise ShapeError(f"object mesh part {i} vertices: got shape {verts.shape}, expected (V>=4, 3)")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ShapeError(f"object mesh part {i} faces: got shape {faces.shape}, expected (F, 3)")
        if not np.isfinite(verts).all():
            raise ValidationError(f"object mesh part {i}: vertices contain NaN or inf")
        name = f"object_mesh_{i}"
        spec.add_mesh(name=name, uservert=verts.ravel().tolist(), userface=faces.ravel().tolist(), scale=[1.0, 1.0, 1.0])
        body.add_geom(
            name=f"object_geom_{i}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name,
            contype=1, conaffinity=1, margin=OBJECT_CONTACT_MARGIN, group=2,
        )
    model = spec.compile()
    check_joint_order(model)
    gids = np.array([model.geom(f"object_geom_{i}").id for i in range(len(parts))], dtype=np.int64)
    return HandObjectModel(model=model, spec=spec, object_geom_ids=gids, mocap_id=int(model.body("object").mocapid[0]))


def hand_object_distance(ho: HandObjectModel, qpos: np.ndarray, object_pose: np.ndarray) -> np.ndarray:
    """(T,) [m] the smallest hand-object contact distance of each frame (< 0: penetration depth; +inf where no
    pair is within `OBJECT_CONTACT_MARGIN`), MuJoCo collision of (T, J) hand joints and (T, 4, 4) object poses."""
    m, d = ho.model, mujoco.MjData(ho.model)
    is_obj = np.zeros(m.ngeom, dtype=bool)
    is_obj[ho.object_geom_ids] = True
    out = np.full(qpos.shape[0], np.inf)
    quat = np.empty(4)
    for t in range(qpos.shape[0]):
        d.qpos[: C.N_JOINTS] = qpos[t]
        d.mocap_pos[ho.mocap_id] = object_pose[t, :3, 3]
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(object_pose[t, :3, :3]).ravel())
        d.mocap_quat[ho.mocap_id] = quat
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        if d.ncon:
            o = is_obj[d.contact.geom[: d.ncon]]
            pair = o[:, 0] != o[:, 1]
            if pair.any():
                out[t] = float(d.contact.dist[: d.ncon][pair].min())
    return out
