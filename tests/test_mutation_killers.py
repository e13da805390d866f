"""Tests written for mutants that survived `benchmarks/bench_mutation.py` (issue 20, item 5).

Each checks documented behaviour (the `RelocateEnv` docstring, `evaluate_policy`'s, the leaderboard module's) against
an independent hand computation from MuJoCo arrays looked up by name; `leaderboards/mutation_score.md` lists the
mutants each one kills. The scripted stand-in env for `evaluate_policy` never touches MuJoCo.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

import dhoi_bench.envs as E  # noqa: E402
from dhoi_bench import rl  # noqa: E402
from dhoi_bench.core.errors import ValidationError  # noqa: E402
from dhoi_bench.envs.relocate import RelocateConfig  # noqa: E402
from dhoi_bench.retarget import constants as C  # noqa: E402  (joint names and their documented order only)


# ------------------------------------------------------------------------- dhoi_bench.rl.evaluate_policy
class _ScriptedEnv:
    """Stands in for an evaluation-mode RelocateEnv: episode i lasts `steps` steps and ends (truncated) at distance
    `finals[i]` from the goal; the earlier steps sit at 0 m and 1 m, which would score otherwise."""

    def __init__(self, finals: list[float], steps: int = 3, render_ok: bool = True) -> None:
        self.finals, self.steps, self.render_ok = finals, steps, render_ok
        self.seeds: list[int | None] = []
        self.i, self.k, self.renders, self.closed = -1, 0, 0, False

    def reset(self, seed=None):
        self.seeds.append(seed)
        self.i, self.k = self.i + 1, 0
        return np.zeros(146, np.float32), {}

    def step(self, action):
        self.k += 1
        final = self.k == self.steps
        dist = self.finals[self.i] if final else float(self.k % 2)
        return np.zeros(146, np.float32), 0.0, False, final, {"object_to_goal": dist}

    def render(self) -> np.ndarray:
        from dhoi_bench.core.errors import NotAvailableError

        if not self.render_ok:
            raise NotAvailableError("no GL context (scripted)")
        self.renders += 1
        return np.full((4, 4, 3), 16 * self.i + self.k, np.uint8)  # the frame names its episode and step

    def close(self) -> None:
        self.closed = True


def _patch_env(monkeypatch, env: _ScriptedEnv) -> list[dict]:
    calls: list[dict] = []

    def make_env(task, source, action_mode, training, render=False):
        calls.append({"training": training, "render": render})
        return env

    monkeypatch.setattr(rl, "make_env", make_env)
    return calls


def test_evaluate_policy_success_is_strictly_inside_each_radius_at_the_final_step(monkeypatch):
    """SR@r = share of episodes whose final object-goal distance is < r (the env's `success@r`); distances exactly
    at 10, 5 and 3 cm do not count, and the counts below/above each radius differ so no flipped comparison ties."""
    finals = [0.0, 0.02, 0.03, 0.04, 0.05, 0.10, 0.2]
    env = _ScriptedEnv(finals)
    calls = _patch_env(monkeypatch, env)
    res = rl.evaluate_policy(lambda o: np.zeros(30), "relocate_mug", None, "residual", episodes=len(finals), seed0=7)
    # by hand: < 0.10: 0, 0.02, 0.03, 0.04, 0.05;  < 0.05: 0, 0.02, 0.03, 0.04;  < 0.03: 0, 0.02
    assert (res["sr10"], res["sr5"], res["sr3"]) == pytest.approx((5 / 7, 4 / 7, 2 / 7))
    np.testing.assert_array_equal(res["object_to_goal"], finals)
    assert env.seeds == list(range(7, 7 + len(finals))) and env.closed
    assert calls == [{"training": False, "render": False}]  # no video: no renderer asked for, no frame grabbed
    assert env.renders == 0 and res["video"] is None


def test_evaluate_policy_video_holds_the_first_video_episodes(monkeypatch, tmp_path):
    """With `video`, the env is made with a renderer and the frames written are one per step of episodes
    0 .. VIDEO_EPISODES - 1, in order (documented: "the first `VIDEO_EPISODES` episodes")."""
    env = _ScriptedEnv([0.5] * (rl.VIDEO_EPISODES + 2))
    calls = _patch_env(monkeypatch, env)
    written: list[tuple] = []
    monkeypatch.setattr(rl, "_write_video", lambda path, frames: written.append((path, frames)) or path)
    res = rl.evaluate_policy(lambda o: np.zeros(30), "relocate_mug", None, "residual", episodes=len(env.finals),
                             video=tmp_path / "eval.mp4")
    assert calls == [{"training": False, "render": True}]
    assert res["video"] == tmp_path / "eval.mp4" and len(written) == 1 and written[0][0] == tmp_path / "eval.mp4"
    labels = [int(f[0, 0, 0]) for f in written[0][1]]
    assert labels == [16 * i + k for i in range(rl.VIDEO_EPISODES) for k in range(1, env.steps + 1)]


def test_evaluate_policy_without_a_renderer_writes_no_video(monkeypatch, tmp_path, capsys):
    env = _ScriptedEnv([0.01, 0.2], render_ok=False)
    _patch_env(monkeypatch, env)

    def no_write(path, frames):
        raise AssertionError(f"_write_video called with {frames!r}")

    monkeypatch.setattr(rl, "_write_video", no_write)
    res = rl.evaluate_policy(lambda o: np.zeros(30), "relocate_mug", None, "residual", episodes=2,
                             video=tmp_path / "eval.mp4")
    assert res["video"] is None and (res["sr10"], res["sr3"]) == (0.5, 0.5)
    assert "--video: skipped" in capsys.readouterr().out


# ------------------------------------------------------------------------------------ envs/relocate.py

TASK = "relocate_mug"
DT = 0.025  # [s] documented control period: 10 physics steps of 0.0025 s
KEYPOINT_SITES = ("S_grasp", "S_thtip", "S_fftip", "S_mftip", "S_rftip", "S_lftip")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """A fresh cache, or `$DHOI_BENCH_TEST_CACHE` (benchmarks/bench_mutation.py)."""
    shared = os.environ.get("DHOI_BENCH_TEST_CACHE")
    return Path(shared) if shared else tmp_path_factory.mktemp("dhoi-cache-killers")


@pytest.fixture(scope="module")
def reference(cache_dir):
    return E.load_reference(TASK, cache_dir=cache_dir)


def _env(reference, cache_dir, **cfg) -> E.RelocateEnv:
    return E.RelocateEnv(reference, E.TASKS[TASK], RelocateConfig(**cfg), cache_dir=cache_dir)


def _ctrl_range(m) -> tuple[np.ndarray, np.ndarray]:
    r = np.stack([m.actuator(f"A_{n}").ctrlrange for n in C.ADROIT_JOINTS])
    return r[:, 0], r[:, 1]


def _ctrl(env) -> np.ndarray:
    return np.array([env.data.ctrl[env.model.actuator(f"A_{n}").id] for n in C.ADROIT_JOINTS])


def _targets(env, steps: int, seed: int = 0) -> np.ndarray:
    """(steps, J) the ctrl written by each of `steps` zero-action steps (residual: the reference servo targets)."""
    env.reset(seed=seed)
    out = []
    for _ in range(steps):
        env.step(np.zeros(C.N_JOINTS))
        out.append(_ctrl(env))
    return np.array(out)


def test_default_config_is_the_documented_design():
    """The numbers the `RelocateEnv` docstring states (yaw +-15 deg, y +-3.75 cm, x = -0.06 m, the goal box, the
    10 cm cut, 2 cm goal steps, feed-forward on the arm and wrist only)."""
    cfg = RelocateConfig()
    assert cfg.action_mode == "residual" and cfg.training is False and cfg.episode_steps is None
    assert cfg.yaw_range == pytest.approx(np.radians(15.0)) and cfg.y_range == 0.0375 and cfg.object_start_x == -0.06
    assert cfg.goal_low == (-0.3, -0.15, 0.15) and cfg.goal_high == (0.1, 0.15, 0.25)
    assert (cfg.lift_cut, cfg.goal_step, cfg.hold_steps) == (0.10, 0.02, 10)
    assert (cfg.arm_feedforward, cfg.finger_feedforward) == (1.0, 0.0)


@pytest.mark.parametrize("kw, ok", [
    ({"hold_steps": 0}, True), ({"hold_steps": -1}, False), ({"episode_steps": 1}, True),
    ({"episode_steps": 0}, False), ({"goal_low": (0.1, 0.15, 0.25)}, True), ({"goal_low": (0.1, 0.16, 0.25)}, False),
    ({"goal_low": (0.0, 0.0), "goal_high": (0.1, 0.1)}, False), ({"goal_step": 1e-6}, True), ({"goal_step": 0.0}, False),
    ({"goal_step": -0.02}, False), ({"lift_cut": 1e-6}, True), ({"lift_cut": 0.0}, False), ({"lift_cut": -0.1}, False),
    ({"episode_steps": -5}, False), ({"hold_steps": -10}, False), ({"action_mode": "delta"}, False),
    ({"goal_low": (0.0,) * 4, "goal_high": (0.1,) * 4}, False),
])
def test_config_validation_boundaries(kw, ok):
    if ok:
        RelocateConfig(**kw)
    else:
        with pytest.raises(ValidationError):
            RelocateConfig(**kw)


def test_spaces_are_the_documented_boxes(reference, cache_dir):
    env = _env(reference, cache_dir)
    assert env.action_space.shape == (30,) and np.all(env.action_space.low == -1.0) and np.all(env.action_space.high == 1.0)
    assert env.observation_space.shape == (146,) and np.all(env.observation_space.low == -np.inf)
    assert np.all(env.observation_space.high == np.inf)


def _moved(reference, offset) -> object:
    """The reference with its object (every frame) translated by `offset` [m] in the world."""
    pose = reference.object_pose.copy()
    pose[:, :3, 3] += offset
    return dataclasses.replace(reference, object_pose=pose)


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.03, 0.05, 0.0)])
def test_reset_places_object_goal_and_hand_as_documented(reference, cache_dir, offset):
    """Object origin at x = -0.06 m, y in +-3.75 cm, yawed by at most 15 deg about the vertical from the settled
    reference start (`object_pose[0]`); goal in the box and on the goal marker; hand at plan frame 0, at rest. The
    placement does not depend on where the reference had the object (second case: 3 cm / 5 cm off)."""
    env = _env(_moved(reference, np.array(offset)), cache_dir)
    m, d = env.model, env.data
    obj = m.body("object").id
    qadr = [m.joint(n).qposadr[0] for n in C.ADROIT_JOINTS]
    ys, yaws = [], []
    for seed in range(12):
        _, info = env.reset(seed=seed)
        assert d.xpos[obj][0] == pytest.approx(-0.06, abs=1e-9)
        ys.append(d.xpos[obj][1])
        R = d.xmat[obj].reshape(3, 3) @ env.object_pose[0, :3, :3].T  # the yaw applied at reset
        np.testing.assert_allclose(R[2], [0.0, 0.0, 1.0], atol=1e-9)
        yaws.append(np.degrees(np.arctan2(R[1, 0], R[0, 0])))
        goal = info["goal"]
        assert np.all(goal >= np.array([-0.3, -0.15, 0.15])) and np.all(goal <= np.array([0.1, 0.15, 0.25]))
        np.testing.assert_allclose(d.mocap_pos[0], goal, atol=1e-12)
        np.testing.assert_allclose(d.qpos[qadr], env.plan.qpos[0], atol=1e-12)
        assert not np.any(d.qvel)
        assert info["reference_length"] == env.plan.length and info["episode_steps"] == env.plan.length + 10
        assert info["plan_clipped"] == 0  # "0 for every built-in reference"
    assert max(np.abs(ys)) <= 0.0375 and max(ys) - min(ys) > 0.03
    assert max(np.abs(yaws)) <= 15.0 and min(yaws) < -5.0 and max(yaws) > 5.0


def test_settled_reference_keeps_the_object_motion_relative_to_its_start(reference, cache_dir):
    """T'[t] = T[t] T[0]^-1 T'[0] with T'[0] resting on the table, for a reference whose frame 0 floats 1 cm above
    frame 1 (as an estimate may): every frame gets the same correction and frame 0 touches the table (z = 0)."""
    pose = reference.object_pose.copy()
    pose[0, 2, 3] += 0.01
    env = E.RelocateEnv(dataclasses.replace(reference, object_pose=pose), E.TASKS[TASK], cache_dir=cache_dir)
    new = env.object_pose
    corr = np.linalg.inv(pose) @ new  # T[t]^-1 T'[t]: one object-frame correction for every t
    np.testing.assert_allclose(corr, np.broadcast_to(corr[0], corr.shape), atol=1e-9)
    v = env.scene.object_collision_vertices
    low = (v @ new[0, :3, :3].T + new[0, :3, 3])[:, 2].min()
    assert abs(low) < 0.003, f"frame 0 does not rest on the table: lowest point at {low:.4f} m"


def test_observation_matches_the_documented_table(reference, cache_dir):
    env = _env(reference, cache_dir)
    m, d = env.model, env.data
    obj = m.body("object").id
    fa = m.jnt_dofadr[m.body_jntadr[obj]]
    qadr = [m.joint(n).qposadr[0] for n in C.ADROIT_JOINTS]
    vadr = [m.joint(n).dofadr[0] for n in C.ADROIT_JOINTS]
    rng = np.random.default_rng(0)
    obs, info = env.reset(seed=5)
    H, goal = info["episode_steps"], info["goal"]
    for t in range(0, H + 1):
        if t:
            obs, *_ = env.step(rng.uniform(-1, 1, 30))
        plan, L = env.plan, env.plan.length
        com, R = d.xipos[obj], d.xmat[obj].reshape(3, 3)
        kp = np.stack([d.site(n).xpos for n in KEYPOINT_SITES])
        fut = []
        for k in (1, 5, 10):
            j = min(t + k, L - 1)
            fut += [plan.obj_com[j] - com, plan.obj_R[j][:, 0], plan.obj_R[j][:, 1]]
        expected = np.concatenate([
            d.qpos[qadr], d.qvel[vadr], com, R[:, 0], R[:, 1], d.qvel[fa: fa + 3], d.qvel[fa + 3: fa + 6],
            kp.ravel(), *fut, (kp - com).ravel(), kp[0] - goal, com - goal, [np.sin(np.pi * t / H), np.cos(np.pi * t / H)]])
        assert obs.dtype == np.float32 and obs.shape == (146,)
        np.testing.assert_allclose(obs, expected, rtol=1e-5, atol=1e-5, err_msg=f"t = {t}")


def test_absolute_action_maps_minus_one_one_to_the_ctrl_range(reference, cache_dir):
    env = _env(reference, cache_dir, action_mode="absolute")
    lo, hi = _ctrl_range(env.model)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(3):
        a = rng.uniform(-1.5, 1.5, 30)  # outside [-1, 1]: clipped first
        env.step(a)
        np.testing.assert_allclose(_ctrl(env), lo + (np.clip(a, -1, 1) + 1.0) * (hi - lo) / 2.0, atol=1e-12)


def _bounds(m) -> np.ndarray:
    """The documented residual bounds: 2 cm (arm slides), 0.1 rad (arm rotations), 0.1 rad (wrist), 0.15 rad."""
    b = []
    for n in C.ADROIT_JOINTS:
        if m.jnt_type[m.joint(n).id] == mujoco.mjtJoint.mjJNT_SLIDE:
            b.append(0.02)
        else:
            b.append(0.1 if n in C.ARM_JOINTS or n in C.WRIST_JOINTS else 0.15)
    return np.array(b)


def test_residual_action_is_the_next_reference_frame_plus_bounded_offsets(reference, cache_dir):
    """Without feed-forward and grip closure: ctrl = clip(q_ref[t+1] + a b, ctrl range), a clipped to [-1, 1]."""
    env = _env(reference, cache_dir, arm_feedforward=0.0, grip_closure=0.0)
    m = env.model
    lo, hi = _ctrl_range(m)
    b = _bounds(m)
    assert (b == 0.02).sum() == 3
    env.reset(seed=2)
    rng = np.random.default_rng(2)
    L = env.plan.length
    for t in range(L + 3):
        a = rng.uniform(-1.3, 1.3, 30)
        env.step(a)
        expected = np.clip(env.plan.qpos[min(t + 1, L - 1)] + np.clip(a, -1, 1) * b, lo, hi)
        np.testing.assert_allclose(_ctrl(env), expected, atol=1e-12, err_msg=f"t = {t}")


def test_feedforward_is_servo_lag_times_the_central_difference_velocity(reference, cache_dir):
    """f = scale (kv + damping) / kp dq_ref/dt (central difference, one-sided at the ends), `arm_feedforward` on
    the arm and wrist, `finger_feedforward` on the fingers; kp, kv, damping read from the model by name."""
    m = _env(reference, cache_dir).model
    lag = []
    for n in C.ADROIT_JOINTS:
        act, jnt = m.actuator(f"A_{n}"), m.joint(n)
        kp, kv = act.gainprm[0], -act.biasprm[2]
        lag.append((kv + m.dof_damping[jnt.dofadr[0]]) / kp)
    fingers = np.array([n not in C.ARM_JOINTS and n not in C.WRIST_JOINTS for n in C.ADROIT_JOINTS])
    scale = np.where(fingers, 0.5, 0.75)
    env = _env(reference, cache_dir, arm_feedforward=0.75, finger_feedforward=0.5, grip_closure=0.0)
    lo, hi = _ctrl_range(env.model)
    env.reset(seed=3)
    L, q = env.plan.length, env.plan.qpos
    for t in range(L + 2):
        env.step(np.zeros(30))
        j = t + 1
        v = (q[min(j + 1, L - 1)] - q[min(max(j - 1, 0), L - 1)]) / (2 * DT)
        expected = np.clip(q[min(j, L - 1)] + scale * np.array(lag) * v, lo, hi)
        np.testing.assert_allclose(_ctrl(env), expected, atol=1e-9, err_msg=f"t = {t}")


def _ramp(j: np.ndarray, start: int, end: int) -> np.ndarray:
    return np.clip((j - start) / max(end - start, 1), 0.0, 1.0)


@pytest.mark.parametrize("staged", [True, False])
def test_grip_closure_ramps_linearly_over_the_staged_closure(reference, cache_dir, staged):
    """ctrl(grip_closure = g) - ctrl(0) = w(j) g c on the fingers (nothing on the arm and wrist), c one fixed
    direction, w rising linearly from 0 to 1 over closure_start .. grasp_step of the reference, or, without a staged
    closure, over `grip_ramp` (6) steps after the pre-grasp frame."""
    ref = reference if staged else dataclasses.replace(reference, closure_start=None, grasp_step=None)
    n = ref.num_frames
    with_grip = _targets(_env(ref, cache_dir, grip_closure=0.5), n)
    without = _targets(_env(ref, cache_dir, grip_closure=0.0), n)
    lo, hi = _ctrl_range(_env(ref, cache_dir).model)
    env = _env(ref, cache_dir)
    env.reset(seed=0)
    start, end = (ref.closure_start, ref.grasp_step) if staged else (env.plan.pregrasp, env.plan.pregrasp + 6)
    assert end < env.plan.cut
    w = _ramp(np.arange(1, n + 1), start, end)  # step t (0-based) writes frame j = t + 1
    diff = with_grip - without
    fingers = np.array([n_ not in C.ARM_JOINTS and n_ not in C.WRIST_JOINTS for n_ in C.ADROIT_JOINTS])
    assert not np.any(diff[:, ~fingers])
    free = (with_grip > lo + 1e-9) & (with_grip < hi - 1e-9) & (without > lo + 1e-9) & (without < hi - 1e-9)
    full = np.nonzero(w == 1.0)[0][0]
    c = diff[full] / 0.5
    assert np.abs(c[fingers & free[full]]).max() > 0.1  # a real flexion direction
    expected = w[:, None] * 0.5 * c[None]
    ok = free & free[full][None]
    np.testing.assert_allclose(diff[ok], expected[ok], atol=1e-9)
    assert 0.0 < w[start + 1] < 1.0 or end - start <= 1


def test_palm_press_moves_the_arm_along_the_placed_palm_normal(reference, cache_dir):
    """palm_press p: the arm slide targets move by w(j) p n, n the unit palm normal (S_grasp - palm body) of the placed
    reference at its grasp frame, in the world (slides act along the forearm's rest axes R0)."""
    n_frames = reference.num_frames
    press = _env(reference, cache_dir, palm_press=0.01)
    pressed, plain = _targets(press, n_frames, seed=4), _targets(_env(reference, cache_dir), n_frames, seed=4)
    m = press.model
    d0 = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d0)
    R0 = d0.xmat[m.body("forearm").id].reshape(3, 3)
    d = mujoco.MjData(m)
    d.qpos[[m.joint(n).qposadr[0] for n in C.ADROIT_JOINTS]] = press.plan.qpos[reference.grasp_step]
    mujoco.mj_kinematics(m, d)
    normal = d.site("S_grasp").xpos - d.body("palm").xpos
    normal /= np.linalg.norm(normal)
    w = _ramp(np.arange(1, n_frames + 1), reference.closure_start, reference.grasp_step)
    lo, hi = _ctrl_range(m)
    inside = np.all((pressed[:, :3] > lo[:3]) & (pressed[:, :3] < hi[:3]) & (plain[:, :3] > lo[:3])
                    & (plain[:, :3] < hi[:3]), axis=1)
    assert inside.sum() > n_frames // 2 and np.any(inside & (w == 1.0)) and np.any(inside & (w == 0.0))
    world = (pressed[:, :3] - plain[:, :3]) @ R0.T
    np.testing.assert_allclose(world[inside], w[inside, None] * 0.01 * normal[None], atol=1e-7)
    np.testing.assert_array_equal(pressed[:, 3:], plain[:, 3:])


def test_two_frame_references_are_accepted_and_one_frame_refused(reference, cache_dir):
    def first(k: int):
        r = reference
        return dataclasses.replace(r, robot_qpos=r.robot_qpos[:k], robot_keypoints=r.robot_keypoints[:k],
                                   object_pose=r.object_pose[:k], contact=r.contact[:k], pregrasp_step=0,
                                   closure_start=None, grasp_step=None)

    env = E.RelocateEnv(first(2), E.TASKS[TASK], cache_dir=cache_dir)
    env.reset(seed=0)
    env.step(np.zeros(30))
    with pytest.raises(ValidationError, match="frames"):
        E.RelocateEnv(first(1), E.TASKS[TASK], cache_dir=cache_dir)



# ---------------------------------------------------------------------- dhoi_bench.leaderboard aggregation
def test_source_metric_reads_synth_among_several_datasets_and_only_known_sources():
    """Per source from the "synth" dataset when there is one (whatever the others), else from the first dataset by
    name; gt = 0; a method that is no trajectory source is left out."""
    from dhoi_bench.leaderboard import source_metric

    synth = {"input estimates": {"mpjpe_mm": 18.0, "ho_offset_mm": 9.0}, "DynamicHOI": {"mpjpe_mm": 12.0},
             "some baseline": {"mpjpe_mm": 99.0}}
    recon = {"dexycb": {"input estimates": {"mpjpe_mm": 30.0}}, "synth": synth, "zeta": {"DynamicHOI": {"mpjpe_mm": 1.0}}}
    assert source_metric(recon) == {"gt": 0.0, "input": 18.0, "dynamichoi": 12.0}
    assert source_metric(recon, "ho_offset_mm") == {"gt": 0.0, "input": 9.0}
    no_synth = {"ho3d": {"input estimates": {"mpjpe_mm": 20.0}}, "dexycb": {"input estimates": {"mpjpe_mm": 30.0}},
                "hot3d": {"input estimates": {"mpjpe_mm": 40.0}}}
    assert source_metric(no_synth) == {"gt": 0.0, "input": 30.0}
    assert source_metric({}) == {"gt": 0.0}


def test_policy_table_columns_follow_the_task_registry_then_names():
    """Task columns in the order of the registered tasks (`dhoi_bench.envs.TASK_NAMES`), not alphabetical (here
    sugar box before cracker box), and tasks outside the registry after them, by name."""
    from dhoi_bench.leaderboard import aggregate_policy

    tasks = ["relocate_zz_custom", "relocate_cracker_box", "relocate_aa_custom", "relocate_sugar_box"]
    rows = [{"task": t, "source": "gt", "seed": 0, "action_mode": "residual", "timesteps": 1000, "sr10": 0.5,
             "sr5": 0.5, "sr3": 0.5} for t in tasks]
    reg = list(E.TASK_NAMES)
    assert reg.index("relocate_sugar_box") < reg.index("relocate_cracker_box")
    got = aggregate_policy(rows, "sr10")[("residual", 1000)]["tasks"]
    assert got == ["relocate_sugar_box", "relocate_cracker_box", "relocate_aa_custom", "relocate_zz_custom"]
