"""The egocentric camera of the built-in world: a head-mounted RGB camera that moves and turns with the head.

Glossary: F frames; W x H image [px]; world frame of `core/world/synth.py` (table top z = 0, z up, metres);
camera frame OpenCV (x right, y down, z forward); T_world_cam (F, 4, 4) maps camera to world coordinates.

Intrinsics ("pinhole after undistortion"). HOT3D's RGB stream (Aria `camera-rgb`, stream 214-1) is a Fisheye624
camera with a focal length of about `ARIA_RGB_FOCAL_PX` = 610 px at `ARIA_RGB_SIZE_PX` = 1408 x 1408 (the
calibration tests/test_hot3d.py uses; not checked against a real HOT3D file). The built-in world renders it
rectified to a pinhole of the same focal length, as projectaria_tools' `get_linear_camera_calibration(W, H, f)`
rectifies it: f = 610 W / 1408, principal point at the image centre ((W - 1) / 2, (H - 1) / 2) in the
pixel-centre-at-integer convention of `render.py`; 98 deg horizontal field of view. HOT3D-Clips files hold a
Fisheye624 model, so `pinhole_fisheye624_params` gives the Fisheye624 parameters whose projection is this pinhole
inside the image: no tangential or thin-prism terms, the radial polynomial theta (1 + k0 theta^2 + ... + k5
theta^12) least-squares fitted to tan(theta) over the image's field angles (error < 0.01 px at 1408 px wide,
tests/test_egocentric.py). Points outside the image do not project as a pinhole would.

Head motion (`head_camera_poses`; deterministic given the random generator). The person sits on the side of the
table that the forearm comes from, looks down at the hands and follows the action a little with the head (gaze
shifts are shared by eyes and head; the head does part of it):
1. nominal eye: e0 = c + D (cos(el) b + sin(el) z) - s l r, with c the clip's mean focus point, b the horizontal
   direction from the hand towards the elbow (`body_direction`), r = (-b) x z the viewer's right, s = +1 for a
   right hand and -1 for a left one (the head is beside the working arm, not above it); D ~ U(0.4, 0.6) m,
   el ~ U(45, 65) deg looking down, l ~ U(0.06, 0.12) m. The eye is sqrt(D^2 + l^2) <= 0.62 m from c.
2. gaze target: g(t) = c + squash(gain (smooth(focus)(t) - c)), smooth a zero-phase Gaussian of sigma 0.2 s
   (gaze leads the hand, so no lag), gain 0.6, and squash a radial tanh that keeps the offset below
   D tan(9 deg): the head turns at most ~9 deg to follow the action.
3. eye: e(t) = e0 + lean (g(t) - c) + sway_t(t), lean 0.25 (the head leans after the action).
4. orientation: R(t) = look_at(e(t), g(t), up z) exp(sway_r(t)), sway_r in the camera frame.
5. sway: each coordinate is a sum of 3 sinusoids (frequency U(0.15, 0.6) Hz, phase U(0, 2 pi), weight U(0.5, 1))
   scaled so that its peak over the clip is its amplitude: translation U(0.5, 2) cm per world axis; pitch and
   yaw U(3, 4.5) deg, roll U(1, 2) deg.
6. bounds: the rotation from the clip's mean orientation (chordal mean) is at most `max_rot_deg` = 15 deg and the
   translation from the mean position at most `max_trans_m` = 0.05 m; a clip whose peak exceeds a bound has its
   deviations (rotation vectors from the mean, offsets from the mean) scaled down to it, which keeps the motion
   smooth.
Every term is band-limited (0.6 Hz sway, 0.2 s smoothing of the minimum-jerk hand motion), so the camera moves
smoothly; tests/test_egocentric.py measures its speeds. Measured on the first 10 sequences of seed 0 (before the
bounds act, which they did not there): peak rotation from the mean 4.4-11.0 deg, peak translation 1.1-3.6 cm, at
most 20 deg/s and 0.08 m/s, the object 0.34-0.65 m from the camera and in view in every frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from dhoi_bench.core.errors import ShapeError, ValidationError

__all__ = ["ARIA_RGB_FOCAL_PX", "ARIA_RGB_SIZE_PX", "RGB_STREAM", "HeadMotion", "EgoCamera", "aria_pinhole_K",
           "pinhole_fisheye624_params", "look_at", "smooth_sway", "body_direction", "head_camera_poses",
           "sequence_camera"]

ARIA_RGB_FOCAL_PX = 610.0
ARIA_RGB_SIZE_PX = 1408
RGB_STREAM = "214-1"
_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class HeadMotion:
    """Ranges of the head model (module docstring, steps 1-6); (lo, hi) pairs are uniform ranges.

    distance_m: D [m]; elevation_deg: el; lateral_m: l [m]; follow_gain, follow_max_deg, follow_sigma_s [s], lean:
    gaze following; sway_trans_m [m] per axis, sway_rot_deg (pitch, yaw), sway_roll_deg, sway_hz [Hz]: sway;
    max_rot_deg, max_trans_m [m]: bounds from the clip's mean pose.
    """

    distance_m: tuple[float, float] = (0.4, 0.6)
    elevation_deg: tuple[float, float] = (45.0, 65.0)
    lateral_m: tuple[float, float] = (0.06, 0.12)
    follow_gain: float = 0.6
    follow_max_deg: float = 9.0
    follow_sigma_s: float = 0.2
    lean: float = 0.25
    sway_trans_m: tuple[float, float] = (0.005, 0.02)
    sway_rot_deg: tuple[float, float] = (3.0, 4.5)
    sway_roll_deg: tuple[float, float] = (1.0, 2.0)
    sway_hz: tuple[float, float] = (0.15, 0.6)
    max_rot_deg: float = 15.0
    max_trans_m: float = 0.05

    def __post_init__(self) -> None:
        for name in ("distance_m", "elevation_deg", "lateral_m", "sway_trans_m", "sway_rot_deg", "sway_roll_deg",
                     "sway_hz"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValidationError(f"HeadMotion.{name}: need 0 <= lo <= hi, got {(lo, hi)}")
        if not 0 < self.elevation_deg[1] < 90:
            raise ValidationError(f"HeadMotion.elevation_deg: need angles below 90 deg, got {self.elevation_deg}")
        if self.distance_m[0] <= 0 or self.sway_hz[0] <= 0:
            raise ValidationError("HeadMotion: distance_m and sway_hz must be positive")
        if not (0 <= self.follow_gain and 0 <= self.follow_max_deg < 90 and self.follow_sigma_s >= 0
                and 0 <= self.lean < 1 and self.max_rot_deg > 0 and self.max_trans_m > 0):
            raise ValidationError(f"HeadMotion: out-of-range gaze or bound parameters in {self}")


@dataclass(frozen=True)
class EgoCamera:
    """The head camera of one clip: K (3, 3) pinhole [px] for width x height, T_world_cam (F, 4, 4) per frame,
    fisheye_params (16,) the equivalent Fisheye624 [fx, fy, cx, cy, k0..k5, p0, p1, s0..s3] (module docstring)."""

    K: np.ndarray
    width: int
    height: int
    T_world_cam: np.ndarray
    fisheye_params: np.ndarray
    stream: str = RGB_STREAM

    def __post_init__(self) -> None:
        if np.shape(self.K) != (3, 3) or np.shape(self.fisheye_params) != (16,):
            raise ShapeError(f"EgoCamera: K {np.shape(self.K)} / fisheye_params {np.shape(self.fisheye_params)}, "
                             "expected (3, 3) / (16,)")
        T = np.asarray(self.T_world_cam)
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ShapeError(f"EgoCamera.T_world_cam: got shape {T.shape}, expected (F, 4, 4)")

    @property
    def num_frames(self) -> int:
        return int(np.shape(self.T_world_cam)[0])


# ------------------------------------------------------------------------------------------------ intrinsics
def aria_pinhole_K(width: int, height: int) -> np.ndarray:
    """(3, 3) pinhole K [px] of the rectified Aria RGB camera at width x height (module docstring)."""
    if width < 1 or height < 1:
        raise ValidationError(f"aria_pinhole_K: need a positive image size, got {width} x {height}")
    f = ARIA_RGB_FOCAL_PX * width / ARIA_RGB_SIZE_PX
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def pinhole_fisheye624_params(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(16,) Fisheye624 parameters [fx, fy, cx, cy, k0..k5, 0, 0, 0, 0, 0, 0] projecting like pinhole K inside
    the width x height image: k least-squares fitted so that theta (1 + sum_i k_i theta^(2 i + 2)) = tan(theta)
    for field angles theta from 0 to the image corners' (plus 0.02 rad)."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ShapeError(f"pinhole_fisheye624_params K: got shape {K.shape}, expected (3, 3)")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    corners = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [-0.5, height - 0.5], [width - 0.5, height - 0.5]])
    r = np.hypot((corners[:, 0] - cx) / fx, (corners[:, 1] - cy) / fy).max()
    theta = np.linspace(1e-4, np.arctan(r) + 0.02, 4000)
    A = np.stack([theta ** (2 * i + 3) for i in range(6)], axis=1)     # theta_d - theta = sum k_i theta^(2i+3)
    k = np.linalg.lstsq(A, np.tan(theta) - theta, rcond=None)[0]
    return np.concatenate([[fx, fy, cx, cy], k, np.zeros(6)])


# ------------------------------------------------------------------------------------------------ motion pieces
def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = _UP) -> np.ndarray:
    """(..., 3, 3) camera-to-world rotation of OpenCV cameras at eye (..., 3) looking at target (..., 3), no roll."""
    z = target - eye
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    x = np.cross(z, up)
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    if np.any(n < 1e-6):
        raise ValidationError("look_at: the view direction is parallel to the up vector")
    x = x / n
    return np.stack([x, np.cross(z, x), z], axis=-1)


def smooth_sway(rng: np.random.Generator, num_frames: int, fps: float, amplitude: np.ndarray,
                hz: tuple[float, float]) -> np.ndarray:
    """(F, D) smooth sway, D = len(amplitude): per coordinate 3 sinusoids (frequency U(hz), random phase, weight
    U(0.5, 1)), scaled so that the peak |value| over the F frames equals that coordinate's amplitude."""
    amplitude = np.asarray(amplitude, dtype=np.float64)
    D = amplitude.shape[0]
    t = np.arange(num_frames)[:, None, None] / fps                   # (F, 1, 1) [s]
    freq = rng.uniform(hz[0], hz[1], (1, D, 3))
    phase = rng.uniform(0.0, 2 * np.pi, (1, D, 3))
    weight = rng.uniform(0.5, 1.0, (1, D, 3))
    s = (weight * np.sin(2 * np.pi * freq * t + phase)).sum(-1)     # (F, D)
    peak = np.abs(s).max(axis=0)
    return s * (amplitude / np.where(peak > 0, peak, 1.0))


def body_direction(wrist: np.ndarray, finger_base: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """(3,) horizontal unit direction from the hand towards the elbow: the mean over frames of wrist (F, 3) minus
    the middle finger's base joint (F, 3), projected on the table plane; `fallback` (3,) when that is ~vertical."""
    d = (np.asarray(wrist) - np.asarray(finger_base)).mean(axis=0)
    d[2] = 0.0
    if np.linalg.norm(d) < 1e-3:
        d = np.asarray(fallback, dtype=np.float64).copy()
        d[2] = 0.0
    n = np.linalg.norm(d)
    if n < 1e-9:
        raise ValidationError("body_direction: neither the forearm nor the fallback has a horizontal component")
    return d / n


def _squash(offset: np.ndarray, limit: float) -> np.ndarray:
    """Radial tanh: offsets (F, 3) keep their direction, norms n -> limit tanh(n / limit) (< limit, ~n when small)."""
    n = np.linalg.norm(offset, axis=-1, keepdims=True)
    if limit <= 0:
        return np.zeros_like(offset)
    return offset * np.where(n > 1e-12, limit * np.tanh(n / limit) / np.where(n > 1e-12, n, 1.0), 1.0)


def head_camera_poses(focus: np.ndarray, body_dir: np.ndarray, side: str, fps: float, rng: np.random.Generator,
                      motion: HeadMotion = HeadMotion()) -> np.ndarray:
    """T_world_cam (F, 4, 4) of a head-mounted camera looking at `focus` (F, 3) [m] (module docstring).

    body_dir (3,): horizontal direction from the workspace towards the person (`body_direction`); side: "right" or
    "left", the working hand; fps [1/s]; rng: the only source of randomness (same generator state, same poses).
    """
    focus = np.asarray(focus, dtype=np.float64)
    if focus.ndim != 2 or focus.shape[1] != 3 or focus.shape[0] < 1:
        raise ShapeError(f"head_camera_poses focus: got shape {focus.shape}, expected (F, 3) with F >= 1")
    if side not in ("right", "left"):
        raise ValidationError(f"head_camera_poses side: got {side!r}, expected 'right' or 'left'")
    if fps <= 0:
        raise ValidationError(f"head_camera_poses fps: got {fps}, expected > 0")
    F = focus.shape[0]
    m = motion
    b = np.asarray(body_dir, dtype=np.float64).copy()
    b[2] = 0.0
    b /= np.linalg.norm(b)
    D = rng.uniform(*m.distance_m)
    el = np.radians(rng.uniform(*m.elevation_deg))
    lateral = rng.uniform(*m.lateral_m)
    right = np.cross(-b, _UP)
    c = focus.mean(axis=0)
    sign = 1.0 if side == "right" else -1.0
    e0 = c + D * (np.cos(el) * b + np.sin(el) * _UP) - sign * lateral * right

    smooth = gaussian_filter1d(focus, m.follow_sigma_s * fps, axis=0, mode="nearest") if m.follow_sigma_s > 0 \
        else focus
    gaze = c + _squash(m.follow_gain * (smooth - c), D * np.tan(np.radians(m.follow_max_deg)))
    sway_t = smooth_sway(rng, F, fps, rng.uniform(*m.sway_trans_m, 3), m.sway_hz)
    amp_r = np.array([rng.uniform(*m.sway_rot_deg), rng.uniform(*m.sway_rot_deg), rng.uniform(*m.sway_roll_deg)])
    sway_r = smooth_sway(rng, F, fps, np.radians(amp_r), m.sway_hz)     # (pitch x, yaw y, roll z) camera frame
    eye = e0 + m.lean * (gaze - c) + sway_t
    R = look_at(eye, gaze) @ Rotation.from_rotvec(sway_r).as_matrix()

    # bounds from the clip's mean pose (step 6)
    limit = np.radians(m.max_rot_deg)
    for _ in range(8):   # scaling moves the mean a little: repeat until the peak about the new mean is the bound
        R_mean = Rotation.from_matrix(R).mean().as_matrix()
        dev = Rotation.from_matrix(R_mean.T @ R).as_rotvec()           # (F, 3) in the mean camera frame
        peak = np.linalg.norm(dev, axis=1).max()
        if peak <= limit * (1 + 1e-9):
            break
        R = R_mean @ Rotation.from_rotvec(dev * (limit / peak)).as_matrix()
    centre = eye.mean(axis=0)
    peak_t = np.linalg.norm(eye - centre, axis=1).max()
    if peak_t > m.max_trans_m:
        eye = centre + (eye - centre) * (m.max_trans_m / peak_t)
    T = np.tile(np.eye(4), (F, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, eye
    return T


# ------------------------------------------------------------------------------------------------ one sequence
def sequence_camera(seq, layer, width: int, height: int, rng: np.random.Generator,
                    motion: HeadMotion = HeadMotion()) -> EgoCamera:
    """The head camera of a `synth.SynthSequence`: focus = midpoint of the hand's 21 keypoints' centroid and the
    object origin per frame; body direction from the wrist and the middle finger's base joint (fallback: from the
    object towards the hand's first position). layer: `ManoLayer` of `seq.side` (float64)."""
    import torch

    from dhoi_bench.core.hand.anchors import FINGER_JOINTS

    F = seq.num_frames
    pose = np.asarray(seq.mano_pose, dtype=np.float64)
    with torch.no_grad():
        out = layer(torch.as_tensor(pose[:, :3]), torch.as_tensor(pose[:, 3:]),
                    torch.as_tensor(np.asarray(seq.betas, dtype=np.float64)).expand(F, 10),
                    torch.as_tensor(np.asarray(seq.mano_trans, dtype=np.float64)))
    keypoints = out.joints.double().numpy()                             # (F, 21, 3)
    joints16 = out.joints16.double().numpy()                            # (F, 16, 3) MANO order, 0 = wrist
    obj = np.asarray(seq.object_pose)[:, :3, 3]
    focus = 0.5 * (keypoints.mean(axis=1) + obj)
    body = body_direction(joints16[:, 0], joints16[:, FINGER_JOINTS["middle"][0]], joints16[0, 0] - obj[0])
    T = head_camera_poses(focus, body, seq.side, seq.fps, rng, motion)
    K = aria_pinhole_K(width, height)
    return EgoCamera(K=K, width=int(width), height=int(height), T_world_cam=T,
                     fisheye_params=pinhole_fisheye624_params(K, width, height))
