"""Executable robot references (issue 12): the object settled at reset, the arm ranges, the coupling tendons, the
staged closure.

Independent checks: MuJoCo itself (free-joint velocities, collision-vertex positions, a physics run with the hand
out of play), scipy `Rotation` for tilts, the MJCF's own tendon coefficients for the coupling.
"""
from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

gym = pytest.importorskip("gymnasium")

import dhoi_bench.envs as E  # noqa: E402
from dhoi_bench.envs.reference_plan import rest_on_table, stable_faces  # noqa: E402

TASKS = list(E.TASK_NAMES)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("dhoi-cache-exec")


@pytest.fixture(scope="module")
def references(cache_dir):
    return {t: E.load_reference(t, cache_dir=cache_dir) for t in TASKS}


@pytest.fixture(scope="module")
def retargeted(cache_dir):
    """The references as the retargeting builds them, before the physics-aware refinement (`envs.refine`)
    shifts the hand: what the staged closure's geometry is designed for."""
    return {t: E.load_reference(t, cache_dir=cache_dir, refine=None) for t in TASKS}


# ------------------------------------------------------------------------------------ A: settled object at reset
def _perturbed(pose: np.ndarray, kind: str) -> np.ndarray:
    """The reference's object trajectory with an estimate-like error: tilted about its frame-0 origin (20 and 8 deg),
    floating 3 cm above the table, or sunk 1 cm into it."""
    pose = pose.copy()
    if kind == "tilted":
        G = Rotation.from_euler("xy", [20.0, 8.0], degrees=True).as_matrix()
        c = pose[0, :3, 3].copy()
        pose[:, :3, :3] = G @ pose[:, :3, :3]
        pose[:, :3, 3] = (pose[:, :3, 3] - c) @ G.T + c
    elif kind == "floating":
        pose[:, 2, 3] += 0.03
    else:
        pose[:, 2, 3] -= 0.01
    return pose


@pytest.mark.parametrize("task", ["relocate_mug", "relocate_mustard_bottle", "relocate_extra_large_clamp"])
@pytest.mark.parametrize("kind", ["tilted", "floating", "sunken"])
def test_reset_places_the_object_upright_and_resting(task, kind, references, cache_dir):
    """Whatever the frame-0 pose, the object starts upright (as the GT clip, which rests on its base), with zero
    velocity, its lowest collision vertex at the table's contact distance (the two geoms' margins) to within 1 mm,
    and it stays put when simulated with the hand out of play; the reference's object agrees with it at step 0."""
    ref = dataclasses.replace(references[task], object_pose=_perturbed(references[task].object_pose, kind))
    env = E.RelocateEnv(ref, E.TASKS[task], cache_dir=cache_dir)
    sc, m = env.scene, env.model
    gap = float(m.geom_margin[sc.object_geom_ids].max() + m.geom_margin[sc.table_geom_id])
    upright = references[task].object_pose[0, :3, :3]  # GT: resting on its base
    for seed in (0, 5):
        env.reset(seed=seed)
        d = env.data
        R, p = d.xmat[sc.object_body_id].reshape(3, 3), d.xpos[sc.object_body_id]
        # upright: the object's own z axis is vertical as in the GT start (the yaw is the start randomisation)
        assert np.degrees(np.arccos(np.clip((R @ upright.T @ [0, 0, 1])[2], -1, 1))) < 1.0
        np.testing.assert_array_equal(d.qvel[sc.object_qvel_adr: sc.object_qvel_adr + 6], 0.0)
        low = float((sc.object_collision_vertices @ R.T + p)[:, 2].min())
        assert abs(low - gap) < 1e-3, f"lowest point {low * 1e3:.2f} mm above the table (contact gap {gap * 1e3:.1f})"
        np.testing.assert_allclose(env.plan.obj_com[0], d.xipos[sc.object_body_id], atol=1e-9)
        np.testing.assert_allclose(env.plan.obj_R[0], R, atol=1e-9)
        # resting: 0.25 s of physics with the hand's collisions off moves it by under 0.1 mm
        d2 = mujoco.MjData(m)
        d2.qpos[:], d2.ctrl[:] = d.qpos, d.ctrl
        h = sc.hand_geom_ids
        saved = m.geom_contype[h].copy(), m.geom_conaffinity[h].copy()
        m.geom_contype[h], m.geom_conaffinity[h] = 0, 0
        try:
            mujoco.mj_step(m, d2, nstep=100)
        finally:
            m.geom_contype[h], m.geom_conaffinity[h] = saved
        assert np.linalg.norm(d2.xipos[sc.object_body_id] - d.xipos[sc.object_body_id]) < 1e-4
        assert np.abs(d2.qvel[sc.object_qvel_adr: sc.object_qvel_adr + 6]).max() < 1e-3


def test_rest_on_table_picks_the_nearest_stable_face():
    """A 4 x 6 x 10 cm box: tilted 30 deg about x from standing on its 4 x 6 face it stands back on it; tilted 70 deg
    it lies on the 4 x 10 face; a pose already resting is unchanged; every result has its lowest vertex at z = 0."""
    import trimesh

    box = trimesh.creation.box((0.04, 0.06, 0.10))
    v = np.asarray(box.vertices)
    faces = stable_faces(v, np.zeros(3))
    assert len(faces.normals) == 6
    for deg, down in ((30.0, [0, 0, -1]), (70.0, [0, -1, 0]), (0.0, [0, 0, -1])):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("x", deg, degrees=True).as_matrix()
        T[:3, 3] = [0.1, -0.2, 0.3]
        out = rest_on_table(T, faces, v, np.zeros(3))
        np.testing.assert_allclose(out[:3, :3] @ down, [0, 0, -1], atol=1e-9)
        assert abs((v @ out[:3, :3].T + out[:3, 3])[:, 2].min()) < 1e-12
        np.testing.assert_allclose(out[:2, 3], T[:2, 3], atol=1e-12)  # centre of mass x, y kept
    T = np.eye(4)
    T[2, 3] = 0.05
    np.testing.assert_allclose(rest_on_table(T, faces, v, np.zeros(3)), T, atol=1e-12)


# ------------------------------------------------------------------------- B: arm ranges and coupling tendons
def test_one_robot_model_with_the_wide_floating_base(cache_dir, references):
    """The IK model and the simulated scene compile the same arm ranges (`constants.ARM_RANGES`), and the servo
    control ranges are those joint ranges."""
    from dhoi_bench.retarget import adroit as A
    from dhoi_bench.retarget import constants as C

    model, _ = A.hand_model()
    env = E.RelocateEnv(references["relocate_mug"], "025_mug", cache_dir=cache_dir)
    for name, (lo, hi) in C.ARM_RANGES.items():
        np.testing.assert_allclose(model.joint(name).range, [lo, hi])
        np.testing.assert_allclose(env.model.joint(name).range, [lo, hi])
        np.testing.assert_allclose(env.model.actuator_ctrlrange[env.model.actuator(f"A_{name}").id], [lo, hi])
    assert C.ARM_RANGES["ARTx"][1] >= 0.6 and C.ARM_RANGES["ARRx"][1] >= 1.75 and C.ARM_RANGES["ARRz"][1] >= 3.14


@pytest.mark.parametrize("task", TASKS)
def test_base_reaches_every_builtin_reference_without_clipping(task, references, cache_dir):
    """No arm joint of the GT reference sits on a limit, and no start randomisation (yaw, y offset, goal line)
    moves any joint of the placed reference out of range: reset clips nothing."""
    from dhoi_bench.retarget import adroit as A

    ref = references[task]
    model, _ = A.hand_model()
    r = A.joint_ranges(model)[:6]
    arm = ref.robot_qpos[:, :6]
    margin = np.minimum(arm - r[:, 0], r[:, 1] - arm).min()
    assert margin > 1e-3, f"{task}: an arm joint within {margin:.4f} of its limit"
    env = E.RelocateEnv(ref, E.TASKS[task], cache_dir=cache_dir)
    for seed in range(12):
        _, info = env.reset(seed=seed)
        assert info["plan_clipped"] == 0, f"{task}, seed {seed}: {info['plan_clipped']} entries clipped"


def _coupling_violation_by_mujoco(qpos: np.ndarray) -> np.ndarray:
    """(T, 4) |J0 - ratio J1| [rad] from MuJoCo's own tendon lengths: ten_length = coef0 J0 + coef1 J1 of each
    coupling tendon, divided by coef0 (J0 units)."""
    from dhoi_bench.retarget import adroit as A
    from dhoi_bench.retarget import constants as C

    model, _ = A.hand_model()
    d = mujoco.MjData(model)
    tids = [model.tendon(n).id for n in C.COUPLING_TENDONS]
    coef0 = np.array([model.wrap_prm[model.tendon_adr[t]] for t in tids])
    out = np.empty((len(qpos), len(tids)))
    for t, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(model, d)
        mujoco.mj_tendon(model, d)
        out[t] = np.abs(d.ten_length[tids] / coef0)
    return out


def test_ik_output_satisfies_the_coupling_tendons(references):
    """Every built-in GT reference (IK, pre-shape, closure, completion) keeps |J0 - 1.142 J1| < 0.05 rad in every
    frame, measured from MuJoCo's tendon lengths; the same IK without the `CouplingLimit` does not (the check
    can fail)."""
    from dhoi_bench.retarget import adroit as A
    from dhoi_bench.retarget import ik as I
    from dhoi_bench.retarget import mapping as M
    from dhoi_bench.retarget import synthetic as S

    for task, ref in references.items():
        v = _coupling_violation_by_mujoco(ref.robot_qpos)
        assert v.max() < 0.05, f"{task}: coupling violated by {v.max():.3f} rad"
    model, _ = A.hand_model()
    rng = np.random.default_rng(0)
    q = S.smooth_trajectory(model, 20, 3, 0.5, rng)
    fingers = [i for i in range(30) if i >= 8]
    q[:, fingers] += rng.normal(0.0, 0.3, (20, len(fingers)))  # an uncoupled hand: targets the robot cannot take
    q = np.clip(q, A.joint_ranges(model)[:, 0], A.joint_ranges(model)[:, 1])
    corr = M.Correspondence()
    tg = M.ik_targets(A.robot_keypoints21(model, q), M.RobotHandGeometry.from_model(model, corr), corr, 1.0)
    coupled = I.solve_ik(model, tg, 30.0, I.IKConfig())
    free = I.solve_ik(model, tg, 30.0, I.IKConfig(coupling_tolerance=None))
    assert _coupling_violation_by_mujoco(coupled).max() < 0.05
    assert _coupling_violation_by_mujoco(free).max() > 0.1


def test_transform_arm_keeps_hinges_continuous_past_half_pi():
    """Arm poses with ARRy beyond pi/2 and ARRz near pi (inside the wide ranges) moved by a small yaw stay inside
    the ranges (scipy's Euler angles jump to the other branch, out of the ARRx range) and FK agrees with the
    rigidly moved hand; away from the gimbal the joints barely change."""
    from dhoi_bench.envs.reference_plan import ForearmRest, transform_arm, yaw_matrix
    from dhoi_bench.retarget import adroit as A
    from dhoi_bench.retarget import constants as C

    model, _ = A.hand_model()
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    fid = model.body("forearm").id
    rest = ForearmRest(d.xpos[fid].copy(), d.xmat[fid].reshape(3, 3).copy())
    q = A.mid_range_qpos(model)[None].repeat(2, 0)
    q[:, 3:6] = [[0.4, 1.65, 2.9], [-1.2, -1.62, -2.9]]
    R_g, t_g = yaw_matrix(np.radians(5.0)), np.array([0.01, 0.02, 0.0])
    hinges = np.array([C.ARM_RANGES[n] for n in C.ARM_JOINTS[3:]])
    q2 = transform_arm(q, R_g, t_g, rest, hinges)
    assert np.all((q2[:, 3:6] >= hinges[:, 0]) & (q2[:, 3:6] <= hinges[:, 1])), q2[:, 3:6]
    from scipy.spatial.transform import Rotation as Rot
    naive = Rot.from_matrix(rest.R0.T @ R_g @ rest.R0 @ Rot.from_euler("XYZ", q[:, 3:6]).as_matrix()).as_euler("XYZ")
    assert np.any(np.abs(naive) > hinges[:, 1])  # the plain conversion leaves the ranges: the check can fail
    q_far = q.copy()
    q_far[:, 3:6] = [[0.4, 0.6, 1.0], [-1.2, -0.5, -2.0]]
    np.testing.assert_allclose(transform_arm(q_far, R_g, t_g, rest, hinges)[:, 3:6], q_far[:, 3:6], atol=0.15)
    sites = A.site_ids(model, C.ROBOT_KEYPOINT_SITES)
    np.testing.assert_allclose(A.forward_sites(model, q2, sites), A.forward_sites(model, q, sites) @ R_g.T + t_g, atol=1e-9)


# --------------------------------------------------------------------------------------- C: staged closure
def _clearances_by_trimesh(ref, t: int, object_name: str) -> dict[str, float]:
    """Clearance [m] of each phalanx capsule to the exact object mesh at reference frame t (trimesh signed
    distance of 9 points on the capsule axis, minus the radius; negative = inside): independent of the
    sampled surface the closure uses."""
    import trimesh

    from dhoi_bench.core.world.objects import load_object
    from dhoi_bench.retarget import adroit as A
    from dhoi_bench.retarget.closure import CLEARANCE_GEOMS

    mesh = load_object(object_name)
    if ref.object_mirrored:
        mesh = trimesh.Trimesh(np.asarray(mesh.vertices) * [-1.0, 1.0, 1.0], np.asarray(mesh.faces)[:, ::-1])
    model, _ = A.hand_model()
    d = mujoco.MjData(model)
    d.qpos[:] = ref.robot_qpos[t]
    mujoco.mj_kinematics(model, d)
    T = ref.object_pose[t]
    out = {}
    for n in CLEARANCE_GEOMS:
        g = model.geom(n).id
        axis = d.geom_xmat[g].reshape(3, 3)[:, 2]
        h = model.geom_size[g, 1]
        pts = d.geom_xpos[g] + np.linspace(-h, h, 9)[:, None] * axis
        sd = -trimesh.proximity.signed_distance(mesh, (pts - T[:3, 3]) @ T[:3, :3])  # trimesh: > 0 inside
        out[n] = float(sd.min() - model.geom_size[g, 0])
    return out


@pytest.mark.parametrize("task", ["relocate_mug", "relocate_sugar_box", "relocate_potted_meat_can",
                                  "relocate_master_chef_can"])
def test_staged_closure_preshape_and_grasp_geometry(task, retargeted):
    """Pre-shape (the closure's first frame): the finger distal phalanges 12-26 mm clear of the surface (or
    farther when they never come near), the thumb tip at least 12 mm and the thumb's lower phalanges at least
    5 mm; grasp frame: the four fingertips and the thumb touch (within 3 mm) and no phalanx is more than 2 mm
    inside (issue 12's bound; the closure's targets are 1 +- 0.5 mm inside the collision hulls, which contain
    the mesh measured here).

    The pre-shape solve aims at 20-25 mm (the thumb's lower phalanges: 15 mm) from the collision hulls at the
    grasp frame's arm pose; measured here on the exact mesh at the closure's first frame, a few frames earlier
    on the approach. Where the bounds are wider than the aims, a measured case sets them: the mug's index finger
    sits in the handle's opening, where the hulls leave at most 13.3 mm (14.3 mm here); the potted meat can's
    ring finger is 25.5 mm off; the mug's thumb proximal phalanx stays 5.9 mm off with THJ1 and THJ2 at their
    limits."""
    ref = retargeted[task]
    pre = _clearances_by_trimesh(ref, ref.closure_start, E.TASKS[task])
    grasp = _clearances_by_trimesh(ref, ref.grasp_step, E.TASKS[task])
    for n in ("C_ffdistal", "C_mfdistal", "C_rfdistal", "C_lfdistal"):
        assert pre[n] > 0.012 and (pre[n] < 0.026 or grasp[n] > 0.025), f"{n}: {pre[n] * 1e3:.1f} mm in the pre-shape"
    assert pre["C_thdistal"] > 0.012 or grasp["C_thdistal"] > 0.012, pre
    assert min(pre["C_thproximal"], pre["C_thmiddle"]) > 0.005, pre
    tips = ("C_thdistal", "C_ffdistal", "C_mfdistal", "C_rfdistal", "C_lfdistal")
    assert all(grasp[n] < 0.003 for n in tips), grasp
    assert min(grasp.values()) > -0.002, grasp


def test_staged_closure_moves_all_fingers_together(retargeted, cache_dir):
    """Within the closure window every finger joint is the same fraction of the way from the pre-shape to the
    grasp, except in frames where the linear path would press a phalanx deeper than the contact targets and the
    penetration limit moved it out (`closure.limit_penetration`: then a phalanx sits at that floor, MuJoCo's
    measure, and the fractions stay within 0.05 of the schedule; at most half the window's frames over all
    tasks); the window is 4-12 frames and the fingers are the pre-shape before it."""
    from dhoi_bench.retarget import constants as C
    from dhoi_bench.retarget.adroit import hand_object_model
    from dhoi_bench.retarget.closure import Clearances, ClosureConfig

    floor = ClosureConfig().contact_depth - ClosureConfig().contact_band
    fingers = [C.ADROIT_JOINTS.index(n) for n in C.FINGER_JOINTS]
    limited = 0
    for task, ref in retargeted.items():
        s, g = ref.closure_start, ref.grasp_step
        assert 4 <= g - s <= 12, task
        q_pre, q_g = ref.robot_qpos[s, fingers], ref.robot_qpos[g, fingers]
        moving = np.abs(q_g - q_pre) > 1e-3
        cl = None
        for t in range(s, g + 1):
            frac = (ref.robot_qpos[t, fingers] - q_pre)[moving] / (q_g - q_pre)[moving]
            if np.allclose(frac, (t - s) / (g - s), atol=1e-9):
                continue
            if cl is None:
                cl = Clearances(hand_object_model(_collision_parts(task, ref, cache_dir)))
            depth = cl.at(ref.robot_qpos[t], ref.object_pose[t])[0].min()
            assert abs(depth - floor) < 2.5e-4, (task, t, depth)
            np.testing.assert_allclose(frac, (t - s) / (g - s), atol=0.05)
            limited += 1
        np.testing.assert_allclose(ref.robot_qpos[:s, fingers], np.repeat(q_pre[None], s, 0), atol=1e-12)
    assert limited < sum(r.grasp_step - r.closure_start for r in retargeted.values()) / 2, limited


def _collision_parts(task: str, ref, cache_dir) -> list:
    """The task object's collision geometry in the reference's (possibly mirrored) table frame."""
    from dhoi_bench.core.world.objects import load_object
    from dhoi_bench.envs.scene import CoacdConfig, convex_decomposition

    parts = convex_decomposition(load_object(E.TASKS[task]), E.TASKS[task], CoacdConfig(), cache_dir)
    if ref.object_mirrored:
        parts = [(v * np.array([-1.0, 1.0, 1.0]), f[:, ::-1].copy()) for v, f in parts]
    return parts


def test_closure_changes_the_cache_key_and_old_files_load(tmp_path, references):
    """The pipeline version and the closure settings are in the config hash (stale cached references are not
    reused); a format-1 file (before the staged closure and the realizability report) still loads, without
    a closure window or report, and an env runs on it."""
    from dhoi_bench.retarget.reference import PIPELINE_VERSION, RetargetConfig, RobotReference

    assert PIPELINE_VERSION >= 2
    assert RetargetConfig().hash() != RetargetConfig(closure=None).hash()
    ref = references["relocate_mug"]
    path = tmp_path / "v1.npz"
    ref.save(path)
    with np.load(path) as z:
        old = {k: z[k] for k in z.files if k not in ("closure_start", "grasp_step", "realizability")}
    old["format_version"] = np.array(1)
    np.savez(path, **old)
    back = RobotReference.load(path)
    assert back.closure_start is None and back.grasp_step is None and back.realizability is None
    np.testing.assert_array_equal(back.robot_qpos, ref.robot_qpos)
    env = E.RelocateEnv(back, "025_mug")
    env.reset(seed=0)
    env.step(np.zeros(30))


# ----------------------------------------------------------------------------------- D: realizability report
def test_realizability_report_stored_and_catches_an_unreachable_reference(tmp_path):
    """An exactly reachable robot clip reports sub-mm fingertip FK error and no coupling violation; the same clip
    with its fingers stretched 1.6x about the palm (out of reach) and the box moved away from the hand is
    flagged (fingertip error and no fingertip in contact); the report survives save/load."""
    import trimesh

    from dhoi_bench.retarget import adroit as A
    from dhoi_bench.retarget import constants as C
    from dhoi_bench.retarget import mapping as M
    from dhoi_bench.retarget import reference as R
    from dhoi_bench.retarget import synthetic as S

    model, _ = A.hand_model()
    q = S.smooth_trajectory(model, 30, 3, 0.4, np.random.default_rng(4))
    kp = A.robot_keypoints21(model, q)
    grasp = A.forward_sites(model, q, A.site_ids(model, [C.PALM_SITE]))[:, 0]
    pose = np.tile(np.eye(4), (30, 1, 1))
    pose[:, :3, 3] = grasp[20]
    box = trimesh.creation.box((0.04, 0.04, 0.04))
    cfg = R.RetargetConfig(mapping=M.MappingConfig(scale=1.0, place_on_table=False), closure=None)
    world = M.FrameInfo("world", np.array([0.0, 0.0, -9.81]))
    good = R.retarget_trajectory(kp, pose, "right", world, box, 30.0, cfg).realizability
    assert good.tip_error_median_mm < 1.0 and good.coupling_violation_rad < 0.05
    _, c = M.hand_frame(kp, M.Correspondence().frame_keypoints, 0.5)
    far = c[:, None] + 1.6 * (kp - c[:, None])
    away = pose.copy()
    away[:, :3, 3] += [0.0, 0.0, 0.5]
    bad_ref = R.retarget_trajectory(far, away, "right", world, box, 30.0, cfg)
    bad = bad_ref.realizability
    assert {"tip_error_median_mm", "tips_in_contact"} <= set(bad.violations()), bad
    bad_ref.save(tmp_path / "bad.npz")
    assert R.RobotReference.load(tmp_path / "bad.npz").realizability == bad


def test_builtin_references_are_realizable(references):
    """Every built-in GT reference: median fingertip FK error under 5 mm, penetration under the documented limit
    (`realizability.LIMITS`, 2 mm; measured 1.2-1.9 mm after the refinement), coupling under 0.05 rad, at least 2
    fingertips touching at the grasp frame."""
    from dhoi_bench.retarget.realizability import LIMITS

    for task, ref in references.items():
        rep = ref.realizability
        assert rep is not None and rep.tip_error_median_mm < 5.0, (task, rep)
        assert rep.penetration_max_mm < LIMITS["penetration_max_mm"], (task, rep)
        assert rep.coupling_violation_rad < 0.05 and rep.tips_in_contact >= 2, (task, rep)


@pytest.mark.parametrize("task", ["relocate_cracker_box", "relocate_sugar_box"])
def test_contact_targets_lie_on_the_surface_and_clearances_match_an_exact_oracle(task, retargeted, cache_dir):
    """On the two box grasps (convex objects: the collision hull is the mesh), every distal phalanx at the grasp
    frame is a contact target and lies at the targets' depth, 1 mm inside, within 0.75 mm (band 0.25 + solver
    tolerance 0.25 + 0.25 for the oracle's 9 axis samples), measured independently by trimesh's signed distance
    to the exact mesh (measured: 0.51-1.26 mm inside); and the solver's clearances (MuJoCo's contact distances)
    agree with that oracle within 0.3 mm on every phalanx in the pre-shape, where they are 5-30 mm."""
    from dhoi_bench.retarget.adroit import hand_object_model
    from dhoi_bench.retarget.closure import CLEARANCE_GEOMS, Clearances, ClosureConfig, DISTAL_GEOMS

    ref = retargeted[task]
    grasp = _clearances_by_trimesh(ref, ref.grasp_step, E.TASKS[task])
    for n in DISTAL_GEOMS:
        assert abs(grasp[n] - ClosureConfig().contact_depth) <= 7.5e-4, (n, grasp[n])
    cl = Clearances(hand_object_model(_collision_parts(task, ref, cache_dir)))
    s = ref.closure_start
    got = cl.at(ref.robot_qpos[s], ref.object_pose[s])[0]
    oracle = _clearances_by_trimesh(ref, s, E.TASKS[task])
    for k, n in enumerate(CLEARANCE_GEOMS):
        if oracle[n] < 0.04:  # MuJoCo reports pairs within its 5 cm margin
            assert abs(got[k] - oracle[n]) < 3e-4, (n, got[k], oracle[n])
