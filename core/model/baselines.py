"""Classical temporal smoothing baseline: Savitzky-Golay filtering of translations and of rotations in a log chart.

Glossary: T frames. Each rotation track (the 16 hand joints and the object) is mapped to axis-angle in a chart
centred on its chordal mean rotation, r_t = log(R_c^T R_t), filtered along time, and mapped back,
R_t' = R_c exp(r_t'). Translations are filtered directly. The window (odd, frames) is tuned on validation clips
with `tune_window`.
"""
from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

from dhoi_bench.core.trajectory import HOITrajectory

WINDOWS = (5, 7, 9, 11, 15, 21, 31)


def _chordal_mean(R: np.ndarray) -> np.ndarray:
    """(T, 3, 3) -> (3, 3) rotation closest (Frobenius) to the mean matrix."""
    u, _, vt = np.linalg.svd(R.mean(axis=0))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def smooth_rotations(R: np.ndarray, window: int, order: int = 2) -> np.ndarray:
    """Savitzky-Golay smoothing of a rotation track R (T, 3, 3) in the log chart of its mean."""
    T = R.shape[0]
    w = min(window, T if T % 2 else T - 1)
    if w <= order:
        return R.copy()
    Rc = _chordal_mean(R)
    r = Rotation.from_matrix(np.einsum("ji,tjk->tik", Rc, R)).as_rotvec()
    r = savgol_filter(r, w, order, axis=0, mode="interp")
    return np.einsum("ij,tjk->tik", Rc, Rotation.from_rotvec(r).as_matrix())


def smooth_translations(t: np.ndarray, window: int, order: int = 2) -> np.ndarray:
    """Savitzky-Golay smoothing of a translation track t (T, 3)."""
    T = t.shape[0]
    w = min(window, T if T % 2 else T - 1)
    return t.copy() if w <= order else savgol_filter(t, w, order, axis=0, mode="interp")


def smooth_trajectory(traj: HOITrajectory, window: int, order: int = 2) -> HOITrajectory:
    """The smoothing baseline applied to every hand joint rotation, the hand translation and the object pose."""
    hand = np.stack([smooth_rotations(traj.hand_rotmats[:, j], window, order) for j in range(16)], axis=1)
    return traj.replace(hand_rotmats=hand, hand_trans=smooth_translations(traj.hand_trans, window, order),
                        obj_rotmat=smooth_rotations(traj.obj_rotmat, window, order),
                        obj_trans=smooth_translations(traj.obj_trans, window, order))


def tune_window(estimates: list[HOITrajectory], gts: list[HOITrajectory], score, windows=WINDOWS) -> int:
    """The window minimising `score(smoothed_list, gts)` (lower is better) on validation clips."""
    best, best_score = windows[0], np.inf
    for w in windows:
        s = score([smooth_trajectory(e, w) for e in estimates], gts)
        if s < best_score:
            best, best_score = w, s
    return best
