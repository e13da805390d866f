"""MuJoCo scene of the relocate tasks: table, Adroit hand on true position servos, one object, a goal marker.

Composition uses `mujoco.MjSpec` on the flattened hand MJCF of `dhoi_bench.retarget.adroit.hand_mjcf()`.
The settings follow `shared/reference/relocate_tasks.md` ("measured in a feasibility prototype"):

| setting | value | why |
|---|---|---|
| timestep, control | 0.0025 s, 10 substeps per control step = 40 Hz | ViViDex timing |
| integrator | implicitfast | the servo damping kv is integrated implicitly (stable at kp 2000) |
| friction cone | elliptic, impratio 10 | a pyramidal cone lets a position-controlled grasp slip |
| object contacts | condim 4 (torsional friction), friction (1.0, 0.01, 1e-4) | |
| hand contacts | friction (1.0, 0.01, 1e-4) (stock 0.5 torsional is replaced) | |
| gravity compensation | gravcomp 1 on the forearm and every body below it | removes a ~3 cm sag |
| servos | force = kp (ctrl - q) - kv qdot, ctrl range = joint range | the stock arm actuators are not servos |

Servo gains (`ServoGains`): arm slides kp 2000 N/m, kv 100 N s/m; arm rotations kp 500 N m/rad, kv 50;
wrist kp 10, kv 0.5; fingers kp 2, kv 0.05 (stock passive joint damping stays on top).

The object: visual mesh (group 1, no collision), collision from a CoACD convex decomposition (group 3, each part
at most `CoacdConfig.max_ch_vertex` vertices; cached on disk, convex-hull fallback), mass from the catalog with
the inertia of the watertight visual mesh at uniform density, a free joint. The goal marker is a mocap body
with a sphere that does not collide (contype = conaffinity = 0). `settle_on_table` lets the object alone come
to rest on the table (the env's start pose).

Glossary: P convex parts, V vertices, F faces.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
import trimesh

from dhoi_bench.core.errors import ValidationError
from dhoi_bench.core.world.objects import get_spec, load_object, mass_properties
import dhoi_bench.retarget.constants as C
from dhoi_bench.retarget.adroit import check_joint_order, hand_mjcf

TIMESTEP = 0.0025
N_SUBSTEPS = 10
CONTROL_DT = TIMESTEP * N_SUBSTEPS  # 0.025 s = 40 Hz
OBJECT_BODY = "object"
OBJECT_JOINT = "object_free"
TABLE_GEOM = "table"
GOAL_BODY = "goal"
HAND_ROOT_BODY = "forearm"
#: Collision geoms of the distal phalanges, in tip order T, I, M, R, L (the fingertip contact terms).
TIP_GEOMS: tuple[str, ...] = ("C_thdistal", "C_ffdistal", "C_mfdistal", "C_rfdistal", "C_lfdistal")
CONTACT_FRICTION = (1.0, 0.01, 1e-4)


def default_cache_dir() -> Path:
    """`$DHOI_BENCH_CACHE` or `~/.cache/dhoi-bench`."""
    return Path(os.environ.get("DHOI_BENCH_CACHE", Path.home() / ".cache" / "dhoi-bench"))


@dataclass(frozen=True)
class ServoGains:
    """Position-servo gains per joint group: (kp, kv) [N/m, N s/m for slides; N m/rad, N m s/rad for hinges]."""

    arm_slide: tuple[float, float] = (2000.0, 100.0)
    arm_rotation: tuple[float, float] = (500.0, 50.0)
    wrist: tuple[float, float] = (10.0, 0.5)
    finger: tuple[float, float] = (2.0, 0.05)

    def __post_init__(self) -> None:
        for name in ("arm_slide", "arm_rotation", "wrist", "finger"):
            kp, kv = getattr(self, name)
            if not (np.isfinite(kp) and np.isfinite(kv) and kp > 0 and kv >= 0):
                raise ValidationError(f"ServoGains.{name}: got {(kp, kv)}, expected kp > 0 and kv >= 0")

    def for_joint(self, joint: str) -> tuple[float, float]:
        if joint in C.ARM_JOINTS[:3]:
            return self.arm_slide
        if joint in C.ARM_JOINTS[3:]:
            return self.arm_rotation
        if joint in C.WRIST_JOINTS:
            return self.wrist
        return self.finger


@dataclass(frozen=True)
class CoacdConfig:
    """CoACD settings, chosen fast (about 2 s for the mug, well under for the boxes); all hashed into the cache key."""

    threshold: float = 0.1
    max_convex_hull: int = 8
    resolution: int = 500
    preprocess_resolution: int = 30
    mcts_iterations: int = 20
    mcts_max_depth: int = 2
    mcts_nodes: int = 10
    max_ch_vertex: int = 64
    seed: int = 0

    def __post_init__(self) -> None:
        if not (0 < self.threshold <= 1):
            raise ValidationError(f"CoacdConfig.threshold: got {self.threshold}, expected in (0, 1]")
        if self.max_ch_vertex < 4:
            raise ValidationError(f"CoacdConfig.max_ch_vertex: got {self.max_ch_vertex}, expected >= 4")


@dataclass(frozen=True)
class SceneConfig:
    """What the scene is made of (see the module table)."""

    gains: ServoGains = field(default_factory=ServoGains)
    coacd: CoacdConfig = field(default_factory=CoacdConfig)
    object_friction: tuple[float, float, float] = CONTACT_FRICTION
    impratio: float = 10.0
    solver_iterations: int = 50
    goal_radius: float = 0.02

    def __post_init__(self) -> None:
        if len(self.object_friction) != 3 or min(self.object_friction) <= 0:
            raise ValidationError(f"SceneConfig.object_friction: got {self.object_friction}, expected 3 positive values")
        if not self.impratio >= 1:
            raise ValidationError(f"SceneConfig.impratio: got {self.impratio}, expected >= 1")


def _mesh_key(verts: np.ndarray, faces: np.ndarray, cfg: CoacdConfig) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(verts, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    h.update(repr(cfg).encode())
    return h.hexdigest()[:16]


def convex_decomposition(
    mesh: trimesh.Trimesh, name: str, cfg: CoacdConfig = CoacdConfig(), cache_dir: str | Path | None = None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Convex parts of `mesh` by CoACD, cached at `<cache_dir>/coacd/<name>-<hash>.npz`.

    Each part is the convex hull of CoACD's (decimated, <= max_ch_vertex vertices) output. Falls back to the
    convex hull of the whole mesh when coacd is missing or fails.

    Returns:
        [(verts (V, 3) [m], faces (F, 3) int64)] in the mesh frame.
    """
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = root / "coacd" / f"{name}-{_mesh_key(verts, faces, cfg)}.npz"
    if path.is_file():
        with np.load(path) as z:
            n = int(z["n"])
            return [(z[f"v{i}"], z[f"f{i}"]) for i in range(n)]
    parts: list[tuple[np.ndarray, np.ndarray]] = []
    try:
        import coacd

        coacd.set_log_level("error")
        raw = coacd.run_coacd(
            coacd.Mesh(verts, faces), threshold=cfg.threshold, max_convex_hull=cfg.max_convex_hull,
            resolution=cfg.resolution, preprocess_resolution=cfg.preprocess_resolution,
            mcts_iterations=cfg.mcts_iterations, mcts_max_depth=cfg.mcts_max_depth, mcts_nodes=cfg.mcts_nodes,
            max_ch_vertex=cfg.max_ch_vertex, decimate=True, seed=cfg.seed,
        )
        for v, _ in raw:
            hull = trimesh.Trimesh(np.asarray(v, dtype=np.float64)).convex_hull
            if len(hull.vertices) >= 4 and hull.volume > 1e-9:
                parts.append((np.asarray(hull.vertices), np.asarray(hull.faces, dtype=np.int64)))
    except Exception:  # noqa: BLE001 - any coacd failure falls back to the hull
        parts = []
    if not parts:
        hull = mesh.convex_hull
        parts = [(np.asarray(hull.vertices), np.asarray(hull.faces, dtype=np.int64))]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    np.savez(tmp, n=len(parts), **{f"v{i}": p[0] for i, p in enumerate(parts)}, **{f"f{i}": p[1] for i, p in enumerate(parts)})
    os.replace(tmp, path)
    return parts


@dataclass(frozen=True)
class Scene:
    """A compiled relocate scene and the ids the env needs (all derived from names).

    Attributes:
        model: the compiled model; qpos[:30] = hand (`ADROIT_JOINTS` order), qpos[30:37] = object free joint.
        xml: the MJCF string.
        object_name, mirrored: which object, and whether its mesh was mirrored (left-hand clip).
        object_geom_ids: (P,) collision geoms of the object.
        hand_geom_ids: (G,) collision geoms of the hand.
        tip_geom_ids: (5,) distal-phalanx geoms, T, I, M, R, L.
        table_geom_id, object_body_id, goal_mocap_id, object_qpos_adr, object_qvel_adr.
        keypoint_site_ids: (6,) `ROBOT_KEYPOINT_SITES` (S_grasp, then the tips T, I, M, R, L).
        object_com: (3,) centre of mass in the object (mesh) frame [m].
        object_collision_vertices: (V, 3) vertices of the object's collision parts, object frame [m].
    """

    model: mujoco.MjModel
    xml: str
    object_name: str
    mirrored: bool
    object_geom_ids: np.ndarray
    hand_geom_ids: np.ndarray
    tip_geom_ids: np.ndarray
    table_geom_id: int
    object_body_id: int
    goal_mocap_id: int
    object_qpos_adr: int
    object_qvel_adr: int
    keypoint_site_ids: np.ndarray
    object_com: np.ndarray
    object_collision_vertices: np.ndarray


def _configure_hand(spec: mujoco.MjSpec, gains: ServoGains) -> None:
    for act in spec.actuators:
        joint = act.target
        kp, kv = gains.for_joint(joint)
        act.dyntype = mujoco.mjtDyn.mjDYN_NONE
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.gainprm[:3] = [kp, 0.0, 0.0]
        act.biasprm[:3] = [0.0, -kp, -kv]
        act.ctrlrange = spec.joint(joint).range
        act.ctrllimited = 1
    stack = [spec.body(HAND_ROOT_BODY)]
    while stack:
        body = stack.pop()
        body.gravcomp = 1.0
        stack.extend(body.bodies)
        for g in body.geoms:
            if g.contype or g.conaffinity:
                g.friction = list(CONTACT_FRICTION)


def build_scene(
    object_name: str, mirrored: bool = False, config: SceneConfig = SceneConfig(), cache_dir: str | Path | None = None,
    object_root: str | Path | None = None,
) -> Scene:
    """Compose and compile the relocate scene for one catalog object.

    Args:
        object_name: catalog name, e.g. "025_mug".
        mirrored: mirror the object mesh in its own frame (v -> diag(-1, 1, 1) v), as a left-hand
            `RobotReference.object_mirrored` requires.
        cache_dir: CoACD cache root (None = `default_cache_dir()`).
        object_root: DexYCB root with real meshes (None = procedural meshes).
    """
    spec_obj = get_spec(object_name)
    mesh = load_object(spec_obj.name, object_root)
    if mirrored:
        mesh = trimesh.Trimesh(np.asarray(mesh.vertices) * np.array([-1.0, 1.0, 1.0]), np.asarray(mesh.faces)[:, ::-1], process=True)
    parts = convex_decomposition(mesh, spec_obj.name + ("-mirrored" if mirrored else ""), config.coacd, cache_dir)
    props = mass_properties(spec_obj, mesh)

    spec = mujoco.MjSpec.from_string(hand_mjcf())
    spec.modelname = f"relocate_{spec_obj.short_name}"
    opt = spec.option
    opt.timestep = TIMESTEP
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = config.impratio
    opt.noslip_iterations = 0
    opt.iterations = config.solver_iterations
    _configure_hand(spec, config.gains)

    world = spec.worldbody
    world.add_light(name="top", pos=[0.0, 0.0, 1.5], dir=[0.0, 0.0, -1.0], diffuse=[0.8, 0.8, 0.8])
    world.add_camera(name="view", pos=[0.0, -0.9, 0.7], xyaxes=[1.0, 0.0, 0.0, 0.0, 0.6, 0.8])
    world.add_geom(name=TABLE_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.7, 0.6, 0.025], pos=[0.0, 0.1, -0.025],
                   rgba=[0.55, 0.45, 0.35, 1.0], contype=1, conaffinity=1, condim=3, friction=list(CONTACT_FRICTION))

    body = world.add_body(name=OBJECT_BODY, pos=[0.0, 0.0, 0.2])
    body.add_freejoint(name=OBJECT_JOINT)
    body.explicitinertial = True
    body.mass = props.mass_kg
    body.ipos = props.com
    body.fullinertia = [props.inertia_com[0, 0], props.inertia_com[1, 1], props.inertia_com[2, 2],
                        props.inertia_com[0, 1], props.inertia_com[0, 2], props.inertia_com[1, 2]]
    spec.add_mesh(name="object_visual", uservert=np.asarray(mesh.vertices).ravel().tolist(),
                  userface=np.asarray(mesh.faces).ravel().tolist(), scale=[1.0, 1.0, 1.0])
    body.add_geom(name="object_visual", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="object_visual", contype=0,
                  conaffinity=0, group=1, rgba=[0.85, 0.3, 0.2, 1.0], mass=0.0)
    for i, (v, f) in enumerate(parts):
        spec.add_mesh(name=f"object_part_{i}", uservert=v.ravel().tolist(), userface=f.ravel().tolist(), scale=[1.0, 1.0, 1.0])
        body.add_geom(name=f"object_part_{i}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"object_part_{i}",
                      contype=1, conaffinity=1, condim=4, group=3, friction=list(config.object_friction),
                      rgba=[0.3, 0.6, 0.9, 0.3], mass=0.0)

    goal = world.add_body(name=GOAL_BODY, mocap=True, pos=[0.0, 0.0, 0.2])
    goal.add_geom(name="goal_marker", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[config.goal_radius, 0, 0],
                  contype=0, conaffinity=0, group=1, rgba=[0.2, 0.9, 0.2, 0.4], mass=0.0)
    goal.add_site(name="goal_site", size=[0.005, 0, 0])

    model = spec.compile()
    check_joint_order(model)
    gid = lambda n: int(model.geom(n).id)  # noqa: E731
    hand_root = int(model.body(HAND_ROOT_BODY).id)
    obj_id = int(model.body(OBJECT_BODY).id)

    def in_hand(b: int) -> bool:
        while b > 0:
            if b == hand_root:
                return True
            b = int(model.body_parentid[b])
        return False

    hand_geoms = [g for g in range(model.ngeom) if (model.geom_contype[g] or model.geom_conaffinity[g])
                  and in_hand(int(model.geom_bodyid[g]))]
    jnt = model.joint(OBJECT_JOINT)
    from dhoi_bench.retarget.adroit import site_ids

    return Scene(
        model=model, xml=spec.to_xml(), object_name=spec_obj.name, mirrored=mirrored,
        object_geom_ids=np.array([gid(f"object_part_{i}") for i in range(len(parts))], dtype=np.int64),
        hand_geom_ids=np.array(hand_geoms, dtype=np.int64),
        tip_geom_ids=np.array([gid(n) for n in TIP_GEOMS], dtype=np.int64),
        table_geom_id=gid(TABLE_GEOM), object_body_id=obj_id, goal_mocap_id=int(model.body(GOAL_BODY).mocapid[0]),
        object_qpos_adr=int(jnt.qposadr[0]), object_qvel_adr=int(jnt.dofadr[0]),
        keypoint_site_ids=site_ids(model, C.ROBOT_KEYPOINT_SITES), object_com=np.asarray(props.com, dtype=np.float64),
        object_collision_vertices=np.concatenate([np.asarray(v, dtype=np.float64) for v, _ in parts]),
    )


def settle_on_table(scene: Scene, T_world_obj: np.ndarray, seconds: float = 0.5) -> np.ndarray:
    """(4, 4) where the object comes to rest when released at `T_world_obj` on the table, the hand out of play.

    The object alone is simulated for `seconds` from rest (hand collisions switched off for the run and restored;
    the hand does not move). Start from `reference_plan.rest_on_table` so that it only settles into its contacts.
    """
    m = scene.model
    d = mujoco.MjData(m)
    hand = scene.hand_geom_ids
    saved = (m.geom_contype[hand].copy(), m.geom_conaffinity[hand].copy())
    a = scene.object_qpos_adr
    d.qpos[a: a + 3] = T_world_obj[:3, 3]
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T_world_obj[:3, :3]).ravel())
    d.qpos[a + 3: a + 7] = quat
    try:
        m.geom_contype[hand] = 0
        m.geom_conaffinity[hand] = 0
        mujoco.mj_step(m, d, nstep=max(int(round(seconds / m.opt.timestep)), 1))
    finally:
        m.geom_contype[hand], m.geom_conaffinity[hand] = saved
    mat = np.empty(9)
    mujoco.mju_quat2Mat(mat, d.qpos[a + 3: a + 7] / np.linalg.norm(d.qpos[a + 3: a + 7]))
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = mat.reshape(3, 3), d.qpos[a: a + 3]
    return out
