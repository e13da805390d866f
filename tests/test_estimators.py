"""Frozen estimators: calibration of the simulated profiles, GT independence, precomputed sources, converters."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dhoi_bench.core.inputs import converters as CV
from dhoi_bench.core.inputs import estimators as E
from dhoi_bench.core.eval.calibration import TARGETS, calibration_metrics
from dhoi_bench.core.errors import DhoiError, FormatError, MissingFileError, ShapeError, ValidationError
from dhoi_bench.core.trajectory import HOITrajectory, write_source_meta

# Targets: the paper's input rows (`calibration.TARGETS`, each with its source and band).
SUBJECTS = 6  # s0 test split: subjects 2..5, sequence 4 -> 4 sequences x 2 cameras


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    """The built-in s0 test split (rendered, so seg exists), read back with the DexYCB loader."""
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.data.dexycb_writer import write_sequence
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.world.synth import SynthConfig, make_camera_rig, make_sequence_or_fallback, object_assignment
    cfg = SynthConfig(subjects=SUBJECTS, sequences=5, num_cameras=2, width=160, height=120)
    layers = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}
    root = tmp_path_factory.mktemp("dexycb")
    cams = make_camera_rig(cfg, np.random.default_rng([cfg.seed, 7]))
    objs = object_assignment(cfg)
    for s in range(2, SUBJECTS):
        seq = make_sequence_or_fallback(cfg, lambda side: layers[side], s, 4, objs[(s, 4)], cams)
        write_sequence(root, seq, layers[seq.side], render=True)
    clips = list(DexYCB(root, "s0", "all", hand_models=layers))
    occ = {c.clip_id: E.SimulatedEstimator("gt", 0, layers).occlusion(c) for c in clips}
    return clips, layers, occ


@pytest.mark.parametrize("name", ["dexycb", "hot3d"])
def test_profile_calibration(split, name):
    """The hand targets hold on this 8-clip split too; the object ones (whose value depends on which objects a split
    holds) within twice their band (the full-split table is leaderboards/estimator_calibration.md)."""
    clips, layers, occ = split
    # The slow error has few independent samples per clip, so one seed on 8 clips varies a lot (see the
    # calibration table); the mean over 4 fixed seeds is what the targets constrain.
    rows = []
    for seed in range(4):
        est = E.SimulatedEstimator(name, seed, layers)
        rows.append(calibration_metrics([(est.estimate(c.trajectory, *occ[c.clip_id]), c.trajectory)
                                           for c in clips], layers, structure=False))
    assert rows[0]["frames"] > 500
    for t in TARGETS[name]:
        if t.band is None:
            continue
        lo, hi = t.band
        if not t.source.endswith("WiLoR input row"):
            lo, hi = lo - (hi - lo) / 2, hi + (hi - lo) / 2
        v = float(np.mean([r[t.metric] for r in rows]))
        assert lo <= v <= hi, f"{name}: {t.metric} = {v:.2f}, target [{lo}, {hi}] ({t.source})"


def test_gt_profile_is_identity(split):
    clips, layers, _ = split
    gt = clips[0].trajectory
    y = E.SimulatedEstimator("gt", 3, layers).estimate(clips[0])
    for k in ("hand_rotmats", "hand_trans", "betas", "obj_rotmat", "obj_trans"):
        np.testing.assert_array_equal(getattr(y, k), getattr(gt, k))


def test_occlusion_from_seg_matches_rerender(split):
    """The seg-based occlusion and the re-rendered approximation agree on the built-in world (same renderer)."""
    clips, layers, occ = split
    c = clips[0]
    from dhoi_bench.core.world.objects import load_object
    h, o = E.occlusion_fractions(c.trajectory, layers[c.trajectory.side], load_object(c.object_name, c.root),
                                 c.width, c.height, seg=None)
    np.testing.assert_allclose(h, occ[c.clip_id][0], atol=1e-9)
    np.testing.assert_allclose(o, occ[c.clip_id][1], atol=1e-9)
    assert (o > 0).any() or (h > 0).any()


def test_errors_grow_with_occlusion(split):
    clips, layers, _ = split
    gt = clips[0].trajectory
    est = E.SimulatedEstimator("dexycb", 0, layers)
    T = gt.num_frames
    lo, hi = est.estimate(gt, np.zeros(T), np.zeros(T)), est.estimate(gt, np.ones(T), np.ones(T))
    # the image evidence weakens (sigma x (1 + occlusion_gain)): the keypoints' reprojection error grows
    px = []
    for y in (lo, hi):
        kp = [E.hand_geometry(layers[gt.side], x).keypoints for x in (y.replace(hand_trans=gt.hand_trans,
                                                                                  betas=gt.betas), gt)]
        px.append(np.linalg.norm(kp[0][..., :2] / kp[0][..., 2:] - kp[1][..., :2] / kp[1][..., 2:], axis=-1).mean())
    obj = [np.linalg.norm(y.obj_trans - gt.obj_trans, axis=1).mean() for y in (lo, hi)]
    assert px[1] > 1.2 * px[0] and obj[1] > 1.2 * obj[0]


# ------------------------------------------------------------------------------------------ GT independence
def _synthetic_gt(T=90, clip_id="clipA", seed=0) -> HOITrajectory:
    rng = np.random.default_rng(seed)
    hand = Rotation.from_rotvec(rng.normal(0, 0.3, (T * 16, 3))).as_matrix().reshape(T, 16, 3, 3)
    t = np.linspace(0, 1, T)[:, None]
    return HOITrajectory(hand_rotmats=hand, hand_trans=np.array([0.0, 0.0, 0.5]) + 0.1 * t, betas=np.zeros(10),
                         side="right", obj_rotmat=Rotation.from_rotvec(rng.normal(0, 1, (T, 3))).as_matrix(),
                         obj_trans=np.array([0.05, 0.0, 0.55]) + 0.05 * t, object_name="025_mug", fps=30.0,
                         frame="camera", K=np.array([[300.0, 0, 80], [0, 300, 60], [0, 0, 1]]), clip_id=clip_id)


def test_seeded_per_clip_and_deterministic():
    est = E.SimulatedEstimator("hot3d", 5)
    a, b = _synthetic_gt(clip_id="A"), _synthetic_gt(clip_id="B")
    occ = np.full(a.num_frames, 0.2)
    ya = est.estimate(a, occ, occ)
    # same call again, and after estimating another clip: identical
    est.estimate(b, occ, occ)
    np.testing.assert_array_equal(est.estimate(a, occ, occ).hand_trans, ya.hand_trans)
    # a fresh estimator with the same seed on clip A, having seen a *different* clip B first
    est2 = E.SimulatedEstimator("hot3d", 5)
    est2.estimate(_synthetic_gt(clip_id="B", seed=9), occ, occ)
    y2 = est2.estimate(a, occ, occ)
    np.testing.assert_array_equal(y2.hand_rotmats, ya.hand_rotmats)
    np.testing.assert_array_equal(y2.obj_trans, ya.obj_trans)
    # another clip id or seed gives other noise
    assert not np.allclose(est.estimate(a.replace(clip_id="C"), occ, occ).hand_trans, ya.hand_trans)
    assert not np.allclose(E.SimulatedEstimator("hot3d", 6).estimate(a, occ, occ).hand_trans, ya.hand_trans)


def test_frame_t_depends_only_on_its_support():
    """Changing GT (and occlusion) at frames >= c leaves every frame before the last valid frame before c alone."""
    est = E.SimulatedEstimator("hot3d", 1)
    gt = _synthetic_gt(T=120)
    T, c = gt.num_frames, 70
    occ = np.full(T, 0.3)
    y = est.estimate(gt, occ, occ)
    R2 = gt.hand_rotmats.copy()
    R2[c:] = Rotation.random(T - c, random_state=3).as_matrix()[:, None]
    occ2 = occ.copy()
    occ2[c:] = 0.9
    gt2 = gt.replace(hand_rotmats=R2, hand_trans=gt.hand_trans + (np.arange(T) >= c)[:, None] * 0.2,
                     obj_trans=gt.obj_trans - (np.arange(T) >= c)[:, None] * 0.1)
    y2 = est.estimate(gt2, occ2, occ2)
    last_valid = np.flatnonzero(y.valid[:c])[-1]
    assert last_valid > 40
    for k in ("hand_rotmats", "hand_trans", "obj_rotmat", "obj_trans"):
        np.testing.assert_array_equal(getattr(y2, k)[: last_valid + 1], getattr(y, k)[: last_valid + 1])
    # the noise sequence itself does not depend on the clip length either
    y_short = est.estimate(gt.slice(0, 100), occ[:100], occ[:100])
    np.testing.assert_array_equal(y_short.hand_trans[:last_valid + 1], y.hand_trans[:last_valid + 1])


def test_error_is_mostly_slow_and_along_the_ray():
    gt = _synthetic_gt(T=600)
    prof = E.PROFILES["dexycb"]
    prof = E.EstimatorProfile("no_events", hand=E.HandNoise(**{**prof.hand.__dict__, "gross": E.Episodes(),
                                                               "missed": E.Episodes()}))
    y = E.SimulatedEstimator(prof, 0).estimate(gt, np.zeros(600), np.zeros(600))
    j0 = lambda b: E.SimulatedEstimator(prof)._rest(b, "right")[0]  # noqa: E731
    e = y.hand_trans - gt.hand_trans - (j0(gt.betas) - j0(y.betas))
    ray = (gt.hand_trans + j0(gt.betas))
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    along = (e * ray).sum(1)
    lateral = np.linalg.norm(e - along[:, None] * ray, axis=1)
    assert np.sqrt((along**2).mean()) > 1.5 * np.sqrt((lateral**2).mean())
    # slow: the lag-1 autocorrelation of the depth error is close to 1
    assert np.corrcoef(along[:-1], along[1:])[0, 1] > 0.9


def test_missed_frames_are_filled_and_flagged():
    prof = E.EstimatorProfile("misses", hand=E.HandNoise(missed=E.Episodes(0.05, 4.0, 8), fill="hold"),
                              obj=E.ObjectNoise(missed=E.Episodes(0.05, 4.0, 8), fill="interpolate"))
    gt = _synthetic_gt(T=200)
    y = E.SimulatedEstimator(prof, 0).estimate(gt)
    assert 0 < (~y.valid).sum() < 100
    bad = np.flatnonzero(~y.valid)
    t = bad[bad > 0][0]
    # hold: a missed hand frame repeats the previous frame (unless it is a missed object-only frame)
    hand_missed = np.any(y.hand_trans[1:] - y.hand_trans[:-1] == 0, axis=1)
    assert hand_missed.any()
    assert np.isfinite(y.obj_trans).all() and t >= 1


def test_smooth_noise_unit_variance_and_prefix_stable():
    s = E.smooth_noise(np.random.default_rng(0), 20000, 2, 20.0)
    assert abs(s.std() - 1) < 0.1
    acc = np.diff(s, 2, axis=0).std()
    assert acc < 0.05  # white noise: sqrt(6) = 2.45
    np.testing.assert_array_equal(E.smooth_noise(np.random.default_rng(0), 50, 2, 20.0), s[:50])


def test_profile_validation():
    with pytest.raises(ValidationError, match="pose_prior"):
        E.HandNoise(pose_prior=-1.0)
    with pytest.raises(ValidationError, match="mean_shrink"):
        E.HandNoise(mean_shrink=1.5)
    with pytest.raises(ValidationError, match="sym_texture"):
        E.ObjectNoise(sym_texture=2.0)
    with pytest.raises(ValidationError, match="fill"):
        E.ObjectNoise(fill="spline")
    with pytest.raises(ValidationError, match="unknown"):
        E.get_profile("wilor")
    with pytest.raises(ShapeError):
        E.SimulatedEstimator("dexycb").estimate(_synthetic_gt(), np.zeros(3), np.zeros(3))


# ------------------------------------------------------------------------------------------ on disk
def test_write_estimates_and_precomputed_round_trip(split, tmp_path):
    clips, layers, _ = split
    out = E.write_estimates(clips[:2], "dexycb", tmp_path / "est", seed=4, hand_layers=layers, progress=False)
    meta = json.loads((out / "source.json").read_text())
    assert meta["config"]["seed"] == 4 and meta["config"]["profile"]["name"] == "dexycb"
    src = E.PrecomputedSource(out)
    assert isinstance(src, E.EstimatorSource)
    direct = E.SimulatedEstimator("dexycb", 4, layers)
    for c, y in zip(clips[:2], E.iter_estimates(src, clips[:2])):
        ref = direct.estimate(c)
        np.testing.assert_array_equal(y.hand_rotmats, ref.hand_rotmats)
        np.testing.assert_array_equal(y.obj_trans, ref.obj_trans)
        np.testing.assert_array_equal(y.valid, ref.valid)
    with pytest.raises(MissingFileError, match=clips[2].clip_id):
        src.estimate(clips[2])


def test_precomputed_errors(tmp_path):
    with pytest.raises(MissingFileError):
        E.PrecomputedSource(tmp_path / "nope")
    (tmp_path / "s").mkdir()
    with pytest.raises(MissingFileError, match="source.json"):
        E.PrecomputedSource(tmp_path / "s")
    (tmp_path / "s" / "source.json").write_text("{not json")
    with pytest.raises(FormatError):
        E.PrecomputedSource(tmp_path / "s")
    write_source_meta(tmp_path / "s", "x", "y")
    gt = _synthetic_gt(clip_id="A")
    (tmp_path / "s" / "A.npz").write_bytes(b"garbage")
    with pytest.raises(FormatError, match="A.npz"):
        E.PrecomputedSource(tmp_path / "s").estimate(gt)
    gt.slice(0, 10).save(tmp_path / "s" / "A.npz")
    with pytest.raises(FormatError, match="frames"):
        E.PrecomputedSource(tmp_path / "s").estimate(gt)


# ------------------------------------------------------------------------------------------ converters
def test_from_wilor_outputs_reproduces_mano_and_interpolates():
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    layer = ManoLayer(load_mano(None, side="right")).double()
    T = 6
    rng = np.random.default_rng(0)
    aa = rng.normal(0, 0.3, (T, 16, 3))
    cam_t = np.array([0.02, -0.01, 0.6]) + 0.01 * np.arange(T)[:, None]
    betas = rng.normal(0, 0.5, 10)
    frames = []
    for t in range(T):
        go = aa[t, 0] if t % 2 else Rotation.from_rotvec(aa[t, 0]).as_matrix()[None]   # aa and rotmat forms
        hp = aa[t, 1:].reshape(45) if t % 2 else Rotation.from_rotvec(aa[t, 1:]).as_matrix()
        frames.append({"global_orient": go, "hand_pose": hp, "betas": betas, "pred_cam_t_full": cam_t[t],
                       "pred_vertices": np.zeros((778, 3))})
    frames[3] = None
    track = CV.from_wilor_outputs(frames, T)
    assert track.valid.tolist() == [True, True, True, False, True, True]
    with torch.no_grad():
        ours = layer.forward_rotmats(torch.as_tensor(track.hand_rotmats[0]), torch.as_tensor(track.betas),
                                     torch.as_tensor(track.hand_trans[0])).verts.numpy()
        ref = layer(torch.as_tensor(aa[0, 0]), torch.as_tensor(aa[0, 1:].reshape(45)), torch.as_tensor(betas),
                    torch.zeros(3, dtype=torch.float64)).verts.numpy() + cam_t[0]
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    np.testing.assert_allclose(track.hand_trans[3], 0.5 * (cam_t[2] + cam_t[4]), atol=1e-12)
    mid = Rotation.from_matrix(track.hand_rotmats[2, 0]).inv() * Rotation.from_matrix(track.hand_rotmats[3, 0])
    full = Rotation.from_matrix(track.hand_rotmats[2, 0]).inv() * Rotation.from_matrix(track.hand_rotmats[4, 0])
    np.testing.assert_allclose(mid.magnitude(), 0.5 * full.magnitude(), atol=1e-9)
    near = CV.from_wilor_outputs(dict(enumerate(frames[:3])), T, fill="nearest")
    np.testing.assert_array_equal(near.hand_trans[5], near.hand_trans[2])


def test_from_wilor_mirrored_left_hand():
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    right = ManoLayer(load_mano(None, side="right")).double()
    left = ManoLayer(load_mano(None, side="left")).double()
    aa = np.random.default_rng(1).normal(0, 0.3, (16, 3))
    cam_t = np.array([0.0, 0.0, 0.5])
    track = CV.from_wilor_outputs([{"global_orient": aa[0], "hand_pose": aa[1:], "betas": np.zeros(10),
                                   "cam_t": cam_t}], 1, side="left", mirrored=True)
    with torch.no_grad():
        r = right(torch.as_tensor(aa[0]), torch.as_tensor(aa[1:].reshape(45))).verts.numpy()
        lv = left.forward_rotmats(torch.as_tensor(track.hand_rotmats[0]), None,
                                  torch.as_tensor(track.hand_trans[0])).verts.numpy()
    np.testing.assert_allclose(lv, r * np.array([-1.0, 1, 1]) + cam_t, atol=1e-6)


def test_from_wilor_errors():
    good = {"global_orient": np.zeros(3), "hand_pose": np.zeros(45), "betas": np.zeros(10), "cam_t": np.zeros(3)}
    with pytest.raises(FormatError, match="frame 1 misses"):
        CV.from_wilor_outputs([good, {"global_orient": np.zeros(3)}], 2)
    with pytest.raises(ShapeError, match="hand_pose"):
        CV.from_wilor_outputs([{**good, "hand_pose": np.zeros(44)}], 1)
    with pytest.raises(ShapeError, match="expected num_frames"):
        CV.from_wilor_outputs([good], 3)
    with pytest.raises(ValidationError, match="no frame"):
        CV.from_wilor_outputs([None, None], 2)


def test_from_foundationpose_and_assemble():
    T = 5
    R = Rotation.from_rotvec(np.outer(np.arange(T), [0, 0, 0.2])).as_matrix()
    poses = np.tile(np.eye(4), (T, 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = R, np.outer(np.arange(T), [0.01, 0, 0]) + [0, 0, 0.6]
    poses[2] = np.nan
    obj = CV.from_foundationpose_outputs(poses.astype(np.float32), T)
    assert obj.valid.tolist() == [True, True, False, True, True]
    np.testing.assert_allclose(obj.obj_rotmat, R, atol=1e-6)
    np.testing.assert_allclose(obj.obj_trans[2], [0.02, 0, 0.6], atol=1e-6)
    hand = CV.from_wilor_outputs([{"global_orient": np.zeros(3), "hand_pose": np.zeros(45), "betas": np.zeros(10),
                                  "cam_t": np.zeros(3)}] * T, T)
    K = np.array([[300.0, 0, 80], [0, 300, 60], [0, 0, 1]])
    traj = CV.assemble_trajectory(hand, obj, object_name="025_mug", fps=30.0, K=K, clip_id="c")
    assert traj.valid.tolist() == obj.valid.tolist() and traj.frame == "camera"
    bad = poses.copy()
    bad[1, :3, :3] *= 2.0
    with pytest.raises(ValidationError, match="frame 1"):
        CV.from_foundationpose_outputs(bad, T)
    with pytest.raises(ShapeError):
        CV.from_foundationpose_outputs([np.eye(3)] * T, T)
    with pytest.raises(DhoiError):
        CV.assemble_trajectory(hand, CV.from_foundationpose_outputs(poses[:4], 4), object_name="025_mug", fps=30.0,
                              K=K, clip_id="c")
