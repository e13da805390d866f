"""Staged grasp closure of a retargeted reference: an opened pre-shape during the approach, then all fingers
closing together onto the grasp.

A kinematic reference that copies the human fingers closes thumb and fingers at different times, 7-15 mm deep
in the object, and shoves it over (`shared/reference/relocate_tasks.md`, prototype findings). So, per reference:

1. the grasp frame g (`grasp_step`): the last frame after the first kinematic contact before the object has
   moved `move_threshold` from where it rests (the grasp is formed when the human starts to lift); the
   closure window is the K = `closure_steps` frames before it;
2. contact targets at the grasp frame (`complete_grasp`): the distal phalanges within `contact_reach` of the
   surface are closed to `contact_depth` (2 mm inside, so the position servos press), the thumb's whenever two
   fingers are - the synthetic human thumb floats 13-21 mm off the object, and a grasp without the thumb
   pushes the object away - and no other phalanx stays inside the object;
3. the pre-shape (`preshape`): from that completed grasp, with the arm and wrist fixed, the fingers open until
   every distal phalanx clears the object surface by `tip_clearance` along the surface normal (one already
   farther than that + 5 mm stays), the thumb's proximal and middle phalanges by at least `thumb_clearance`
   and the fingers' proximal and middle ones by at least `link_clearance`;
4. the reference (`staged_closure`): the finger joints hold the pre-shape up to g - K, move linearly, all
   together (thumb included), from the pre-shape to the completed grasp over the K frames up to g, and after
   g follow the retargeted human fingers plus the completion's offset; the arm and wrist are never changed;
5. after g, any frame with a phalanx deeper than half the contact targets' depth (`contact_depth` / 2, 1 mm)
   has its fingers moved out to that depth (`limit_penetration`): while the object is carried the IK's
   frame-to-frame wobble would otherwise press them 3-14 mm in (the clamp's little finger: 14.2 mm).
Steps 2 and 3 are one fingers-only solve (`solve_clearances`): Gauss-Newton on the phalanges' clearances
(distance of each capsule to the surface, from a dense sampling of the mesh, `SurfaceSampler`), damped least
squares, at most 0.2 rad per iteration; the coupling tendons stay exact by construction (J0 = ratio J1 is not
a variable).
The env ramps its grip closure over the same window (`RobotReference.closure_start`, `grasp_step`).

Glossary: T frames, J = 30 joints, F = 22 finger joints, G clearance geoms, S samples per capsule axis,
N surface samples.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial import cKDTree

from dhoi_bench.core.errors import ValidationError
import dhoi_bench.retarget.constants as C
from dhoi_bench.retarget.adroit import Coupling, joint_ranges

#: Distal phalanges (thumb first) and the thumb's lower phalanges whose clearance the pre-shape sets.
DISTAL_GEOMS: tuple[str, ...] = ("C_thdistal", "C_ffdistal", "C_mfdistal", "C_rfdistal", "C_lfdistal")
THUMB_LINK_GEOMS: tuple[str, ...] = ("C_thproximal", "C_thmiddle")
#: The fingers' proximal and middle phalanges: kept out of the object in the pre-shape and the completed grasp.
FINGER_LINK_GEOMS: tuple[str, ...] = tuple(f"C_{f}{link}" for f in ("ff", "mf", "rf", "lf") for link in ("proximal", "middle"))
CLEARANCE_GEOMS: tuple[str, ...] = DISTAL_GEOMS + THUMB_LINK_GEOMS + FINGER_LINK_GEOMS


@dataclass(frozen=True)
class ClosureConfig:
    """Settings of the staged closure (module docstring).

    Attributes:
        closure_steps: K, frames over which the fingers close (4-12 worked in the prototype).
        tip_clearance: [m] distal phalanx to surface in the pre-shape; thumb_clearance: [m] the thumb's
            proximal and middle phalanges.
        move_threshold: [m] the object has moved this far from its start after the grasp frame.
        iterations: of the pre-shape solve; damping [m^2]: of its least squares; posture_weight [m^2/rad^2]:
            pull to the grasp joints (keeps the pre-shape the grasp, opened; small against the clearance rows,
            whose Jacobians are ~0.05 m/rad).
        surface_samples: N, points sampled on the object mesh for distances and normals.
        link_clearance: [m] the fingers' proximal and middle phalanges in the pre-shape (at least); in the
            completed grasp every phalanx that is not a contact target stays out of the object (clearance >= 0).
        contact_reach: [m] distal phalanges this close to the surface at the grasp frame get a contact target
            (`complete_grasp`); None = the grasp-frame fingers as retargeted.
        contact_depth: [m] the contact targets' clearance (negative: inside the surface).
    """

    closure_steps: int = 8
    tip_clearance: float = 0.02
    thumb_clearance: float = 0.015
    move_threshold: float = 0.003
    iterations: int = 30
    damping: float = 1e-5
    posture_weight: float = 1e-6
    surface_samples: int = 20000
    link_clearance: float = 0.01
    contact_reach: float | None = 0.025
    contact_depth: float = -0.002

    def __post_init__(self) -> None:
        if self.closure_steps < 1 or self.iterations < 1 or self.surface_samples < 100:
            raise ValidationError(f"ClosureConfig: closure_steps {self.closure_steps}, iterations {self.iterations}, "
                                  f"surface_samples {self.surface_samples}; expected >= 1, >= 1, >= 100")
        for name in ("tip_clearance", "thumb_clearance", "move_threshold", "damping", "posture_weight"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValidationError(f"ClosureConfig.{name}: got {v}, expected a finite value >= 0")


class SurfaceSampler:
    """Nearest surface point, outward normal and signed distance (negative inside) from dense mesh samples: the
    distance to the nearest sample, negative when the point lies behind that sample's face normal.

    Args:
        parts: [(verts (V, 3) [m], faces (F, 3))] in the object frame (a whole mesh or convex parts).
    """

    def __init__(self, parts, n: int, seed: int = 0) -> None:
        import trimesh

        v = np.concatenate([p[0] for p in parts])
        off = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
        f = np.concatenate([np.asarray(p[1]) + o for p, o in zip(parts, off)])
        mesh = trimesh.Trimesh(v, f, process=False)
        pts, fid = trimesh.sample.sample_surface(mesh, n, seed=seed)
        self.points = np.asarray(pts)
        self.normals = np.asarray(mesh.face_normals)[fid]
        self.tree = cKDTree(self.points)

    def query(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x (..., 3) object frame -> (signed distance (...,), surface point (..., 3), outward normal (..., 3))."""
        dist, i = self.tree.query(x)
        p, n = self.points[i], self.normals[i]
        return np.where(np.einsum("...k,...k->...", x - p, n) < 0, -dist, dist), p, n


def grasp_step(object_pose: np.ndarray, pregrasp: int, closure_steps: int, move_threshold: float) -> int:
    """The grasp frame g: the last frame before the object has moved `move_threshold` [m] from where it rests
    (the median of its positions up to `pregrasp`, robust to an estimate's jitter), and not before `pregrasp`;
    if it never moves, pregrasp + closure_steps. Clamped to the clip."""
    T = object_pose.shape[0]
    rest = np.median(object_pose[: max(pregrasp, 0) + 1, :3, 3], axis=0)
    moved = np.flatnonzero(np.linalg.norm(object_pose[:, :3, 3] - rest, axis=1) > move_threshold)
    moved = moved[moved > pregrasp]
    g = int(moved[0]) - 1 if moved.size else pregrasp + closure_steps
    return int(np.clip(g, 0, T - 1))


def _capsule_axis(model: mujoco.MjModel, data: mujoco.MjData, g: int, S: int) -> tuple[np.ndarray, float]:
    """(S, 3) world points along capsule geom g's axis, and its radius."""
    half = model.geom_size[g, 1]
    axis = data.geom_xmat[g].reshape(3, 3)[:, 2]
    s = np.linspace(-half, half, S)
    return data.geom_xpos[g] + s[:, None] * axis, float(model.geom_size[g, 0])


def solve_clearances(
    model: mujoco.MjModel, q_start: np.ndarray, T_world_obj: np.ndarray, surface: SurfaceSampler,
    low: np.ndarray, high: np.ndarray, config: ClosureConfig = ClosureConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """Fingers-only solve: move the finger joints from `q_start` until the clearance of every phalanx in
    `CLEARANCE_GEOMS` lies in [low, high] (G,) [m] (+-inf = no bound), staying near `q_start`.

    Gauss-Newton on the clearances outside their box (each pulled to the nearest bound), damped least squares,
    steps of at most 0.2 rad; the arm and wrist do not move; the coupled J0 are not variables (J0 = ratio J1 by
    construction, the chain rule puts their Jacobian on J1).

    Returns:
        q: (J,) the solution; clearance: (G,) [m] there (distance of each capsule to the surface, < 0 inside).
    """
    coupling = Coupling.from_model(model)
    ranges = joint_ranges(model)
    fingers = np.array([C.ADROIT_JOINTS.index(n) for n in C.FINGER_JOINTS])
    free = np.array([i for i in fingers if i not in set(coupling.j0)])
    geoms = [model.geom(n).id for n in CLEARANCE_GEOMS]
    R, t = T_world_obj[:3, :3], T_world_obj[:3, 3]
    data = mujoco.MjData(model)
    q0 = coupling.project(np.asarray(q_start, dtype=np.float64), ranges)
    q = q0.copy()
    lift = np.eye(model.nv)[:, free]
    for j0, j1, r in zip(coupling.j0, coupling.j1, coupling.ratio):
        lift[j0, list(free).index(j1)] = r
    jacp = np.zeros((3, model.nv))

    S = 5
    radius = model.geom_size[geoms, 0]
    bodies = model.geom_bodyid[geoms]

    def clearances() -> tuple[np.ndarray, list]:
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        pts = np.concatenate([_capsule_axis(model, data, g, S)[0] for g in geoms])  # (G S, 3)
        sd, _, n = surface.query((pts - t) @ R)
        sd, n, pts = sd.reshape(len(geoms), S), n.reshape(len(geoms), S, 3), pts.reshape(len(geoms), S, 3)
        i = np.argmin(sd, axis=1)
        k = np.arange(len(geoms))
        near = [(pts[j, i[j]], R @ n[j, i[j]], int(bodies[j])) for j in k]
        return sd[k, i] - radius, near

    for _ in range(config.iterations):
        c, near = clearances()
        goal = np.clip(c, low, high)
        active = np.flatnonzero(np.abs(goal - c) > 5e-4)
        if active.size == 0:
            break
        mujoco.mj_comPos(model, data)
        rows = []
        for k in active:
            p, n, body = near[k]
            mujoco.mj_jac(model, data, jacp, None, p, body)
            rows.append(n @ jacp @ lift)  # d clearance / d free joints
        Jc = np.array(rows)
        w = config.posture_weight
        H = Jc.T @ Jc + (config.damping + w) * np.eye(len(free))
        dq = np.linalg.solve(H, Jc.T @ (goal - c)[active] - w * (q[free] - q0[free]))
        q[free] += dq * min(1.0, 0.2 / max(np.abs(dq).max(), 1e-12))
        q = coupling.project(np.clip(q, ranges[:, 0], ranges[:, 1]), ranges)
    c, _ = clearances()
    return q, c


def clearances_of(model: mujoco.MjModel, q: np.ndarray, T_world_obj: np.ndarray, surface: SurfaceSampler) -> np.ndarray:
    """(G,) [m] clearance of each phalanx in `CLEARANCE_GEOMS` at joints q (J,) and object pose (4, 4)."""
    inf = np.full(len(CLEARANCE_GEOMS), np.inf)
    return solve_clearances(model, q, T_world_obj, surface, -inf, inf, ClosureConfig(iterations=1))[1]


def preshape(
    model: mujoco.MjModel, q_grasp: np.ndarray, T_world_obj: np.ndarray, surface: SurfaceSampler,
    config: ClosureConfig = ClosureConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """The opened pre-shape of a grasp (module docstring, step 2): distal phalanges at `tip_clearance` (those
    already farther than it + 5 mm stay), the thumb's proximal and middle at least `thumb_clearance`, the
    fingers' proximal and middle at least `link_clearance`.

    Args:
        model: the hand-only model; q_grasp: (J,) grasp-frame joints; T_world_obj: (4, 4) object pose there.
    Returns:
        q: (J,) the pre-shape (arm and wrist as q_grasp); clearance: (G,) [m] of `CLEARANCE_GEOMS` in it.
    """
    c = clearances_of(model, q_grasp, T_world_obj, surface)
    nd = len(DISTAL_GEOMS)
    low = np.array([config.tip_clearance] * nd + [config.thumb_clearance] * len(THUMB_LINK_GEOMS)
                   + [config.link_clearance] * len(FINGER_LINK_GEOMS))
    high = np.full(len(low), np.inf)
    near = c[:nd] < config.tip_clearance + 0.005
    high[:nd][near] = config.tip_clearance + 0.005
    return solve_clearances(model, q_grasp, T_world_obj, surface, low, high, config)


def complete_grasp(
    model: mujoco.MjModel, q_grasp: np.ndarray, T_world_obj: np.ndarray, surface: SurfaceSampler,
    config: ClosureConfig = ClosureConfig(),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contact targets at the grasp frame: every distal phalanx within `contact_reach` of the surface is moved
    to `contact_depth` (slightly inside: the servos then press), and the thumb's whenever at least two fingers
    are (the synthetic human thumb floats 13-21 mm off); the other distal phalanges stay, and every other
    phalanx is kept out of the object (clearance >= 0).

    Returns:
        q: (J,) the completed grasp; clearance: (G,) [m] there; targeted: (5,) bool, the distal phalanges
        (T, I, M, R, L) that were given a contact target.
    """
    c = clearances_of(model, q_grasp, T_world_obj, surface)
    nd = len(DISTAL_GEOMS)
    targeted = c[:nd] < config.contact_reach
    targeted[0] = targeted[0] or targeted[1:].sum() >= 2
    low = np.zeros(len(CLEARANCE_GEOMS))  # no phalanx inside the object ...
    low[:nd][~targeted] = -np.inf  # ... but an untargeted distal one stays as retargeted
    high = np.full(len(CLEARANCE_GEOMS), np.inf)
    low[:nd][targeted] = config.contact_depth - 0.001
    high[:nd][targeted] = config.contact_depth + 0.001
    q, c = solve_clearances(model, q_grasp, T_world_obj, surface, low, high, config)
    return q, c, targeted


def staged_closure(
    qpos: np.ndarray, q_pre: np.ndarray, q_grasp: np.ndarray, grasp: int, closure_steps: int, ranges: np.ndarray,
) -> tuple[np.ndarray, int]:
    """(T, J) the reference with its fingers staged (module docstring, step 3), and the closure start g - K.

    Args:
        qpos: (T, J) retargeted joints; q_pre: (J,) the pre-shape; q_grasp: (J,) the fingers at the grasp frame
            g (`complete_grasp`, or qpos[g]); after g the fingers keep the offset q_grasp - qpos[g] on the
            retargeted ones (the contact targets move with the object); only finger joints are changed.
        grasp: g; closure_steps: K; ranges: (J, 2) joint ranges (the offset fingers are clipped to them).
    """
    q = np.array(qpos, dtype=np.float64, copy=True)
    fingers = np.array([C.ADROIT_JOINTS.index(n) for n in C.FINGER_JOINTS])
    start = max(grasp - closure_steps, 0)
    q[: start + 1, fingers] = q_pre[fingers]
    if grasp > start:
        s = (np.arange(start + 1, grasp + 1) - start) / (grasp - start)
        q[start + 1: grasp + 1][:, fingers] = (1 - s)[:, None] * q_pre[fingers] + s[:, None] * q_grasp[fingers]
    offset = q_grasp[fingers] - qpos[grasp, fingers]
    q[grasp:, fingers] = np.clip(qpos[grasp:, fingers] + offset, ranges[fingers, 0], ranges[fingers, 1])
    return q, start


def limit_penetration(
    model: mujoco.MjModel, qpos: np.ndarray, object_pose: np.ndarray, surface: SurfaceSampler, frames: range,
    floor: float, config: ClosureConfig = ClosureConfig(),
) -> np.ndarray:
    """(T, J) `qpos` with the fingers of every frame in `frames` where a phalanx is deeper than `floor` [m]
    (negative: inside) moved out to it by a fingers-only solve (`solve_clearances`, lower bound `floor` on every
    phalanx of `CLEARANCE_GEOMS`, no upper bound); other frames and the arm and wrist are unchanged.

    After the grasp frame the fingers are the retargeted human ones plus the completion's offset while the arm
    follows the human wrist, so the IK's frame-to-frame wobble of a few mm drives phalanges deeper than the
    grasp's contact targets (3-4 mm on the built-in box grasps without this step).
    """
    q = np.array(qpos, dtype=np.float64, copy=True)
    low = np.full(len(CLEARANCE_GEOMS), floor)
    high = np.full(len(CLEARANCE_GEOMS), np.inf)
    for t in frames:
        if clearances_of(model, q[t], object_pose[t], surface).min() < floor:
            q[t], _ = solve_clearances(model, q[t], object_pose[t], surface, low, high, config)
    return q
