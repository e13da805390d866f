"""Evaluation of trajectories and the smoothing baseline on generated clips."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dhoi_bench.core.model.baselines import smooth_rotations, smooth_trajectory, tune_window
from dhoi_bench.core.eval.evaluate import evaluate, object_info_from_meshes
from dhoi_bench.core.hand.mano import ManoLayer, load_mano
from dhoi_bench.core.world.synth import SynthConfig, make_camera_rig, make_sequence, sequence_to_trajectory

LAYERS = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}
INFO = object_info_from_meshes()


@pytest.fixture(scope="module")
def clips():
    cfg = SynthConfig(subjects=3, sequences=5, seed=5)
    cams = make_camera_rig(cfg, np.random.default_rng(0))
    return [sequence_to_trajectory(make_sequence(cfg, LAYERS.__getitem__, 2, i, o, cams))
            for i, o in enumerate(["025_mug", "004_sugar_box"])]


def _noisy(traj, seed, sigma_rot=0.08, sigma_t=0.01):
    rng = np.random.default_rng(seed)
    T = traj.num_frames
    dR = Rotation.from_rotvec(rng.normal(0, sigma_rot, (T * 16, 3))).as_matrix().reshape(T, 16, 3, 3)
    dO = Rotation.from_rotvec(rng.normal(0, sigma_rot, (T, 3))).as_matrix()
    return traj.replace(hand_rotmats=traj.hand_rotmats @ dR, hand_trans=traj.hand_trans + rng.normal(0, sigma_t, (T, 3)),
                        obj_rotmat=traj.obj_rotmat @ dO, obj_trans=traj.obj_trans + rng.normal(0, sigma_t, (T, 3)))


def test_perfect_prediction_scores_perfectly(clips):
    m = evaluate(clips, clips, LAYERS, INFO)
    assert m["mpjpe_mm"] < 1e-9 and m["pa_mpjpe_mm"] < 1e-6 and m["accel_mm_f2"] < 1e-9
    assert m["adds_auc10"] > 99 and m["deg5cm5_pct"] == 100 and m["d01_pct"] == 100
    assert m["frames"] == sum(c.num_frames for c in clips)


def test_noise_is_measured_and_smoothing_reduces_it(clips):
    noisy = [_noisy(c, k) for k, c in enumerate(clips)]
    m_noisy = evaluate(noisy, clips, LAYERS, INFO)
    smooth = [smooth_trajectory(n, 11) for n in noisy]
    m_smooth = evaluate(smooth, clips, LAYERS, INFO)
    assert m_noisy["mpjpe_mm"] > 5 and m_noisy["accel_mm_f2"] > 5
    assert m_smooth["accel_mm_f2"] < 0.5 * m_noisy["accel_mm_f2"]
    assert m_smooth["mpjpe_mm"] < m_noisy["mpjpe_mm"]
    assert m_smooth["adds_auc10"] > m_noisy["adds_auc10"]
    w = tune_window(noisy, clips, lambda p, g: evaluate(p, g, LAYERS, INFO)["mpjpe_mm"], windows=(3, 11))
    assert w == 11


def test_smooth_rotations_keeps_a_constant_rotation_and_handles_short_tracks():
    R = np.repeat(Rotation.from_rotvec([0.3, -2.0, 1.0]).as_matrix()[None], 9, 0)
    np.testing.assert_allclose(smooth_rotations(R, 7), R, atol=1e-12)
    np.testing.assert_allclose(smooth_rotations(R[:2], 7), R[:2], atol=1e-12)
