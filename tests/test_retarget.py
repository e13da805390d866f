"""Tests of dhoi_bench.retarget: Adroit model, mapping, mink IK, RobotReference.

Independent references: MuJoCo forward kinematics on a fresh MjData (mj_forward), the robot's own
configurations as ground truth for the round trip, scipy Rotation for frames, hand-computed placements.
"""
from __future__ import annotations

import warnings

import mujoco
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from dhoi_bench.core.errors import DhoiError, ShapeError, ValidationError
from dhoi_bench.retarget import adroit as A
from dhoi_bench.retarget import constants as C
from dhoi_bench.retarget import ik as I
from dhoi_bench.retarget import mapping as M
from dhoi_bench.retarget import reference as R
from dhoi_bench.retarget import synthetic as S

warnings.filterwarnings("ignore", message=".*reward functions were updated.*")

GRAVITY = np.array([0.0, 0.0, -9.81])
FPS = 30.0


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return A.hand_model()[0]


@pytest.fixture(scope="module")
def clip(model):
    """A smooth, exactly reachable 90-frame clip with a 4 cm box at frame 60's grasp centre."""
    rng = np.random.default_rng(1)
    q = S.smooth_trajectory(model, 90, 4, 0.5, rng)
    kp = A.robot_keypoints21(model, q)
    grasp = A.forward_sites(model, q, A.site_ids(model, [C.PALM_SITE]))[:, 0]
    pose = np.tile(np.eye(4), (90, 1, 1))
    pose[:, :3, 3] = grasp[60]
    return q, kp, pose, trimesh.creation.box((0.04, 0.04, 0.04))


IDENTITY_CFG = R.RetargetConfig(mapping=M.MappingConfig(scale=1.0, place_on_table=False), closure=None)
WORLD = M.FrameInfo("world", GRAVITY)


def test_model_names_and_order(model):
    assert model.nq == model.nv == C.N_JOINTS == 30
    assert [model.joint(i).name for i in range(model.njnt)] == list(C.ADROIT_JOINTS)
    assert len(C.FINGER_JOINTS) == 22
    A.site_ids(model, C.ROBOT_KEYPOINT_SITES)  # raises if a site is missing
    assert "include" not in A.hand_mjcf()
    for name in C.NON_HAND_BODIES:
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) == -1


def test_object_mesh_is_in_metres():
    ho = A.hand_object_model([(trimesh.creation.box((0.04, 0.06, 0.1)).vertices, trimesh.creation.box((0.04, 0.06, 0.1)).faces)])
    assert 'scale="1 1 1"' in ho.xml
    g = ho.object_geom_ids[0]
    # half extents of the compiled geom's bounding box (would be 1000x smaller with the default 0.001 scale)
    np.testing.assert_allclose(np.sort(ho.model.geom_aabb[g, 3:]), [0.02, 0.03, 0.05], atol=1e-6)


def test_robot_frame_mapping_is_identity_on_robot_keypoints(model):
    """The keypoint-estimated palm target of the robot's own keypoints is the palm pose from MuJoCo FK."""
    rng = np.random.default_rng(0)
    q = S.random_configurations(model, 8, 0.8, rng)
    kp = A.robot_keypoints21(model, q)
    corr = M.Correspondence()
    tg = M.ik_targets(kp, M.RobotHandGeometry.from_model(model, corr), corr, 1.0)
    d = mujoco.MjData(model)
    for t in range(len(q)):
        d.qpos[:] = q[t]
        mujoco.mj_forward(model, d)
        np.testing.assert_allclose(tg.palm_pose[t, :3, :3], d.body("palm").xmat.reshape(3, 3), atol=1e-9)
        np.testing.assert_allclose(tg.palm_pose[t, :3, 3], d.body("palm").xpos, atol=1e-9)


def test_round_trip_single_frames(model):
    """Random configurations near mid-range, each solved from mid-range, are recovered to < 1 mm."""
    rng = np.random.default_rng(2)
    q = S.random_configurations(model, 10, 0.4, rng)
    kp = A.robot_keypoints21(model, q)
    corr = M.Correspondence()
    geo = M.RobotHandGeometry.from_model(model, corr)
    sids = A.site_ids(model, [p.site for p in corr.pairs])
    for t in range(len(q)):
        tg = M.ik_targets(kp[t : t + 1], geo, corr, 1.0)
        qs = I.solve_ik(model, tg, FPS, I.IKConfig())
        err = np.linalg.norm(A.forward_sites(model, qs, sids) - tg.positions, axis=-1)
        assert err.max() < 1e-3, f"config {t}: max keypoint error {err.max() * 1e3:.2f} mm"


def test_round_trip_trajectory_and_velocity_bound(model, clip):
    q, kp, pose, box = clip
    ref = R.retarget_trajectory(kp, pose, "right", WORLD, box, FPS, IDENTITY_CFG)
    idx = list(C.KP_TIPS) + list(C.KP_DISTALS)
    sids = A.site_ids(model, list(C.TIP_SITES) + [A.keypoint_site_name(k) for k in C.KP_DISTALS])
    err = np.linalg.norm(A.forward_sites(model, ref.robot_qpos, sids) - kp[:, idx], axis=-1)
    assert err.max() < 1e-3
    step = IDENTITY_CFG.ik.max_step(FPS)
    assert np.all(np.abs(np.diff(ref.robot_qpos, axis=0)) <= step + 1e-9)


def test_velocity_limit_is_active_and_respected(model):
    """A fast clip with a tight limit: the bound holds and is reached (the check is not vacuous)."""
    rng = np.random.default_rng(3)
    q = S.smooth_trajectory(model, 30, 6, 0.5, rng)
    kp = A.robot_keypoints21(model, q)
    corr = M.Correspondence()
    tg = M.ik_targets(kp, M.RobotHandGeometry.from_model(model, corr), corr, 1.0)
    cfg = I.IKConfig(max_finger_velocity=2.0, max_arm_rot_velocity=1.0, max_slide_velocity=0.2, max_wrist_velocity=2.0)
    qs = I.solve_ik(model, tg, FPS, cfg)
    dq = np.abs(np.diff(qs, axis=0))
    step = cfg.max_step(FPS)
    assert np.all(dq <= step + 1e-9)
    assert np.any(dq >= 0.99 * step)


def test_robot_keypoints_are_fk_of_qpos(model, clip):
    q, kp, pose, box = clip
    ref = R.retarget_trajectory(kp, pose, "right", WORLD, box, FPS, IDENTITY_CFG)
    d = mujoco.MjData(model)
    for t in range(0, ref.num_frames, 7):
        d.qpos[:] = ref.robot_qpos[t]
        mujoco.mj_forward(model, d)
        fk = np.stack([d.site(n).xpos for n in C.ROBOT_KEYPOINT_SITES])
        np.testing.assert_allclose(ref.robot_keypoints[t], fk, atol=1e-12)


def test_pregrasp_from_contacts(model, clip):
    q, kp, pose, box = clip
    ref = R.retarget_trajectory(kp, pose, "right", WORLD, box, FPS, IDENTITY_CFG)
    assert ref.contact[60]  # the box sits at frame 60's grasp centre, 4 cm box vs the 5 cm palm offset
    first = int(np.argmax(ref.contact))
    assert ref.pregrasp_step == first - 1 and not ref.contact[: first].any()
    far = pose.copy()
    far[:, :3, 3] += [0.0, 0.0, 2.0]
    ref_far = R.retarget_trajectory(kp, far, "right", WORLD, box, FPS, IDENTITY_CFG)
    assert not ref_far.contact.any() and ref_far.pregrasp_step == ref_far.num_frames - 1


def test_save_load_round_trip(tmp_path, model, clip):
    q, kp, pose, box = clip
    ref = R.retarget_trajectory(kp[:20], pose[:20], "right", WORLD, box, FPS, IDENTITY_CFG, source="syn", clip_id="c7")
    ref.save(tmp_path / "ref.npz")
    back = R.RobotReference.load(tmp_path / "ref.npz")
    for f in ("robot_qpos", "robot_keypoints", "object_pose", "contact", "table_from_clip"):
        np.testing.assert_array_equal(getattr(back, f), getattr(ref, f))
    for f in ("pregrasp_step", "fps", "object_mirrored", "scale", "source", "clip_id", "config_hash"):
        assert getattr(back, f) == getattr(ref, f)
    assert ref.config_hash == IDENTITY_CFG.hash() != R.RetargetConfig().hash()


def test_clear_errors(clip):
    q, kp, pose, box = clip
    bad = kp.copy()
    bad[5, 3, 1] = np.nan
    with pytest.raises(ValidationError, match="NaN"):
        R.retarget_trajectory(bad, pose, "right", WORLD, box, FPS)
    with pytest.raises(ValidationError, match="object_pose is None"):
        R.retarget_trajectory(kp, None, "right", WORLD, box, FPS)
    with pytest.raises(ValidationError, match="object_mesh is None"):
        R.retarget_trajectory(kp, pose, "right", WORLD, None, FPS)
    with pytest.raises(ShapeError, match=r"expected \(T>=1, 21, 3\)"):
        R.retarget_trajectory(kp[:, :20], pose, "right", WORLD, box, FPS)
    with pytest.raises(ShapeError, match="object_pose"):
        R.retarget_trajectory(kp, pose[:-1], "right", WORLD, box, FPS)
    mm = trimesh.creation.box((40.0, 40.0, 40.0))
    with pytest.raises(ValidationError, match="millimetres"):
        R.retarget_trajectory(kp, pose, "right", WORLD, mm, FPS)
    with pytest.raises(DhoiError):
        I.IKConfig(iters_per_frame=0)
    with pytest.raises(DhoiError):
        M.FrameInfo("world", np.zeros(3))


def test_mirror_twice_is_identity(clip):
    _, kp, pose, _ = clip
    pose = pose.copy()
    pose[:, :3, :3] = Rotation.random(len(pose), random_state=4).as_matrix()
    kp1, pose1 = M.mirror_clip(kp, pose, plane_x=0.03)
    assert not np.allclose(kp1, kp)
    np.testing.assert_allclose(np.linalg.det(pose1[:, :3, :3]), 1.0)
    kp2, pose2 = M.mirror_clip(kp1, pose1, plane_x=0.03)
    np.testing.assert_allclose(kp2, kp, atol=1e-15)
    np.testing.assert_allclose(pose2, pose, atol=1e-15)


def test_table_frame_placement_and_invariance(clip):
    """A camera-frame copy (random rotation, gravity in the camera frame) gives the same reference as the world
    clip; the object starts at (-0.06, 0) with its lowest point on the table; a mirrored left clip of the same
    motion retargets to the same robot motion (symmetric box). The mapping is under test: no staged closure."""
    _, kp, pose, box = clip
    kp, pose = kp[:25], pose[:25]
    cfg = R.RetargetConfig(closure=None)
    ref = R.retarget_trajectory(kp, pose, "right", WORLD, box, FPS, cfg)
    np.testing.assert_allclose(ref.object_pose[0, :2, 3], [-0.06, 0.0], atol=1e-12)
    verts0 = box.vertices @ ref.object_pose[0, :3, :3].T + ref.object_pose[0, :3, 3]
    assert abs(verts0[:, 2].min()) < 1e-12
    # the default yaw: the forearm (middle MCP -> wrist) at the grasp frame points to -y, where the Adroit's is
    g = M.grasp_frame(kp, pose, np.asarray(box.vertices))
    A_ = ref.table_from_clip
    fore = A_[:3, :3] @ (kp[g, C.KP_WRIST] - kp[g, C.KP_MIDDLE_MCP])
    np.testing.assert_allclose(fore[:2] / np.linalg.norm(fore[:2]), [0.0, -1.0], atol=1e-9)
    ref_app = R.retarget_trajectory(kp, pose, "right", WORLD, box, FPS,
                                    R.RetargetConfig(mapping=M.MappingConfig(yaw_mode="approach"), closure=None))
    wrist = ref_app.table_from_clip[:3, :3] @ kp[0, C.KP_WRIST] + ref_app.table_from_clip[:3, 3]
    assert abs(wrist[0] + 0.06) < 1e-9 and wrist[1] < 0  # "approach": the hand approaches from -y
    R_cam = Rotation.from_euler("xyz", [0.7, -1.1, 2.0]).as_matrix()
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3], T_world_cam[:3, 3] = R_cam, [0.1, -0.4, 0.9]
    kp_cam = (kp - T_world_cam[:3, 3]) @ R_cam
    pose_cam = np.linalg.inv(T_world_cam) @ pose
    ref_cam = R.retarget_trajectory(kp_cam, pose_cam, "right", M.FrameInfo("camera", R_cam.T @ GRAVITY), box, FPS, cfg)
    np.testing.assert_allclose(ref_cam.robot_qpos, ref.robot_qpos, atol=1e-6)
    np.testing.assert_allclose(ref_cam.object_pose, ref.object_pose, atol=1e-9)
    ref_ext = R.retarget_trajectory(kp_cam, pose_cam, "right", M.FrameInfo("camera", R_cam.T @ GRAVITY, T_world_cam), box, FPS, cfg)
    np.testing.assert_allclose(ref_ext.robot_qpos, ref.robot_qpos, atol=1e-6)
    kp_l, pose_l = M.mirror_clip(kp, pose)
    ref_l = R.retarget_trajectory(kp_l, pose_l, "left", WORLD, box, FPS, cfg)
    assert ref_l.object_mirrored and not ref.object_mirrored
    np.testing.assert_allclose(ref_l.robot_qpos, ref.robot_qpos, atol=1e-6)
    np.testing.assert_array_equal(ref_l.contact, ref.contact)


def test_scale_from_bone_lengths(model):
    rng = np.random.default_rng(5)
    kp = A.robot_keypoints21(model, S.random_configurations(model, 5, 0.3, rng))
    small = kp[:, :1] + 0.8 * (kp - kp[:, :1])  # a hand 0.8x the robot's, scaled about the wrist
    geo = M.RobotHandGeometry.from_model(model, M.Correspondence())
    assert M.human_to_robot_scale(small, geo, M.MappingConfig()) == pytest.approx(1.25, rel=1e-9)
    assert M.human_to_robot_scale(small, geo, M.MappingConfig(scale=1.1)) == 1.1
    # a hand shrunk about its palm centre is scaled back exactly onto the robot's own keypoints
    corr = M.Correspondence()
    _, c = M.hand_frame(kp, corr.frame_keypoints, corr.palm_alpha)
    small = c[:, None] + 0.8 * (kp - c[:, None])
    np.testing.assert_allclose(M.ik_targets(small, geo, corr, 1.25).positions, M.ik_targets(kp, geo, corr, 1.0).positions, atol=1e-12)


@pytest.mark.parametrize("side", ["right", "left"])
def test_hoi_trajectory_glue(model, side):
    """A bundled-MANO reach towards a box, palm down: runs end to end, palm faces the table, tips follow."""
    traj_mod = pytest.importorskip("dhoi_bench.core.trajectory")
    mano = pytest.importorskip("dhoi_bench.core.hand.mano")
    T = 40
    s = np.linspace(0.0, 1.0, T)[:, None]
    R_down = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # bundled hand: palm -y -> -z, fingers +x
    if side == "left":
        R_down = np.diag([-1.0, 1.0, 1.0]) @ R_down @ np.diag([-1.0, 1.0, 1.0])  # fingers -x for the mirror hand
    rot = np.tile(np.eye(3), (T, 16, 1, 1))
    rot[:, 0] = R_down
    sign = 1.0 if side == "right" else -1.0
    trans = np.concatenate([sign * (-0.30 + 0.12 * s), 0 * s, 0.16 - 0.04 * s], axis=1)
    traj = traj_mod.HOITrajectory(
        hand_rotmats=rot, hand_trans=trans, betas=np.zeros(10), side=side, obj_rotmat=np.tile(np.eye(3), (T, 1, 1)),
        obj_trans=np.tile([0.0, 0.0, 0.025], (T, 1)), object_name="036_wood_block", fps=30.0, clip_id=f"reach_{side}",
    )
    box = trimesh.creation.box((0.05, 0.05, 0.05))
    ref = R.retarget_hoi_trajectory(traj, box, source="unit")
    assert ref.object_mirrored == (side == "left") and ref.clip_id == f"reach_{side}"
    assert 0.8 < ref.scale < 1.3
    np.testing.assert_allclose(ref.object_pose[:, 2, 3], 0.025, atol=1e-9)  # box resting on the table
    d = mujoco.MjData(model)
    for t in range(0, T, 5):
        d.qpos[:] = ref.robot_qpos[t]
        mujoco.mj_kinematics(model, d)
        assert d.body("palm").xmat.reshape(3, 3)[2, 1] > 0.8  # the back of the palm (+y) points up
    # tips follow the scaled MANO tips (not exactly reachable: different hand kinematics)
    torch = pytest.importorskip("torch")
    kp = mano.ManoLayer(mano.load_mano(side=side)).forward_rotmats(
        torch.as_tensor(rot), torch.zeros(T, 10, dtype=torch.float64), torch.as_tensor(trans)).joints.numpy()
    corr = M.Correspondence()
    tg = M.ik_targets(M.TableTransform(ref.table_from_clip, ref.object_mirrored).points(kp),
                      M.RobotHandGeometry.from_model(model, corr), corr, ref.scale)
    tip_err = np.linalg.norm(ref.robot_keypoints[:, 1:] - tg.positions[:, :5], axis=-1)
    print(f"{side}: scale {ref.scale:.3f}, median tip error {np.median(tip_err) * 1e3:.1f} mm, pregrasp {ref.pregrasp_step}")
    assert np.median(tip_err) < 0.02, f"median tip error {np.median(tip_err) * 1e3:.1f} mm"
    if side == "right":  # frames an estimator missed hold filled values and are retargeted as they are
        valid = np.ones(T, dtype=bool)
        valid[10:14] = False
        ref_missed = R.retarget_hoi_trajectory(traj.replace(valid=valid), box, source="unit")
        np.testing.assert_array_equal(ref_missed.robot_qpos, ref.robot_qpos)


@pytest.mark.parametrize("obj,subject,index", [("025_mug", 3, 4), ("004_sugar_box", 4, 9),
                                               ("005_tomato_soup_can", 2, 14), ("025_mug", 2, 2)])
def test_builtin_ground_truth_clips_fingertip_error(model, obj, subject, index):
    """Built-in GT clips (the last one is a left hand): median scaled fingertip error of the IK under 10 mm (without
    the staged closure, which opens and closes the fingers on purpose: tests/test_executable_references.py)."""
    import torch

    from dhoi_bench.core.hand import mano
    from dhoi_bench.core.world.objects import load_object
    from dhoi_bench.core.world.synth import SynthConfig, make_camera_rig, make_sequence, sequence_to_trajectory

    cfg = SynthConfig()
    layers = {s: mano.ManoLayer(mano.load_mano(side=s)).double() for s in ("right", "left")}
    cams = make_camera_rig(cfg, np.random.default_rng(0))
    traj = sequence_to_trajectory(make_sequence(cfg, layers.__getitem__, subject, index, obj, cams))
    ref = R.retarget_hoi_trajectory(traj, load_object(obj), R.RetargetConfig(closure=None), source="gt")
    T = traj.num_frames
    kp = layers[traj.side].forward_rotmats(torch.as_tensor(traj.hand_rotmats), torch.as_tensor(traj.betas).expand(T, 10),
                                           torch.as_tensor(traj.hand_trans)).joints.numpy()
    corr = M.Correspondence()
    tg = M.ik_targets(M.TableTransform(ref.table_from_clip, ref.object_mirrored).points(kp),
                      M.RobotHandGeometry.from_model(model, corr), corr, ref.scale)
    tip_err = np.linalg.norm(ref.robot_keypoints[:, 1:] - tg.positions[:, :5], axis=-1)
    print(f"{obj} ({traj.side}): median fingertip error {np.median(tip_err) * 1e3:.1f} mm")
    assert np.median(tip_err) < 0.010, f"median fingertip error {np.median(tip_err) * 1e3:.1f} mm"
