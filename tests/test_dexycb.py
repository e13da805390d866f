"""DexYCB writer + loader: a hand-built sequence written in the DexYCB layout and read back.

Independent references: the hand joints are computed in the WORLD frame from the input MANO parameters and moved
to each camera with the camera's own transform (so decoding the camera-frame pose_m checks the J0 frame change),
quaternions are checked with scipy (which uses xyzw natively), projection is K x / z by hand.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from scipy.spatial.transform import Rotation

from dhoi_bench.core.data.dexycb import DexYCB, HOIClip, read_labels, split_filter
from dhoi_bench.core.data.dexycb_writer import npz_bytes, write_sequence
from dhoi_bench.core.errors import DhoiError, FormatError, MissingFileError

mano = pytest.importorskip("dhoi_bench.core.hand.mano")
synth = pytest.importorskip("dhoi_bench.core.world.synth")

F, W, H = 3, 320, 240
YCB_ID, OBJECT = 14, "025_mug"


def look_at(eye, target=(0.0, 0.0, 0.06)) -> np.ndarray:
    """OpenCV camera (x right, y down, z forward) at `eye` looking at `target`, world z up; T_world_cam."""
    eye = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target) - eye
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, f], axis=1)
    T[:3, 3] = eye
    return T


@pytest.fixture(scope="module")
def layer():
    return mano.ManoLayer(mano.load_mano(None, side="right"))


@pytest.fixture(scope="module")
def seq(layer):
    rng = np.random.default_rng(7)
    betas = rng.normal(0.0, 0.5, 10)
    J0 = layer.rest_joints(torch.as_tensor(betas)).numpy()[0]
    pose = np.zeros((F, 48))
    pose[:, :3] = Rotation.from_euler("xyz", [[0.3 + 0.1 * t, -0.4, 1.2] for t in range(F)]).as_rotvec()
    pose[:, 3:] = rng.normal(0.0, 0.25, 45) + 0.05 * np.arange(F)[:, None]
    wrist = np.array([[-0.09, -0.02 + 0.01 * t, 0.08] for t in range(F)])
    T_wo = np.tile(np.eye(4), (F, 1, 1))
    T_wo[:, :3, :3] = Rotation.from_euler("z", [[0.2 * t] for t in range(F)]).as_matrix()
    T_wo[:, :3, 3] = [[0.0, 0.01 * t, 0.041] for t in range(F)]
    K = np.array([[300.0, 0.0, 161.0], [0.0, 305.0, 118.0], [0.0, 0.0, 1.0]])
    cams = (synth.SynthCamera("900000000001", K, look_at([0.45, 0.25, 0.35]), W, H),
            synth.SynthCamera("900000000002", K * [[1.1], [1.1], [1.0]], look_at([-0.2, 0.5, 0.4]), W, H))
    return synth.SynthSequence(
        subject=2, sequence_index=4, subject_dir="20200820-subject-03", name="20200820_143000", side="right",
        betas=betas, mano_pose=pose, mano_trans=wrist - J0, object_name=OBJECT, ycb_id=YCB_ID, object_pose=T_wo,
        contact=np.zeros(F, bool), fps=30.0, cameras=cams, grasp_type="test", ending="hold")


@pytest.fixture(scope="module")
def root(tmp_path_factory, seq, layer) -> Path:
    root = tmp_path_factory.mktemp("dexycb")
    write_sequence(root, seq, layer, render=True, config={"note": "test"}, seed=3)
    return root


@pytest.fixture(scope="module")
def clips(root, layer) -> list[HOIClip]:
    ds = DexYCB(root, split="s0", subset="all")
    return list(ds)


def world_joints(layer, seq) -> np.ndarray:
    out = layer(torch.as_tensor(seq.mano_pose[:, :3]), torch.as_tensor(seq.mano_pose[:, 3:]),
                torch.as_tensor(seq.betas).expand(F, 10), torch.as_tensor(seq.mano_trans))
    return out.joints.numpy()


def test_layout(root, seq):
    seq_dir = root / "20200820-subject-03" / "20200820_143000"
    meta = yaml.safe_load((seq_dir / "meta.yml").read_text())
    assert meta == {"serials": ["900000000001", "900000000002"], "num_frames": F, "ycb_ids": [YCB_ID],
                    "ycb_grasp_ind": 0, "mano_sides": ["right"], "mano_calib": ["20200820_subject_03"],
                    "extrinsics": "20200820_143000"}
    for serial in meta["serials"]:
        for f in range(F):
            for name in (f"color_{f:06d}.jpg", f"labels_{f:06d}.npz", f"aligned_depth_to_color_{f:06d}.png"):
                assert (seq_dir / serial / name).is_file()
        intr = yaml.safe_load((root / "calibration" / "intrinsics" / f"{serial}_640x480.yml").read_text())
        assert set(intr["color"]) == {"fx", "fy", "ppx", "ppy", "width", "height"}
    extr = yaml.safe_load((root / "calibration" / "extrinsics_20200820_143000" / "extrinsics.yml").read_text())
    assert np.allclose(np.reshape(extr["extrinsics"]["900000000002"], (3, 4)), seq.cameras[1].T_world_cam[:3])
    betas = yaml.safe_load((root / "calibration" / "mano_20200820_subject_03" / "mano.yml").read_text())["betas"]
    assert np.allclose(betas, seq.betas)
    assert (root / "models" / OBJECT / "textured_simple.obj").is_file()
    assert not list(root.rglob("*.tmp"))
    lab = read_labels(seq_dir / "900000000001" / "labels_000000.npz")
    assert lab["seg"].dtype == np.uint8 and lab["seg"].shape == (H, W)
    assert {k: (v.dtype, v.shape) for k, v in lab.items() if k != "seg"} == {
        "pose_y": (np.float32, (1, 3, 4)), "pose_m": (np.float32, (1, 51)),
        "joint_3d": (np.float32, (1, 21, 3)), "joint_2d": (np.float32, (1, 21, 2))}


def test_decoded_hand_reproduces_joints(clips, seq, layer):
    assert [c.serial for c in clips] == ["900000000001", "900000000002"]
    jw = world_joints(layer, seq)
    for clip, cam in zip(clips, seq.cameras):
        traj = clip.trajectory
        assert traj.frame == "camera" and traj.valid.all()
        assert np.allclose(traj.betas, seq.betas)
        out = layer.forward_rotmats(torch.as_tensor(traj.hand_rotmats), torch.as_tensor(traj.betas),
                                    torch.as_tensor(traj.hand_trans))
        T_cw = np.linalg.inv(cam.T_world_cam)
        expected = jw @ T_cw[:3, :3].T + T_cw[:3, 3]
        assert np.abs(clip.joints_3d - expected).max() < 1e-5
        assert np.abs(out.joints.numpy() - clip.joints_3d).max() < 1e-5
        uvw = clip.joints_3d @ traj.K.T
        assert np.abs(uvw[..., :2] / uvw[..., 2:] - clip.joints_2d).max() < 1e-3
        assert np.allclose(traj.K, cam.K) and np.allclose(traj.T_world_cam, cam.T_world_cam)
        assert np.allclose(traj.gravity, T_cw[:3, :3] @ [0.0, 0.0, -9.81])


def test_object_pose_roundtrip(root, clips, seq):
    for clip, cam in zip(clips, seq.cameras):
        expected = np.linalg.inv(cam.T_world_cam) @ seq.object_pose
        assert np.abs(clip.trajectory.T_frame_obj - expected).max() < 1e-5
        assert clip.object_name == OBJECT and clip.ycb_id == YCB_ID
    with np.load(root / "20200820-subject-03" / "20200820_143000" / "pose.npz") as z:
        pose_y, pose_m = z["pose_y"], z["pose_m"]
    assert pose_y.shape == (F, 1, 7) and pose_m.shape == (F, 1, 51)
    assert np.abs(Rotation.from_quat(pose_y[:, 0, :4].astype(np.float64)).as_matrix()
                  - seq.object_pose[:, :3, :3]).max() < 1e-6
    assert np.abs(pose_y[:, 0, 4:] - seq.object_pose[:, :3, 3]).max() < 1e-6
    assert np.abs(pose_m[:, 0, :3] - seq.mano_pose[:, :3]).max() < 1e-6
    assert np.abs(pose_m[:, 0, 48:] - seq.mano_trans).max() < 1e-6


def test_object_projects_inside_its_segmentation(clips):
    for clip in clips:
        traj = clip.trajectory
        mesh = clip.object_mesh()
        centre = mesh.bounding_box.centroid
        for f in range(clip.num_frames):
            seg = clip.seg(f)
            assert set(np.unique(seg)) == {0, YCB_ID, 255}
            p = traj.obj_rotmat[f] @ centre + traj.obj_trans[f]
            uv = (traj.K @ p)[:2] / p[2]
            col, row = int(round(uv[0])), int(round(uv[1]))
            pts = np.asarray(mesh.vertices) @ traj.obj_rotmat[f].T + traj.obj_trans[f]
            uvs = np.rint((pts @ traj.K.T)[:, :2] / pts[:, 2:]).astype(int)
            inside = (uvs[:, 0] >= 0) & (uvs[:, 0] < clip.width) & (uvs[:, 1] >= 0) & (uvs[:, 1] < clip.height)
            on_obj = seg[uvs[inside, 1], uvs[inside, 0]] == YCB_ID
            assert on_obj.mean() > 0.5, (clip.serial, f, on_obj.mean())
            assert seg[row, col] in (YCB_ID, 255)  # the centre lies on the object or the hand in front of it
        assert clip.frame(0).shape == (H, W, 3) and clip.frame(0).dtype == np.uint8
        assert 0.2 < clip.depth(0)[clip.seg(0) == YCB_ID].mean() < 1.0


def test_deterministic_bytes(root, seq, layer, tmp_path):
    write_sequence(tmp_path, seq, layer, render=True, config={"note": "test"}, seed=3)
    files = sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    for rel in files:
        assert (root / rel).read_bytes() == (tmp_path / rel).read_bytes(), rel


@pytest.fixture
def copy_root(root, tmp_path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(root, dst)
    return dst


def test_truncated_and_wrong_shape_labels(copy_root):
    lab = copy_root / "20200820-subject-03" / "20200820_143000" / "900000000001" / "labels_000001.npz"
    data = lab.read_bytes()
    lab.write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match="labels_000001.npz"):
        DexYCB(copy_root, subset="all")[0]
    arrays = dict(np.load(copy_root / "20200820-subject-03" / "20200820_143000" / "900000000002" /
                          "labels_000000.npz"))
    arrays["pose_m"] = arrays["pose_m"][:, :50]
    lab.write_bytes(npz_bytes(arrays))
    with pytest.raises(FormatError, match=r"labels_000001\.npz: pose_m has shape \(1, 50\)"):
        DexYCB(copy_root, subset="all")[0]
    del arrays["joint_2d"]
    lab.write_bytes(npz_bytes(arrays))
    with pytest.raises(FormatError, match="lacks keys"):
        DexYCB(copy_root, subset="all")[0]


def test_frames_without_hand_are_invalid_and_filled(copy_root):
    lab = copy_root / "20200820-subject-03" / "20200820_143000" / "900000000001" / "labels_000002.npz"
    arrays = dict(np.load(lab))
    arrays["pose_m"] = np.zeros_like(arrays["pose_m"])
    lab.write_bytes(npz_bytes(arrays))
    traj = DexYCB(copy_root, subset="all")[0].trajectory
    assert traj.valid.tolist() == [True, True, False]
    assert np.array_equal(traj.hand_rotmats[2], traj.hand_rotmats[1])
    assert np.array_equal(traj.hand_trans[2], traj.hand_trans[1])


def test_missing_files(copy_root, tmp_path):
    with pytest.raises(MissingFileError, match="not found"):
        DexYCB(tmp_path / "nowhere")
    with pytest.raises(MissingFileError, match="no '<YYYYMMDD>-subject-<NN>'"):
        DexYCB(tmp_path)
    with pytest.raises(MissingFileError, match="MANO_RIGHT.pkl"):
        DexYCB(copy_root, subset="all", mano_dir=tmp_path / "mano")[0]
    mano_yml = copy_root / "calibration" / "mano_20200820_subject_03" / "mano.yml"
    mano_yml.unlink()
    with pytest.raises(MissingFileError, match="mano.yml"):
        DexYCB(copy_root, subset="all")[0]
    intr = copy_root / "calibration" / "intrinsics" / "900000000001_640x480.yml"
    intr.unlink()
    with pytest.raises(MissingFileError, match="900000000001_640x480.yml"):
        DexYCB(copy_root, subset="all")[0]
    shutil.rmtree(copy_root / "calibration" / "extrinsics_20200820_143000")
    with pytest.raises(MissingFileError, match=r"extrinsics_20200820_143000/extrinsics\.yml"):
        DexYCB(copy_root, subset="all")[1]
    (copy_root / "20200820-subject-03" / "20200820_143000" / "meta.yml").write_text("serials: [1]\n")
    with pytest.raises(FormatError, match=r"meta\.yml: missing keys"):
        DexYCB(copy_root, subset="all")


# ------------------------------------------------------------------------------------------------ splits
SERIALS = [f"8{i:011d}" for i in range(8)]


@pytest.fixture(scope="module")
def fake_tree(tmp_path_factory) -> Path:
    """10 subjects x 5 sequences x 8 serials; sequence (s, i) grasps catalog object (5 s + i) % 20."""
    from dhoi_bench.core.world.objects import OBJECT_NAMES, OBJECTS
    root = tmp_path_factory.mktemp("fake_dexycb")
    for s in (9, 3, 0, 7, 1, 5, 2, 8, 4, 6):  # creation order must not matter
        for i in (4, 0, 2, 1, 3):
            d = root / f"2020{s + 1:02d}01-subject-{s + 1:02d}" / f"2020{s + 1:02d}01_1000{i:02d}"
            d.mkdir(parents=True)
            obj = OBJECTS[OBJECT_NAMES[(5 * s + i) % 20]].ycb_id
            (d / "meta.yml").write_text(yaml.safe_dump({
                "serials": SERIALS[::-1], "num_frames": 1, "ycb_ids": [1, obj], "ycb_grasp_ind": 1,
                "mano_sides": ["right"], "mano_calib": ["x"], "extrinsics": "x"}))
    return root


def expected_keys(rule) -> list[tuple[int, int, int]]:
    return [(s, i, c) for s in range(10) for i in range(5) for c in range(8) if rule(s, i, (5 * s + i) % 20, c)]


@pytest.mark.parametrize("split,subset,rule", [
    ("s0", "train", lambda s, i, k, c: i % 5 != 4),
    ("s0", "val", lambda s, i, k, c: s in (0, 1) and i == 4),
    ("s0", "test", lambda s, i, k, c: s >= 2 and i == 4),
    ("s1", "train", lambda s, i, k, c: s in (0, 1, 2, 3, 4, 5, 9)),
    ("s1", "val", lambda s, i, k, c: s == 6),
    ("s1", "test", lambda s, i, k, c: s in (7, 8)),
    ("s2", "train", lambda s, i, k, c: c <= 5),
    ("s2", "val", lambda s, i, k, c: c == 6),
    ("s2", "test", lambda s, i, k, c: c == 7),
    ("s3", "train", lambda s, i, k, c: k not in (3, 7, 11, 15, 19)),
    ("s3", "val", lambda s, i, k, c: k in (3, 19)),
    ("s3", "test", lambda s, i, k, c: k in (7, 11, 15)),
    ("s0", "all", lambda s, i, k, c: True),
])
def test_splits(fake_tree, split, subset, rule):
    ds = DexYCB(fake_tree, split=split, subset=subset)
    got = [(int(subj[-2:]) - 1, int(seq[-2:]), SERIALS.index(serial)) for subj, seq, serial in ds.clip_keys]
    assert got == expected_keys(rule)


def test_split_rules_match_toolkit_index_form():
    """On the real layout (100 sequences, object = i // 5) the object rule equals the toolkit's i // 5 rule."""
    for i in range(100):
        assert split_filter("s3", "val", 0, i, i // 5, 0) == (i // 5 in (3, 19))
        assert split_filter("s3", "test", 0, i, i // 5, 0) == (i // 5 in (7, 11, 15))
    with pytest.raises(DhoiError, match="split"):
        DexYCB.__init__(object.__new__(DexYCB), ".", split="s9")


def test_left_hand_without_render(seq, tmp_path):
    """Left hand (mirrored bundled model), render=False: no images, seg zeros, decoding still exact."""
    import dataclasses
    left = mano.ManoLayer(mano.load_mano(None, side="left"))
    seq_l = dataclasses.replace(seq, side="left")
    with pytest.raises(DhoiError, match="left"):
        write_sequence(tmp_path / "wrong", seq_l, mano.ManoLayer(mano.load_mano(None, side="right")))
    write_sequence(tmp_path, seq_l, left, render=False)
    assert not list(tmp_path.rglob("*.jpg"))
    jw = world_joints(left, seq_l)
    for clip, cam in zip(DexYCB(tmp_path, subset="all"), seq_l.cameras):
        traj = clip.trajectory
        assert traj.side == "left" and not clip.seg(0).any()
        out = left.forward_rotmats(torch.as_tensor(traj.hand_rotmats), torch.as_tensor(traj.betas),
                                   torch.as_tensor(traj.hand_trans))
        T_cw = np.linalg.inv(cam.T_world_cam)
        assert np.abs(out.joints.numpy() - (jw @ T_cw[:3, :3].T + T_cw[:3, 3])).max() < 1e-5
