"""`RelocateEnv`: follow a retargeted human reference with the Adroit hand, then bring the object to a goal.

Glossary: J = 30 hand joints, L planned reference frames, H episode length [control steps].
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import mujoco
import numpy as np

from dhoi_bench.core.errors import NotAvailableError, ValidationError
from dhoi_bench.envs.reference_plan import ForearmRest, Plan, closing_direction, make_plan, rest_on_table, stable_faces
from dhoi_bench.envs.scene import N_SUBSTEPS, Scene, SceneConfig, build_scene, settle_on_table
import dhoi_bench.retarget.constants as C
from dhoi_bench.retarget.adroit import Coupling
from dhoi_bench.retarget.reference import RobotReference

TRAINING_ENV_VERSION = 2  # part of `dhoi_bench.rl.config_hash`: runs of training envs that differ never mix
REWARD_TERMS: tuple[str, ...] = ("reward_approach", "reward_contact", "reward_object", "reward_lift", "reward_tips")
FUTURE_STEPS: tuple[int, ...] = (1, 5, 10)
OBS_DIM = 146


@dataclass(frozen=True)
class RelocateConfig:
    """Episode, action and reward settings (defaults = the reference design).

    Attributes:
        action_mode: "residual" (reference targets + bounded offsets) or "absolute" ([-1, 1] -> ctrl range).
        training: early termination on (see `RelocateEnv`); False = evaluation, always the full episode.
        hold_steps: control steps at the goal after the planned reference ends.
        episode_steps: fixed episode length H (e.g. 60 as ViViDex evaluates); None = L + hold_steps.
        object_start_x: x [m] the object's start is shifted to; yaw_range [rad]; y_range [m]: uniform +-.
        goal_low, goal_high: goal box of the object's centre of mass [m].
        lift_cut: cut the human reference once the object has risen this much [m]; goal_step [m per step].
        residual_arm_slide [m], residual_arm_rotation, residual_wrist, residual_finger [rad]: residual bounds.
        grip_closure: [rad] extra flexion of the finger servo targets along the direction that closes the
            fingertips on the object (distal joints by the coupling ratio), ramped over the reference's staged
            closure (`RobotReference.closure_start` to `grasp_step`), or, for a reference without one, over
            `grip_ramp` steps after the pre-grasp frame: a kinematic reference sits at the geometric contact,
            where position servos press with zero force.
        palm_press: [m] arm targets moved along the palm normal after the pre-grasp frame.
        arm_feedforward, finger_feedforward: velocity feed-forward of the reference servo targets, as a fraction
            of the servo's steady-state lag: target = q_ref + f (kv + damping) / kp dq_ref/dt (central
            difference of the plan); without it the simulated hand trails the plan by 2-5 cm whenever it moves.
    """

    action_mode: Literal["residual", "absolute"] = "residual"
    training: bool = False
    hold_steps: int = 10
    episode_steps: int | None = None
    object_start_x: float = -0.06
    yaw_range: float = np.radians(15.0)
    y_range: float = 0.0375
    goal_low: tuple[float, float, float] = (-0.3, -0.15, 0.15)
    goal_high: tuple[float, float, float] = (0.1, 0.15, 0.25)
    lift_cut: float = 0.10
    goal_step: float = 0.02
    residual_arm_slide: float = 0.02
    residual_arm_rotation: float = 0.1
    residual_wrist: float = 0.1
    residual_finger: float = 0.15
    grip_closure: float = 0.5
    grip_ramp: int = 6
    palm_press: float = 0.0
    arm_feedforward: float = 1.0
    finger_feedforward: float = 0.0

    def __post_init__(self) -> None:
        if self.action_mode not in ("residual", "absolute"):
            raise ValidationError(f"RelocateConfig.action_mode: got {self.action_mode!r}, expected 'residual' or 'absolute'")
        if self.hold_steps < 0 or (self.episode_steps is not None and self.episode_steps < 1):
            raise ValidationError(f"RelocateConfig: hold_steps {self.hold_steps} / episode_steps {self.episode_steps} invalid")
        if not (np.all(np.asarray(self.goal_low) <= np.asarray(self.goal_high)) and len(self.goal_low) == 3):
            raise ValidationError(f"RelocateConfig.goal_low {self.goal_low} must be <= goal_high {self.goal_high}")
        if self.goal_step <= 0 or self.lift_cut <= 0:
            raise ValidationError(f"RelocateConfig: goal_step {self.goal_step} and lift_cut {self.lift_cut} must be > 0")

    def residual_bounds(self) -> np.ndarray:
        """(J,) the residual offset at action +-1, per joint."""
        b = np.empty(C.N_JOINTS)
        for i, n in enumerate(C.ADROIT_JOINTS):
            b[i] = (self.residual_arm_slide if n in C.ARM_JOINTS[:3] else self.residual_arm_rotation if n in C.ARM_JOINTS
                    else self.residual_wrist if n in C.WRIST_JOINTS else self.residual_finger)
        return b


@functools.lru_cache(maxsize=32)
def _cached_scene(object_name: str, mirrored: bool, config: SceneConfig, cache_dir: str | None) -> Scene:
    return build_scene(object_name, mirrored, config, cache_dir)


def _rot6d(R: np.ndarray) -> np.ndarray:
    return np.concatenate([R[:, 0], R[:, 1]])


def _rot_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


class RelocateEnv(gym.Env):
    """Adroit relocate task bound to one `RobotReference` (ViViDex-style; `shared/reference/relocate_tasks.md`).

    Timing: 40 Hz control (10 physics steps of 0.0025 s), one reference frame per control step.

    **Reset.** The reference (hand and object together) is rotated by a yaw ~ U(-15, 15) deg about the vertical
    through the object's start and translated so the object starts at x = `object_start_x` (-0.06 m),
    y ~ U(-3.75, 3.75) cm. A goal g ~ U((-0.3, -0.15, 0.15), (0.1, 0.15, 0.25)) m is drawn for the object's
    centre of mass. The human reference is cut at the first frame where the object has risen 10 cm and
    completed by a straight line of hand and object to the goal in 2 cm steps (L frames). The hand starts at
    the reference's frame 0 at rest. The object starts at rest, settled upright on the table: the reference's
    frame-0 object (tilted, floating or sunken when it comes from an estimate) is put on the stable face of its
    convex hull nearest that pose and settled by physics once per env, and the reference's object poses all
    get the same object-frame correction (`object_pose`), so reference and object agree at step 0; the
    randomisation then moves that reference, hand and object together.

    **Episode.** H = L + hold_steps control steps (`episode_steps` fixes H, e.g. 60). Step t (1..H) compares
    the state to reference frame j = min(t, L - 1). `truncated` at t = H. In training mode `terminated` when
    (a) the object is more than 0.25 m from its reference, (b) the hand touches the object before the
    reference's closure starts (`RobotReference.closure_start`, else the pre-grasp frame p), or (c) at t = p the
    keypoint error e >= 5 cm (failed pre-grasp). Evaluation mode never terminates. (b) was "before p" until
    TRAINING_ENV_VERSION 2: the staged closure touches 5-7 frames before p, so every training episode of every
    ground-truth reference ended in the approach phase and PPO never trained on the grasp, lift or hold.

    **Action** (30,) in [-1, 1], `ADROIT_JOINTS` order. `absolute`: ctrl = lo + (a + 1)(hi - lo)/2 (joint
    ranges). `residual`: ctrl = clip(q_ref[t+1] + f[t+1] + c[t+1] + a * b) with b = 2 cm (arm slides), 0.1 rad
    (arm rotations), 0.1 rad (wrist), 0.15 rad (fingers), f the velocity feed-forward of the arm and wrist
    ((kv + damping) / kp times the plan's joint velocity, `arm_feedforward`), and c the grip closure
    (`RelocateConfig.grip_closure` along the fingertip-closing direction, ramped over the reference's staged
    closure). `info["action_mode"]` and `spec.kwargs` record the mode.

    **Reward** (per step; every term is in `info`, reward == their sum). e = mean distance of palm (S_grasp)
    and the 5 fingertips to the reference keypoints; d = ||com - com_ref||, theta = rotation error.
    | phase | term | value |
    |---|---|---|
    | approach (t <= p) | reward_approach | 10 exp(-10 e) |
    | imitation (p < t < L), only while the hand touches the object | reward_contact | 0.5 per fingertip (distal phalanx) in contact |
    | | reward_object | 10 exp(-50 (d + 0.1 theta / pi)) |
    | | reward_lift | 2.5 if object and reference risen > 2 cm and the object is off the table |
    | | reward_tips | 4 exp(-10 mean fingertip error) if d < 1 cm |
    | hold (t >= L) | same four terms, reference = the final (goal) frame | |

    **Observation** (146,) float32:
    | slice | content |
    |---|---|
    | 0:30 | hand qpos (`ADROIT_JOINTS`) [m, rad] |
    | 30:60 | hand qvel |
    | 60:63 | object centre of mass [m] |
    | 63:69 | object rotation, 6D (first two columns) |
    | 69:72 | object linear velocity (free joint) [m/s] |
    | 72:75 | object angular velocity (free joint, local) [rad/s] |
    | 75:93 | palm + 5 fingertip positions [m] |
    | 93:120 | reference object 1, 5, 10 steps ahead: (com_ref - com) (3) and rotation 6D (6) each |
    | 120:138 | palm + fingertips relative to the object com |
    | 138:141 | palm - goal |
    | 141:144 | object com - goal |
    | 144:146 | sin, cos of pi t / H |

    **Info** at every step: the reward terms, `phase`, `touching`, `object_to_goal` [m], `success@10`,
    `success@5`, `success@3` (object com within 10/5/3 cm of the goal; the episode's final step is the one
    to score), `is_success` (= success@10), `action_mode`, `goal`. At reset: `action_mode`, `goal`,
    `reference_length` (L), `episode_steps` (H), `plan_clipped` (how many (frame, joint) entries of the placed
    reference lay outside the joint ranges and were clipped; 0 for every built-in reference).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 40}

    def __init__(
        self, reference: RobotReference, object_name: str, config: RelocateConfig = RelocateConfig(),
        scene_config: SceneConfig = SceneConfig(), render_mode: str | None = None, cache_dir: str | Path | None = None,
        width: int = 256, height: int = 256,
    ) -> None:
        if not isinstance(reference, RobotReference):
            raise ValidationError(f"reference: got {type(reference).__name__}, expected a RobotReference")
        if reference.num_frames < 2:
            raise ValidationError(f"reference {reference.clip_id!r}: {reference.num_frames} frames, expected >= 2")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValidationError(f"render_mode: got {render_mode!r}, expected None or 'rgb_array'")
        self.reference, self.config, self.render_mode = reference, config, render_mode
        self.scene = _cached_scene(object_name, bool(reference.object_mirrored), scene_config,
                                   None if cache_dir is None else str(cache_dir))
        self.model = self.scene.model
        self.data = mujoco.MjData(self.model)
        self._width, self._height, self._renderer = width, height, None
        m = self.model
        ranges = np.stack([m.actuator_ctrlrange[m.actuator(f"A_{n}").id] for n in C.ADROIT_JOINTS])
        self._act_ids = np.array([m.actuator(f"A_{n}").id for n in C.ADROIT_JOINTS])
        self._lo, self._hi = ranges[:, 0], ranges[:, 1]
        self._bounds = config.residual_bounds()
        self._dt = float(m.opt.timestep * N_SUBSTEPS)
        dofs = np.array([m.jnt_dofadr[m.joint(n).id] for n in C.ADROIT_JOINTS])
        lag = (-m.actuator_biasprm[self._act_ids, 2] + m.dof_damping[dofs]) / m.actuator_gainprm[self._act_ids, 0]  # [s]
        scale = np.array([config.arm_feedforward if n in C.ARM_JOINTS + C.WRIST_JOINTS else config.finger_feedforward
                          for n in C.ADROIT_JOINTS])
        self._lead = scale * lag
        self._is_obj, self._is_hand, self._is_tip = (np.zeros(m.ngeom, dtype=bool) for _ in range(3))
        self._is_obj[self.scene.object_geom_ids] = True
        self._is_hand[self.scene.hand_geom_ids] = True
        self._is_tip[self.scene.tip_geom_ids] = True
        fid = m.body("forearm").id
        d0 = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d0)
        self._rest = ForearmRest(p0=d0.xpos[fid].copy(), R0=d0.xmat[fid].reshape(3, 3).copy())
        self.object_pose = self._settled_object_reference()
        self._closing, self._press_dir = self._grip_directions()
        self.action_space = gym.spaces.Box(-1.0, 1.0, (C.N_JOINTS,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.plan: Plan | None = None
        self._t, self._H = 0, 1

    # --------------------------------------------------------------------------------------------- helpers
    def _settled_object_reference(self) -> np.ndarray:
        """(T, 4, 4) the reference's object poses moved so that frame 0 is the object settled upright on the table.

        Frame 0 goes to rest on the stable face nearest its pose (`reference_plan.rest_on_table`) and is settled
        by physics (`scene.settle_on_table`); every frame gets the same object-frame correction
        T'[t] = T[t] T[0]^-1 T'[0], so the object's motion relative to its start (and hence to the hand) is kept.
        A ground-truth reference, already resting, moves by under a millimetre.
        """
        sc, pose = self.scene, self.reference.object_pose
        verts = sc.object_collision_vertices
        start = rest_on_table(pose[0], stable_faces(verts, sc.object_com), verts, sc.object_com)
        start = settle_on_table(sc, start)
        return pose @ (np.linalg.inv(pose[0]) @ start)

    def _grip_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """Closing signs (J,) at the grasp frame (the first contact frame without a staged closure), and the palm
        normal (world) there."""
        ref, m = self.reference, self.model
        g = ref.grasp_step if ref.grasp_step is not None else min(ref.pregrasp_step + 1, ref.num_frames - 1)
        d = mujoco.MjData(m)
        d.qpos[: C.N_JOINTS] = ref.robot_qpos[g]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        tips = self.scene.keypoint_site_ids[1:]
        jac = np.zeros((len(tips), 3, m.nv))
        for k, sid in enumerate(tips):
            mujoco.mj_jacSite(m, d, jac[k], None, int(sid))
        centre = self.object_pose[g, :3, 3] + self.object_pose[g, :3, :3] @ self.scene.object_com
        closing = closing_direction(jac[:, :, : C.N_JOINTS], d.site_xpos[tips], centre)
        cp = Coupling.from_model(m)
        closing[cp.j0] = cp.ratio * closing[cp.j1]  # closed servo targets stay on the coupling tendons
        palm = d.xpos[m.body(C.PALM_BODY).id]
        grasp = d.site_xpos[m.site(C.PALM_SITE).id]
        n = grasp - palm
        return closing, n / max(np.linalg.norm(n), 1e-9)

    def _servo_targets(self, j: int) -> np.ndarray:
        """(J,) reference servo targets at plan frame j (with grip closure and palm press)."""
        plan, cfg = self.plan, self.config
        q = plan.qpos[min(j, plan.length - 1)].copy()
        if self._lead.any():  # velocity feed-forward: a servo at steady velocity v trails by (kv + damping) v / kp
            L = plan.length
            v = (plan.qpos[min(j + 1, L - 1)] - plan.qpos[min(max(j - 1, 0), L - 1)]) / (2.0 * self._dt)
            q += self._lead * v
        w = float(np.clip((j - self._ramp[0]) / max(self._ramp[1] - self._ramp[0], 1), 0.0, 1.0))
        if w > 0:
            q += w * cfg.grip_closure * self._closing
            if cfg.palm_press:
                q[:3] += w * cfg.palm_press * (self._R_yaw @ self._press_dir) @ self._rest.R0
        return np.clip(q, self._lo, self._hi)

    def _contacts(self) -> tuple[bool, int, bool]:
        """(hand touches object, number of fingertips touching it, object touches the table)."""
        n = self.data.ncon
        if n == 0:
            return False, 0, False
        g = self.data.contact.geom[:n]  # (n, 2) geom ids of each contact
        o = self._is_obj[g]
        pair = o[:, 0] != o[:, 1]  # exactly one side is the object
        other = np.where(o[:, 0], g[:, 1], g[:, 0])[pair]
        hand = other[self._is_hand[other]]
        tips = np.unique(hand[self._is_tip[hand]])
        return bool(hand.size), int(tips.size), bool(np.any(other == self.scene.table_geom_id))

    def _object_state(self) -> tuple[np.ndarray, np.ndarray]:
        bid = self.scene.object_body_id
        return self.data.xipos[bid].copy(), self.data.xmat[bid].reshape(3, 3).copy()

    def _keypoints(self) -> np.ndarray:
        return self.data.site_xpos[self.scene.keypoint_site_ids].copy()

    def _obs(self) -> np.ndarray:
        d, plan = self.data, self.plan
        com, R = self._object_state()
        kp = self._keypoints()
        v = self.scene.object_qvel_adr
        fut = []
        for k in FUTURE_STEPS:
            j = min(self._t + k, plan.length - 1)
            fut += [plan.obj_com[j] - com, _rot6d(plan.obj_R[j])]
        phase = np.pi * self._t / self._H
        obs = np.concatenate([
            d.qpos[: C.N_JOINTS], d.qvel[: C.N_JOINTS], com, _rot6d(R), d.qvel[v: v + 3], d.qvel[v + 3: v + 6],
            kp.ravel(), *fut, (kp - com).ravel(), kp[0] - plan.goal, com - plan.goal, [np.sin(phase), np.cos(phase)],
        ])
        return obs.astype(np.float32)

    # ------------------------------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        cfg, ref, rng = self.config, self.reference, self.np_random
        yaw = float(rng.uniform(-cfg.yaw_range, cfg.yaw_range))
        start = self.object_pose[0, :3, 3]
        shift = np.array([cfg.object_start_x - start[0], rng.uniform(-cfg.y_range, cfg.y_range) - start[1], 0.0])
        goal = rng.uniform(cfg.goal_low, cfg.goal_high)
        self._R_yaw = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        self.plan = make_plan(ref.robot_qpos, ref.robot_keypoints, self.object_pose, ref.pregrasp_step,
                              self.scene.object_com, self._rest, yaw, shift, goal, cfg.lift_cut, cfg.goal_step,
                              np.stack([self._lo[3:6], self._hi[3:6]], axis=1))
        clipped = np.clip(self.plan.qpos, self._lo, self._hi)
        n_clipped = int(np.count_nonzero(np.abs(clipped - self.plan.qpos) > 1e-9))
        self.plan = Plan(**{**self.plan.__dict__, "qpos": clipped})
        if ref.closure_start is not None:  # the grip closes with the staged closure of the fingers
            self._ramp = (min(ref.closure_start, self.plan.cut), min(ref.grasp_step, self.plan.cut))
        else:
            self._ramp = (self.plan.pregrasp, self.plan.pregrasp + cfg.grip_ramp)
        self._H = cfg.episode_steps if cfg.episode_steps is not None else self.plan.length + cfg.hold_steps
        self._t = 0
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[: C.N_JOINTS] = self.plan.qpos[0]
        a = self.scene.object_qpos_adr
        d.qpos[a: a + 3] = self.plan.obj_origin0
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, self.plan.obj_R[0].ravel())
        d.qpos[a + 3: a + 7] = quat
        d.ctrl[self._act_ids] = self.plan.qpos[0]
        d.mocap_pos[self.scene.goal_mocap_id] = goal
        mujoco.mj_forward(m, d)
        self._z0 = self._object_state()[0][2]
        return self._obs(), {"action_mode": cfg.action_mode, "goal": goal.copy(), "reference_length": self.plan.length,
                             "episode_steps": self._H, "plan_clipped": n_clipped}

    def step(self, action: np.ndarray):
        if self.plan is None:
            raise ValidationError("RelocateEnv.step called before reset")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(C.N_JOINTS), -1.0, 1.0)
        cfg, plan = self.config, self.plan
        if cfg.action_mode == "absolute":
            ctrl = self._lo + (a + 1.0) * 0.5 * (self._hi - self._lo)
        else:
            ctrl = np.clip(self._servo_targets(self._t + 1) + a * self._bounds, self._lo, self._hi)
        self.data.ctrl[self._act_ids] = ctrl
        mujoco.mj_step(self.model, self.data, nstep=N_SUBSTEPS)
        self._t += 1
        t = self._t
        j = min(t, plan.length - 1)
        com, R = self._object_state()
        kp = self._keypoints()
        touching, n_tips, on_table = self._contacts()
        terms = dict.fromkeys(REWARD_TERMS, 0.0)
        e = float(np.linalg.norm(kp - plan.keypoints[j], axis=1).mean())
        dist = float(np.linalg.norm(com - plan.obj_com[j]))
        if t <= plan.pregrasp:
            phase = "approach"
            terms["reward_approach"] = 10.0 * np.exp(-10.0 * e)
        else:
            phase = "imitation" if t < plan.length else "hold"
            if touching:
                theta = _rot_angle(R, plan.obj_R[j])
                terms["reward_contact"] = 0.5 * n_tips
                terms["reward_object"] = 10.0 * np.exp(-50.0 * (dist + 0.1 * theta / np.pi))
                lifted = com[2] - self._z0 > 0.02 and plan.obj_com[j, 2] - plan.obj_com[0, 2] > 0.02 and not on_table
                terms["reward_lift"] = 2.5 if lifted else 0.0
                if dist < 0.01:
                    tip_err = float(np.linalg.norm(kp[1:] - plan.keypoints[j, 1:], axis=1).mean())
                    terms["reward_tips"] = 4.0 * np.exp(-10.0 * tip_err)
        terms = {k: float(v) for k, v in terms.items()}
        reward = float(sum(terms.values()))
        terminated = False
        if cfg.training:
            terminated = dist > 0.25 or (touching and t < self._ramp[0]) or (t == plan.pregrasp and e >= 0.05)
        truncated = (t >= self._H) and not terminated
        to_goal = float(np.linalg.norm(com - plan.goal))
        info = {**terms, "phase": phase, "touching": touching, "keypoint_error": e, "object_error": dist,
                "object_to_goal": to_goal, "success@10": to_goal < 0.10, "success@5": to_goal < 0.05,
                "success@3": to_goal < 0.03, "is_success": to_goal < 0.10, "action_mode": cfg.action_mode,
                "goal": plan.goal.copy(), "object_rise": float(com[2] - self._z0)}
        return self._obs(), reward, bool(terminated), bool(truncated), info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, self._height, self._width)
            except Exception as exc:  # noqa: BLE001 - GL context failures come in many types
                raise NotAvailableError(
                    f"offscreen rendering failed ({exc!r}); on a headless CPU machine set MUJOCO_GL=egl (Mesa) or "
                    "MUJOCO_GL=osmesa (libosmesa6) before importing mujoco") from exc
        self._renderer.update_scene(self.data, camera="view")
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
