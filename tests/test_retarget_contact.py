"""Contact labelling of the retargeting (`retarget.reference.contact_replay`, `RobotReference.contact`,
`pregrasp_step`) on a fixture whose contact frames are known by construction.

Fixture: the Adroit hand at a fixed pose with straight fingers, and a 12 x 12 x 6 mm box whose large face is held
perpendicular to the index distal capsule's axis, `s` [m] beyond the capsule's end (the apex: centre + (half
length + radius) along the axis). The capsule-box signed distance is then exactly `s`; `mj_geomDistance` confirms
it and that no other hand geom is nearer. `RetargetConfig.contact_distance` is documented as "a hand geom touches
the object when their signed distance is <= this [m]" (default 0).
"""
from __future__ import annotations

import mujoco
import numpy as np
import pytest
import trimesh

from dhoi_bench.retarget import adroit as A
from dhoi_bench.retarget import constants as C
from dhoi_bench.retarget import mapping as M
from dhoi_bench.retarget import reference as R

TIP_GEOM, TIP_SITE = "C_ffdistal", "S_fftip"
BOX = trimesh.creation.box((0.012, 0.012, 0.006))
PARTS = [(np.asarray(BOX.vertices, dtype=np.float64), np.asarray(BOX.faces, dtype=np.int64))]
MM = 1e-3


@pytest.fixture(scope="module")
def hand():
    """(model, qpos (30,), T_world_box(s) -> (4, 4)): the pose of the box at signed distance s from the tip."""
    model, _ = A.hand_model()
    q = A.mid_range_qpos(model)
    q[[C.ADROIT_JOINTS.index(n) for n in C.FINGER_JOINTS]] = 0.0  # straight fingers: the index tip leads
    d = mujoco.MjData(model)
    d.qpos[:] = q
    mujoco.mj_kinematics(model, d)
    g = model.geom(TIP_GEOM).id
    assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
    radius, half = model.geom_size[g, :2]
    axis = d.geom_xmat[g].reshape(3, 3)[:, 2]
    if np.dot(d.site(TIP_SITE).xpos - d.geom_xpos[g], axis) < 0:
        axis = -axis  # the end of the capsule towards the fingertip site
    apex = d.geom_xpos[g] + (half + radius) * axis
    x = np.cross(axis, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R_box = np.stack([x, np.cross(axis, x), axis], axis=1)  # box z (its 6 mm side) along the capsule axis

    def pose(s: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = R_box
        T[:3, 3] = apex + (s + 0.003) * axis  # the box's near face (z = -3 mm) at distance s from the apex
        return T

    return model, q, pose


def signed_distances(q: np.ndarray, T_box: np.ndarray) -> dict[str, float]:
    """Oracle: signed distance of every colliding hand geom to the box (mj_geomDistance, no contact filter)."""
    ho = A.hand_object_model(PARTS)
    m, d = ho.model, mujoco.MjData(ho.model)
    d.qpos[: C.N_JOINTS] = q
    d.mocap_pos[ho.mocap_id] = T_box[:3, 3]
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, T_box[:3, :3].ravel())
    d.mocap_quat[ho.mocap_id] = quat
    mujoco.mj_kinematics(m, d)
    obj = int(ho.object_geom_ids[0])
    return {m.geom(g).name: mujoco.mj_geomDistance(m, d, g, obj, 0.05, None)
            for g in range(m.ngeom) if g != obj and (m.geom_contype[g] or m.geom_conaffinity[g])}


def frames(hand, gaps_mm) -> tuple[np.ndarray, np.ndarray]:
    _, q, pose = hand
    return np.tile(q, (len(gaps_mm), 1)), np.stack([pose(s * MM) for s in gaps_mm])


def test_fixture_distance_is_the_constructed_gap(hand):
    _, q, pose = hand
    for s in sorted(set(GAPS_MM) | {6.0, -3.0, -1.0, 0.2, 0.6}):
        dist = signed_distances(q, pose(s * MM))
        nearest = min(dist, key=dist.get)
        assert nearest == TIP_GEOM and dist[TIP_GEOM] == pytest.approx(s * MM, abs=1e-6)
        assert sorted(dist.values())[1] > 0.008  # every other hand geom stays > 8 mm away: only the tip can touch


def test_default_contact_needs_touch_or_penetration(hand):
    """Default contact_distance 0: 0.3 mm apart is no contact although MuJoCo reports that pair (inside its
    0.5 mm geom margin); 0.3 mm deep is. A slack of 1 cm would label the first three frames too."""
    gaps = [6.0, 2.0, 0.3, -0.3, -2.0]
    q, poses = frames(hand, gaps)
    assert R.RetargetConfig().contact_distance == 0.0
    np.testing.assert_array_equal(R.contact_replay(q, poses, PARTS), [False, False, False, True, True])
    np.testing.assert_array_equal(R.contact_replay(q, poses, PARTS, R.RetargetConfig().contact_distance),
                                  [False, False, False, True, True])


@pytest.mark.parametrize("contact_distance", [-2.0 * MM, -0.5 * MM, 0.4 * MM])
def test_contact_at_half_and_not_at_one_and_a_half_contact_distance(hand, contact_distance):
    """Signed distance 0.5 x and 1.5 x contact_distance: for a negative (penetration) threshold 1.5 x is the
    deeper one and is the contact; for a positive one 0.5 x is."""
    q, poses = frames(hand, [0.5 * contact_distance / MM, 1.5 * contact_distance / MM])
    got = R.contact_replay(q, poses, PARTS, contact_distance)
    np.testing.assert_array_equal(got, [contact_distance > 0, contact_distance < 0])


@pytest.mark.parametrize("contact_distance", [4.0 * MM])
def test_contact_distance_above_the_geom_margin(hand, contact_distance):
    q, poses = frames(hand, [0.5 * contact_distance / MM, 1.5 * contact_distance / MM])
    np.testing.assert_array_equal(R.contact_replay(q, poses, PARTS, contact_distance), [True, False])


#: the box approaches, presses 2 mm into the tip and withdraws; contact (default) only where the gap is <= 0
GAPS_MM = [12.0, 8.0, 5.0, 2.0, 0.3, -0.3, -2.0, -0.3, 0.3, 3.0]
FIRST_CONTACT = 5


@pytest.mark.parametrize("contact_distance_mm,first,last", [(0.0, FIRST_CONTACT, 7), (-1.0, 6, 6)])
def test_retarget_trajectory_contact_frames_and_pregrasp(hand, monkeypatch, contact_distance_mm, first, last):
    """Through the whole `retarget_trajectory` (IK replaced by the exact joint trajectory, identity placement, no
    staged closure so the joints stay as constructed): `contact` is True exactly on the frames within
    contact_distance and `pregrasp_step` is the frame before the first one."""
    model, _, _ = hand
    q, poses = frames(hand, GAPS_MM)
    monkeypatch.setattr(R, "solve_ik", lambda *args, **kwargs: q.copy())
    cfg = R.RetargetConfig(mapping=M.MappingConfig(scale=1.0, place_on_table=False),
                           contact_distance=contact_distance_mm * MM, closure=None)
    ref = R.retarget_trajectory(A.robot_keypoints21(model, q), poses, "right", M.FrameInfo("world", [0.0, 0.0, -9.81]),
                                BOX, 30.0, cfg)
    np.testing.assert_allclose(ref.table_from_clip, np.eye(4), atol=1e-12)  # the constructed gaps hold in the table frame
    np.testing.assert_allclose(ref.object_pose, poses, atol=1e-12)
    expected = np.zeros(len(GAPS_MM), dtype=bool)
    expected[first: last + 1] = True
    np.testing.assert_array_equal(ref.contact, expected)
    assert ref.pregrasp_step == first - 1


def test_retarget_trajectory_default_config_labels_the_constructed_frames(hand, monkeypatch):
    model, _, _ = hand
    q, poses = frames(hand, GAPS_MM)
    monkeypatch.setattr(R, "solve_ik", lambda *args, **kwargs: q.copy())
    cfg = R.RetargetConfig(mapping=M.MappingConfig(scale=1.0, place_on_table=False), closure=None)  # default distance
    ref = R.retarget_trajectory(A.robot_keypoints21(model, q), poses, "right", M.FrameInfo("world", [0.0, 0.0, -9.81]),
                                BOX, 30.0, cfg)
    np.testing.assert_array_equal(np.nonzero(ref.contact)[0], [5, 6, 7])
    assert ref.pregrasp_step == FIRST_CONTACT - 1


def test_retarget_trajectory_with_staged_closure_labels_the_returned_joints(hand, monkeypatch):
    """With the default staged closure the fingers move after the IK; the labels must be those of the returned
    `robot_qpos` (oracle: some hand geom at signed distance <= 0 from the box, by mj_geomDistance)."""
    model, _, _ = hand
    q, poses = frames(hand, GAPS_MM)
    monkeypatch.setattr(R, "solve_ik", lambda *args, **kwargs: q.copy())
    cfg = R.RetargetConfig(mapping=M.MappingConfig(scale=1.0, place_on_table=False))
    ref = R.retarget_trajectory(A.robot_keypoints21(model, q), poses, "right", M.FrameInfo("world", [0.0, 0.0, -9.81]),
                                BOX, 30.0, cfg)
    oracle = np.array([min(signed_distances(ref.robot_qpos[t], poses[t]).values()) <= 0.0 for t in range(len(poses))])
    np.testing.assert_array_equal(ref.contact, oracle)
    assert oracle.any()
    first = int(np.argmax(oracle))
    assert ref.pregrasp_step == first - 1
