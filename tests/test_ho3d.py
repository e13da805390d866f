"""HO3D-v2 loader against fixtures written here in the real layout (latin1-readable protocol-2 pickles)."""
from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

from dhoi_bench.core.data.ho3d import HO3D, HO3D_DEPTH_SCALE, read_meta, rigid_transform_mano
from dhoi_bench.core.errors import FormatError, MissingFileError
from dhoi_bench.core.hand.mano import KEYPOINT21_FROM_MANO, ManoLayer, load_mano

GL_TO_CV = np.diag([1.0, -1.0, -1.0])
K = np.array([[614.6, 0.0, 312.3], [0.0, 614.9, 238.5], [0.0, 0.0, 1.0]])
N_FRAMES = 4


@pytest.fixture(scope="module")
def layer():
    return ManoLayer(load_mano(None, "right"), tip_convention="ho3d")


def _mano_joints(layer, go, pose45, beta, trans):
    """(N, 21, 3) common-order joints of full axis-angle MANO parameters (flat_hand_mean=True)."""
    t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
    with torch.no_grad():
        return layer(t(go), t(pose45), t(beta), t(trans)).joints.numpy()


def _to_ho3d_order(j_common):
    """Common order -> HO3D order (16 MANO joints, then tips T I M R L)."""
    out = np.empty_like(j_common)
    out[..., list(KEYPOINT21_FROM_MANO), :] = j_common
    return out


def _write_pkl(path, meta):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(meta, fh, protocol=2)


def _make_params(rng, n):
    go = Rotation.random(n, random_state=1).as_rotvec()
    pose45 = 0.3 * rng.standard_normal((n, 45))
    beta = 0.5 * rng.standard_normal(10)
    trans = np.array([0.05, -0.02, -0.45]) + 0.01 * rng.standard_normal((n, 3))  # in front: z < 0 in OpenGL
    obj_aa = Rotation.random(n, random_state=2).as_rotvec()
    obj_t = np.array([0.02, 0.01, -0.5]) + 0.01 * rng.standard_normal((n, 3))
    return go, pose45, beta, trans, obj_aa, obj_t


@pytest.fixture(scope="module")
def ho3d_root(tmp_path_factory, layer):
    root = tmp_path_factory.mktemp("ho3d")
    rng = np.random.default_rng(0)
    go, pose45, beta, trans, obj_aa, obj_t = _make_params(rng, N_FRAMES)
    joints = _to_ho3d_order(_mano_joints(layer, go, pose45, beta, trans))
    corners = rng.uniform(-0.05, 0.05, (8, 3))
    frames = [f"{i:04d}" for i in range(N_FRAMES)]
    for i, fr in enumerate(frames):
        hand_missing = i == 2  # one train frame without hand annotation
        _write_pkl(root / "train" / "ABF10" / "meta" / f"{fr}.pkl", {
            "handPose": None if hand_missing else np.concatenate([go[i], pose45[i]]),
            "handTrans": None if hand_missing else trans[i], "handBeta": None if hand_missing else beta,
            "handJoints3D": None if hand_missing else joints[i].astype(np.float32),
            "objRot": obj_aa[i].reshape(3, 1), "objTrans": obj_t[i], "objName": "006_mustard_bottle",
            "objCorners3DRest": corners, "camMat": K})
        _write_pkl(root / "evaluation" / "SM1" / "meta" / f"{fr}.pkl", {
            "handJoints3D": joints[i, 0], "handPose": None, "handTrans": None, "handBeta": None,
            "objRot": obj_aa[i].reshape(3, 1), "objTrans": obj_t[i], "objName": "mustard_bottle", "camMat": K})
    # listed out of order on purpose: the loader sorts frames
    (root / "train.txt").write_text("\n".join(f"ABF10/{f}" for f in reversed(frames)) + "\n")
    (root / "evaluation.txt").write_text("\n".join(f"SM1/{f}" for f in frames) + "\n")
    rgb = (rng.uniform(0, 255, (480, 640, 3))).astype(np.uint8)
    (root / "train" / "ABF10" / "rgb").mkdir()
    Image.fromarray(rgb).save(root / "train" / "ABF10" / "rgb" / "0001.png")
    depth_m = 0.5
    units = int(round(depth_m / HO3D_DEPTH_SCALE))
    d = np.zeros((480, 640, 3), np.uint8)
    d[..., 0], d[..., 1] = units % 256, units // 256
    (root / "train" / "ABF10" / "depth").mkdir()
    Image.fromarray(d).save(root / "train" / "ABF10" / "depth" / "0001.png")
    params = dict(go=go, pose45=pose45, beta=beta, trans=trans, obj_aa=obj_aa, obj_t=obj_t, corners=corners,
                  joints_ho3d=joints, rgb=rgb, depth_units=units)
    return root, params


def test_train_clip_recovers_mano_joints_in_opencv_frame(ho3d_root, layer):
    root, p = ho3d_root
    ds = HO3D(root, "train")
    assert ds.sequences == ["ABF10"] and len(ds) == 1
    clip = ds[0]
    traj = clip.trajectory
    assert clip.frames == ("0000", "0001", "0002", "0003")
    assert traj.frame == "camera" and np.allclose(traj.K, K) and traj.object_name == "006_mustard_bottle"
    np.testing.assert_array_equal(traj.valid, [True, True, False, True])
    # independent: joints computed from the OpenGL parameters, then the points flipped
    expected = _mano_joints(layer, p["go"], p["pose45"], p["beta"], p["trans"]) @ GL_TO_CV.T
    with torch.no_grad():
        got = layer.forward_rotmats(torch.as_tensor(traj.hand_rotmats), torch.as_tensor(traj.betas),
                                    torch.as_tensor(traj.hand_trans)).joints.numpy()
    ok = traj.valid
    np.testing.assert_allclose(got[ok], expected[ok], atol=1e-6)
    np.testing.assert_allclose(got[2], got[1], atol=1e-12)  # missing frame: filled with the earlier nearest
    # raw keypoints: flipped, reordered to the common order, NaN where missing (float32 file)
    np.testing.assert_allclose(clip.joints_3d[ok], expected[ok], atol=1e-6)
    assert np.all(np.isnan(clip.joints_3d[2]))
    # the frame change is not a trans-only flip
    naive = _mano_joints(layer, p["go"], p["pose45"], p["beta"], p["trans"] @ GL_TO_CV.T)
    assert np.abs(naive - expected).max() > 1e-3


def test_object_pose_flip(ho3d_root):
    root, p = ho3d_root
    traj = HO3D(root, "train")[0].trajectory
    R_gl = Rotation.from_rotvec(p["obj_aa"]).as_matrix()
    corners_gl = np.einsum("fij,cj->fci", R_gl, p["corners"]) + p["obj_t"][:, None]
    corners_cv = np.einsum("fij,cj->fci", traj.obj_rotmat, p["corners"]) + traj.obj_trans[:, None]
    np.testing.assert_allclose(corners_cv, corners_gl @ GL_TO_CV.T, atol=1e-9)
    assert np.all(corners_cv[..., 2] > 0)  # in front of the OpenCV camera
    np.testing.assert_allclose(np.linalg.det(traj.obj_rotmat), 1.0, atol=1e-9)


def test_rigid_transform_mano_matches_moved_joints(layer):
    rng = np.random.default_rng(3)
    go, pose45, beta, trans, *_ = _make_params(rng, 3)
    R, t = Rotation.random(random_state=5).as_matrix(), np.array([0.1, -0.2, 0.3])
    J0 = layer.rest_joints(torch.as_tensor(beta))[0].numpy()
    R0, tr = rigid_transform_mano(Rotation.from_rotvec(go).as_matrix(), trans, J0, R, t)
    moved = _mano_joints(layer, Rotation.from_matrix(R0).as_rotvec(), pose45, beta, tr)
    np.testing.assert_allclose(moved, _mano_joints(layer, go, pose45, beta, trans) @ R.T + t, atol=1e-9)


def test_evaluation_split_root_only(ho3d_root, layer):
    root, p = ho3d_root
    clip = HO3D(root, "evaluation")[0]
    traj = clip.trajectory
    assert not traj.valid.any() and not clip.hand_valid.any() and clip.obj_valid.all()
    assert traj.object_name == "006_mustard_bottle"
    root_cv = p["joints_ho3d"][:, 0] @ GL_TO_CV.T
    np.testing.assert_allclose(clip.joints_3d[:, 0], root_cv, atol=1e-9)
    assert np.all(np.isnan(clip.joints_3d[:, 1:]))
    with torch.no_grad():
        wrist = layer.forward_rotmats(torch.as_tensor(traj.hand_rotmats), torch.as_tensor(traj.betas),
                                      torch.as_tensor(traj.hand_trans)).joints16[:, 0].numpy()
    np.testing.assert_allclose(wrist, root_cv, atol=1e-9)  # placeholder hand sits on the annotated root


def test_lazy_frames(ho3d_root):
    root, p = ho3d_root
    clip = HO3D(root, "train")[0]
    np.testing.assert_array_equal(clip.frame(1), p["rgb"])
    np.testing.assert_allclose(clip.depth(1), p["depth_units"] * HO3D_DEPTH_SCALE, rtol=1e-6)
    with pytest.raises(MissingFileError, match="0000"):
        clip.frame(0)
    assert clip.meta(1)["objName"] == "006_mustard_bottle"


def test_errors_name_the_path(ho3d_root, tmp_path):
    root, _ = ho3d_root
    with pytest.raises(MissingFileError, match="train.txt"):
        HO3D(tmp_path, "train")
    bad = tmp_path / "x.pkl"
    bad.write_bytes(pickle.dumps({"a": 1}, protocol=2)[:-5])
    with pytest.raises(FormatError, match="x.pkl"):
        read_meta(bad)
    with pytest.raises(MissingFileError, match="nope.pkl"):
        read_meta(tmp_path / "nope.pkl")
    # a listed frame whose meta is missing
    (tmp_path / "train" / "S1" / "meta").mkdir(parents=True)
    (tmp_path / "train.txt").write_text("S1/0000\n")
    with pytest.raises(MissingFileError, match="0000.pkl"):
        HO3D(tmp_path, "train")[0]
    # a wrong shape
    _write_pkl(tmp_path / "train" / "S1" / "meta" / "0000.pkl", {"handPose": np.zeros(45), "handTrans": np.zeros(3),
                                                                 "handBeta": np.zeros(10), "camMat": K})
    with pytest.raises(FormatError, match=r"0000.pkl.*handPose"):
        HO3D(tmp_path, "train")[0]
    (tmp_path / "train.txt").write_text("garbage line\n")
    with pytest.raises(FormatError, match="train.txt:1"):
        HO3D(tmp_path, "train")


def test_unknown_object_name_is_a_format_error(tmp_path):
    _write_pkl(tmp_path / "train" / "S1" / "meta" / "0000.pkl", {"objName": "999_unicorn", "camMat": K})
    (tmp_path / "train.txt").write_text("S1/0000\n")
    with pytest.raises(FormatError, match=r"0000.pkl.*999_unicorn"):
        HO3D(tmp_path, "train")[0]
