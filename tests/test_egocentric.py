"""The head-mounted camera of the built-in world (`core/world/egocentric.py`): its Fisheye624 is the pinhole it
renders with (checked with the HOT3D loader's projection), and its per-frame poses move and turn smoothly within
the stated amplitudes, deterministically under the generator, looking down at the action."""
from __future__ import annotations

import numpy as np
import pytest

from dhoi_bench.core.data.fisheye624 import fisheye624_project
from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.core.world.egocentric import (
    ARIA_RGB_FOCAL_PX, HeadMotion, aria_pinhole_K, head_camera_poses, look_at, pinhole_fisheye624_params,
    smooth_sway)

FPS = 30.0


def _focus(F=120):
    """A grasp-and-lift path [m]: rest, then a 15 cm lift with 10 cm sideways in 1.5 s (minimum jerk), then hold."""
    t = np.clip((np.arange(F) - 30) / 45.0, 0.0, 1.0)
    s = t ** 3 * (10 - 15 * t + 6 * t * t)
    return np.array([0.02, -0.01, 0.05]) + s[:, None] * np.array([0.10, 0.03, 0.15])


def _angle(Ra, Rb):
    """Geodesic angle [rad] between rotations (..., 3, 3), from the trace (independent of scipy)."""
    c = (np.einsum("...ij,...ij->...", Ra, Rb) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


@pytest.mark.parametrize("size", [(1408, 1408), (320, 240), (64, 48)])
def test_fisheye624_params_project_like_the_pinhole(size):
    W, H = size
    K = aria_pinhole_K(W, H)
    assert K[0, 0] == K[1, 1] == pytest.approx(ARIA_RGB_FOCAL_PX * W / 1408)
    assert (K[0, 2], K[1, 2]) == ((W - 1) / 2, (H - 1) / 2)
    params = pinhole_fisheye624_params(K, W, H)
    assert params.shape == (16,) and np.all(params[10:] == 0)
    # every pixel centre, and the image's outer corners, back-projected to random depths
    u, v = np.meshgrid(np.linspace(-0.5, W - 0.5, 97), np.linspace(-0.5, H - 0.5, 89))
    depth = np.random.default_rng(0).uniform(0.2, 2.0, u.shape)
    pts = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) * depth[..., None]
    err = np.abs(fisheye624_project(pts, params) - np.stack([u, v], -1)).max()
    assert err < 0.01 * W / 1408 + 1e-6, err
    # the zero-distortion Fisheye624 (equidistant) is a different camera: the fit is what makes them agree
    equidistant = np.r_[params[:4], np.zeros(12)]
    assert np.abs(fisheye624_project(pts, equidistant) - np.stack([u, v], -1)).max() > 0.05 * W


def test_head_poses_are_deterministic_under_the_generator():
    f = _focus()
    a = head_camera_poses(f, np.array([0.0, -1.0, 0.0]), "right", FPS, np.random.default_rng(3))
    b = head_camera_poses(f, np.array([0.0, -1.0, 0.0]), "right", FPS, np.random.default_rng(3))
    c = head_camera_poses(f, np.array([0.0, -1.0, 0.0]), "right", FPS, np.random.default_rng(4))
    assert np.array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3
    assert a.shape == (len(f), 4, 4)
    np.testing.assert_allclose(np.einsum("fji,fjk->fik", a[:, :3, :3], a[:, :3, :3]),
                               np.broadcast_to(np.eye(3), (len(f), 3, 3)), atol=1e-12)
    assert np.allclose(np.linalg.det(a[:, :3, :3]), 1.0) and np.all(a[:, 3] == [0, 0, 0, 1])


@pytest.mark.parametrize("side", ["right", "left"])
def test_head_moves_and_turns_smoothly_within_the_stated_amplitudes(side):
    f = _focus()
    F = len(f)
    K = aria_pinhole_K(320, 240)
    rot_peaks, trans_peaks = [], []
    for seed in range(12):
        body = np.array([np.cos(seed), np.sin(seed), 0.0])
        T = head_camera_poses(f, body, side, FPS, np.random.default_rng(seed))
        R, e = T[:, :3, :3], T[:, :3, 3]
        # amplitudes, pairwise (no mean orientation needed): within 2 x the bounds from the mean pose
        pair_rot = _angle(R[:, None], R[None]).max()
        pair_trans = np.linalg.norm(e[:, None] - e[None], axis=-1).max()
        assert np.degrees(pair_rot) <= 2 * 15.0 + 1e-9 and pair_trans <= 2 * 0.05 + 1e-12
        rot_peaks.append(np.degrees(pair_rot) / 2)
        trans_peaks.append(pair_trans / 2)
        # smooth: speeds a head has while watching its hands, and no frame-to-frame jitter
        step_rot = np.degrees(_angle(R[:-1], R[1:])) * FPS            # deg/s
        step_trans = np.linalg.norm(np.diff(e, axis=0), axis=1) * FPS  # m/s
        assert step_rot.max() < 45.0 and step_trans.max() < 0.25, (step_rot.max(), step_trans.max())
        accel = np.linalg.norm(np.diff(e, 2, axis=0), axis=1).max() * FPS ** 2   # m/s^2
        assert accel < 1.5, accel
        # a head above and beside the workspace, 0.4-0.62 m from it, looking down at the action
        c = f.mean(0)
        dist = np.linalg.norm(e - c, axis=1)
        assert dist.min() > 0.4 - 0.06 and dist.max() < 0.62 + 0.06
        assert np.all(R[:, 2, 2] < -np.sin(np.radians(30)))          # optical axis at least 30 deg below level
        off_axis = np.degrees(np.arccos(np.einsum("fi,fi->f", R[:, :, 2], (f - e) /
                                                   np.linalg.norm(f - e, axis=1, keepdims=True))))
        assert off_axis.max() < 25.0
        # the focus is in the 320 x 240 image in every frame
        p = np.einsum("fji,fj->fi", R, f - e) @ K.T
        uv = p[:, :2] / p[:, 2:]
        assert np.all(p[:, 2] > 0) and np.all((uv >= 0) & (uv <= [319, 239]))
        # above the body side of the table, and beside the working arm: left of it for a right hand
        assert np.all((e - c) @ body > 0)
        viewer_right = np.cross(-body, [0.0, 0.0, 1.0])
        assert np.all(((e - c) @ viewer_right) * (1 if side == "right" else -1) < 0)
    # it does move and turn: peaks of a few cm and 5-15 deg
    assert min(trans_peaks) > 0.005 and max(trans_peaks) <= 0.05
    assert min(rot_peaks) > 2.0 and max(rot_peaks) > 5.0, rot_peaks


def test_bounds_scale_the_motion_down_to_them():
    f = _focus()
    tight = HeadMotion(max_rot_deg=2.0, max_trans_m=0.004)
    T = head_camera_poses(f, np.array([1.0, 0.0, 0.0]), "right", FPS, np.random.default_rng(0), tight)
    from scipy.spatial.transform import Rotation
    R_mean = Rotation.from_matrix(T[:, :3, :3]).mean().as_matrix()
    assert 1.99 < np.degrees(_angle(R_mean[None], T[:, :3, :3])).max() <= 2.0 + 1e-7
    assert np.linalg.norm(T[:, :3, 3] - T[:, :3, 3].mean(0), axis=1).max() == pytest.approx(0.004, abs=1e-9)
    still = HeadMotion(follow_gain=0.0, lean=0.0, sway_trans_m=(0.0, 0.0), sway_rot_deg=(0.0, 0.0),
                       sway_roll_deg=(0.0, 0.0))
    T = head_camera_poses(f, np.array([1.0, 0.0, 0.0]), "left", FPS, np.random.default_rng(0), still)
    assert np.abs(T - T[0]).max() < 1e-12          # no sway and no following: a static camera


def test_sway_peaks_at_its_amplitude_and_look_at_has_no_roll():
    s = smooth_sway(np.random.default_rng(1), 200, FPS, np.array([0.02, 0.0, 0.5]), (0.15, 0.6))
    np.testing.assert_allclose(np.abs(s).max(0), [0.02, 0.0, 0.5], rtol=1e-12)
    R = look_at(np.array([0.3, -0.4, 0.5]), np.zeros(3))
    assert abs(R[2, 0]) < 1e-12                              # camera x axis horizontal: no roll
    np.testing.assert_allclose(R[:, 2], -np.array([0.3, -0.4, 0.5]) / np.linalg.norm([0.3, -0.4, 0.5]))
    assert R[2, 1] < 0                                       # image y points down in the world


def test_bad_inputs_are_refused():
    with pytest.raises(ShapeError, match=r"\(F, 3\)"):
        head_camera_poses(np.zeros((5, 2)), np.array([1.0, 0, 0]), "right", FPS, np.random.default_rng(0))
    with pytest.raises(ValidationError, match="side"):
        head_camera_poses(_focus(), np.array([1.0, 0, 0]), "both", FPS, np.random.default_rng(0))
    with pytest.raises(ValidationError, match="elevation"):
        HeadMotion(elevation_deg=(45.0, 95.0))
