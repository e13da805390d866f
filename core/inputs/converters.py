"""Converters from real estimators' per-frame outputs to a `HOITrajectory`: WiLoR hand parameters
(`from_wilor_outputs`), FoundationPose object poses (`from_foundationpose_outputs`), joined by
`assemble_trajectory`; frames an estimator missed are filled (`fill_gaps`).

Glossary: T frames of a clip, 16 MANO joints (0 = global orientation).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from dhoi_bench.core.errors import FormatError, ShapeError, ValidationError
from dhoi_bench.core.inputs.estimator_profiles import exp_so3
from dhoi_bench.core.trajectory import HOITrajectory

__all__ = ["HandTrack", "ObjectTrack", "from_wilor_outputs", "from_foundationpose_outputs", "assemble_trajectory",
           "fill_gaps"]


def fill_gaps(valid: np.ndarray, R: np.ndarray, x: np.ndarray, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Fill frames with valid False: R (T, J, 3, 3), x (T, K, 3); "hold" last valid, or "interpolate" slerp/lerp."""
    T = valid.shape[0]
    idx = np.flatnonzero(valid)
    if idx.size == 0 or idx.size == T:
        return R, x
    t = np.arange(T)
    pos = np.searchsorted(idx, t, side="right")
    prev = idx[np.clip(pos - 1, 0, idx.size - 1)]
    nxt = idx[np.clip(pos, 0, idx.size - 1)]
    before = pos == 0
    after = pos == idx.size
    if mode == "hold":
        src = np.where(before, idx[0], prev)
        return R[src], x[src]
    prev = np.where(before, nxt, prev)
    nxt = np.where(after, prev, nxt)
    w = np.where(nxt > prev, (t - prev) / np.maximum(nxt - prev, 1), 0.0)
    x_out = x[prev] + w[:, None, None] * (x[nxt] - x[prev])
    rel = np.swapaxes(R[prev], -1, -2) @ R[nxt]
    step = Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec().reshape(rel.shape[:-2] + (3,))
    R_out = R[prev] @ exp_so3(w[:, None, None] * step)
    keep = valid
    return np.where(keep[:, None, None, None], R, R_out), np.where(keep[:, None, None], x, x_out)


@dataclass(frozen=True)
class HandTrack:
    """A hand estimate over T frames: rotmats (T, 16, 3, 3), trans (T, 3) [m], betas (10,), valid (T,) bool."""

    hand_rotmats: np.ndarray
    hand_trans: np.ndarray
    betas: np.ndarray
    valid: np.ndarray
    side: str = "right"


@dataclass(frozen=True)
class ObjectTrack:
    """An object estimate over T frames: obj_rotmat (T, 3, 3), obj_trans (T, 3) [m], valid (T,) bool."""

    obj_rotmat: np.ndarray
    obj_trans: np.ndarray
    valid: np.ndarray


def _per_frame(frames: Sequence[Any] | Mapping[int, Any], num_frames: int, what: str) -> list[Any]:
    if isinstance(frames, Mapping):
        bad = [k for k in frames if not (isinstance(k, (int, np.integer)) and 0 <= k < num_frames)]
        if bad:
            raise ValidationError(f"{what}: frame indices {bad[:5]} outside [0, {num_frames})")
        return [frames.get(t) for t in range(num_frames)]
    frames = list(frames)
    if len(frames) != num_frames:
        raise ShapeError(f"{what}: got {len(frames)} frames, expected num_frames = {num_frames} (use None for "
                         "frames without a detection, or a dict {frame_index: output})")
    return frames


def _rotations(x: Any, n: int, name: str, t: int) -> np.ndarray:
    """(n, 3, 3) from axis-angle (n*3,) / (n, 3) or rotation matrices (n, 3, 3) (leading 1s allowed)."""
    a = np.asarray(x, dtype=np.float64)
    if a.size == 9 * n:
        R = a.reshape(n, 3, 3)
        u, _, vt = np.linalg.svd(R)
        if np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max() > 1e-3:
            raise ValidationError(f"frame {t}: {name} holds {n} 3x3 matrices that are not rotations")
        d = np.sign(np.linalg.det(u @ vt))
        u[..., :, 2] *= d[..., None]
        return u @ vt
    if a.size == 3 * n:
        return exp_so3(a.reshape(n, 3))
    raise ShapeError(f"frame {t}: {name} has shape {a.shape}, expected {n} axis-angles ({3 * n} values) or "
                     f"({n}, 3, 3) rotation matrices")


def _fill_valid(valid: np.ndarray, R: np.ndarray, x: np.ndarray, fill: str, what: str):
    if fill not in ("nearest", "interpolate"):
        raise ValidationError(f"{what}: fill must be 'nearest' or 'interpolate', got {fill!r}")
    if not valid.any():
        raise ValidationError(f"{what}: no frame has an estimate; nothing to fill the trajectory with")
    if fill == "nearest":
        idx = np.flatnonzero(valid)
        t = np.arange(valid.size)
        pos = np.clip(np.searchsorted(idx, t), 0, idx.size - 1)
        prev = idx[np.clip(pos - 1, 0, idx.size - 1)]
        src = np.where(np.abs(t - prev) <= np.abs(idx[pos] - t), prev, idx[pos])
        return R[src], x[src]
    return fill_gaps(valid, R, x, "interpolate")


def from_wilor_outputs(frames: Sequence[Mapping[str, Any] | None] | Mapping[int, Mapping[str, Any]],
                       num_frames: int, *, side: str = "right", flat_hand_mean: bool = True,
                       mirrored: bool = False, hands_mean: np.ndarray | None = None,
                       fill: str = "interpolate") -> HandTrack:
    """Per-frame WiLoR (HaMeR-style) MANO outputs of one hand -> `HandTrack` in the camera frame.

    Args:
        frames: T entries (None = no detection) or {frame index: output}. Each output is a mapping with
            `global_orient` (3,) / (1, 3) axis-angle or (1, 3, 3) / (3, 3) rotation, `hand_pose` (45,) / (15, 3)
            axis-angle or (15, 3, 3) rotations (local, MANO order), `betas` (10,), and the camera translation
            `pred_cam_t_full` (3,) [m] (alias `cam_t`); the MANO vertices are assumed to be
            MANO(trans=0) + cam_t, which is the manopth/smplx translation `trans = cam_t`. Other keys (vertices,
            keypoints, scores) are ignored.
        num_frames: T.
        side: the hand. mirrored: the parameters are those of the right-hand model on the flipped image
            (WiLoR's outputs for is_right = 0): rotations are conjugated by diag(-1, 1, 1) (the MANO left hand is
            the mirror of the right one), cam_t is kept (WiLoR's demo already un-flips it).
        flat_hand_mean: hand_pose is relative to the flat hand (WiLoR / HaMeR's MANO config); False adds
            `hands_mean` (45,) (default: the bundled model's) first.
        fill: "interpolate" (lerp translations, slerp rotations, nearest at the ends) or "nearest".
    Returns: HandTrack; betas = mean of the detected frames' betas; valid = frames with a detection.
    """
    items = _per_frame(frames, num_frames, "from_wilor_outputs")
    R = np.tile(np.eye(3), (num_frames, 16, 1, 1))
    trans = np.zeros((num_frames, 1, 3))
    betas = []
    valid = np.zeros(num_frames, bool)
    if not flat_hand_mean and hands_mean is None:
        from dhoi_bench.core.hand.mano import load_mano
        hands_mean = load_mano(None, side="right" if mirrored else side).hands_mean
    M = np.diag([-1.0, 1.0, 1.0])
    for t, out in enumerate(items):
        if out is None:
            continue
        if not isinstance(out, Mapping):
            raise FormatError(f"from_wilor_outputs: frame {t} is {type(out).__name__}, expected a mapping or None")
        missing = [k for k in ("global_orient", "hand_pose", "betas") if k not in out]
        tkey = "pred_cam_t_full" if "pred_cam_t_full" in out else "cam_t"
        if missing or tkey not in out:
            raise FormatError(f"from_wilor_outputs: frame {t} misses {missing + ([] if tkey in out else ['pred_cam_t_full'])}")
        pose = np.asarray(out["hand_pose"], dtype=np.float64)
        if not flat_hand_mean:
            if pose.size != 45:
                raise ValidationError(f"frame {t}: flat_hand_mean=False needs axis-angle hand_pose (45 values)")
            pose = pose.reshape(45) + np.asarray(hands_mean)
        Rt = np.concatenate([_rotations(out["global_orient"], 1, "global_orient", t),
                             _rotations(pose, 15, "hand_pose", t)])
        R[t] = M @ Rt @ M if mirrored else Rt
        trans[t, 0] = np.asarray(out[tkey], dtype=np.float64).reshape(3)
        b = np.asarray(out["betas"], dtype=np.float64).reshape(-1)
        if b.shape != (10,):
            raise ShapeError(f"frame {t}: betas has {b.size} values, expected 10")
        betas.append(b)
        valid[t] = True
    R, trans = _fill_valid(valid, R, trans, fill, "from_wilor_outputs")
    return HandTrack(R, trans[:, 0], np.mean(betas, axis=0), valid, side)


def from_foundationpose_outputs(poses: Sequence[Any] | Mapping[int, Any] | np.ndarray, num_frames: int, *,
                                fill: str = "interpolate") -> ObjectTrack:
    """Per-frame FoundationPose object poses (4, 4) T_cam_obj [m] -> `ObjectTrack` in the camera frame.

    poses: T entries (None or an all-NaN matrix = lost track) or {frame index: pose} or an array (T, 4, 4).
    The rotation block is projected to the nearest rotation (float32 files); a block far from a rotation raises.
    """
    if isinstance(poses, np.ndarray) and poses.ndim == 3:
        poses = [None if np.isnan(p).all() else p for p in poses]
    items = _per_frame(poses, num_frames, "from_foundationpose_outputs")
    R = np.tile(np.eye(3), (num_frames, 1, 1, 1))
    x = np.zeros((num_frames, 1, 3))
    valid = np.zeros(num_frames, bool)
    for t, P in enumerate(items):
        if P is None:
            continue
        P = np.asarray(P, dtype=np.float64)
        if P.shape != (4, 4):
            raise ShapeError(f"from_foundationpose_outputs: frame {t} pose has shape {P.shape}, expected (4, 4)")
        if np.isnan(P).all():
            continue
        if not np.all(np.isfinite(P)):
            raise ValidationError(f"from_foundationpose_outputs: frame {t} pose has non-finite entries")
        R[t, 0] = _rotations(P[:3, :3], 1, "pose rotation", t)[0]
        x[t, 0] = P[:3, 3]
        valid[t] = True
    R, x = _fill_valid(valid, R, x, fill, "from_foundationpose_outputs")
    return ObjectTrack(R[:, 0], x[:, 0], valid)


def assemble_trajectory(hand: HandTrack, obj: ObjectTrack, *, object_name: str, fps: float, K: np.ndarray,
                        clip_id: str, T_world_cam: np.ndarray | None = None,
                        gravity: np.ndarray | None = None) -> HOITrajectory:
    """Camera-frame `HOITrajectory` from a hand and an object track (valid = both valid).

    gravity (3,) [m/s^2] in the camera frame; None = R_cam_world (0, 0, -9.81) from `T_world_cam` (world z up), or
    (0, 9.81, 0) (a level OpenCV camera, y down) without extrinsics.
    """
    if hand.hand_rotmats.shape[0] != obj.obj_rotmat.shape[0]:
        raise ShapeError(f"assemble_trajectory: hand has {hand.hand_rotmats.shape[0]} frames, object "
                         f"{obj.obj_rotmat.shape[0]}")
    g = np.array([0.0, 9.81, 0.0]) if gravity is None else gravity
    if gravity is None and T_world_cam is not None:
        g = np.asarray(T_world_cam)[:3, :3].T @ np.array([0.0, 0.0, -9.81])
    return HOITrajectory(hand_rotmats=hand.hand_rotmats, hand_trans=hand.hand_trans, betas=hand.betas,
                         side=hand.side, obj_rotmat=obj.obj_rotmat, obj_trans=obj.obj_trans, object_name=object_name,
                         fps=fps, frame="camera", gravity=g, K=K, T_world_cam=T_world_cam, contact=None,
                         valid=hand.valid & obj.valid, clip_id=clip_id)
