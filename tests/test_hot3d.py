"""HOT3D-Clips loader against tar fixtures written here in the HOT3D-Clips layout."""
from __future__ import annotations

import io
import json
import math
import tarfile

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

from dhoi_bench.core.data.fisheye624 import Fisheye624, fisheye624_project
from dhoi_bench.core.data.hot3d import (
    HOT3D, HOT3DConfig, aria_video_split, clip_key, clip_sequences, pose_from_json)
from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError
from dhoi_bench.core.hand.mano import ManoLayer, load_mano

N = 6
PARAMS16 = [610.0, 612.0, 703.5, 705.2, 0.39, -0.36, -0.21, 1.6, -2.0, 0.75, 4e-4, -3e-4, 1e-3, -5e-4, -2e-4, 3e-4]


# ----------------------------------------------------------------------------------------------- writer
def _pose_json(T):
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()  # scipy: scalar last
    return {"quaternion_wxyz": [w, x, y, z], "translation_xyz": T[:3, 3].tolist()}


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _add(tar, name, data: bytes):
    info = tarfile.TarInfo(name)
    info.size = len(data)
    tar.addfile(info, io.BytesIO(data))


def _jpg(color):
    buf = io.BytesIO()
    Image.fromarray(np.full((32, 40, 3), color, np.uint8)).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def _fixture_params(seed=0):
    rng = np.random.default_rng(seed)
    cam_R = Rotation.from_rotvec(0.05 * np.arange(N)[:, None] * np.array([0.3, 1.0, -0.2])).as_matrix()
    cam_t = np.array([0.2, 1.5, 0.1]) + 0.01 * np.arange(N)[:, None] * np.array([1.0, 0.0, -1.0])
    hands = {}
    for side, base in (("right", [0.1, 1.4, 0.4]), ("left", [-0.25, 1.3, 0.45])):
        hands[side] = dict(thetas=0.8 * rng.standard_normal((N, 15)),
                           go=Rotation.random(N, random_state=3 if side == "right" else 4).as_rotvec(),
                           transl=np.array(base) + 0.01 * rng.standard_normal((N, 3)))
    obj_R = Rotation.random(N, random_state=5).as_matrix()
    objs = {  # uid -> per-frame positions
        "3": hands["right"]["transl"] + np.array([0.0, 0.0, 0.03 * 1]) + 0.01 * np.arange(N)[:, None],  # moving, held
        "7": np.tile([-0.26, 1.31, 0.47], (N, 1)),  # static next to the left hand
        "12": np.array([1.5, 0.0, 2.0]) + 0.05 * np.arange(N)[:, None],  # moving, far away
    }
    return dict(betas=0.5 * rng.standard_normal(10), cam_R=cam_R, cam_t=cam_t, hands=hands, obj_R=obj_R, objs=objs)


def write_clip(path, p, skip=(), corrupt=None):
    with tarfile.open(path, "w") as tar:
        _add(tar, "__hand_shapes.json__", json.dumps({"mano": p["betas"].tolist(), "umetrack": {}}).encode())
        for f in range(N):
            k = f"{f:06d}"
            cams = {s: {"calibration": {"label": "camera-rgb", "stream_id": s, "image_width": 40, "image_height": 32,
                                        "projection_model_type": "CameraModelType.FISHEYE624",
                                        "projection_params": PARAMS16,
                                        "T_device_from_camera": _pose_json(np.eye(4))},
                        "T_world_from_camera": _pose_json(_T(p["cam_R"][f], p["cam_t"][f]))}
                    for s in ("214-1", "1201-1")}
            hands = {side: {"mano_pose": {"thetas": h["thetas"][f].tolist(),
                                          "wrist_xform": np.concatenate([h["go"][f], h["transl"][f]]).tolist()},
                            "umetrack_pose": {}} for side, h in p["hands"].items()
                     if not (side == "right" and f == 2)}  # right hand not annotated in frame 2
            objs = {uid: [{"object_uid": uid, "object_bop_id": int(uid),
                           "T_world_from_object": _pose_json(_T(p["obj_R"][f], pos[f])),
                           "visibilities_modeled": {"214-1": 0.5 + 0.05 * f}, "masks_amodal": {}}]
                    for uid, pos in p["objs"].items()}
            members = {f"{k}.cameras.json": json.dumps(cams).encode(), f"{k}.hands.json": json.dumps(hands).encode(),
                       f"{k}.objects.json": json.dumps(objs).encode(), f"{k}.image_214-1.jpg": _jpg(10 * f),
                       f"{k}.info.json": b"{}"}
            for name, data in members.items():
                if name in skip:
                    continue
                _add(tar, name, b"{not json" if name == corrupt else data)
    return path


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("hot3d")
    p = _fixture_params()
    write_clip(d / "clip-001849.tar", p)
    return d, p


# ----------------------------------------------------------------------------------------------- fisheye
def _fisheye_scalar(X, Y, Z, params):
    """Independent per-point Fisheye624 (projectaria reading), 16-parameter vector."""
    fx, fy, cx, cy = params[:4]
    k, (p0, p1), s = params[4:10], params[10:12], params[12:16]
    r = math.sqrt(X * X + Y * Y)
    th = math.atan2(r, Z)
    th_d = th + sum(k[i] * th ** (2 * i + 3) for i in range(6))
    u, v = (X / Z, Y / Z) if r == 0 else (th_d * X / r, th_d * Y / r)
    r2 = u * u + v * v
    ud = u + 2 * p1 * u * v + p0 * (r2 + 2 * u * u) + s[0] * r2 + s[1] * r2 ** 2
    vd = v + 2 * p0 * u * v + p1 * (r2 + 2 * v * v) + s[2] * r2 + s[3] * r2 ** 2
    return fx * ud + cx, fy * vd + cy


def test_fisheye_matches_scalar_loop():
    rng = np.random.default_rng(1)
    pts = rng.uniform([-1, -1, 0.05], [1, 1, 2], (5, 7, 3))
    pts[0, 0] = [0.0, 0.0, 1.0]
    got = fisheye624_project(pts, PARAMS16)
    assert got.shape == (5, 7, 2)
    want = np.array([_fisheye_scalar(*x, PARAMS16) for x in pts.reshape(-1, 3)]).reshape(5, 7, 2)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got[0, 0], PARAMS16[2:4], atol=1e-12)


def test_fisheye_zero_distortion_is_equidistant_and_15_params():
    f, cx, cy = 500.0, 320.0, 240.0
    theta = np.linspace(0.0, 1.4, 8)
    phi = np.linspace(-3.0, 3.0, 8)
    pts = 2.0 * np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    want = np.stack([cx + f * theta * np.cos(phi), cy + f * theta * np.sin(phi)], -1)
    p15 = [f, cx, cy] + [0.0] * 12
    np.testing.assert_allclose(fisheye624_project(pts, p15), want, atol=1e-9)
    p16 = [f, f, cx, cy] + PARAMS16[4:]
    np.testing.assert_allclose(fisheye624_project(pts, p16), fisheye624_project(pts, [f, cx, cy] + PARAMS16[4:]))
    with pytest.raises(ShapeError, match="15"):
        fisheye624_project(pts, [1.0, 2.0])


def test_pose_json_is_wxyz():
    T = pose_from_json({"quaternion_wxyz": [math.cos(0.3), 0.0, 0.0, math.sin(0.3)], "translation_xyz": [1, 2, 3]},
                       "here")
    np.testing.assert_allclose(T[:3, :3], Rotation.from_euler("z", 0.6).as_matrix(), atol=1e-12)
    with pytest.raises(FormatError, match="here"):
        pose_from_json({"quaternion_xyzw": [0, 0, 0, 1]}, "here")


# ----------------------------------------------------------------------------------------------- clips
def _expected_joints_cam(p, side):
    """Independent decoding: PCA by hand from the model arrays, MANO in the world, then the points moved."""
    model = load_mano(None, side)
    h = p["hands"][side]
    pose45 = h["thetas"] @ model.hands_components[:15] + model.hands_mean
    layer = ManoLayer(model, "smplx")
    t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
    with torch.no_grad():
        jw = layer(t(h["go"]), t(pose45), t(p["betas"]), t(h["transl"])).joints.numpy()
    R_cw = np.swapaxes(p["cam_R"], 1, 2)
    return np.einsum("fij,fkj->fki", R_cw, jw - p["cam_t"][:, None]), layer


def test_grasp_pairs_and_camera_frame_poses(clip_dir):
    d, p = clip_dir
    clips = list(HOT3D(d))
    assert [(c.side, c.object_uid) for c in clips] == [("right", "3")]  # static "7" and far "12" are not grasped
    c = clips[0]
    traj = c.trajectory
    assert c.clip == "001849" and traj.clip_id == "hot3d_001849_right_3" and c.num_frames == N
    assert traj.frame == "camera" and traj.side == "right" and traj.object_name == "hot3d_000003"
    np.testing.assert_array_equal(traj.valid, [True, True, False, True, True, True])
    np.testing.assert_allclose(traj.K, [[610, 0, 703.5], [0, 612, 705.2], [0, 0, 1]])
    np.testing.assert_allclose(traj.betas, p["betas"])
    expected, layer = _expected_joints_cam(p, "right")
    with torch.no_grad():
        got = layer.forward_rotmats(torch.as_tensor(traj.hand_rotmats), torch.as_tensor(traj.betas),
                                    torch.as_tensor(traj.hand_trans)).joints.numpy()
    ok = traj.valid
    np.testing.assert_allclose(got[ok], expected[ok], atol=1e-6)
    np.testing.assert_allclose(c.joints_3d[ok], expected[ok], atol=1e-6)
    assert np.all(np.isnan(c.joints_3d[2]))
    # object: camera-from-object = inv(world-from-camera) world-from-object
    R_cw = np.swapaxes(p["cam_R"], 1, 2)
    np.testing.assert_allclose(traj.obj_rotmat, R_cw @ p["obj_R"], atol=1e-9)
    np.testing.assert_allclose(traj.obj_trans, np.einsum("fij,fj->fi", R_cw, p["objs"]["3"] - p["cam_t"]),
                               atol=1e-9)
    np.testing.assert_allclose(c.T_world_cam[:, :3, :3], p["cam_R"], atol=1e-9)
    np.testing.assert_allclose(traj.gravity, R_cw[0] @ [0, 0, -9.81], atol=1e-9)
    np.testing.assert_allclose(c.visibility, 0.5 + 0.05 * np.arange(N))
    # projection of the joints through the clip's camera equals the scalar model
    uv = c.project(expected[0])
    np.testing.assert_allclose(uv, [_fisheye_scalar(*x, PARAMS16) for x in expected[0]], atol=1e-9)
    img = c.frame(3)
    assert img.shape == (32, 40, 3) and abs(float(img.mean()) - 30.0) < 3.0


def test_config_changes_pairs(clip_dir):
    d, _ = clip_dir
    clips = list(HOT3D(d, config=HOT3DConfig(min_motion_m=0.0)))
    assert sorted((c.side, c.object_uid) for c in clips) == [("left", "7"), ("right", "3")]


def test_aria_video_split(tmp_path):
    defs = {"1849": {"sequence_id": "P0003_624f2ba9", "device": "Aria"},
            "001850": {"sequence_id": "P0009_aaaa", "device": "Aria"},
            "2": {"sequence_id": "P0003_624f2ba9", "device": "Aria"}}
    (tmp_path / "clip_definitions.json").write_text(json.dumps(defs))
    seqs = clip_sequences(tmp_path / "clip_definitions.json")
    assert seqs == {"001849": "P0003_624f2ba9", "001850": "P0009_aaaa", "000002": "P0003_624f2ba9"}
    train, held = aria_video_split(["clip-001849.tar", "clip-001850", 2], seqs, ["P0003_624f2ba9"])
    assert train == ["001850"] and held == ["001849", "000002"]
    assert clip_key("clip-000007.tar") == "000007"
    with pytest.raises(Exception, match="000099"):
        aria_video_split(["99"], seqs, [])
    (tmp_path / "bad.json").write_text(json.dumps({"1": {"device": "Aria"}}))
    with pytest.raises(FormatError, match="bad.json"):
        clip_sequences(tmp_path / "bad.json")


def test_errors_name_the_path(tmp_path):
    p = _fixture_params()
    with pytest.raises(MissingFileError, match="clip-000001.tar"):
        HOT3D([tmp_path / "clip-000001.tar"]).load_tar(tmp_path / "clip-000001.tar")
    (tmp_path / "clip-000002.tar").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(FormatError, match="clip-000002.tar"):
        list(HOT3D([tmp_path / "clip-000002.tar"]))
    write_clip(tmp_path / "clip-000003.tar", p, skip=("000004.hands.json",))
    with pytest.raises(FormatError, match=r"clip-000003.tar.*000004.hands.json"):
        list(HOT3D([tmp_path / "clip-000003.tar"]))
    write_clip(tmp_path / "clip-000004.tar", p, corrupt="000001.objects.json")
    with pytest.raises(FormatError, match=r"clip-000004.tar.*000001.objects.json.*json"):
        list(HOT3D([tmp_path / "clip-000004.tar"]))
    write_clip(tmp_path / "clip-000005.tar", p)
    with pytest.raises(FormatError, match="stream"):
        list(HOT3D([tmp_path / "clip-000005.tar"], config=HOT3DConfig(stream="9999-1")))
    with pytest.raises(MissingFileError, match="not found"):
        HOT3D(tmp_path / "missing_dir")
    (tmp_path / "empty").mkdir()
    with pytest.raises(MissingFileError, match="no clip-"):
        HOT3D(tmp_path / "empty")
    assert isinstance(Fisheye624(PARAMS16, 40, 32).K, np.ndarray)
