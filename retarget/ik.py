"""Per-frame differential IK with mink: palm pose, fingertip (and distal-joint) positions, posture.

Per frame t: the palm `FrameTask` (position and orientation) takes `IKTargets.palm_pose[t]`, one `SitePositions`
task (all correspondence sites stacked: error p_i(q) - t_i in the world frame) takes `positions[t]` (a mink
`FrameTask` with orientation cost 0 would measure each error through the SE(3) log of the site's whole pose,
which rotates and scales it with the site's orientation, and costs one task per site), a small `PostureTask` pulls
towards the middle of the joint ranges; `ConfigurationLimit` keeps the joints in range. From the second frame on,
the solve is warm-started from the previous frame's solution and runs a fixed number of iterations whose
steps are bounded by a `VelocityLimit`: each iteration integrates over dt_iter = 1 / (fps * iters_per_frame), so
the change between consecutive frames is at most v_max / fps per joint. The first frame starts at mid-range
(q = 0 sits on finger limits) and runs `first_frame_iters` unconstrained-in-velocity iterations.

The fingers' J0/J1 coupling tendons (`adroit.Coupling`: J0 = 1.142 J1) are a hard linear constraint of every
QP (`CouplingLimit`, a mink `Limit`: |J0 - ratio J1| <= `IKConfig.coupling_tolerance` after each step), so a
retargeted finger posture is one the simulated tendons and servos can hold; the start is coupled exactly.

Glossary: T frames, J = 30 joints, P position targets.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from dhoi_bench.core.errors import NotAvailableError, ShapeError, ValidationError
import dhoi_bench.retarget.constants as C
from dhoi_bench.retarget.adroit import Coupling, check_joint_order, mid_range_qpos
from dhoi_bench.retarget.mapping import IKTargets


@dataclass(frozen=True)
class IKConfig:
    """Settings of the per-frame mink IK.

    Attributes:
        solver: qpsolvers backend name ("daqp", "quadprog", "osqp", ...).
        iters_per_frame: IK iterations per frame after the first.
        first_frame_iters: iterations for the first frame (from mid-range).
        posture_cost: weight of the posture task towards mid-range [1/rad].
        damping: Levenberg-Marquardt damping of the QP.
        max_slide_velocity: arm slides [m/s]; max_arm_rot_velocity: arm hinges [rad/s];
        max_wrist_velocity, max_finger_velocity: [rad/s].
        use_velocity_limit: bound consecutive-frame changes (False = only joint limits).
        coupling_tolerance: [rad] the largest |J0 - 1.142 J1| an IK step may leave (`CouplingLimit`); None = the
            coupling tendons are ignored (the IK before issue 12).
    """

    solver: str = "daqp"
    iters_per_frame: int = 4
    first_frame_iters: int = 100
    posture_cost: float = 1e-3
    damping: float = 1e-6
    max_slide_velocity: float = 1.5
    max_arm_rot_velocity: float = 6.0
    max_wrist_velocity: float = 10.0
    max_finger_velocity: float = 15.0
    use_velocity_limit: bool = True
    coupling_tolerance: float | None = 0.01

    def __post_init__(self) -> None:
        if self.coupling_tolerance is not None and not (np.isfinite(self.coupling_tolerance) and self.coupling_tolerance >= 0):
            raise ValidationError(f"IKConfig.coupling_tolerance: got {self.coupling_tolerance}, expected None or >= 0")
        if self.iters_per_frame < 1 or self.first_frame_iters < 1:
            raise ValidationError(
                f"IKConfig: iters_per_frame={self.iters_per_frame}, first_frame_iters={self.first_frame_iters}; both must be >= 1"
            )
        for name in ("posture_cost", "damping", "max_slide_velocity", "max_arm_rot_velocity",
                     "max_wrist_velocity", "max_finger_velocity"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValidationError(f"IKConfig.{name}: got {v}, expected a finite value >= 0")

    def velocity_limits(self) -> dict[str, float]:
        """Max joint speed per joint name [m/s or rad/s]."""
        v = {n: self.max_slide_velocity for n in C.ARM_JOINTS[:3]}
        v.update({n: self.max_arm_rot_velocity for n in C.ARM_JOINTS[3:]})
        v.update({n: self.max_wrist_velocity for n in C.WRIST_JOINTS})
        v.update({n: self.max_finger_velocity for n in C.FINGER_JOINTS})
        return v

    def max_step(self, fps: float) -> np.ndarray:
        """(J,) the largest allowed change between consecutive frames [m or rad]."""
        lim = self.velocity_limits()
        return np.array([lim[n] for n in C.ADROIT_JOINTS]) / fps


class CouplingLimit(mink.Limit):
    """The J0/J1 coupling tendons as QP inequalities on the step dq: |c(q) + a . dq| <= tol per finger, with
    c(q) = J0 - ratio J1 (`adroit.Coupling.violation`) and a its (constant) gradient."""

    def __init__(self, model: mujoco.MjModel, tolerance: float) -> None:
        self.coupling = Coupling.from_model(model)
        self.tolerance = float(tolerance)
        a = np.zeros((len(self.coupling.j0), model.nv))
        for k, (j0, j1, r) in enumerate(zip(self.coupling.j0, self.coupling.j1, self.coupling.ratio)):
            a[k, model.jnt_dofadr[list(model.jnt_qposadr).index(j0)]] = 1.0
            a[k, model.jnt_dofadr[list(model.jnt_qposadr).index(j1)]] = -r
        self._G = np.vstack([a, -a])

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float) -> mink.Constraint:
        del dt  # a position constraint
        c = self.coupling.violation(configuration.q)
        return mink.Constraint(G=self._G, h=np.concatenate([self.tolerance - c, self.tolerance + c]))


class SitePositions(mink.Task):
    """Position targets of P sites as one stacked task: error e = (p_i(q) - t_i)_i (3P,) [m], world frame, and
    Jacobian de/dq (3P, nv) from `mj_jacSite`; cost (3P,) = each site's cost [1/m] on its 3 coordinates.

    Args:
        model: the model; sites: P site names; costs: (P,) [1/m].
    """

    def __init__(self, model: mujoco.MjModel, sites, costs) -> None:
        super().__init__(cost=np.repeat(np.asarray(costs, dtype=np.float64), 3), gain=1.0, lm_damping=0.0)
        self.site_ids = np.array([model.site(s).id for s in sites])
        self.targets: np.ndarray | None = None
        self._jac = np.zeros((len(self.site_ids), 3, model.nv))

    def set_targets(self, positions: np.ndarray) -> None:
        """positions: (P, 3) [m] world frame."""
        self.targets = np.asarray(positions, dtype=np.float64)

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        return (configuration.data.site_xpos[self.site_ids] - self.targets).ravel()

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        for k, sid in enumerate(self.site_ids):
            mujoco.mj_jacSite(configuration.model, configuration.data, self._jac[k], None, int(sid))
        return self._jac.reshape(-1, configuration.model.nv).copy()


def _check_targets(targets: IKTargets) -> int:
    T = targets.palm_pose.shape[0]
    if targets.palm_pose.shape != (T, 4, 4):
        raise ShapeError(f"palm_pose: got shape {targets.palm_pose.shape}, expected (T, 4, 4)")
    if targets.positions.shape != (T, len(targets.sites), 3):
        raise ShapeError(f"positions: got shape {targets.positions.shape}, expected ({T}, {len(targets.sites)}, 3)")
    if T == 0:
        raise ShapeError("IK targets: zero frames")
    if not (np.isfinite(targets.palm_pose).all() and np.isfinite(targets.positions).all()):
        raise ValidationError("IK targets contain NaN or inf")
    return T


def solve_ik(
    model: mujoco.MjModel,
    targets: IKTargets,
    fps: float,
    config: IKConfig,
    palm_position_cost: float = 1.0,
    palm_orientation_cost: float = 0.2,
    q_init: np.ndarray | None = None,
) -> np.ndarray:
    """Retarget a sequence of targets to joint positions.

    Args:
        model: the hand-only Adroit model (`adroit.hand_model()`).
        targets: palm_pose (T,4,4), positions (T,P,3) [m] in the model's world (table) frame.
        fps: frames per second of the clip (sets the per-frame velocity bound).
        q_init: (J,) start of the first frame; None = mid-range.
    Returns:
        (T, J) qpos in `constants.ADROIT_JOINTS` order.
    """
    check_joint_order(model)
    if model.nq != C.N_JOINTS:
        raise ShapeError(f"IK model: nq = {model.nq}, expected the hand-only model with {C.N_JOINTS}")
    if not (np.isfinite(fps) and fps > 0):
        raise ValidationError(f"fps: got {fps}, expected > 0")
    import qpsolvers

    if config.solver not in qpsolvers.available_solvers:
        raise NotAvailableError(
            f"QP solver {config.solver!r} is not installed (available: {qpsolvers.available_solvers}); "
            "`pip install daqp` or set IKConfig.solver"
        )
    T = _check_targets(targets)

    q0 = mid_range_qpos(model) if q_init is None else np.asarray(q_init, dtype=np.float64)
    configuration = mink.Configuration(model, q0.copy())
    palm_task = mink.FrameTask(C.PALM_BODY, "body", position_cost=palm_position_cost, orientation_cost=palm_orientation_cost)
    pos_task = SitePositions(model, targets.sites, targets.costs)
    posture = mink.PostureTask(model, cost=config.posture_cost)
    posture.set_target(mid_range_qpos(model))
    tasks: list[mink.Task] = [palm_task, pos_task]
    if config.posture_cost > 0:
        tasks.append(posture)
    joint_limit = mink.ConfigurationLimit(model)
    limits_first: list[mink.Limit] = [joint_limit]
    limits: list[mink.Limit] = [joint_limit]
    if config.coupling_tolerance is not None:
        coupling = CouplingLimit(model, config.coupling_tolerance)
        limits_first.append(coupling)
        limits.append(coupling)
    if config.use_velocity_limit:
        limits.append(mink.VelocityLimit(model, config.velocity_limits()))
    dt_iter = 1.0 / (fps * config.iters_per_frame)

    # mink warns (logging) whenever q touches a limit within its tolerance; that is expected here.
    mink_logger = logging.getLogger("mink")
    level = mink_logger.level
    mink_logger.setLevel(logging.ERROR)
    out = np.empty((T, C.N_JOINTS))
    try:
        for t in range(T):
            palm_task.set_target(mink.SE3.from_matrix(targets.palm_pose[t]))
            pos_task.set_targets(targets.positions[t])
            n_iter, lim, dt = (config.first_frame_iters, limits_first, dt_iter) if t == 0 else (config.iters_per_frame, limits, dt_iter)
            for _ in range(n_iter):
                v = mink.solve_ik(configuration, tasks, dt, config.solver, damping=config.damping, limits=lim)
                configuration.integrate_inplace(v, dt)
            out[t] = configuration.q[: C.N_JOINTS]
    finally:
        mink_logger.setLevel(level)
    return out
