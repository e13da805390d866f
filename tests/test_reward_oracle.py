"""Reward, phases, termination and success of `RelocateEnv` against hand computations from the raw MuJoCo state.

The oracle (`expected_step`) reads only MuJoCo arrays looked up by name - `data.xipos`/`data.xmat` of body
"object", `data.site_xpos` of S_grasp and the five fingertip sites, `data.contact` classified by geom and body
names - plus the episode's reference (`env.plan`), and evaluates the formulas of the `RelocateEnv` docstring
(`shared/reference/relocate_tasks.md`). It never calls the env's helpers (`_contacts`, `_keypoints`, ...), so a
wrong coefficient, threshold or phase boundary in `envs/relocate.py` shows up as a mismatch.

Scripted states: the `frozen` fixture stands in for the `mujoco` module inside `envs/relocate.py` with one whose
`mj_step` is `mj_forward`, so a step's reward is evaluated on exactly the qpos the test wrote (hand joints, object
free joint). `test_replay_rewards_match_oracle_under_real_physics` checks the same oracle on unpatched physics.
"""
from __future__ import annotations

import copy
import os
from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
mujoco = pytest.importorskip("mujoco")
from scipy.spatial.transform import Rotation  # noqa: E402

import dhoi_bench.envs as E  # noqa: E402
import dhoi_bench.envs.relocate as relocate_module  # noqa: E402
from dhoi_bench.envs.reference_plan import Plan  # noqa: E402
from dhoi_bench.envs.relocate import REWARD_TERMS, RelocateConfig  # noqa: E402
from dhoi_bench.retarget import constants as C  # noqa: E402  (joint names only)

TASK = "relocate_mug"
#: palm then the fingertips T, I, M, R, L, as the docstring lists the keypoints (plan.keypoints rows)
KEYPOINT_SITES = ("S_grasp", "S_thtip", "S_fftip", "S_mftip", "S_rftip", "S_lftip")
#: the distal-phalanx collision geoms ("fingertip (distal phalanx) in contact")
TIP_GEOMS = ("C_thdistal", "C_ffdistal", "C_mfdistal", "C_rfdistal", "C_lfdistal")
FINGERS = np.array([n in C.FINGER_JOINTS for n in C.ADROIT_JOINTS])


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """A fresh cache, or `$DHOI_BENCH_TEST_CACHE` (benchmarks/bench_mutation.py: references built once by the
    unmutated code, reused by every mutant)."""
    shared = os.environ.get("DHOI_BENCH_TEST_CACHE")
    return Path(shared) if shared else tmp_path_factory.mktemp("dhoi-cache-oracle")


@pytest.fixture(scope="module")
def reference(cache_dir):
    return E.load_reference(TASK, cache_dir=cache_dir)


class _FrozenPhysics:
    """The `mujoco` module as `envs/relocate.py` sees it, except that a step only recomputes the scripted state."""

    def __getattr__(self, name):
        return getattr(mujoco, name)

    @staticmethod
    def mj_step(m, d, nstep=1):
        mujoco.mj_forward(m, d)


@pytest.fixture
def frozen(monkeypatch):
    monkeypatch.setattr(relocate_module, "mujoco", _FrozenPhysics())


def make(reference, cache_dir, **cfg) -> E.RelocateEnv:
    return E.RelocateEnv(reference, E.TASKS[TASK], RelocateConfig(**cfg), cache_dir=cache_dir)


# ------------------------------------------------------------------------------------------------ raw state
class Raw:
    """What the oracle reads from MuJoCo after a step."""

    def __init__(self, env: E.RelocateEnv) -> None:
        m, d = env.model, env.data
        obj, forearm = m.body("object").id, m.body("forearm").id
        self.com = d.xipos[obj].copy()
        self.R = d.xmat[obj].reshape(3, 3).copy()
        self.kp = np.stack([d.site(n).xpos.copy() for n in KEYPOINT_SITES])  # (6, 3)
        self.touching, tips, self.on_table = False, set(), False
        for c in d.contact[: d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if (b1 == obj) == (b2 == obj):
                continue
            other = int(c.geom2 if b1 == obj else c.geom1)
            name = m.geom(other).name
            if m.body_rootid[m.geom_bodyid[other]] == forearm:  # any geom of the hand's kinematic tree
                self.touching = True
                if name in TIP_GEOMS:
                    tips.add(name)
            elif name == "table":
                self.on_table = True
        self.n_tips = len(tips)


def expected_step(plan: Plan, t: int, z0: float, raw: Raw) -> tuple[str, dict[str, float]]:
    """(phase, reward terms) of step t by the docstring's table."""
    L, p = plan.length, plan.pregrasp
    j = min(t, L - 1)
    terms = dict.fromkeys(REWARD_TERMS, 0.0)
    e = np.linalg.norm(raw.kp - plan.keypoints[j], axis=1).mean()
    d = np.linalg.norm(raw.com - plan.obj_com[j])
    if t <= p:
        terms["reward_approach"] = 10.0 * np.exp(-10.0 * e)
        return "approach", terms
    if raw.touching:
        theta = Rotation.from_matrix(plan.obj_R[j].T @ raw.R).magnitude()
        terms["reward_contact"] = 0.5 * raw.n_tips
        terms["reward_object"] = 10.0 * np.exp(-50.0 * (d + 0.1 * theta / np.pi))
        risen = raw.com[2] - z0 > 0.02 and plan.obj_com[j, 2] - plan.obj_com[0, 2] > 0.02
        terms["reward_lift"] = 2.5 if risen and not raw.on_table else 0.0
        if d < 0.01:
            terms["reward_tips"] = 4.0 * np.exp(-10.0 * np.linalg.norm(raw.kp[1:] - plan.keypoints[j, 1:], axis=1).mean())
    return ("imitation" if t < L else "hold"), terms


# ------------------------------------------------------------------------------------------- scripting
class Script:
    """Writes hand and object states into an env under frozen physics and steps it."""

    def __init__(self, env: E.RelocateEnv, seed: int = 0) -> None:
        self.env = env
        _, self.reset_info = env.reset(seed=seed)
        self.t = 0
        self.z0 = float(env.data.xipos[env.model.body("object").id, 2])  # the object's start com height
        m = env.model
        self.obj = m.body("object").id
        self.free_adr = int(m.jnt_qposadr[m.body_jntadr[self.obj]])
        self.qadr = np.array([m.joint(n).qposadr[0] for n in C.ADROIT_JOINTS])
        jid = [m.joint(n).id for n in C.ADROIT_JOINTS]
        self.q_lo, self.q_hi = m.jnt_range[jid, 0], m.jnt_range[jid, 1]
        self.slide_ids = [m.joint(n).id for n in C.ARM_JOINTS[:3]]

    @property
    def plan(self) -> Plan:
        return self.env.plan

    def place(self, q_hand: np.ndarray, R_obj: np.ndarray, com: np.ndarray, shift=(0.0, 0.0, 0.0)) -> None:
        """Hand joints q_hand, object rotation R_obj with its centre of mass at `com`; then hand and object both
        translated by `shift` [m] (world), which keeps every hand-object distance."""
        m, d = self.env.model, self.env.data
        shift = np.asarray(shift, dtype=float)
        d.qpos[self.qadr] = q_hand
        d.qvel[:] = 0.0
        if np.any(shift):
            mujoco.mj_kinematics(m, d)
            axes = d.xaxis[self.slide_ids].T  # (3, 3) world directions of ARTx/y/z
            d.qpos[self.qadr[:3]] += np.linalg.solve(axes, shift)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R_obj).ravel())
        a = self.free_adr
        d.qpos[a: a + 3] = com + shift - R_obj @ m.body_ipos[self.obj]  # body origin such that xipos = com
        d.qpos[a + 3: a + 7] = quat

    def place_reference(self, j: int, shift=(0.0, 0.0, 0.0)) -> None:
        """Hand and object at the reference frame j."""
        self.place(self.plan.qpos[j], self.plan.obj_R[j], self.plan.obj_com[j], shift)

    def step(self):
        self.t += 1
        out = self.env.step(np.zeros(C.N_JOINTS))
        return out[1:]  # reward, terminated, truncated, info

    def walk_to(self, t_before: int):
        """Step until `t_before` steps are done: hand at the reference frame j, the object at its reference pose
        but 10 cm further from the palm (no contact, and within training's 0.25 m: nothing terminates)."""
        m, d = self.env.model, self.env.data
        while self.t < t_before:
            j = min(self.t + 1, self.plan.length - 1)
            self.place_reference(j)
            mujoco.mj_kinematics(m, d)
            away = d.xipos[self.obj] - d.body("palm").xpos
            self.place(self.plan.qpos[j], self.plan.obj_R[j], self.plan.obj_com[j] + 0.1 * away / np.linalg.norm(away))
            _, term, trunc, _ = self.step()
            assert not (term or trunc), f"walk along the reference ended at t = {self.t}"

    def check(self, info: dict, reward: float) -> tuple[str, dict[str, float], Raw]:
        raw = Raw(self.env)
        phase, terms = expected_step(self.plan, self.t, self.z0, raw)
        assert info["phase"] == phase, f"t = {self.t}: phase {info['phase']!r}, documented {phase!r}"
        for k in REWARD_TERMS:
            assert info[k] == pytest.approx(terms[k], rel=1e-6, abs=1e-9), f"t = {self.t}, {k}: {terms}"
        assert reward == pytest.approx(sum(terms.values()), rel=1e-6, abs=1e-9)
        return phase, terms, raw


def test_scripted_episode_every_term_and_phase_match_the_documented_formulas(reference, cache_dir, frozen):
    """A full evaluation episode of scripted states (random finger flexion, object offsets and tilts); every
    step's five terms, phase and truncation equal the hand computation, and the episode exercises each branch."""
    env = make(reference, cache_dir)
    s = Script(env, seed=0)
    plan, L, p = s.plan, s.plan.length, s.plan.pregrasp
    assert p == min(reference.pregrasp_step, plan.cut) and 0 < p < L - 1
    H = L + RelocateConfig().hold_steps
    assert s.reset_info["episode_steps"] == H
    rng = np.random.default_rng(0)
    seen: dict[str, set] = {"n_tips": set(), "lift": set(), "tips_on": set(), "phase": set()}
    approach_touching = after_p_free = 0
    for t in range(1, H + 1):
        j = min(t, L - 1)
        q = plan.qpos[j].copy()
        q[FINGERS] += rng.normal(0.0, 0.25, FINGERS.sum())
        q[:3] += rng.normal(0.0, 0.01, 3)  # arm off the reference: e > 0 in every phase
        q = np.clip(q, s.q_lo, s.q_hi)
        R = Rotation.from_rotvec(rng.normal(0.0, 0.15, 3)).as_matrix() @ plan.obj_R[j]  # theta > 0
        offset = rng.normal(0.0, 0.004 if t % 4 else 0.012, 3)
        if t <= p and t % 5 == 0:  # grasp posture during the approach: touching must not pay
            q, R, offset = plan.qpos[p + 6], plan.obj_R[p + 6], plan.obj_com[p + 6] - plan.obj_com[j]
        elif t > p and t % 7 == 0:  # object 30 cm away from the hand: nothing may pay
            offset = np.array([0.0, 0.0, 0.3])
        s.place(q, R, plan.obj_com[j] + offset)
        reward, term, trunc, info = s.step()
        phase, terms, raw = s.check(info, reward)
        assert not term and trunc == (t == H)
        seen["phase"].add(phase)
        if phase == "approach":
            approach_touching += raw.touching
            assert info["reward_approach"] > 0.0
        elif raw.touching:
            seen["n_tips"].add(raw.n_tips)
            seen["lift"].add(terms["reward_lift"] > 0)
            seen["tips_on"].add(terms["reward_tips"] > 0)
        else:
            after_p_free += 1
            assert all(info[k] == 0.0 for k in REWARD_TERMS)
    # the scripted states reach every branch of the table (else the comparison above proves little)
    assert seen["phase"] == {"approach", "imitation", "hold"}
    assert approach_touching >= 3 and after_p_free >= 3
    assert len(seen["n_tips"] - {0}) >= 3, seen["n_tips"]
    assert seen["lift"] == {True, False} and seen["tips_on"] == {True, False}


def test_phase_switches_at_pregrasp_and_reference_end(reference, cache_dir, frozen):
    """Hand and object held in the reference's grasp at every step: `approach` pays only at t <= p (and nothing
    else even while touching), the contact terms start at t = p + 1, `hold` starts at t = L and compares against
    the final (goal) frame L - 1."""
    env = make(reference, cache_dir)
    s = Script(env, seed=3)
    plan, L, p = s.plan, s.plan.length, s.plan.pregrasp
    g = p + 6  # a grasp frame of the reference
    for t in range(1, L + 4):
        j = min(t, L - 1)
        if t <= p + 1:  # the grasp, carried to frame j's object position: touching, approach error e > 0
            s.place(plan.qpos[g], plan.obj_R[g], plan.obj_com[g], shift=plan.obj_com[j] - plan.obj_com[g])
        else:
            s.place_reference(j)
        reward, _, _, info = s.step()
        phase, terms, raw = s.check(info, reward)
        assert raw.touching, f"t = {t}: the scripted grasp does not touch"
        if t <= p:
            assert phase == "approach" and info["reward_approach"] > 0
            assert all(info[k] == 0.0 for k in REWARD_TERMS if k != "reward_approach")
        else:
            assert phase == ("imitation" if t < L else "hold")
            assert info["reward_approach"] == 0.0 and info["reward_object"] > 0.0
        if t >= L - 1:  # object exactly at the final reference frame: d = 0, theta = 0
            assert info["object_error"] == pytest.approx(0.0, abs=1e-9)
            assert info["reward_object"] == pytest.approx(10.0, rel=1e-6)


@pytest.mark.parametrize("d_obj", [0.009, 0.011])
def test_tips_term_switches_at_one_centimetre(reference, cache_dir, frozen, d_obj):
    """reward_tips is paid at d = 0.9 cm and not at d = 1.1 cm, with the hand touching in both."""
    env = make(reference, cache_dir)
    s = Script(env, seed=1)
    plan, p = s.plan, s.plan.pregrasp
    t = p + 12
    s.walk_to(t - 1)
    # hand at the reference frame t, object lifted d_obj above its reference (still held by the fingers)
    s.place(plan.qpos[t], plan.obj_R[t], plan.obj_com[t] + [0.0, 0.0, d_obj])
    reward, _, _, info = s.step()
    _, terms, raw = s.check(info, reward)
    assert raw.touching and info["object_error"] == pytest.approx(d_obj, abs=1e-9)
    assert (info["reward_tips"] > 0) == (d_obj < 0.01)
    if d_obj < 0.01:
        assert info["reward_tips"] < 4.0  # fingertip error > 0: the exp factor is exercised


@pytest.mark.parametrize("case", ["lifted", "object_low", "reference_low", "reference_at_2cm", "on_table"])
def test_lift_term_conditions(reference, cache_dir, frozen, case):
    """2.5 only if the object has risen > 2 cm, its reference has risen > 2 cm, and it is off the table; each
    condition is put 1 mm on the wrong side of its boundary on its own (the reference also exactly at 2 cm: "> 2 cm"
    is strict)."""
    env = make(reference, cache_dir)
    s = Script(env, seed=2)
    plan = s.plan
    rise_ref = plan.obj_com[:, 2] - plan.obj_com[0, 2]
    j = int(np.nonzero(rise_ref > 0.05)[0][0])  # reference well risen, still in the imitation phase
    assert plan.pregrasp < j < plan.length - 1
    s.walk_to(j - 1)
    shift = np.zeros(3)
    if case == "object_low":  # hand and object together down to a rise of 1.9 cm
        shift[2] = s.z0 + 0.019 - plan.obj_com[j, 2]
    elif case in ("reference_low", "reference_at_2cm"):  # frame j's reference edited to a rise of 1.9 / 2.0 cm
        obj_com = plan.obj_com.copy()
        if case == "reference_low":
            obj_com[j, 2] = plan.obj_com[0, 2] + 0.019
        else:  # frames 0 and j at heights 0 and 0.02: a rise of exactly 0.02 in float64 (frame 0 is used only here)
            obj_com[0, 2], obj_com[j, 2] = 0.0, 0.02
            assert obj_com[j, 2] - obj_com[0, 2] == 0.02
        env.plan = Plan(**{**plan.__dict__, "obj_com": obj_com})
        shift[2] = s.z0 + 0.021 - plan.obj_com[j, 2]
    elif case == "lifted":
        shift[2] = s.z0 + 0.021 - plan.obj_com[j, 2]
    s.place(plan.qpos[j], plan.obj_R[j], plan.obj_com[j], shift)
    if case == "on_table":  # a private copy of the model with the table top raised to touch the object
        m = copy.deepcopy(env.model)
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = env.data.qpos, env.data.qvel
        mujoco.mj_forward(m, d)
        z_low = np.inf  # lowest point of the object's collision meshes
        for g in range(m.ngeom):
            if m.geom_bodyid[g] == s.obj and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and m.geom_contype[g]:
                mid = m.geom_dataid[g]
                verts = m.mesh_vert[m.mesh_vertadr[mid]: m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
                z_low = min(z_low, (d.geom_xpos[g] + verts @ d.geom_xmat[g].reshape(3, 3).T)[:, 2].min())
        table = m.geom("table").id
        m.geom_pos[table, 2] += z_low + 0.001 - (m.geom_pos[table, 2] + m.geom_size[table, 2])
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE  # the world body's BVH still has the old table
        env.model, env.data = m, d
    reward, _, _, info = s.step()
    _, terms, raw = s.check(info, reward)
    assert raw.touching
    assert raw.on_table == (case == "on_table")
    assert (info["reward_lift"] == 2.5) == (case == "lifted")
    assert info["object_rise"] == pytest.approx(raw.com[2] - s.z0, abs=1e-12)
    if case in ("lifted", "reference_low", "reference_at_2cm"):
        assert raw.com[2] - s.z0 == pytest.approx(0.021, abs=1e-9)
    elif case == "object_low":
        assert raw.com[2] - s.z0 == pytest.approx(0.019, abs=1e-9)
    else:
        assert raw.com[2] - s.z0 > 0.04


@pytest.mark.parametrize("radius", [0.099, 0.101, 0.049, 0.051, 0.029, 0.031])
def test_success_flags_at_their_thresholds(reference, cache_dir, frozen, radius):
    env = make(reference, cache_dir)
    s = Script(env, seed=4)
    goal = s.reset_info["goal"]
    s.walk_to(s.plan.length + 2)  # in the hold phase
    u = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    j = s.plan.length - 1
    s.place(s.plan.qpos[j], s.plan.obj_R[j], goal + radius * u)
    _, _, _, info = s.step()
    to_goal = np.linalg.norm(Raw(env).com - goal)
    assert to_goal == pytest.approx(radius, abs=1e-9)
    assert info["object_to_goal"] == pytest.approx(to_goal, abs=1e-12)
    assert info["success@10"] is (radius < 0.10) and info["is_success"] is (radius < 0.10)
    assert info["success@5"] is (radius < 0.05)
    assert info["success@3"] is (radius < 0.03)


@pytest.mark.parametrize("dist", [0.249, 0.251])
def test_training_terminates_beyond_quarter_metre_from_reference(reference, cache_dir, frozen, dist):
    env = make(reference, cache_dir, training=True)
    s = Script(env, seed=5)
    t = s.plan.pregrasp + 3
    s.walk_to(t - 1)
    u = np.array([-2.0, 1.0, 2.0]) / 3.0
    s.place(s.plan.qpos[0], s.plan.obj_R[t], s.plan.obj_com[t] + dist * u)  # hand back at its start: no contact
    _, term, trunc, info = s.step()
    assert not Raw(env).touching and info["object_error"] == pytest.approx(dist, abs=1e-9)
    assert term is (dist > 0.25) and not trunc


@pytest.mark.parametrize("e_target", [0.049, 0.051])
def test_training_terminates_on_failed_pregrasp_at_five_centimetres(reference, cache_dir, frozen, e_target):
    """At t = p the hand is translated off the reference so that the keypoint error e is 4.9 / 5.1 cm (the object
    20 cm away, untouched)."""
    env = make(reference, cache_dir, training=True)
    s = Script(env, seed=6)
    p = s.plan.pregrasp
    s.walk_to(p - 1)
    # keypoints move rigidly with the shift: e(shift) = mean ||kp(q_p) + a u - kp_ref||, solved for a by bisection
    s.place_reference(p)
    mujoco.mj_kinematics(env.model, env.data)
    away = env.data.xipos[s.obj] - env.data.body("palm").xpos
    com_far = s.plan.obj_com[p] + 0.2 * away / np.linalg.norm(away)  # no contact; 0.2 m < 0.25 m: (a) stays off
    u = np.array([0.0, 0.0, 1.0])  # the hand goes up
    kp0 = np.stack([env.data.site(n).xpos.copy() for n in KEYPOINT_SITES]) - s.plan.keypoints[p]
    lo, hi = 0.0, 0.2
    for _ in range(60):
        a = 0.5 * (lo + hi)
        lo, hi = (a, hi) if np.linalg.norm(kp0 + a * u, axis=1).mean() < e_target else (lo, a)
    s.place(s.plan.qpos[p], s.plan.obj_R[p], com_far - a * u, shift=a * u)  # the object stays at com_far
    _, term, _, info = s.step()
    raw = Raw(env)
    assert s.t == p and not raw.touching
    assert np.linalg.norm(raw.kp - s.plan.keypoints[p], axis=1).mean() == pytest.approx(e_target, abs=1e-6)
    assert info["keypoint_error"] == pytest.approx(e_target, abs=1e-6)
    assert term is (e_target >= 0.05)


@pytest.mark.parametrize("when", ["before_closure", "at_closure", "at_pregrasp"])
def test_training_terminates_on_contact_before_the_closure(reference, cache_dir, frozen, when):
    """(b): touching the object terminates a training episode only before the reference's own closure starts
    (`RobotReference.closure_start`, else the pre-grasp frame): the reference touches from there on."""
    env = make(reference, cache_dir, training=True)
    s = Script(env, seed=7)
    p, c = s.plan.pregrasp, env._ramp[0]
    assert c <= p
    t = {"before_closure": c - 1, "at_closure": c, "at_pregrasp": p}[when]
    s.walk_to(t - 1)
    g = p + 6  # the reference's grasp, carried to frame t: touching, keypoint error small
    s.place(s.plan.qpos[g], s.plan.obj_R[g], s.plan.obj_com[g], shift=s.plan.obj_com[t] - s.plan.obj_com[g])
    _, term, _, info = s.step()
    assert Raw(env).touching
    if t == p:
        assert info["keypoint_error"] < 0.05  # the pre-grasp itself is reached: only (b) could terminate
    assert term is (t < c)


def test_evaluation_mode_never_terminates(reference, cache_dir, frozen):
    env = make(reference, cache_dir, training=False)
    s = Script(env, seed=5)
    s.walk_to(3)
    s.place(s.plan.qpos[0], s.plan.obj_R[4], s.plan.obj_com[4] + [0.0, 0.0, 0.5])
    _, term, trunc, info = s.step()
    assert info["object_error"] > 0.25 and not term and not trunc


@pytest.mark.parametrize("task", ["relocate_mug", "relocate_potted_meat_can"])
def test_replay_rewards_match_oracle_under_real_physics(task, cache_dir):
    """Open-loop replay (zero residual) on unpatched physics: every step's terms equal the hand computation on
    the state MuJoCo reached, through grasp and lift."""
    env = E.RelocateEnv(E.load_reference(task, cache_dir=cache_dir), E.TASKS[task], cache_dir=cache_dir)
    _, reset_info = env.reset(seed=0)
    z0 = float(env.data.xipos[env.model.body("object").id, 2])
    paid = set()
    for t in range(1, reset_info["episode_steps"] + 1):
        _, reward, term, trunc, info = env.step(np.zeros(C.N_JOINTS))
        phase, terms = expected_step(env.plan, t, z0, Raw(env))
        assert info["phase"] == phase
        for k in REWARD_TERMS:
            assert info[k] == pytest.approx(terms[k], rel=1e-6, abs=1e-9), (t, k)
            paid |= {k} if terms[k] > 0 else set()
        assert reward == pytest.approx(sum(terms.values()), rel=1e-6, abs=1e-9)
        assert trunc == (t == reset_info["episode_steps"]) and not term
    if task == "relocate_mug":  # the replay grasps and lifts the mug
        assert {"reward_approach", "reward_contact", "reward_object", "reward_lift"} <= paid


# ------------------------------------------------------------------------------- evaluation SR@10/5/3
RADII = (0.099, 0.101, 0.049, 0.051, 0.029, 0.031)


class _EpisodeEnv:
    """Stands in for a RelocateEnv: episode i lasts 3 steps; only its final step is at distance RADII[i]."""

    def __init__(self) -> None:
        self.seeds, self.i, self.k, self.closed = [], -1, 0, False

    def reset(self, seed=None):
        self.seeds.append(seed)
        self.i, self.k = self.i + 1, 0
        return np.zeros(146, np.float32), {}

    def step(self, action):
        self.k += 1
        final = self.k == 3
        dist = RADII[self.i] if final else (0.0 if self.k == 1 else 1.0)  # earlier steps would score otherwise
        return np.zeros(146, np.float32), 0.0, False, final, {"object_to_goal": dist}

    def close(self) -> None:
        self.closed = True


def test_evaluate_policy_sr_thresholds_on_final_step_distances(monkeypatch):
    from dhoi_bench import rl

    fake = _EpisodeEnv()
    monkeypatch.setattr(rl, "make_env", lambda *a, **k: fake)
    res = rl.evaluate_policy(lambda o: np.zeros(30), TASK, None, "residual", episodes=len(RADII), seed0=100)
    assert fake.seeds == [100 + i for i in range(len(RADII))] and fake.closed
    np.testing.assert_array_equal(res["object_to_goal"], RADII)
    # < 10 cm: 0.099 0.049 0.051 0.029 0.031;  < 5 cm: 0.049 0.029 0.031;  < 3 cm: 0.029
    assert res["sr10"] == pytest.approx(5 / 6) and res["sr5"] == pytest.approx(3 / 6)
    assert res["sr3"] == pytest.approx(1 / 6)


def test_evaluate_policy_sr_on_real_env_with_scripted_final_states(reference, cache_dir, frozen, monkeypatch):
    """The same thresholds end to end: a RelocateEnv (evaluation mode) whose object the policy places at
    RADII[i] from episode i's goal at every step."""
    from dhoi_bench import rl

    made = []

    def make_env(task, source, action_mode, training, render=False):
        assert task == TASK and not training
        env = make(reference, cache_dir, action_mode=action_mode, training=training)
        made.append(env)
        return env

    monkeypatch.setattr(rl, "make_env", make_env)
    episode = {"i": -1, "goal": None}
    u = np.array([0.3, 0.4, -0.5]) / np.linalg.norm([0.3, 0.4, -0.5])

    def predict(obs):
        env = made[0]
        if episode["goal"] is None or not np.array_equal(episode["goal"], env.plan.goal):
            episode["i"] += 1
            episode["goal"] = env.plan.goal.copy()
        m, d = env.model, env.data
        obj = m.body("object").id
        a = int(m.jnt_qposadr[m.body_jntadr[obj]])
        d.qpos[a: a + 3] = env.plan.goal + RADII[episode["i"]] * u - d.xmat[obj].reshape(3, 3) @ m.body_ipos[obj]
        return np.zeros(30)

    res = rl.evaluate_policy(predict, TASK, None, "residual", episodes=len(RADII))
    assert episode["i"] == len(RADII) - 1
    np.testing.assert_allclose(res["object_to_goal"], RADII, atol=1e-9)
    assert (res["sr10"], res["sr5"], res["sr3"]) == pytest.approx((5 / 6, 3 / 6, 1 / 6))
