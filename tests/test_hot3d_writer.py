"""The built-in egocentric world in the HOT3D-Clips layout (`core/data/hot3d_writer.py`, `data synth --camera
egocentric`): a written clip round-trips through the HOT3D loader (`core/data/hot3d.py`), its images show the hand
and object where the loader's camera-frame ground truth puts them, simulated estimates are in the moving camera
frame, and `reconstruct --dataset hot3d` scores it with the HOT3D table."""
from __future__ import annotations

import dataclasses
import json
import tarfile

import numpy as np
import pytest
import torch

from dhoi_bench.cli import main
from dhoi_bench.core.data.hot3d import HOT3D, default_models_dir, load_object_model, model_symmetric
from dhoi_bench.core.data.hot3d_writer import write_clip
from dhoi_bench.core.hand.mano import ManoLayer, load_mano
from dhoi_bench.core.world.egocentric import sequence_camera
from dhoi_bench.core.world.objects import get_spec, load_object
from dhoi_bench.core.world.render import RenderMesh, RenderOptions, render_frame
from dhoi_bench.core.world.synth import GRAVITY, SynthConfig, make_sequence_or_fallback

W, H, STEP = 128, 96, 8


def _layer(side, tips="manopth"):
    return ManoLayer(load_mano(None, side=side), tip_convention=tips).double()


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """One generated sequence seen by its head camera, every STEP-th frame, written as a clip (and again)."""
    cfg = SynthConfig(subjects=1, sequences=1, seed=2, num_cameras=1, width=W, height=H)
    seq = make_sequence_or_fallback(cfg, _layer, 0, 0, "025_mug", ())
    cam = sequence_camera(seq, _layer(seq.side), W, H, np.random.default_rng([2, 8, 0, 0]))
    keep = np.arange(0, seq.num_frames, STEP)
    seq = dataclasses.replace(seq, mano_pose=seq.mano_pose[keep], mano_trans=seq.mano_trans[keep],
                              object_pose=seq.object_pose[keep], contact=seq.contact[keep])
    cam = dataclasses.replace(cam, T_world_cam=cam.T_world_cam[keep])
    roots = [tmp_path_factory.mktemp("ego_a"), tmp_path_factory.mktemp("ego_b")]
    for root in roots:
        write_clip(root, seq, cam, _layer(seq.side), config={"test": 1}, seed=2)
    return roots, seq, cam


def _world_joints(seq, tips):
    with torch.no_grad():
        out = _layer(seq.side, tips)(torch.as_tensor(seq.mano_pose[:, :3]), torch.as_tensor(seq.mano_pose[:, 3:]),
                                     torch.as_tensor(seq.betas).expand(seq.num_frames, 10),
                                     torch.as_tensor(seq.mano_trans))
    return out.joints.numpy(), out.verts.numpy()


def test_clip_round_trips_through_the_hot3d_loader(written):
    (root, other), seq, cam = written
    clips = list(HOT3D(root))
    assert len(clips) == 1                                    # the loader's grasp rule finds the held object
    c = clips[0]
    F = seq.num_frames
    assert (c.num_frames, c.width, c.height, c.side) == (F, W, H, seq.side)
    assert c.object_name == seq.object_name and c.object_bop_id == get_spec(seq.object_name).ycb_id
    assert c.trajectory.valid.all() and c.trajectory.frame == "camera"
    # per-frame extrinsics and the intrinsics
    np.testing.assert_allclose(c.T_world_cam, cam.T_world_cam, atol=1e-12)
    np.testing.assert_array_equal(c.trajectory.K, cam.K)
    np.testing.assert_allclose(c.trajectory.T_world_cam, cam.T_world_cam[0], atol=1e-12)
    pts = np.random.default_rng(0).uniform([-0.3, -0.2, 0.3], [0.3, 0.2, 0.8], (200, 3))
    uv = pts @ cam.K.T
    np.testing.assert_allclose(c.project(pts), uv[:, :2] / uv[:, 2:], atol=1e-3)
    # object pose: camera frame of each frame's own camera
    T_co = np.tile(np.eye(4), (F, 1, 1))
    T_co[:, :3, :3], T_co[:, :3, 3] = c.trajectory.obj_rotmat, c.trajectory.obj_trans
    np.testing.assert_allclose(c.T_world_cam @ T_co, seq.object_pose, atol=1e-9)
    # hand: the generated MANO parameters (45 PCA coefficients: lossless), joints with the smplx tips
    np.testing.assert_array_equal(c.trajectory.betas, seq.betas)
    j_w, _ = _world_joints(seq, "smplx")
    j_c = np.einsum("fij,fkj->fki", np.linalg.inv(c.T_world_cam)[:, :3, :3], j_w) \
        + np.linalg.inv(c.T_world_cam)[:, None, :3, 3]
    np.testing.assert_allclose(c.joints_3d, j_c, atol=1e-8)
    np.testing.assert_allclose(c.trajectory.gravity, cam.T_world_cam[0, :3, :3].T @ GRAVITY, atol=1e-12)
    assert np.all((c.visibility >= 0) & (c.visibility <= 1))
    with tarfile.open(root / "clip-000000.tar") as tar:
        hands = json.load(tar.extractfile("000000.hands.json"))
    assert len(hands[seq.side]["mano_pose"]["thetas"]) == 45 and list(hands) == [seq.side]
    # the object model beside it, its symmetry from the catalog
    models = default_models_dir(root)
    assert models == (root / "object_models_eval").resolve()
    mesh = load_object_model(models, c.object_bop_id)
    assert abs(mesh.area - load_object(seq.object_name).area) < 1e-9
    assert model_symmetric(models, c.object_bop_id) == get_spec(seq.object_name).symmetric
    assert model_symmetric(models, get_spec("002_master_chef_can").ycb_id)        # every catalog object listed
    # the records, and the same bytes again
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["layout"] == "HOT3D-Clips" and manifest["sequences"][f"{seq.subject_dir}/{seq.name}"]["clip"] \
        == "clip-000000.tar"
    defs = json.loads((root / "clip_definitions.json").read_text())
    assert defs["000000"]["sequence_id"] == f"{seq.subject_dir}/{seq.name}"
    for name in ("clip-000000.tar", "clip_definitions.json", f"object_models_eval/obj_{c.object_bop_id:06d}.glb",
                 "object_models_eval/models_info.json"):
        assert (root / name).read_bytes() == (other / name).read_bytes(), name


def _foreground(img, opts=RenderOptions()):
    """Pixels that differ clearly from the renderer's background gradient (JPEG tolerant)."""
    a = np.linspace(0.0, 1.0, img.shape[0])[:, None, None]
    bg = 255 * ((1 - a) * np.array(opts.background_top) + a * np.array(opts.background_bottom))
    return np.abs(img.astype(float) - bg).max(-1) > 40


def test_images_show_hand_and_object_where_the_loaded_ground_truth_projects(written):
    from dhoi_bench.core.data.dexycb_writer import object_color, skin_color

    (root, _), seq, cam = written
    c = list(HOT3D(root))[0]
    t = c.trajectory
    layer = _layer(t.side)
    with torch.no_grad():
        verts = layer.forward_rotmats(torch.as_tensor(t.hand_rotmats), torch.as_tensor(t.betas),
                                      torch.as_tensor(t.hand_trans)).verts.numpy()
    mesh = load_object(c.object_name)
    faces = layer.faces.numpy()
    diff, diff_static = [], []
    for f in range(c.num_frames):
        # the loader's camera-frame GT, rendered here with identity extrinsics, in the writer's colours
        meshes = [RenderMesh(verts[f], faces, skin_color(seq.subject), 1),
                  RenderMesh(np.asarray(mesh.vertices) @ t.obj_rotmat[f].T + t.obj_trans[f], mesh.faces,
                             object_color(c.object_bop_id), 2)]
        rgb, seg, _ = render_frame(meshes, t.K, np.eye(4), W, H)
        img = c.frame(f)
        fg = _foreground(img)
        assert fg.sum() > 20 and (fg & (seg > 0)).sum() / fg.sum() > 0.97    # what the image shows is the GT
        assert (seg == 1).any() and (seg == 2).any()
        # the same GT seen from frame 0's camera: the images follow the moving camera, not a static one
        T_0f = np.linalg.inv(c.T_world_cam[0]) @ c.T_world_cam[f]
        rgb0, seg0, _ = render_frame(meshes, t.K, np.linalg.inv(T_0f), W, H)
        drawn = (seg > 0) | (seg0 > 0)
        diff.append(np.abs(img.astype(float) - rgb)[drawn].mean())
        diff_static.append(np.abs(img.astype(float) - rgb0)[drawn].mean())
        # the loader's projection of its keypoints lands on the drawn hand (or on the object in front of it)
        uv = np.round(c.project(c.joints_3d[f])).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        assert inside.mean() > 0.9 and np.mean(seg[uv[inside, 1], uv[inside, 0]] > 0) > 0.9
    assert max(diff) < 6.0, diff                                        # JPEG error only
    assert np.mean(diff_static[1:]) > 3 * np.mean(diff[1:]), (diff, diff_static)


def test_estimates_are_in_the_moving_camera_frame(written):
    from dhoi_bench.core.inputs.estimators import SimulatedEstimator

    (root, _), seq, cam = written
    c = list(HOT3D(root))[0]
    F = c.num_frames
    layer = _layer(seq.side, "smplx")

    def world(traj, T_wc):   # object translation and wrist (F, 3) of a camera-frame trajectory in the world
        with torch.no_grad():
            wrist = layer.forward_rotmats(torch.as_tensor(traj.hand_rotmats), torch.as_tensor(traj.betas),
                                          torch.as_tensor(traj.hand_trans)).joints.numpy()[:, 0]
        to_w = lambda x: np.einsum("fij,fj->fi", T_wc[:, :3, :3], x) + T_wc[:, :3, 3]  # noqa: E731
        return to_w(traj.obj_trans), to_w(wrist)

    obj_gt, wrist_gt = seq.object_pose[:, :3, 3], _world_joints(seq, "smplx")[0][:, 0]
    moving, static = c.T_world_cam, np.repeat(c.T_world_cam[:1], F, 0)
    gt = SimulatedEstimator("gt").estimate(c)
    for T_wc, exact in ((moving, True), (static, False)):
        o, w = world(gt, T_wc)
        err = max(np.abs(o - obj_gt).max(), np.abs(w - wrist_gt).max())
        assert (err < 1e-8) if exact else (err > 0.01), err
    est = SimulatedEstimator("hot3d", seed=0).estimate(c)
    assert est.frame == "camera" and np.array_equal(est.K, c.trajectory.K)
    o, w = world(est, moving)
    e_obj, e_wrist = np.linalg.norm(o - obj_gt, axis=1), np.linalg.norm(w - wrist_gt, axis=1)
    # world errors are the camera-frame errors (one rigid motion per frame) ...
    o_c, w_c = world(est, np.tile(np.eye(4), (F, 1, 1)))
    o_g, w_g = world(c.trajectory, np.tile(np.eye(4), (F, 1, 1)))
    np.testing.assert_allclose(e_obj, np.linalg.norm(o_c - o_g, axis=1), atol=1e-9)
    np.testing.assert_allclose(e_wrist, np.linalg.norm(w_c - w_g, axis=1), atol=1e-9)
    # ... at the hot3d profile's level: centimetres, not zero
    assert 0.002 < np.median(e_obj) < 0.15 and 0.002 < np.median(e_wrist) < 0.15, (np.median(e_obj),
                                                                                     np.median(e_wrist))


def test_data_synth_egocentric_then_reconstruct_hot3d(tmp_path, capsys):
    from dhoi_bench.core.model.diffusion import DiffusionConfig
    from dhoi_bench.core.model.network import ModelConfig, RefinementNet
    from dhoi_bench.core.model.checkpoint import save_checkpoint

    from pathlib import Path

    from dhoi_bench.configs import DataSynthConfig

    assert DataSynthConfig(camera="egocentric").out == Path("data/synth_ego") and DataSynthConfig().out == Path(
        "data/synth")                                         # distinct default roots
    ego, dex = tmp_path / "ego", tmp_path / "dex"
    args = ["--subjects", "1", "--sequences", "2", "--width", "64", "--height", "48", "--workers", "1", "--seed", "3"]
    assert main(["data", "synth", "--camera", "egocentric", "--out", str(ego), *args]) == 0
    assert sorted(p.name for p in ego.glob("clip-*.tar")) == ["clip-000000.tar", "clip-000001.tar"]
    assert json.loads((ego / "synth_config.json").read_text())["camera"] == "egocentric"
    capsys.readouterr()
    assert main(["data", "synth", "--camera", "egocentric", "--out", str(ego), *args]) == 0
    assert "2 of 2 sequences present, generating 0" in capsys.readouterr().out
    # one kind per root, refused in one line either way
    assert main(["data", "synth", "--out", str(ego), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "holds a egocentric dataset" in err and "choose another --out" in err
    assert main(["data", "synth", "--out", str(dex), *args[:-2], "--cameras", "1", "--no-render"]) == 0
    capsys.readouterr()
    assert main(["data", "synth", "--camera", "egocentric", "--out", str(dex), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "holds a dexycb dataset" in err and "data/synth_ego" in err

    torch.manual_seed(0)
    mc = ModelConfig(grounding=False, width=16, layers=1, heads=2, hand_verts=16)
    ckpt = save_checkpoint(tmp_path / "tiny.pt", RefinementNet(mc), None, None, 0, None, mc, DiffusionConfig())
    out = tmp_path / "rec"
    assert main(["reconstruct", "--dataset", "hot3d", "--root", str(ego), "--checkpoint", str(ckpt),
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for column in ("W-MPJPE [cm]", "WA-MPJPE [cm]", "PA-MPJPE [mm]", "RTE [%]", "ADD-S@0.1 [%]", "Obj ACCEL"):
        assert column in text, column
    result = json.loads((out / "metrics.json").read_text())
    assert result["clips"] == 2 and result["estimates"] == "simulated:hot3d"
    row = result["rows"]["input estimates"]
    assert all(np.isfinite(row[k]) and row[k] > 0 for k in ("w_mpjpe_cm", "wa_mpjpe_cm", "rte_pct"))
    assert row["w_mpjpe_cm"] >= row["wa_mpjpe_cm"]


def test_an_interrupted_egocentric_dataset_resumes_to_the_same_bytes(tmp_path, monkeypatch):
    import dhoi_bench.core.data.hot3d_writer as writer
    from dhoi_bench.configs import DataSynthConfig
    from dhoi_bench.synthdata import SynthInterrupted, generate_dataset

    tiny = dict(camera="egocentric", subjects=1, sequences=2, width=48, height=36, seed=4, workers=1)
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    assert generate_dataset(DataSynthConfig(out=whole, **tiny)) == 2
    first = json.loads((whole / "manifest.json").read_text())["sequences"]
    n_first = len([m for m in tarfile.open(whole / "clip-000000.tar").getnames() if m.endswith(".jpg")])
    calls = {"n": 0}
    jpeg = writer._jpeg_bytes

    def interrupting(rgb, quality):
        calls["n"] += 1
        if calls["n"] == n_first + 5:           # inside the second clip's tar
            raise KeyboardInterrupt
        return jpeg(rgb, quality)

    monkeypatch.setattr(writer, "_jpeg_bytes", interrupting)
    with pytest.raises(SynthInterrupted) as info:
        generate_dataset(DataSynthConfig(out=resumed, **tiny))
    assert (info.value.done, info.value.total) == (1, 2)
    assert sorted(p.name for p in resumed.glob("clip-*")) == ["clip-000000.tar"] and not list(resumed.rglob("*.tmp"))
    monkeypatch.setattr(writer, "_jpeg_bytes", jpeg)
    assert generate_dataset(DataSynthConfig(out=resumed, **tiny)) == 1
    files = lambda r: {p.relative_to(r): p.read_bytes() for p in sorted(r.rglob("*")) if p.is_file()}  # noqa: E731
    a, b = files(whole), files(resumed)
    assert sorted(a) == sorted(b) and [p for p in a if a[p] != b[p]] == []
    assert json.loads((resumed / "manifest.json").read_text())["sequences"] == first


def test_loader_reads_15_or_45_thetas_but_not_a_mixture(written, tmp_path):
    import io

    from dhoi_bench.core.errors import FormatError

    (root, _), seq, _ = written
    src = root / "clip-000000.tar"
    bad = tmp_path / "clips"
    bad.mkdir()
    with tarfile.open(src) as tin, tarfile.open(bad / "clip-000007.tar", "w") as tout:
        for m in tin.getmembers():
            data = tin.extractfile(m).read()
            if m.name == "000001.hands.json":
                h = json.loads(data)
                h[seq.side]["mano_pose"]["thetas"] = h[seq.side]["mano_pose"]["thetas"][:15]
                data = json.dumps(h).encode()
            m.size = len(data)
            tout.addfile(m, io.BytesIO(data))
    with pytest.raises(FormatError, match="lengths \\[15, 45\\]"):
        list(HOT3D(bad))
