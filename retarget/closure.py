"""Staged grasp closure of a retargeted reference: an opened pre-shape during the approach, then all fingers
closing together onto the grasp.

A kinematic reference that copies the human fingers closes thumb and fingers at different times, 7-15 mm deep
in the object, and shoves it over (`shared/reference/relocate_tasks.md`, prototype findings). So, per reference:

1. the grasp frame g (`grasp_step`): the last frame after the first kinematic contact before the object has
   moved `move_threshold` from where it rests (the grasp is formed when the human starts to lift); the
   closure window is the K = `closure_steps` frames before it;
2. contact targets at the grasp frame (`complete_grasp`): the distal phalanges within `contact_reach` of the
   surface are closed to `contact_depth` (1 mm inside; the env's grip closure does the pressing), the thumb's
   whenever two fingers are - the synthetic human thumb floats 13-21 mm off the object, and a grasp without the thumb
   pushes the object away - and no other phalanx is deeper than `contact_depth`;
3. the pre-shape (`preshape`): from that completed grasp, with the arm and wrist fixed, the fingers open until
   every distal phalanx clears the object surface by `tip_clearance` along the surface normal (one already
   farther than that + 5 mm stays), the thumb's proximal and middle phalanges by at least `thumb_clearance`
   and the fingers' proximal and middle ones by at least `link_clearance`;
4. the reference (`staged_closure`): the finger joints hold the pre-shape up to g - K, move linearly, all
   together (thumb included), from the pre-shape to the completed grasp over the K frames up to g, and after
   g follow the retargeted human fingers plus the completion's offset; where the completion had to move the
   wrist or shift the hand (`BASE_JOINTS`), that constant offset applies to every frame;
5. from the closure's first frame on, any frame with a phalanx deeper than the contact targets (`contact_depth` -
   `contact_band`, 1.25 mm) has its fingers (and, where they cannot, `BASE_JOINTS`) moved out to that depth (`limit_penetration`):
   the linear closure can sweep a phalanx through an edge (the clamp's thumb: 5.3 mm), and while the object is
   carried the IK's frame-to-frame wobble would otherwise press them 3-14 mm in (the clamp's little finger:
   14.2 mm).
Steps 2, 3 and 5 are one solve (`Clearances.solve`): Gauss-Newton on the phalanges' clearances (MuJoCo's contact
distance of each capsule to the object's collision geometry, so the bounds hold as the simulator and the
realizability report measure them), damped least squares, at most 0.2 rad per iteration, over the finger joints
(and `BASE_JOINTS` in steps 2 and 5, where a finger at its joint limit cannot reach its bound alone: 3.3-3.9 mm
deep thumbs on the box grasps with the fingers alone); the coupling tendons stay exact by construction (J0 =
ratio J1 is not a variable).
The env ramps its grip closure over the same window (`RobotReference.closure_start`, `grasp_step`).

Glossary: T frames, J = 30 joints, F = 22 finger joints, G clearance geoms.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import mujoco
import numpy as np

from dhoi_bench.core.errors import ValidationError
import dhoi_bench.retarget.constants as C
from dhoi_bench.retarget.adroit import Coupling, joint_ranges

#: Distal phalanges (thumb first) and the thumb's lower phalanges whose clearance the pre-shape sets.
DISTAL_GEOMS: tuple[str, ...] = ("C_thdistal", "C_ffdistal", "C_mfdistal", "C_rfdistal", "C_lfdistal")
THUMB_LINK_GEOMS: tuple[str, ...] = ("C_thproximal", "C_thmiddle")
#: The fingers' proximal and middle phalanges: kept out of the object in the pre-shape and the completed grasp.
FINGER_LINK_GEOMS: tuple[str, ...] = tuple(f"C_{f}{link}" for f in ("ff", "mf", "rf", "lf") for link in ("proximal", "middle"))
CLEARANCE_GEOMS: tuple[str, ...] = DISTAL_GEOMS + THUMB_LINK_GEOMS + FINGER_LINK_GEOMS
#: What the grasp completion and the penetration limit may move besides the fingers, where a finger at its joint
#: limit cannot reach its bound alone: the wrist and the arm's translations (a rigid shift of the hand).
BASE_JOINTS: tuple[str, ...] = C.WRIST_JOINTS + C.ARM_JOINTS[:3]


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
            whose Jacobians are ~0.05 m/rad); wrist_weight [m^2/rad^2], shift_weight [-]: extra damping of the
            steps of the wrist joints and of the arm's translations (`BASE_JOINTS`), as large as the squares of
            their clearance rows (~0.03 m/rad, 1 m/m), so that the fingers move first (an undamped shift of
            the hand oscillates between the thumb's and the fingers' bounds on the box grasps).
        link_clearance: [m] the fingers' proximal and middle phalanges in the pre-shape (at least); in the
            completed grasp every phalanx that is not a contact target stays out of the object (clearance >= 0).
        contact_reach: [m] distal phalanges this close to the surface at the grasp frame get a contact target
            (`complete_grasp`); None = the grasp-frame fingers as retargeted.
        contact_depth: [m] the contact targets' clearance (negative: inside the surface); contact_band: [m]
            the targets' half-width (clearance in contact_depth +- contact_band).
        tolerance: [m] a clearance this close to its bounds counts as met (the solve stops).
        With the defaults a contact target ends 0.5-1.5 mm inside the surface (-1 +- 0.25 mm, +- 0.25 mm tolerance):
        the realizability bound on penetration is 2 mm, and the env's grip closure (`RelocateConfig.grip_closure`)
        does the pressing.
    """

    closure_steps: int = 8
    tip_clearance: float = 0.02
    thumb_clearance: float = 0.015
    move_threshold: float = 0.003
    iterations: int = 30
    damping: float = 1e-5
    posture_weight: float = 1e-6
    link_clearance: float = 0.01
    wrist_weight: float = 1e-3
    shift_weight: float = 1.0
    contact_reach: float | None = 0.025
    contact_depth: float = -0.001
    contact_band: float = 0.00025
    tolerance: float = 0.00025

    def __post_init__(self) -> None:
        if self.closure_steps < 1 or self.iterations < 1:
            raise ValidationError(f"ClosureConfig: closure_steps {self.closure_steps}, iterations {self.iterations}; "
                                  "expected >= 1, >= 1")
        for name in ("tip_clearance", "thumb_clearance", "move_threshold", "damping", "posture_weight",
                     "contact_band", "tolerance", "wrist_weight", "shift_weight"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValidationError(f"ClosureConfig.{name}: got {v}, expected a finite value >= 0")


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


@dataclass(frozen=True)
class Contacts:
    """Phalanx-object contacts of one frame (N of them): row (N,) index into `CLEARANCE_GEOMS`, dist (N,) [m]
    (< 0 inside), point (N, 3) on the phalanx and outward (N, 3) unit direction that increases dist (world)."""

    row: np.ndarray
    dist: np.ndarray
    point: np.ndarray
    outward: np.ndarray


class Clearances:
    """Clearance of each phalanx in `CLEARANCE_GEOMS` to the object (< 0 inside) as the simulator measures it:
    MuJoCo's contact distance between the phalanx's capsule and the object's collision geometry (each part
    through its convex hull), reported for pairs within `adroit.OBJECT_CONTACT_MARGIN` (5 cm; farther = +inf).
    `at` one frame, `solve` for joints that bound them.

    Args:
        ho: `adroit.hand_object_model` of the object's collision geometry (its first J joints are the hand's).
    """

    def __init__(self, ho) -> None:
        self.ho, self.model, self.data = ho, ho.model, mujoco.MjData(ho.model)
        self.coupling = Coupling.from_model(ho.model)
        self.ranges = joint_ranges(ho.model)[: C.N_JOINTS]
        self.geoms = np.array([ho.model.geom(n).id for n in CLEARANCE_GEOMS])
        self.row_of = np.full(ho.model.ngeom, -1)
        self.row_of[self.geoms] = np.arange(len(self.geoms))
        self.is_object = np.zeros(ho.model.ngeom, dtype=bool)
        self.is_object[ho.object_geom_ids] = True
        self.jacp = np.zeros((3, ho.model.nv))

    def at(self, q: np.ndarray, T_world_obj: np.ndarray) -> tuple[np.ndarray, "Contacts"]:
        """At joints q (J,) and object pose (4, 4): clearance (G,) [m] (the deepest or nearest contact of each
        phalanx with any object part; +inf beyond the margin), and all phalanx-object contacts (kinematics left
        in `self.data`)."""
        m, d = self.model, self.data
        d.qpos[: C.N_JOINTS] = q
        d.mocap_pos[self.ho.mocap_id] = T_world_obj[:3, 3]
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T_world_obj[:3, :3]).ravel())
        d.mocap_quat[self.ho.mocap_id] = quat
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        n = d.ncon
        geom = d.contact.geom[:n]
        obj = self.is_object[geom]
        pair = obj[:, 0] != obj[:, 1]
        hand = np.where(obj[:, 0], geom[:, 1], geom[:, 0])
        row = self.row_of[hand]
        keep = pair & (row >= 0)
        sign = np.where(obj[:, 0], -1.0, 1.0)[keep, None]  # the frame's normal points from geom1 to geom2
        normal = sign * d.contact.frame[:n, :3][keep]  # hand -> object
        dist = d.contact.dist[:n][keep]
        con = Contacts(row[keep], dist, d.contact.pos[:n][keep] - 0.5 * dist[:, None] * normal, -normal)
        c = np.full(len(self.geoms), np.inf)
        np.minimum.at(c, con.row, con.dist)
        return c, con

    def solve(self, q_start: np.ndarray, T_world_obj: np.ndarray, low: np.ndarray, high: np.ndarray,
              config: "ClosureConfig", wrist: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Move the finger joints (and `BASE_JOINTS` if `wrist`) from `q_start` (J,) until every clearance lies
        in [low, high] (G,) [m] (+-inf = no bound) within `config.tolerance`, staying near `q_start`.

        Gauss-Newton on the clearances outside their box (each pulled to the nearest bound; a step is halved
        up to twice until the summed squared misses fall, and the solve stops when none does, when every miss is
        within `config.tolerance`, or after `config.iterations`), damped least
        squares with a pull to the start (`posture_weight`) and extra damping of the base joints
        (`wrist_weight`, `shift_weight`, so that they move only where the fingers cannot do it alone), steps of at most 0.2 rad;
        a joint at a limit that the step would push through is held there and the step solved again without
        it. The arm's rotations never move; the coupled J0 are not variables (J0 = ratio J1 by construction,
        the chain rule puts their Jacobian on J1).

        Returns:
            q: (J,) the solution; clearance: (G,) [m] there.
        """
        model, coupling, ranges = self.model, self.coupling, self.ranges
        names = C.FINGER_JOINTS + (BASE_JOINTS if wrist else ())
        free = np.array([C.ADROIT_JOINTS.index(n) for n in names if C.ADROIT_JOINTS.index(n) not in set(coupling.j0)])
        lift = np.eye(model.nv)[:, free]
        for j0, j1, r in zip(coupling.j0, coupling.j1, coupling.ratio):
            lift[j0, list(free).index(j1)] = r
        is_wrist = np.isin(free, [C.ADROIT_JOINTS.index(n) for n in C.WRIST_JOINTS])
        is_shift = np.isin(free, [C.ADROIT_JOINTS.index(n) for n in C.ARM_JOINTS[:3]])
        weight = (config.damping + config.posture_weight + np.where(is_wrist, config.wrist_weight, 0.0)
                  + np.where(is_shift, config.shift_weight, 0.0))
        q0 = coupling.project(np.asarray(q_start, dtype=np.float64), ranges)
        q = q0.copy()
        lo, hi = ranges[free, 0], ranges[free, 1]

        def misses(c: np.ndarray) -> np.ndarray:
            finite = np.isfinite(c)
            return np.where(finite, np.abs(np.clip(c, low, high) - np.where(finite, c, 0.0)), 0.0)

        c, con = self.at(q, T_world_obj)
        miss = misses(c)
        for _ in range(config.iterations):
            if miss.max() <= config.tolerance:
                break
            # rows: every contact below its phalanx's lower bound (a phalanx in the crease of two convex parts
            # must leave both), and each phalanx's nearest contact above its upper bound
            nearest = np.zeros(len(con.dist), dtype=bool)
            first: dict[int, int] = {}
            for i in np.argsort(con.dist):
                first.setdefault(int(con.row[i]), int(i))
            nearest[list(first.values())] = True
            lo_c, hi_c = low[con.row], high[con.row]
            rows = np.flatnonzero((con.dist < lo_c - config.tolerance) | (nearest & (con.dist > hi_c + config.tolerance)))
            mujoco.mj_comPos(model, self.data)
            Jc = np.empty((rows.size, free.size))
            for r, i in enumerate(rows):
                body = int(model.geom_bodyid[self.geoms[con.row[i]]])
                mujoco.mj_jac(model, self.data, self.jacp, None, con.point[i], body)
                Jc[r] = con.outward[i] @ self.jacp @ lift  # d dist / d free joints
            err = np.clip(con.dist[rows], lo_c[rows], hi_c[rows]) - con.dist[rows]
            rhs = Jc.T @ err - config.posture_weight * (q[free] - q0[free])
            held = np.zeros(free.size, dtype=bool)
            for _ in range(free.size):
                use = ~held
                dq = np.zeros(free.size)
                H = Jc[:, use].T @ Jc[:, use] + np.diag(weight[use])
                dq[use] = np.linalg.solve(H, rhs[use])
                pushing = ((q[free] <= lo + 1e-9) & (dq < 0)) | ((q[free] >= hi - 1e-9) & (dq > 0))
                if not (pushing & use).any():
                    break
                held |= pushing
            dq *= min(1.0, 0.2 / max(np.abs(dq).max(), 1e-12))
            for alpha in (1.0, 0.5, 0.25):  # backtracking on the summed squared misses
                q_try = q.copy()
                q_try[free] += alpha * dq
                q_try = coupling.project(np.clip(q_try, ranges[:, 0], ranges[:, 1]), ranges)
                c_try, con_try = self.at(q_try, T_world_obj)
                miss_try = misses(c_try)
                if np.sum(miss_try ** 2) < np.sum(miss ** 2) - 1e-12:
                    break
            else:  # no descent: the bounds conflict here (or a joint limit stops the phalanx)
                break
            q, c, con, miss = q_try, c_try, con_try, miss_try
        return q, c


def preshape(cl: Clearances, q_grasp: np.ndarray, T_world_obj: np.ndarray,
             config: ClosureConfig = ClosureConfig()) -> tuple[np.ndarray, np.ndarray]:
    """The opened pre-shape of a grasp (module docstring, step 3): distal phalanges at `tip_clearance` (those
    already farther than it + 5 mm stay), the thumb's proximal and middle at least `thumb_clearance`, the
    fingers' proximal and middle at least `link_clearance`; a fingers-only solve.

    Args:
        cl: the hand's `Clearances` on the object; q_grasp: (J,) grasp-frame joints; T_world_obj: (4, 4) object
            pose there.
    Returns:
        q: (J,) the pre-shape (arm and wrist as q_grasp); clearance: (G,) [m] of `CLEARANCE_GEOMS` in it.
    """
    c = cl.at(q_grasp, T_world_obj)[0]
    nd = len(DISTAL_GEOMS)
    low = np.array([config.tip_clearance] * nd + [config.thumb_clearance] * len(THUMB_LINK_GEOMS)
                   + [config.link_clearance] * len(FINGER_LINK_GEOMS))
    high = np.full(len(low), np.inf)
    near = c[:nd] < config.tip_clearance + 0.005
    high[:nd][near] = config.tip_clearance + 0.005
    return cl.solve(q_grasp, T_world_obj, low, high, config)


def complete_grasp(cl: Clearances, q_grasp: np.ndarray, T_world_obj: np.ndarray,
                   config: ClosureConfig = ClosureConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contact targets at the grasp frame: every distal phalanx within `contact_reach` of the surface is moved
    to `contact_depth` +- `contact_band` (slightly inside), and the thumb's whenever at least two fingers
    are (the synthetic human thumb floats 13-21 mm off); the other distal phalanges stay, and every other
    phalanx is kept out of the object to within `contact_depth` (lying on a flat object's face, the middle
    phalanges of a pinch touch it too; a bound of 0 there conflicts with the fingertip targets). The fingers and the wrist move (the wrist only where
    a finger at its joint limit cannot reach its target: the opposed thumb on the box grasps).

    Returns:
        q: (J,) the completed grasp; clearance: (G,) [m] there; targeted: (5,) bool, the distal phalanges
        (T, I, M, R, L) that were given a contact target.
    """
    c = cl.at(q_grasp, T_world_obj)[0]
    nd = len(DISTAL_GEOMS)
    targeted = c[:nd] < config.contact_reach
    targeted[0] = targeted[0] or targeted[1:].sum() >= 2
    low = np.full(len(CLEARANCE_GEOMS), config.contact_depth)  # no phalanx deeper than the targets ...
    low[:nd][~targeted] = -np.inf  # ... but an untargeted distal one stays as retargeted
    high = np.full(len(CLEARANCE_GEOMS), np.inf)
    low[:nd][targeted] = config.contact_depth - config.contact_band
    high[:nd][targeted] = config.contact_depth + config.contact_band
    q, c = cl.solve(q_grasp, T_world_obj, low, high, config, wrist=True)
    return q, c, targeted


def staged_closure(
    qpos: np.ndarray, q_pre: np.ndarray, q_grasp: np.ndarray, grasp: int, closure_steps: int, ranges: np.ndarray,
) -> tuple[np.ndarray, int]:
    """(T, J) the reference with its fingers staged (module docstring, step 4), and the closure start g - K.

    Args:
        qpos: (T, J) retargeted joints; q_pre: (J,) the pre-shape; q_grasp: (J,) the hand at the grasp frame
            g (`complete_grasp`, or qpos[g]); after g the fingers keep the offset q_grasp - qpos[g] on the
            retargeted ones (the contact targets move with the object); `BASE_JOINTS` keep their offset
            q_grasp - qpos[g] in every frame (the completion's shift of the hand, a constant one); the arm's
            rotations are unchanged.
        grasp: g; closure_steps: K; ranges: (J, 2) joint ranges (the offset joints are clipped to them).
    """
    q = np.array(qpos, dtype=np.float64, copy=True)
    fingers = np.array([C.ADROIT_JOINTS.index(n) for n in C.FINGER_JOINTS])
    base = np.array([C.ADROIT_JOINTS.index(n) for n in BASE_JOINTS])
    q[:, base] = np.clip(qpos[:, base] + (q_grasp[base] - qpos[grasp, base]), ranges[base, 0], ranges[base, 1])
    start = max(grasp - closure_steps, 0)
    q[: start + 1, fingers] = q_pre[fingers]
    if grasp > start:
        s = (np.arange(start + 1, grasp + 1) - start) / (grasp - start)
        q[start + 1: grasp + 1][:, fingers] = (1 - s)[:, None] * q_pre[fingers] + s[:, None] * q_grasp[fingers]
    offset = q_grasp[fingers] - qpos[grasp, fingers]
    q[grasp:, fingers] = np.clip(qpos[grasp:, fingers] + offset, ranges[fingers, 0], ranges[fingers, 1])
    return q, start


def limit_penetration(cl: Clearances, qpos: np.ndarray, object_pose: np.ndarray, frames: Sequence[int], floor: float,
                      config: ClosureConfig = ClosureConfig(), base: bool = True) -> np.ndarray:
    """(T, J) `qpos` with every frame in `frames` where a phalanx is deeper than `floor` [m] (negative: inside)
    moved out to it (`Clearances.solve`, lower bound `floor` on every phalanx of `CLEARANCE_GEOMS`, no upper
    bound; fingers first, and `BASE_JOINTS` where they cannot unless `base` is False); other frames and the arm's
    rotations are unchanged.

    After the grasp frame the fingers are the retargeted human ones plus the completion's offset while the arm
    follows the human wrist, so the IK's frame-to-frame wobble of a few mm drives phalanges deeper than the
    grasp's contact targets (3-4 mm on the built-in box grasps without this step).
    """
    q = np.array(qpos, dtype=np.float64, copy=True)
    frames = np.asarray(frames, dtype=int)
    if frames.size == 0:
        return q
    low = np.full(len(CLEARANCE_GEOMS), floor)
    high = np.full(len(CLEARANCE_GEOMS), np.inf)
    c = np.array([cl.at(q[t], object_pose[t])[0].min() for t in frames])
    deep = frames[c < floor - config.tolerance]
    for t in deep:
        q[t], _ = cl.solve(q[t], object_pose[t], low, high, config, wrist=base)
    return q
