"""The error model of the simulated frozen estimators: its parameters, the named profiles, and the pure functions
that draw each error component. `dhoi_bench.core.inputs.estimators.SimulatedEstimator` applies them to a clip.

Glossary: T frames, K = 21 hand keypoints (16 MANO joint centres + 5 fingertips), P parameters of one error block
(48 for the hand: global orientation + 15 local joints, 3 axis-angle each; 5 for the object: rotation (3) and
position across the camera ray (2)), N object surface points, D noise channels. Units: metres, radians, frames;
image-plane quantities in **reference pixels** (ref px): pixels of a camera with focal length
`REFERENCE_FOCAL_PX` = 615 (DexYCB's 640x480 colour cameras, and the built-in cameras at 640x480), so e ref px is
an angle of e / 615 rad whatever the clip's resolution.

Why this model. A monocular regressor (WiLoR for the hand) or render-and-compare estimator (FoundationPose with
the object's template) fits what the image shows: where the hand keypoints and the object's surface project.
What the image leaves open -- depth along the camera ray, rotation out of the image plane, the size of a hand of
unknown shape, rotation about an object's symmetry axis -- comes from the estimator's prior. Each error block is
drawn from the linearised posterior of its parameters given 2D evidence (the Laplace approximation):
    C(t) = ( J(t)^T W J(t) / sigma(t)^2 + diag(prior^-2) )^-1                                    (P, P)
J (M, P) [ref px / unit] is the Jacobian of the projected points w.r.t. the error parameters at the GT of frame
t (`hand_image_jacobian`, `object_image_jacobian`), W measurement weights, sigma(t) = px (1 + occlusion_gain
occ(t)) the 2D evidence noise (occlusion hides evidence), prior (P,) the error where the image says nothing.
Directions the image fixes get errors of a few px; the others get the prior. Without tuning each one this gives a
small 2D reprojection error, out-of-plane rotation errors larger than in-plane ones, finger errors along the
viewing rays, and a split that follows the view and the pose of every frame (input-dependent).

Components (parameter: formula; the statistic tests/test_estimator_structure.py checks):
* shaped error (hand articulation + orientation, object rotation + lateral position): delta(t) = S(t) (s(t) +
  jitter w(t)), S S^T = C (`posterior`), s unit-variance slow noise (`smooth_noise`, time constant
  `EstimatorProfile.time_constant_s`), w white. Statistic: mean reprojection error [ref px] of the keypoints /
  surface points; in-plane vs out-of-plane rotation split; `jitter` sets the frame-to-frame part (ACCEL).
* regression to the mean (hand, systematic, input-dependent): an L2-trained regressor returns a posterior mean,
  which along weakly observed directions shrinks toward its prior mean (MANO's `hands_mean`):
  bias(t) = -mean_shrink C(t) diag(prior^-2) d(t), d = log(R_j R_mean_j^T) per joint (0 for the orientation).
  C diag(prior^-2) is ~0 where the image fixes a direction and ~1 where it does not, so fingers hidden behind the
  object or bent along the ray relax toward the mean pose: they float off or sink into the object.
* hand depth and scale: the hand's size is unknown. betas_est = betas + size_std n0 u + betas_std n (per clip;
  u the unit direction of shape space along which the size grows fastest, n0, n standard normal); the wrist moves
  along its ray by the size ratio rho = L(betas_est) / L(betas) (L: RMS rest-joint distance from the wrist), so
  the scaled hand projects where the true one does, times exp(depth_slow s + depth_jitter w): a *relative* depth
  error. Across the ray: root_px_* [ref px] at the wrist's depth. Statistic: depth error >> lateral error.
* object depth: the template's size is known, so its apparent size fixes its depth: log(z_est / z) = e / d_img,
  e = size_px_slow s + size_px_jitter w [ref px] the apparent-size error, d_img = f D / z the object's image
  diameter (D its mesh diameter): dz ~ e z^2 / (f D) grows with distance and shrinks with object size, unlike the
  hand's relative error. An occluded silhouette looks smaller, hence farther: + occlusion_depth_bias occ(t).
* symmetry (object): about a continuous symmetry axis (catalog `SYM_AXIAL`) only texture is evidence: that
  direction of J is scaled by `sym_texture`. Flips (episodes) jump to a random non-identity element of the
  object's discrete symmetry group (`symmetry_rotations`: boxes D2, square boxes D4, flat flipping objects); an
  object without one never flips.
* episodes: gross failures (a constant random rotation / pose / translation offset for a few frames), missed
  frames (valid = False, filled by "hold" or "interpolate"), flips. Start at frame t when u(t) < rate (1 +
  event_occlusion_gain occ(t)), geometric length (mean `mean_frames`, at most `max_frames`).
Hand and object draw from disjoint random streams: given the input (clip, occlusion) their errors are
independent. Every draw comes from rng([seed, crc32(clip_id), channel]) (`stream`); no draw depends on GT or on
T; frame t depends on the GT and occlusion of frames t - max_frames .. t only (episode starts; a filled frame
also on its gap's ends).

Profiles (every parameter's source: `PARAMETER_SOURCES`; targets: `dhoi_bench.core.eval.calibration.TARGETS`;
table: `leaderboards/estimator_calibration.md`):
* "dexycb": WiLoR + FoundationPose on DexYCB. Hand calibrated to the paper's WiLoR input row on DexYCB
  (DynamicHOI Table 1c: MPJPE 11.52, PA-MPJPE 5.33 mm, AUC 0.893, ACCEL 6.88 mm/frame^2). Object: no DexYCB figure
  of FoundationPose run as the paper runs it (RGB frames + template) is published; its only published run is the
  paper's HOT3D input row (Table 1a). The `hot3d` object levels are divided by the HOT3D / DexYCB difficulty
  ratios the paper's own WiLoR rows give for a framewise monocular estimator: 6.52 / 5.33 = 1.22 for image-space
  accuracy (PA-MPJPE, blind to depth and scale: slow px levels, event rates) and 16.22 / 6.88 = 2.36 for
  frame-to-frame jitter (ACCEL: white px levels). The metric errors follow from the DexYCB geometry through the
  known-size template.
* "hot3d": WiLoR + FoundationPose on HOT3D, calibrated on the built-in (DexYCB-like, static-camera) data to the
  paper's HOT3D input rows (Table 1a: WiLoR PA-MPJPE 6.52 mm, WA-MPJPE 3.70 cm, ACCEL 16.22; FoundationPose
  ADD@.1 12.8, ADD@.3 38.9, ADD-S@.1 25.3, ADD-S@.3 52.8, 0.1d 6.5 %, ACCEL 70.15 mm/frame^2, 5deg5cm 6.7 %).
* "gt": no error.
"""
from __future__ import annotations

import zlib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from types import MappingProxyType

import numpy as np
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

from dhoi_bench.core.errors import ShapeError, ValidationError

__all__ = ["REFERENCE_FOCAL_PX", "Episodes", "HandNoise", "ObjectNoise", "EstimatorProfile", "PROFILES",
           "PARAMETER_SOURCES", "get_profile", "smooth_noise", "episodes", "ray_frames", "exp_so3", "skew",
           "projection_jacobian", "posterior", "PosteriorShape", "HOT3D_OVER_DEXYCB_IMAGE",
           "HOT3D_OVER_DEXYCB_JITTER", "stream"]

REFERENCE_FOCAL_PX = 615.0
"""Focal length [px] that defines a reference pixel: DexYCB's 640x480 colour cameras (fx ~ 615) and the built-in
cameras scaled to 640x480."""

# Difficulty ratios HOT3D / DexYCB of the same framewise monocular estimator (WiLoR), DynamicHOI Table 1a and 1c.
HOT3D_OVER_DEXYCB_IMAGE = 6.52 / 5.33    # PA-MPJPE: image-space accuracy (depth, scale and rotation removed)
HOT3D_OVER_DEXYCB_JITTER = 16.22 / 6.88  # ACCEL: frame-to-frame jitter


# ------------------------------------------------------------------------------------------------ parameters
def _check_nonneg(obj: object) -> None:
    for k, v in asdict(obj).items():
        if isinstance(v, (int, float)) and not isinstance(v, bool) and not (np.isfinite(v) and v >= 0):
            raise ValidationError(f"{type(obj).__name__}.{k}: must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class Episodes:
    """Rare events that last a few frames: start rate per frame, mean / max duration [frames]."""

    rate: float = 0.0
    mean_frames: float = 1.0
    max_frames: int = 1

    def __post_init__(self) -> None:
        _check_nonneg(self)
        if self.rate > 1 or self.mean_frames < 1 or self.max_frames < 1:
            raise ValidationError(f"Episodes: need rate in [0, 1], mean_frames >= 1, max_frames >= 1; got {self}")


@dataclass(frozen=True)
class HandNoise:
    """Hand error model (module docstring). Angles [rad], image-plane errors [ref px], depth as log-ratios.

    keypoint_px: 2D evidence noise of each of the 21 keypoints. orient_prior / pose_prior: error std per
    axis-angle component of the global orientation / the 15 local joints where the image gives no evidence.
    jitter: white / slow ratio of the shaped error. mean_shrink: regression-to-the-mean fraction in [0, 1].
    size_std: shape error along the size direction of MANO's shape space [population std units] (sets the size
    ratio rho); betas_std: isotropic shape error on top (hand proportions). depth_slow / depth_jitter: log-depth error
    beyond the size coupling. root_px_slow / root_px_jitter: lateral wrist error. occlusion_gain: sigma and the
    root errors grow by (1 + gain occ). gross_*: offsets during a gross failure (rotation and per-joint pose std
    [rad], wrist [m]).
    """

    keypoint_px: float = 0.0
    orient_prior: float = 0.0
    pose_prior: float = 0.0
    jitter: float = 0.0
    mean_shrink: float = 0.0
    size_std: float = 0.0
    betas_std: float = 0.0
    depth_slow: float = 0.0
    depth_jitter: float = 0.0
    root_px_slow: float = 0.0
    root_px_jitter: float = 0.0
    occlusion_gain: float = 0.0
    gross: Episodes = Episodes()
    gross_rot: float = 0.0
    gross_pose: float = 0.0
    gross_trans_m: float = 0.0
    missed: Episodes = Episodes()
    event_occlusion_gain: float = 0.0
    fill: str = "hold"

    def __post_init__(self) -> None:
        _check_nonneg(self)
        if self.mean_shrink > 1:
            raise ValidationError(f"HandNoise.mean_shrink: must be in [0, 1], got {self.mean_shrink}")
        if self.fill not in ("hold", "interpolate"):
            raise ValidationError(f"HandNoise.fill: got {self.fill!r}, expected 'hold' or 'interpolate'")


@dataclass(frozen=True)
class ObjectNoise:
    """Object error model (module docstring). Angles [rad], translations [m], image-plane errors [ref px].

    point_px: 2D evidence noise of each of `points` effective surface measurements (the visible surface counts as
    `points` independent points whatever its sampling), for the rotation and the lateral position.
    rot_prior / lateral_prior: error std per axis without evidence. jitter: white / slow ratio of that shaped
    error. size_px_slow / size_px_jitter: error of the object's apparent size (its image diameter), which sets the
    depth: dz / z = size error / image diameter. sym_texture: share of J kept about a continuous symmetry axis
    (texture evidence), in [0, 1]. occlusion_depth_bias: relative depth bias per unit occlusion. flips: episodes
    of a jump to a symmetry-equivalent pose (objects with a discrete symmetry group only).
    """

    point_px: float = 0.0
    points: float = 8.0
    rot_prior: float = 0.0
    lateral_prior: float = 0.0
    jitter: float = 0.0
    size_px_slow: float = 0.0
    size_px_jitter: float = 0.0
    sym_texture: float = 1.0
    occlusion_depth_bias: float = 0.0
    occlusion_gain: float = 0.0
    flips: Episodes = Episodes()
    gross: Episodes = Episodes()
    gross_rot: float = 0.0
    gross_trans_m: float = 0.0
    missed: Episodes = Episodes()
    event_occlusion_gain: float = 0.0
    fill: str = "interpolate"

    def __post_init__(self) -> None:
        _check_nonneg(self)
        if self.sym_texture > 1 or self.points < 1:
            raise ValidationError(f"ObjectNoise: need sym_texture in [0, 1] and points >= 1, got "
                                  f"{self.sym_texture}, {self.points}")
        if self.fill not in ("hold", "interpolate"):
            raise ValidationError(f"ObjectNoise.fill: got {self.fill!r}, expected 'hold' or 'interpolate'")


@dataclass(frozen=True)
class EstimatorProfile:
    """A named error profile: hand and object noise, time constant of the slow error [s]."""

    name: str
    hand: HandNoise = HandNoise()
    obj: ObjectNoise = ObjectNoise()
    time_constant_s: float = 0.7

    def __post_init__(self) -> None:
        if not (np.isfinite(self.time_constant_s) and self.time_constant_s > 0):
            raise ValidationError(f"EstimatorProfile.time_constant_s: must be > 0 s, got {self.time_constant_s}")

    @property
    def is_identity(self) -> bool:
        return self.hand == HandNoise() and self.obj == ObjectNoise()


def _hot3d_object() -> ObjectNoise:
    """FoundationPose on HOT3D RGB frames, calibrated to DynamicHOI Table 1a (`PARAMETER_SOURCES`)."""
    return ObjectNoise(point_px=4.0, points=8.0, rot_prior=0.6, lateral_prior=0.1, jitter=0.35,
                       size_px_slow=18.0, size_px_jitter=2.0, sym_texture=0.1, occlusion_depth_bias=0.1,
                       occlusion_gain=0.5, flips=Episodes(0.02, 15.0, 45), gross=Episodes(0.01, 8.0, 20),
                       gross_rot=1.5, gross_trans_m=0.3, missed=Episodes(0.008, 4.0, 12), event_occlusion_gain=3.0)


def _transfer(o: ObjectNoise, image: float, jitter: float) -> ObjectNoise:
    """`o` with its image-space levels divided by `image` (slow px errors, event rates) and its frame-to-frame
    levels by `jitter` (white px errors; the white / slow ratio becomes jitter ratio x image / jitter)."""
    ep = lambda e: Episodes(e.rate / image, e.mean_frames, e.max_frames)  # noqa: E731
    return replace(o, point_px=o.point_px / image, jitter=o.jitter * image / jitter,
                   size_px_slow=o.size_px_slow / image, size_px_jitter=o.size_px_jitter / jitter,
                   flips=ep(o.flips), gross=ep(o.gross), missed=ep(o.missed))


PROFILES: Mapping[str, EstimatorProfile] = {
    # WiLoR + FoundationPose on DexYCB (third-person, static cameras).
    "dexycb": EstimatorProfile(
        "dexycb",
        hand=HandNoise(keypoint_px=5.0, orient_prior=0.4, pose_prior=0.12, jitter=0.24, mean_shrink=0.2,
                       size_std=1.0, betas_std=0.3, depth_slow=0.02, depth_jitter=0.002, root_px_slow=2.0,
                       root_px_jitter=0.3, occlusion_gain=0.6, gross=Episodes(0.004, 3.0, 8), gross_rot=0.6,
                       gross_pose=0.3, gross_trans_m=0.03, missed=Episodes(0.005, 3.0, 10), event_occlusion_gain=3.0,
                       fill="hold"),
        obj=_transfer(_hot3d_object(), HOT3D_OVER_DEXYCB_IMAGE, HOT3D_OVER_DEXYCB_JITTER),
        time_constant_s=0.7),
    # WiLoR + FoundationPose on HOT3D (egocentric, moving camera): more jitter, larger errors.
    "hot3d": EstimatorProfile(
        "hot3d",
        hand=HandNoise(keypoint_px=6.0, orient_prior=0.4, pose_prior=0.14, jitter=0.28, mean_shrink=0.2,
                       size_std=1.0, betas_std=0.3, depth_slow=0.1, depth_jitter=0.006, root_px_slow=4.0,
                       root_px_jitter=1.0, occlusion_gain=0.6, gross=Episodes(0.008, 3.0, 8), gross_rot=0.8,
                       gross_pose=0.4, gross_trans_m=0.06, missed=Episodes(0.01, 4.0, 12), event_occlusion_gain=3.0,
                       fill="hold"),
        obj=_hot3d_object(),
        time_constant_s=0.7),
    "gt": EstimatorProfile("gt"),
}

_NP = "not published; "
PARAMETER_SOURCES: Mapping[str, str] = MappingProxyType({
    "hand.keypoint_px": "calibrated with pose_prior to MPJPE / PA-MPJPE (Table 1c; 1a for hot3d); WiLoR's 2D "
                        "keypoint error is not published, the resulting reprojection error is reported",
    "hand.orient_prior": _NP + "wide (23 deg per axis), so the image evidence, not the prior, bounds the "
                         "orientation error",
    "hand.pose_prior": "calibrated to PA-MPJPE (Table 1c; 1a)",
    "hand.jitter": "calibrated to ACCEL (Table 1c; 1a)",
    "hand.mean_shrink": _NP + "regression to the mean of an L2-trained regressor; 0.2 of the Bayes shrinkage, small "
                        "so that a learnable bias stays a minor part of the error",
    "hand.size_std": "MANO's shape space is a PCA of registered scans in population-std units (Romero et al. 2017): "
                     "a single image cannot resolve size, so the error is one population std (7 % size on the "
                     "bundled hand)",
    "hand.betas_std": _NP + "proportions are visible in the image: 0.3 std",
    "hand.depth_slow": _NP + "dexycb: 2 % on top of the size coupling; hot3d: 10 %, calibrated to WA-MPJPE "
                       "(Table 1a)",
    "hand.depth_jitter": _NP + "a tenth of depth_slow",
    "hand.root_px_slow": _NP + "below keypoint_px (the wrist is the best-localised keypoint)",
    "hand.root_px_jitter": _NP + "sub-px (dexycb), 1 px (hot3d)",
    "hand.occlusion_gain": _NP + "evidence noise x1.6 when fully occluded (previous profile's value)",
    "hand.gross": _NP + "rare (0.4-0.8 % of frames start one), previous profile's values",
    "hand.gross_rot": _NP + "a gross failure turns the hand by 34-46 deg (previous profile's values)",
    "hand.gross_pose": _NP + "and bends each joint by 17-23 deg (std)",
    "hand.gross_trans_m": _NP + "and moves the wrist by 3-6 cm",
    "hand.missed": _NP + "rare (0.5-1 %), previous profile's values",
    "hand.event_occlusion_gain": _NP + "events are 4x likelier in a fully occluded frame",
    "hand.fill": "a framewise detector without a tracker: a missed frame keeps the last estimate",
    "obj.point_px": "hot3d: calibrated with rot_prior to 5deg5cm and the ADD vs ADD-S gap (Table 1a); dexycb: "
                    "hot3d / 1.22",
    "obj.points": "8 effective measurements (as the 8 box corners of keypoint-based pose methods); only "
                  "point_px / sqrt(points) matters",
    "obj.rot_prior": _NP + "calibrated with point_px (Table 1a)",
    "obj.lateral_prior": _NP + "10 cm: the detection fixes the position across the ray",
    "obj.jitter": "hot3d: calibrated to object ACCEL 70.15 (Table 1a); dexycb: x 1.22 / 2.36",
    "obj.size_px_slow": "hot3d: calibrated to ADD-S@.1 / @.3 (Table 1a), where depth is the dominant error of "
                        "RGB-only FoundationPose; dexycb: hot3d / 1.22",
    "obj.size_px_jitter": "hot3d: calibrated to object ACCEL (Table 1a); dexycb: hot3d / 2.36",
    "obj.sym_texture": _NP + "0.1: weak label texture about a revolution axis (affects ADD, not ADD-S)",
    "obj.occlusion_depth_bias": _NP + "0.1 per unit occlusion: a half-hidden object reads 5 % farther",
    "obj.occlusion_gain": _NP + "evidence noise x1.5 when fully occluded",
    "obj.flips": "objects with a discrete symmetry group only (catalog); rate calibrated to the ADD vs ADD-S gap "
                 "(Table 1a); dexycb: / 1.22",
    "obj.gross": "calibrated to ADD@.3 / ADD-S@.3 (Table 1a): frames lost entirely (0.3 m, 86 deg); dexycb: "
                 "/ 1.22",
    "obj.gross_rot": "calibrated with obj.gross",
    "obj.gross_trans_m": "calibrated with obj.gross",
    "obj.missed": _NP + "rare (0.8 %)",
    "obj.event_occlusion_gain": _NP + "events are 4x likelier in a fully occluded frame",
    "obj.fill": "pose tracks are interpolated over lost frames",
    "time_constant_s": _NP + "0.7 s, the previous profile's value; the white jitter carries ACCEL",
})
"""Where each profile parameter's value comes from (`leaderboards/estimator_calibration.md` prints it). Table
numbers refer to DynamicHOI: 1a = HOT3D, 1c = DexYCB input rows."""


def get_profile(name: str | EstimatorProfile) -> EstimatorProfile:
    """A profile by name (`PROFILES`), or the profile itself."""
    if isinstance(name, EstimatorProfile):
        return name
    if name not in PROFILES:
        raise ValidationError(f"estimator profile {name!r} unknown; expected one of {sorted(PROFILES)}")
    return PROFILES[name]


# ------------------------------------------------------------------------------------------------ noise pieces
def stream(seed: int, clip_id: str, channel: int) -> np.random.Generator:
    """The random stream `channel` of one clip: default_rng([seed, crc32(clip_id), channel])."""
    return np.random.default_rng([int(seed), zlib.crc32(clip_id.encode()), channel])


def smooth_noise(rng: np.random.Generator, T: int, D: int, tau_frames: float) -> np.ndarray:
    """(T, D) unit-variance slow noise: white noise through two cascaded causal AR(1) filters with pole
    phi = exp(-1 / tau_frames), after a burn-in of 10 tau. Frame t depends only on draws 0..burn+t (not on T)."""
    phi = float(np.exp(-1.0 / tau_frames))
    burn = int(np.ceil(10 * tau_frames))
    e = rng.standard_normal((burn + T, D))
    x = lfilter([1.0], [1.0, -phi], e, axis=0)
    x = lfilter([1.0], [1.0, -phi], x, axis=0)
    # var of the cascade's output for unit white input: (1 + phi^2) / (1 - phi^2)^3
    x *= np.sqrt((1 - phi**2) ** 3 / (1 + phi**2))
    return x[burn:]


def episodes(rng: np.random.Generator, ep: Episodes, occ: np.ndarray, gain: float) -> np.ndarray:
    """(T,) int: index of the episode start covering each frame (latest start), -1 outside episodes."""
    T = occ.shape[0]
    u, v = rng.random((T, 2)).T                        # one row per frame: the draws of frame t do not depend on T
    p = 1.0 / ep.mean_frames
    length = np.ones(T, int) if p >= 1 else np.ceil(np.log1p(-v) / np.log1p(-p)).astype(int)   # geometric
    length = np.clip(length, 1, ep.max_frames)
    start = u < ep.rate * (1.0 + gain * occ)
    out = np.full(T, -1)
    for s in np.flatnonzero(start):
        out[s:s + length[s]] = s
    return out


def ray_frames(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points (T, 3) -> unit ray (T, 3) from the camera centre, depth along it (T,), and two lateral
    unit vectors (T, 2, 3) completing an orthonormal frame."""
    depth = np.linalg.norm(points, axis=-1)
    ray = points / np.maximum(depth, 1e-9)[:, None]
    helper = np.where(np.abs(ray[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    a = np.cross(ray, helper)
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    b = np.cross(ray, a)
    return ray, depth, np.stack([a, b], axis=1)


def exp_so3(aa: np.ndarray) -> np.ndarray:
    """Axis-angle (..., 3) -> rotation matrices (..., 3, 3)."""
    return Rotation.from_rotvec(aa.reshape(-1, 3)).as_matrix().reshape(aa.shape[:-1] + (3, 3))


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices, skew(a) @ b = a x b."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def projection_jacobian(p_cam: np.ndarray, focal_px: float = REFERENCE_FOCAL_PX) -> np.ndarray:
    """d(u, v) / d p (..., 2, 3) [px / m] of the pinhole projection u = f x / z, v = f y / z at camera-frame
    points p_cam (..., 3) [m] (z > 0; clipped at 1 cm)."""
    x, y = p_cam[..., 0], p_cam[..., 1]
    z = np.maximum(p_cam[..., 2], 1e-2)
    f = focal_px / z
    zero = np.zeros_like(z)
    return np.stack([np.stack([f, zero, -f * x / z], -1), np.stack([zero, f, -f * y / z], -1)], -2)


@dataclass(frozen=True)
class PosteriorShape:
    """Per-frame posterior of one error block: C (T, P, P) covariance; S (T, P, P) a square root, S S^T = C (the
    inverse transposed Cholesky factor of the information matrix: continuous in t, so S(t) s(t) stays slow when
    s is); prior_weight (T, P, P) = C diag(prior^-2), the share of the prior in the posterior mean."""

    C: np.ndarray
    S: np.ndarray
    prior_weight: np.ndarray


def posterior(J: np.ndarray, sigma: np.ndarray, prior_std: np.ndarray, weights: np.ndarray | None = None
              ) -> PosteriorShape:
    """Linearised posterior of P parameters given M image measurements per frame.

    J (T, M, P) [px / unit], sigma (T,) [px] evidence noise, prior_std (P,) [unit] (0 = the parameter is exact),
    weights (T, M) optional measurement weights. C = (J^T W J / sigma^2 + diag(prior^-2))^-1 on the parameters
    with prior > 0 (0 rows and columns elsewhere).
    """
    T, M, P = J.shape
    prior_std = np.asarray(prior_std, dtype=np.float64)
    if prior_std.shape != (P,) or sigma.shape != (T,):
        raise ShapeError(f"posterior: J {J.shape}, sigma {sigma.shape} (expected ({T},)), prior_std "
                         f"{prior_std.shape} (expected ({P},))")
    act = np.flatnonzero(prior_std > 0)
    C, S, W = (np.zeros((T, P, P)) for _ in range(3))
    if act.size == 0:
        return PosteriorShape(C, S, W)
    Ja = J[:, :, act]
    if weights is not None:
        Ja = Ja * np.sqrt(weights)[:, :, None]
    info = np.swapaxes(Ja, 1, 2) @ Ja / np.maximum(sigma, 1e-6)[:, None, None] ** 2
    info[:, np.arange(act.size), np.arange(act.size)] += prior_std[act] ** -2
    L_inv = np.linalg.inv(np.linalg.cholesky(info))                    # info = L L^T, C = L^-T L^-1
    Sa = np.swapaxes(L_inv, 1, 2)
    Ca = Sa @ L_inv
    ix = np.ix_(np.arange(T), act, act)
    C[ix], S[ix] = Ca, Sa
    W[ix] = Ca * prior_std[act][None, None, :] ** -2
    return PosteriorShape(C, S, W)
