"""Frozen estimators: the per-clip initial estimates y (hand and object trajectories) that refinement starts from.

Glossary: T frames of a clip, 16 MANO joints (0 = global orientation), K = 21 hand keypoints, N object surface
points, H x W image [px]. Units: metres, radians, frames; trajectories are `HOITrajectory` (the frame of the
ground truth they imitate).

An `EstimatorSource` turns a clip (a DexYCB `HOIClip` or a ground-truth `HOITrajectory`) into an estimate with
the same clip id, frame count, frame, K and fps. Backends:
* `PrecomputedSource(dir)`: estimates already on disk as a trajectory source (e.g. real WiLoR + FoundationPose
  outputs converted with `from_wilor_outputs` / `from_foundationpose_outputs` + `assemble_trajectory`).
* `SimulatedEstimator(profile, seed)`: ground truth corrupted by the error model of
  `dhoi_bench.core.inputs.estimator_profiles` (its docstring gives every component, parameter and source). Named
  profiles `PROFILES["dexycb" | "hot3d" | "gt"]` are calibrated on the built-in test split
  (`benchmarks/calibrate_estimators.py`, table in `leaderboards/estimator_calibration.md`).

What `SimulatedEstimator` computes per clip: the GT hand keypoints, joint centres and global joint rotations
(MANO forward), the object's visible surface points, the camera frame (the trajectory's own for camera-frame clips;
`T_world_cam` for world-frame ones, else the identity); then the Jacobians of their projections [ref px] w.r.t.
the error parameters (hand: `hand_image_jacobian`, object: `object_image_jacobian`), the per-frame posterior shape
(`estimator_profiles.posterior`), and applies the shaped error, the biases, the wrist depth / size coupling and
the episodes. Rotation errors are applied on the left, in the parent (trajectory) frame: R_j <- exp(delta_j) R_j,
R_obj <- exp(delta) R_obj F (F a symmetry element during a flip).
Occlusion: from the segmentation (`HOIClip.seg`, 255 = hand, ycb id = object): occ = 1 - visible pixels /
pixels of the object's silhouette rendered alone (`dhoi_bench.core.world.render`). When the clip has no segmentation
(all-zero seg, e.g. `write_sequence(render=False)`, or a bare trajectory) the scene is re-rendered from the GT
meshes instead (an approximation that ignores occluders other than the hand and the object). An explicit
per-frame array can be passed instead.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from scipy.spatial.transform import Rotation

from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError, ValidationError
from dhoi_bench.core.inputs.converters import fill_gaps
from dhoi_bench.core.inputs.estimator_profiles import (
    PROFILES, REFERENCE_FOCAL_PX, EstimatorProfile, Episodes, HandNoise, ObjectNoise, episodes, exp_so3,
    get_profile, posterior, ray_frames, smooth_noise, stream)
from dhoi_bench.core.inputs.image_evidence import (
    HandGeometry, camera_of, continuous_symmetry_axis, hand_geometry, hand_image_jacobian, object_image_jacobian,
    object_surface, symmetry_axis, symmetry_rotations)
from dhoi_bench.core.trajectory import HOITrajectory, TrajectorySource, load_source, write_source_meta

__all__ = ["EstimatorSource", "PrecomputedSource", "SimulatedEstimator", "HandNoise", "ObjectNoise", "Episodes",
           "EstimatorProfile", "PROFILES", "get_profile", "iter_estimates", "write_estimates",
           "occlusion_fractions", "symmetry_axis", "smooth_noise", "REFERENCE_FOCAL_PX", "camera_of",
           "hand_image_jacobian", "object_image_jacobian", "HandGeometry", "hand_geometry", "object_surface",
           "hand_size"]

HAND_LABEL = 255  # seg value of the hand (DexYCB)


# ------------------------------------------------------------------------------------------------ occlusion
def occlusion_fractions(traj: HOITrajectory, layer, object_mesh, width: int | None = None,
                        height: int | None = None, seg: Sequence[np.ndarray] | None = None,
                        ycb_id: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame (hand, object) occlusion (T,), (T,) in [0, 1] of a camera-frame GT trajectory.

    occ = 1 - visible pixels / silhouette pixels, the silhouette rendered with that mesh alone. Visible pixels come
    from `seg` (T arrays (H, W): 255 hand, `ycb_id` object) or, when seg is None, from a render of both GT meshes.
    A mesh with an empty silhouette (out of view) counts as fully occluded. layer: `ManoLayer` of `traj.side`.
    """
    import torch
    from dhoi_bench.core.world.render import RenderMesh, render_frame
    if traj.frame != "camera":
        raise ValidationError("occlusion_fractions: needs a camera-frame trajectory (frame='camera', K); "
                              "pass the occlusion arrays explicitly for world-frame clips")
    K = traj.K
    W = int(width) if width is not None else int(round(2 * K[0, 2]))
    H = int(height) if height is not None else int(round(2 * K[1, 2]))
    with torch.no_grad():
        verts = layer.forward_rotmats(torch.as_tensor(traj.hand_rotmats), torch.as_tensor(traj.betas),
                                      torch.as_tensor(traj.hand_trans)).verts.double().numpy()
    faces = np.asarray(layer.faces.cpu().numpy())
    ov, of = np.asarray(object_mesh.vertices, dtype=np.float64), np.asarray(object_mesh.faces)
    eye = np.eye(4)
    color = np.array([0.5, 0.5, 0.5])
    occ = np.ones((traj.num_frames, 2))
    for t in range(traj.num_frames):
        hand = RenderMesh(verts[t], faces, color, 1)
        obj = RenderMesh(ov @ traj.obj_rotmat[t].T + traj.obj_trans[t], of, color, 2)
        if seg is None:
            s = render_frame([hand, obj], K, eye, W, H)[1]
            vis = (s == 1, s == 2)
        else:
            s = np.asarray(seg[t])
            vis = (s == HAND_LABEL, s == ycb_id)
        for k, mesh in enumerate((hand, obj)):
            sil = render_frame([mesh], K, eye, W, H)[1] > 0
            n = int(sil.sum())
            if n:
                occ[t, k] = 1.0 - float((vis[k] & sil).sum()) / n
    return occ[:, 0], occ[:, 1]

def hand_size(rest_joints: np.ndarray) -> float:
    """Size [m] of a hand: RMS distance of its rest joints (16, 3) from the wrist (joint 0)."""
    return float(np.sqrt(((rest_joints[1:] - rest_joints[0]) ** 2).sum(-1).mean()))


# ------------------------------------------------------------------------------------------------ estimators
@runtime_checkable
class EstimatorSource(Protocol):
    """Anything that gives the initial estimate y of a clip (same clip_id, frames, frame, K, fps)."""

    name: str

    def estimate(self, clip: Any) -> HOITrajectory:
        """clip: a DexYCB `HOIClip` (its GT `.trajectory` and `.seg`) or a GT `HOITrajectory` -> the estimate."""
        ...


def _gt_of(clip: Any) -> HOITrajectory:
    traj = clip if isinstance(clip, HOITrajectory) else getattr(clip, "trajectory", None)
    if not isinstance(traj, HOITrajectory):
        raise ValidationError(f"estimator input: expected an HOIClip or HOITrajectory, got {type(clip).__name__}")
    return traj


def iter_estimates(source: EstimatorSource, clips: Iterable[Any]) -> Iterator[HOITrajectory]:
    """The estimate of every clip, in order."""
    for clip in clips:
        yield source.estimate(clip)


class SimulatedEstimator:
    """Ground truth corrupted by the error model of `estimator_profiles` (see the module docstrings).

    Args:
        profile: an `EstimatorProfile` or a name in `PROFILES`.
        seed: combined with each clip id (crc32) into the per-clip random streams.
        hand_layers: optional {"right": ManoLayer, "left": ManoLayer} (float64; keypoints, occlusion renders);
            None = the bundled hand, built on first use.
    """

    def __init__(self, profile: str | EstimatorProfile, seed: int = 0, hand_layers: Mapping[str, Any] | None = None):
        self.profile = get_profile(profile)
        self.seed = int(seed)
        self.name = f"simulated_{self.profile.name}"
        self._layers = dict(hand_layers or {})
        self._size_dirs: dict[str, np.ndarray] = {}

    def layer(self, side: str):
        if side not in self._layers:
            from dhoi_bench.core.hand.mano import ManoLayer, load_mano
            self._layers[side] = ManoLayer(load_mano(None, side=side)).double()
        return self._layers[side]

    def size_direction(self, side: str) -> np.ndarray:
        """(10,) unit direction in MANO shape space along which the hand's size (`hand_size`) grows fastest, at
        betas = 0 (central differences)."""
        if side not in self._size_dirs:
            e = 1e-3 * np.eye(10)
            g = np.array([hand_size(self._rest(e[k], side)) - hand_size(self._rest(-e[k], side)) for k in range(10)])
            self._size_dirs[side] = g / np.linalg.norm(g)
        return self._size_dirs[side]

    def _rest(self, betas: np.ndarray, side: str) -> np.ndarray:
        import torch
        with torch.no_grad():
            return self.layer(side).rest_joints(torch.as_tensor(betas, dtype=torch.float64)).double().numpy()

    # ---------------------------------------------------------------------------------------------
    def occlusion(self, clip: Any) -> tuple[np.ndarray, np.ndarray]:
        """(hand, object) occlusion (T,) of a clip: from its seg when it has one, else re-rendered from GT."""
        from dhoi_bench.core.world.objects import load_object
        gt = _gt_of(clip)
        root = getattr(clip, "root", None)
        mesh = clip.object_mesh() if hasattr(clip, "object_mesh") else load_object(gt.object_name, root)
        seg = None
        if hasattr(clip, "seg"):
            frames = [clip.seg(i) for i in range(gt.num_frames)]
            if any(np.any(s) for s in frames):
                seg = frames
        return occlusion_fractions(gt, self.layer(gt.side), mesh, getattr(clip, "width", None),
                                   getattr(clip, "height", None), seg, getattr(clip, "ycb_id", None))

    def estimate(self, clip: Any, hand_occlusion: np.ndarray | None = None,
                 object_occlusion: np.ndarray | None = None) -> HOITrajectory:
        """The estimate of one clip. Occlusions (T,) in [0, 1]; None = `occlusion(clip)` when the profile uses it."""
        gt = _gt_of(clip)
        if self.profile.is_identity:
            return gt.replace(contact=None)
        T = gt.num_frames
        p = self.profile
        uses_occ = any(v > 0 for v in (p.hand.occlusion_gain, p.hand.event_occlusion_gain, p.obj.occlusion_gain,
                                       p.obj.event_occlusion_gain, p.obj.occlusion_depth_bias))
        if uses_occ and (hand_occlusion is None or object_occlusion is None):
            h, o = self.occlusion(clip)
            hand_occlusion = h if hand_occlusion is None else hand_occlusion
            object_occlusion = o if object_occlusion is None else object_occlusion
        occ_h = self._occ("hand_occlusion", hand_occlusion, T)
        occ_o = self._occ("object_occlusion", object_occlusion, T)
        tau = p.time_constant_s * gt.fps
        cam = camera_of(gt)
        rng = lambda k: stream(self.seed, gt.clip_id, k)  # noqa: E731
        R_h, trans, betas, valid_h = self._hand(gt, occ_h, tau, cam, rng)
        mesh = clip.object_mesh() if hasattr(clip, "object_mesh") else None
        R_o, t_o, valid_o = self._object(gt, occ_o, tau, cam, rng, getattr(clip, "root", None), mesh)
        return gt.replace(hand_rotmats=R_h, hand_trans=trans, betas=betas, obj_rotmat=R_o, obj_trans=t_o,
                          contact=None, valid=valid_h & valid_o)

    __call__ = estimate

    @staticmethod
    def _occ(name: str, occ: np.ndarray | None, T: int) -> np.ndarray:
        if occ is None:
            return np.zeros(T)
        occ = np.asarray(occ, dtype=np.float64)
        if occ.shape != (T,):
            raise ShapeError(f"{name}: got shape {occ.shape}, expected ({T},)")
        if not np.all(np.isfinite(occ)) or occ.min() < 0 or occ.max() > 1:
            raise ValidationError(f"{name}: values must be in [0, 1], got range [{occ.min()}, {occ.max()}]")
        return occ

    def hand_posterior(self, gt: HOITrajectory, occ: np.ndarray):
        """(HandGeometry, PosteriorShape) of the hand error of `gt` under occlusion occ (T,)."""
        n = self.profile.hand
        layer = self.layer(gt.side)
        geo = hand_geometry(layer, gt)
        J = hand_image_jacobian(geo, *camera_of(gt))
        prior = np.r_[np.full(3, n.orient_prior), np.full(45, n.pose_prior)]
        return geo, posterior(J, n.keypoint_px * (1.0 + n.occlusion_gain * occ), prior)

    def _hand(self, gt: HOITrajectory, occ: np.ndarray, tau: float, cam, rng):
        n, T = self.profile.hand, gt.num_frames
        R_cam, centre = cam
        layer = self.layer(gt.side)
        R = gt.hand_rotmats
        if n.orient_prior > 0 or n.pose_prior > 0:
            _, post = self.hand_posterior(gt, occ)
            z = smooth_noise(rng(1), T, 48, tau) + n.jitter * rng(2).standard_normal((T, 48))
            delta = np.einsum("tpq,tq->tp", post.S, z)
            if n.mean_shrink > 0:
                mean = exp_so3(layer.hands_mean.double().numpy().reshape(15, 3))
                d = Rotation.from_matrix((R[:, 1:] @ np.swapaxes(mean, -1, -2)).reshape(-1, 3, 3)).as_rotvec()
                d = np.concatenate([np.zeros((T, 3)), d.reshape(T, 45)], axis=1)   # offset from the mean pose
                delta -= n.mean_shrink * np.einsum("tpq,tq->tp", post.prior_weight, d)
        else:
            delta = np.zeros((T, 48))
        # gross failures: constant offsets per episode (drawn per possible start frame, GT-independent)
        ep = episodes(rng(10), n.gross, occ, n.event_occlusion_gain)
        g = rng(11).standard_normal((T, 51))              # per frame: axis (3), pose (45), direction (3)
        g_axis, g_pose, g_dir = g[:, :3], g[:, 3:48], g[:, 48:]
        g_axis /= np.linalg.norm(g_axis, axis=1, keepdims=True)
        g_dir /= np.linalg.norm(g_dir, axis=1, keepdims=True)
        on = ep >= 0
        s = np.where(on, ep, 0)
        delta[on, :3] += n.gross_rot * g_axis[s[on]]
        delta[on, 3:] += n.gross_pose * g_pose[s[on]]
        R = exp_so3(delta.reshape(T, 16, 3)) @ R
        # wrist: size-coupled depth along the ray, lateral error in px at the wrist's depth
        b = rng(9).standard_normal(11)
        betas = gt.betas + n.size_std * b[0] * self.size_direction(gt.side) + n.betas_std * b[1:]
        rest_gt, rest_est = self._rest(gt.betas, gt.side), self._rest(betas, gt.side)
        rho = hand_size(rest_est) / hand_size(rest_gt)
        scale = 1.0 + n.occlusion_gain * occ
        wrist = rest_gt[0] + gt.hand_trans
        ray, depth, lat = ray_frames((wrist - centre) @ R_cam.T)
        log_d = scale * (n.depth_slow * smooth_noise(rng(5), T, 1, tau)[:, 0]
                         + n.depth_jitter * rng(6).standard_normal(T))
        px = scale[:, None] * (n.root_px_slow * smooth_noise(rng(7), T, 2, tau)
                               + n.root_px_jitter * rng(8).standard_normal((T, 2)))
        z_est = rho * depth * np.exp(log_d)
        w_cam = z_est[:, None] * ray + (z_est / REFERENCE_FOCAL_PX)[:, None] * np.einsum("tk,tkc->tc", px, lat)
        wrist = w_cam @ R_cam + centre
        wrist[on] += n.gross_trans_m * g_dir[s[on]]
        trans = wrist - rest_est[0]
        valid = episodes(rng(12), n.missed, occ, n.event_occlusion_gain) < 0
        R, trans = fill_gaps(valid, R, trans[:, None], n.fill)
        return R, trans[:, 0], betas, valid

    def object_posterior(self, gt: HOITrajectory, occ: np.ndarray, root=None, mesh=None):
        """The object's rotation / lateral error shape: (PosteriorShape over [omega (3), lateral (2)],
        lateral units (T, 2, 3) trajectory frame, visibility (T, N)) of `gt` under occlusion occ (T,)."""
        n = self.profile.obj
        pts, nrm, _ = object_surface(gt.object_name, root, mesh=mesh)
        R_cam, centre = camera_of(gt)
        J, vis = object_image_jacobian(gt.obj_rotmat, gt.obj_trans, pts, nrm, R_cam, centre)
        axis = continuous_symmetry_axis(gt.object_name)
        if axis is not None:       # about a continuous symmetry axis only texture is evidence
            a = gt.obj_rotmat @ axis                                       # (T, 3) trajectory frame
            keep = np.eye(3) - (1.0 - n.sym_texture) * a[:, :, None] * a[:, None, :]
            J = np.concatenate([J[..., :3] @ keep, J[..., 3:]], axis=-1)
        lat = ray_frames((gt.obj_trans - centre) @ R_cam.T)[2] @ R_cam     # (T, 2, 3) trajectory frame
        J = np.concatenate([J[..., :3], J[..., 3:] @ np.swapaxes(lat, -1, -2)], axis=-1)   # (T, 2N, 5)
        w = vis * (n.points / np.maximum(vis.sum(1, keepdims=True), 1))
        prior = np.r_[np.full(3, n.rot_prior), np.full(2, n.lateral_prior)]
        sigma = n.point_px * (1.0 + n.occlusion_gain * occ)
        return posterior(J, sigma, prior, np.repeat(w, 2, axis=1)), lat, vis

    def _object(self, gt: HOITrajectory, occ: np.ndarray, tau: float, cam, rng, root=None, mesh=None):
        n, T = self.profile.obj, gt.num_frames
        R_cam, centre = cam
        rot, dpos = np.zeros((T, 3)), np.zeros((T, 3))
        if n.rot_prior > 0 or n.lateral_prior > 0:
            post, lat, _ = self.object_posterior(gt, occ, root, mesh)
            z = smooth_noise(rng(21), T, 5, tau) + n.jitter * rng(22).standard_normal((T, 5))
            delta = np.einsum("tpq,tq->tp", post.S, z)
            rot, dpos = delta[:, :3], np.einsum("tk,tkc->tc", delta[:, 3:], lat)
        # depth from the template's apparent size: dz / z = size error [px] / image diameter f D / z [px]
        ray, depth, _ = ray_frames((gt.obj_trans - centre) @ R_cam.T)
        size_err = (1.0 + n.occlusion_gain * occ) * (n.size_px_slow * smooth_noise(rng(23), T, 1, tau)[:, 0]
                                                     + n.size_px_jitter * rng(24).standard_normal(T))
        log_z = size_err * depth / (REFERENCE_FOCAL_PX * object_surface(gt.object_name, root, mesh=mesh)[2])
        dz = depth * np.expm1(log_z + n.occlusion_depth_bias * occ)
        dpos = dpos + (dz[:, None] * ray) @ R_cam
        ep = episodes(rng(27), n.gross, occ, n.event_occlusion_gain)
        g = rng(28).standard_normal((T, 6))
        g_rot, g_dir = g[:, :3], g[:, 3:]
        g_rot /= np.linalg.norm(g_rot, axis=1, keepdims=True)
        g_dir /= np.linalg.norm(g_dir, axis=1, keepdims=True)
        on = ep >= 0
        s = np.where(on, ep, 0)
        rot[on] += n.gross_rot * g_rot[s[on]]
        dpos[on] += n.gross_trans_m * g_dir[s[on]]
        F = np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
        group = symmetry_rotations(gt.object_name)
        if len(group):
            flip = episodes(rng(29), n.flips, occ, n.event_occlusion_gain)
            pick = rng(32).integers(0, len(group), T)
            F[flip >= 0] = group[pick[flip[flip >= 0]]]
        R = exp_so3(rot) @ gt.obj_rotmat @ F
        t = gt.obj_trans + dpos
        valid = episodes(rng(30), n.missed, occ, n.event_occlusion_gain) < 0
        R, t = fill_gaps(valid, R[:, None], t[:, None], n.fill)
        return R[:, 0], t[:, 0], valid


# ------------------------------------------------------------------------------------------------ on disk
class PrecomputedSource:
    """Estimates stored as a trajectory source (`<clip_id>.npz` + `source.json`, see `core.trajectory`)."""

    def __init__(self, root: str | Path) -> None:
        self.source: TrajectorySource = load_source(root)
        self.name = self.source.name
        self._ids = set(self.source.clip_ids)

    def estimate(self, clip: Any) -> HOITrajectory:
        """The stored estimate of `clip` (HOIClip, HOITrajectory or a clip id), checked against its frame count."""
        cid = clip if isinstance(clip, str) else _gt_of(clip).clip_id
        if cid not in self._ids:
            raise MissingFileError(f"{self.source.root}: no estimate for clip {cid!r} ({cid}.npz); the source has "
                                   f"{len(self._ids)} clips")
        est = self.source.load(cid)
        if not isinstance(clip, str) and est.num_frames != _gt_of(clip).num_frames:
            raise FormatError(f"{self.source.root / (cid + '.npz')}: {est.num_frames} frames, the clip has "
                              f"{_gt_of(clip).num_frames}; the estimates were made for other data")
        return est

    __call__ = estimate


def write_estimates(dataset_clips: Iterable[Any], profile: str | EstimatorProfile, out_dir: str | Path,
                    seed: int = 0, hand_layers: Mapping[str, Any] | None = None, progress: bool = True) -> Path:
    """Run `SimulatedEstimator(profile, seed)` on every clip and write a trajectory source to `out_dir`.

    source.json: name "simulated_<profile>", method "SimulatedEstimator", config {"profile": the profile as a
    dict, "seed": seed}. Returns out_dir.
    """
    from tqdm import tqdm
    est = SimulatedEstimator(profile, seed, hand_layers)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    clips = list(dataset_clips) if not hasattr(dataset_clips, "__len__") else dataset_clips
    for clip in tqdm(clips, desc=f"estimates ({est.profile.name})", unit="clip", disable=not progress):
        y = est.estimate(clip)
        y.save(out / f"{y.clip_id}.npz")
    write_source_meta(out, est.name, "SimulatedEstimator", {"profile": asdict(est.profile), "seed": est.seed})
    return out
