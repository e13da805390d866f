"""End-to-end CLI commands on tiny inputs: data synth (resumable), retarget."""
from __future__ import annotations

import json

import numpy as np

from dhoi_bench.cli import main
from dhoi_bench.core.hand.mano import ManoLayer, load_mano
from dhoi_bench.core.world.synth import SynthConfig, make_camera_rig, make_sequence, sequence_to_trajectory
from dhoi_bench.core.trajectory import write_source_meta


def test_data_synth_writes_a_loadable_dataset_and_resumes(tmp_path, capsys):
    args = ["data", "synth", "--out", str(tmp_path), "--subjects", "1", "--sequences", "2", "--cameras", "1",
            "--width", "64", "--height", "48", "--workers", "1"]
    assert main(args) == 0
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert len(manifest["sequences"]) == 2
    assert main(args) == 0
    assert "2 of 2 sequences present, generating 0" in capsys.readouterr().out
    from dhoi_bench.core.data.dexycb import DexYCB

    clips = list(DexYCB(tmp_path, split="s0", subset="train"))
    assert len(clips) == 2 and clips[0].trajectory.frame == "camera"


def test_retarget_command(tmp_path):
    from dhoi_bench.retarget import RobotReference

    cfg = SynthConfig(subjects=3, sequences=5, seed=5)
    layers = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}
    cams = make_camera_rig(cfg, np.random.default_rng(0))
    traj = sequence_to_trajectory(make_sequence(cfg, layers.__getitem__, 2, 4, "004_sugar_box", cams))
    src = tmp_path / "src"
    traj.save(src / f"{traj.clip_id}.npz")
    write_source_meta(src, "gt", "ground_truth")
    assert main(["retarget", "--source", str(src), "--out", str(tmp_path / "refs")]) == 0
    ref = RobotReference.load(tmp_path / "refs" / f"{traj.clip_id}.npz")
    assert ref.robot_qpos.shape == (traj.num_frames, 30) and np.isfinite(ref.robot_qpos).all()
    assert main(["retarget", "--source", str(tmp_path / "nothing"), "--out", str(tmp_path / "r2")]) == 2


def test_data_estimates_gt_profile_reproduces_ground_truth(tiny_synth, tmp_path):
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.trajectory import load_source

    out = tmp_path / "gt"
    assert main(["data", "estimates", "--root", str(tiny_synth), "--profile", "gt", "--subset", "all",
                 "--out", str(out)]) == 0
    source = load_source(out)
    clips = list(DexYCB(tiny_synth, split="s0", subset="all"))
    assert sorted(source.clip_ids) == sorted(c.clip_id for c in clips)
    for clip in clips:
        est = source.load(clip.clip_id)
        np.testing.assert_allclose(est.hand_trans, clip.trajectory.hand_trans, atol=1e-9)
        np.testing.assert_allclose(est.obj_rotmat, clip.trajectory.obj_rotmat, atol=1e-9)


def test_retarget_refuses_an_unrealizable_reference(tmp_path, capsys):
    cfg = SynthConfig(subjects=3, sequences=5, seed=5)
    layers = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}
    cams = make_camera_rig(cfg, np.random.default_rng(0))
    traj = sequence_to_trajectory(make_sequence(cfg, layers.__getitem__, 2, 4, "004_sugar_box", cams))
    far = traj.replace(obj_trans=traj.obj_trans + np.array([0.0, 0.0, 0.4]))  # the hand never reaches the object
    src = tmp_path / "src"
    far.save(src / f"{far.clip_id}.npz")
    write_source_meta(src, "far", "test")
    capsys.readouterr()
    assert main(["retarget", "--source", str(src), "--out", str(tmp_path / "refs")]) == 2
    captured = capsys.readouterr()
    assert "tips_in_contact" in captured.err and "--allow-unrealizable" in captured.err
    assert "| clip | tip error" in captured.out
    assert not list((tmp_path / "refs").glob("*.npz"))
    assert main(["retarget", "--source", str(src), "--out", str(tmp_path / "refs"), "--allow-unrealizable"]) == 0
    assert (tmp_path / "refs" / f"{far.clip_id}.npz").is_file()
