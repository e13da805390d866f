"""Evaluation metrics for hand and object reconstruction and for the downstream relocate policy.

Definitions follow `shared/reference/metrics.md`. Everything is computed in numpy float64; torch tensors and
array-likes are accepted and converted (detached, moved to the CPU). Positions go in **metres**; the per-frame
functions return metres (or radians / fractions) and only the summary dicts (`core.eval.summary`: `hand_metrics`,
`object_metrics`, `policy_metrics`) convert to the table units, which appear in each key (`mpjpe_mm`, `rte_pct`).

Glossary of dimension letters:
    ...  any leading batch dims (frames, clips); per-frame functions keep them
    N    points of one frame that are compared one-to-one (joints or vertices)
    J    hand keypoints (21 in the common order, wrist = 0)
    V    hand mesh vertices (778 for MANO)
    T    frames of one trajectory (the time axis, always the one right before the point axis)
    P    object model points
    L    thresholds of a PCK / accuracy curve
    K    several F-score thresholds evaluated at once
    E    policy evaluation episodes

How to aggregate over a dataset (so that every frame weighs the same, whatever the clip lengths):
    * MPJPE, PA-MPJPE, PA-V, F@x, ADD, ADD-S, W-MPJPE, WA-MPJPE, ACCEL: concatenate the per-frame values of all
      clips (`*_per_frame`), then take the mean. ACCEL per-frame values exist for interior frames only (T - 2).
    * PCK AUC (hand): concatenate the per-point errors (`point_errors`, `pa_point_errors`) of all frames into one
      (F, J) array and call `pck_auc` once (the curve is per joint over pooled frames).
    * ADD(-S) AUC, 0.1d, 5deg5cm, SR@x: pool the per-frame (per-episode) values first, then one `accuracy_auc` /
      mean of the boolean per-frame values.
    * RTE is one number per sequence (`rte_per_sequence`); average over sequences.
Curves (PCK, ADD AUC) count an error as correct when `error <= threshold`, so a perfect prediction scores
exactly 1; fixed-threshold rates (0.1d, 5deg5cm, SR) use strict `<` as the definitions say "below".

Which public implementation each metric matches (read from their code; the function docstrings say more):
    MPJPE (root-relative), PA-MPJPE, AUC   dex-ycb-toolkit `hpe_eval.py` (FreiHAND's `EvalUtil` and
        `align_w_scale`; 0-50 mm, 100 thresholds). It reports absolute, root-relative and Procrustes rows, each
        with its AUC; the paper's DexYCB AUC is the Procrustes one (1 - PA / 50 mm reproduces its values, e.g.
        1 - 5.33 / 50 = 0.893), so the tables' AUC is `pck_auc(pa_point_errors(...))`.
    PA, AUC, PA-V, AUC-V, F@5, F@15 (HO3D)   FreiHAND / HO3D `eval.py`: per-frame `align_w_scale` of joints and of
        vertices, `EvalUtil.get_measures(0, 0.05, 100)` on the aligned errors (AUC-V: 778 "keypoints"),
        `calculate_fscore` on the aligned vertices (distance < threshold).
    ACCEL   VIBE `compute_error_accel` (second differences of pred minus GT, frames next to an invisible one
        dropped); this project reports mm/frame^2 where HaWoR's script multiplies by 30^2.
    W-MPJPE, WA-MPJPE, RTE (HOT3D)   HaWoR `scripts/scripts_eval/eval_hawor_hot3d.py` with `eval_utils.py`
        (`first_align_joints`, `global_align_joints`, `compute_rte`, SLAHMR's `align_pcl`): chunks of 100 frames,
        similarity from the first two frames / all frames, RTE = rigid-aligned root error / GT path length x 100.
    ADD, ADD-S, rotation error   bop_toolkit `pose_error.py` (`add`, `adi`, `re`).
    ADD(-S) AUC @0.1 / @0.3   PoseCNN YCB-Video toolbox `VOCap` (area under accuracy-vs-threshold, normalised by
        the maximum threshold); here a trapezoid on 1 mm steps, within one percentage point of VOCap's exact area.
    0.1d   the ADD(-S) < 0.1 x diameter recall of the LINEMOD / BOP protocol (bop_toolkit `pose_error` distances).
    5deg5cm   rotation error (bop_toolkit `re`) < 5 deg and translation error (`te`) < 5 cm.
"""
from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from dhoi_bench.core.errors import ShapeError, ValidationError, check_shape

__all__ = [
    "DEXYCB_AUC_THRESHOLDS_M", "HO3D_AUC_THRESHOLDS_M", "WINDOW_FRAMES",
    "similarity_procrustes", "apply_similarity", "procrustes_align",
    "point_errors", "pa_point_errors", "mpjpe_per_frame", "pa_mpjpe_per_frame", "pa_mpvpe_per_frame",
    "pck_curve", "pck_auc", "f_score_per_frame",
    "accel_error_per_frame", "w_mpjpe_per_frame", "wa_mpjpe_per_frame", "rte_per_sequence",
    "pose_points", "add_per_frame", "adds_per_frame", "add_or_adds_per_frame", "accuracy_auc",
    "below_diameter_fraction_per_frame", "rotation_error_rad", "translation_error",
    "five_deg_five_cm_per_frame", "object_accel_error_per_frame", "hand_object_offset_error_per_frame",
    "success_per_episode", "paired_arrays", "pose_arrays",
]

DEXYCB_AUC_THRESHOLDS_M = np.linspace(0.0, 0.050, 100)
DEXYCB_AUC_THRESHOLDS_M.flags.writeable = False
"""DexYCB PCK thresholds: linspace(0, 50 mm, 100), in metres."""
HO3D_AUC_THRESHOLDS_M = np.linspace(0.0, 0.05, 100)
HO3D_AUC_THRESHOLDS_M.flags.writeable = False
"""HO3D PCK thresholds: linspace(0, 5 cm, 100), in metres (numerically the same range as DexYCB's)."""
WINDOW_FRAMES = 100
"""Window length of W-MPJPE / WA-MPJPE [frames]."""


# ----------------------------------------------------------------------------------------------- input helpers
def _f64(x: Any, name: str) -> np.ndarray:
    """Convert an array-like or torch tensor to a finite float64 numpy array."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # torch.Tensor, without importing torch here
        x = x.detach().cpu().double().numpy()
    a = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValidationError(f"{name}: contains NaN or inf values; drop or mask those frames before scoring")
    return a


def paired_arrays(pred: Any, gt: Any, name: str, trailing: tuple[int | None, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(pred, gt) as finite float64 arrays of one shape ending in `trailing`; ShapeError naming the pair if not."""
    p, g = _f64(pred, f"pred_{name}"), _f64(gt, f"gt_{name}")
    check_shape(f"pred_{name}", p.shape, trailing)
    check_shape(f"gt_{name}", g.shape, trailing)
    if p.shape != g.shape:
        raise ShapeError(f"pred_{name} has shape {p.shape} but gt_{name} has shape {g.shape}; they must match")
    return p, g


# ------------------------------------------------------------------------------------------------- alignment
def similarity_procrustes(
    source: Any, target: Any, weights: Any | None = None, *, with_scale: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares similarity transform `target ≈ s R source + t`, batched (Umeyama 1991, with det guard).

    With Sigma = sum_n w_n (y_n - mu_y)(x_n - mu_x)^T = U D V^T, R = U S V^T with S = diag(1, 1, sign(det U det V))
    (so det R = +1, never a reflection), s = tr(D S) / sum_n w_n |x_n - mu_x|^2, t = mu_y - s R mu_x.

    Args:
        source: (..., N, 3) points to move (prediction).
        target: (..., N, 3) points to match (ground truth).
        weights: optional (..., N) non-negative weights (broadcast); 0 excludes a point. Default uniform.
        with_scale: False fits a rigid transform (s = 1).
    Returns:
        s (...,), R (..., 3, 3) proper rotation, t (..., 3).
    """
    X, Y = paired_arrays(source, target, "points", (None, 3))
    if weights is None:
        w = np.full(X.shape[:-1], 1.0 / X.shape[-2])
    else:
        w = np.broadcast_to(_f64(weights, "weights"), X.shape[:-1])
        if np.any(w < 0):
            raise ValidationError("weights: must be non-negative")
        total = w.sum(-1, keepdims=True)
        if np.any(total <= 0):
            raise ValidationError("weights: every alignment needs at least one point with positive weight")
        w = w / total
    mu_x = np.einsum("...n,...nd->...d", w, X)
    mu_y = np.einsum("...n,...nd->...d", w, Y)
    Xc, Yc = X - mu_x[..., None, :], Y - mu_y[..., None, :]
    sigma = np.swapaxes(Yc * w[..., None], -1, -2) @ Xc  # (..., 3, 3)
    U, D, Vt = np.linalg.svd(sigma)
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    S = np.ones(D.shape)
    S[..., 2] = np.where(d == 0, 1.0, d)
    R = (U * S[..., None, :]) @ Vt
    if with_scale:
        var_x = np.einsum("...n,...n->...", w, (Xc**2).sum(-1))
        s = (D * S).sum(-1) / np.maximum(var_x, 1e-300)
    else:
        s = np.ones(D.shape[:-1])
    t = mu_y - s[..., None] * np.einsum("...ij,...j->...i", R, mu_x)
    return s, R, t


def apply_similarity(points: Any, s: Any, R: Any, t: Any) -> np.ndarray:
    """`s R x + t` for points (..., N, 3), s (...,), R (..., 3, 3), t (..., 3) -> (..., N, 3)."""
    x, s, R, t = _f64(points, "points"), _f64(s, "s"), _f64(R, "R"), _f64(t, "t")
    return s[..., None, None] * (x @ np.swapaxes(R, -1, -2)) + t[..., None, :]


def procrustes_align(source: Any, target: Any, weights: Any | None = None, *, with_scale: bool = True) -> np.ndarray:
    """`source` (..., N, 3) moved by its best similarity (or rigid) fit onto `target` (..., N, 3)."""
    s, R, t = similarity_procrustes(source, target, weights, with_scale=with_scale)
    return apply_similarity(source, s, R, t)


# --------------------------------------------------------------------------------------------- hand, per frame
def point_errors(pred: Any, gt: Any, root_index: int | None = None) -> np.ndarray:
    """Per-point Euclidean error (..., N) [m] of pred/gt points (..., N, 3) [m].

    `root_index` (e.g. 0 = wrist) makes both root-relative first (DexYCB's MPJPE); None compares as given.
    """
    p, g = paired_arrays(pred, gt, "points", (None, 3))
    if root_index is not None:
        p = p - p[..., root_index : root_index + 1, :]
        g = g - g[..., root_index : root_index + 1, :]
    return np.linalg.norm(p - g, axis=-1)


def pa_point_errors(pred: Any, gt: Any) -> np.ndarray:
    """Per-point error (..., N) [m] after a per-frame similarity Procrustes of pred (..., N, 3) onto gt."""
    p, g = paired_arrays(pred, gt, "points", (None, 3))
    return np.linalg.norm(procrustes_align(p, g) - g, axis=-1)


def mpjpe_per_frame(pred_joints: Any, gt_joints: Any, root_index: int | None = None) -> np.ndarray:
    """MPJPE (...,) [m] of joints (..., J, 3) [m]; `root_index` as in `point_errors`."""
    return point_errors(pred_joints, gt_joints, root_index).mean(-1)


def pa_mpjpe_per_frame(pred_joints: Any, gt_joints: Any) -> np.ndarray:
    """PA-MPJPE (...,) [m] of joints (..., J, 3) [m], per-frame similarity alignment."""
    return pa_point_errors(pred_joints, gt_joints).mean(-1)


def pa_mpvpe_per_frame(pred_verts: Any, gt_verts: Any) -> np.ndarray:
    """PA-V (...,) [m] of vertices (..., V, 3) [m], Procrustes fitted on the vertices."""
    return pa_point_errors(pred_verts, gt_verts).mean(-1)


def pck_curve(errors: Any, thresholds: Any | None = None) -> np.ndarray:
    """PCK per point: (N, L) fraction of frames with error <= threshold, from errors (..., N) [m] pooled over ....

    thresholds: (L,) increasing [m]; None = `DEXYCB_AUC_THRESHOLDS_M`.
    """
    e = _f64(errors, "errors")
    th = _f64(DEXYCB_AUC_THRESHOLDS_M if thresholds is None else thresholds, "thresholds")
    if e.ndim < 1 or th.ndim != 1 or th.size < 2 or np.any(np.diff(th) <= 0):
        raise ValidationError(f"pck_curve: need errors (..., N) and >= 2 increasing thresholds; got {e.shape}, {th}")
    return _fraction_below(e.reshape(-1, e.shape[-1]), th)


def _fraction_below(e: np.ndarray, th: np.ndarray) -> np.ndarray:
    """(N, L) fraction of the F rows of e (F, N) with e <= th[l], without an (F, N, L) intermediate."""
    F, N = e.shape
    L = th.size
    idx = np.searchsorted(th, e, side="left")  # (F, N) number of thresholds strictly below e; e <= th[l] iff l >= idx
    counts = np.bincount((idx + (L + 1) * np.arange(N)).reshape(-1), minlength=N * (L + 1)).reshape(N, L + 1)
    return np.cumsum(counts, axis=1)[:, :L] / F


def pck_auc(errors: Any, thresholds: Any | None = None) -> float:
    """Area under the PCK curve in [0, 1]: per point, trapezoid over `thresholds` (L,) [m] / their range, mean.

    errors: (..., N) [m] per-point errors of all frames to pool (e.g. `pa_point_errors` of a whole split).
    None = `DEXYCB_AUC_THRESHOLDS_M`; pass `HO3D_AUC_THRESHOLDS_M` for HO3D.
    Matches FreiHAND's `EvalUtil.get_measures` (per-keypoint PCK with `<=`, `np.trapz` / range, mean over
    keypoints) as dex-ycb-toolkit `hpe_eval.py` and HO3D `eval.py` call it. The paper's AUC column (DexYCB, HO3D)
    is this function on `pa_point_errors`; AUC-V is it on the PA vertex errors.
    """
    th = _f64(DEXYCB_AUC_THRESHOLDS_M if thresholds is None else thresholds, "thresholds")
    curve = pck_curve(errors, th)
    area = ((curve[:, 1:] + curve[:, :-1]) * 0.5 * np.diff(th)).sum(-1)
    return float((area / (th[-1] - th[0])).mean())


def f_score_per_frame(
    pred_verts: Any, gt_verts: Any, thresholds: Any = (0.005, 0.015), *, align: bool = True
) -> np.ndarray:
    """F-score (..., K) at each threshold (K,) [m] between vertex sets (..., V, 3) [m].

    Precision = fraction of predicted vertices within the threshold of their nearest GT vertex, recall the
    reverse, F = 2PR / (P + R) (0 when P + R = 0); "within" is strict (d < threshold). `align` first
    similarity-aligns pred onto gt (the benchmark convention). Nearest neighbours are exact (one cKDTree over all
    frames, kept apart by a spatial offset). Matches FreiHAND / HO3D `eval.py` `calculate_fscore` (Open3D
    point-cloud distances, `d < th`) on the `align_w_scale`-aligned vertices.
    Aggregate: mean over pooled frames.
    """
    p, g = paired_arrays(pred_verts, gt_verts, "verts", (None, 3))
    th = np.atleast_1d(_f64(thresholds, "thresholds"))
    if align:
        p = procrustes_align(p, g)
    lead, n = p.shape[:-2], p.shape[-2]
    pf, gf = p.reshape(-1, n, 3), g.reshape(-1, n, 3)
    # One KD-tree for all frames: centre each frame and space the frames `gap` apart along x; any point of
    # another frame is then farther than every point of the same frame, so nearest neighbours stay in-frame.
    centre = gf.mean(1, keepdims=True)
    pf, gf = pf - centre, gf - centre
    radius = max(np.linalg.norm(pf, axis=-1).max(), np.linalg.norm(gf, axis=-1).max())
    shift = np.zeros((pf.shape[0], 1, 3))
    shift[:, 0, 0] = np.arange(pf.shape[0]) * (4.0 * radius + 1.0)
    pf, gf = (pf + shift).reshape(-1, 3), (gf + shift).reshape(-1, 3)
    d_pg = cKDTree(gf).query(pf, k=1)[0].reshape(-1, n)  # (F, V) pred -> nearest gt
    d_gp = cKDTree(pf).query(gf, k=1)[0].reshape(-1, n)
    prec = (d_pg[:, :, None] < th).mean(1)  # (F, K)
    rec = (d_gp[:, :, None] < th).mean(1)
    denom = prec + rec
    f = np.where(denom > 0, 2.0 * prec * rec / np.where(denom > 0, denom, 1.0), 0.0)
    return f.reshape(*lead, th.size)


# ----------------------------------------------------------------------------------------- hand, trajectories
def accel_error_per_frame(pred: Any, gt: Any) -> np.ndarray:
    """Acceleration error (..., T-2) [input unit / frame^2] of point trajectories (..., T, N, 3).

    Per interior frame t: mean over points of ||(x[t-1] - 2x[t] + x[t+1])_pred - (...)_gt||. Computed on the
    points as given (not root-relative). Multiply by fps^2 for [unit / s^2]. Matches VIBE's
    `compute_error_accel` (also HaWoR's copy of it) without a visibility mask: score runs of visible frames
    separately to drop the frames VIBE's mask drops (`evaluate` does).
    """
    p, g = paired_arrays(pred, gt, "points", (None, None, 3))
    if p.shape[-3] < 3:
        raise ValidationError(f"accel: need at least 3 frames on the time axis (-3), got {p.shape[-3]}")
    diff = p - g
    acc = diff[..., :-2, :, :] - 2.0 * diff[..., 1:-1, :, :] + diff[..., 2:, :, :]
    return np.linalg.norm(acc, axis=-1).mean(-1)


def _windowed_mpjpe(pred: Any, gt: Any, window: int, fit_frames: int | None) -> np.ndarray:
    p, g = paired_arrays(pred, gt, "joints", (None, None, 3))
    if window < 1:
        raise ValidationError(f"window: must be >= 1 frame, got {window}")
    *lead, T, J, _ = p.shape
    n_w = -(-T // window)
    pad = n_w * window - T
    widths = [(0, 0)] * len(lead) + [(0, pad), (0, 0), (0, 0)]
    pw = np.pad(p, widths, mode="edge").reshape(*lead, n_w, window * J, 3)
    gw = np.pad(g, widths, mode="edge").reshape(*lead, n_w, window * J, 3)
    real = (np.arange(n_w * window) < T).reshape(n_w, window)  # padded frames carry no weight
    fit = real & (np.arange(window) < (window if fit_frames is None else fit_frames))[None, :]
    w = np.repeat(fit, J, axis=1).astype(np.float64)  # (n_w, window*J), broadcast over lead
    aligned = procrustes_align(pw, gw, w)
    err = np.linalg.norm(aligned - gw, axis=-1).reshape(*lead, n_w * window, J).mean(-1)
    return err[..., :T]


def w_mpjpe_per_frame(pred_joints: Any, gt_joints: Any, window: int = WINDOW_FRAMES) -> np.ndarray:
    """W-MPJPE (..., T) [m]: per window of `window` frames (the last may be shorter), a similarity fitted on the
    window's first two frames (all joints pooled) is applied to the whole window, then per-frame MPJPE.

    pred_joints, gt_joints: (..., T, J, 3) [m] absolute joints. Aggregate: mean over pooled frames.
    Matches HaWoR's HOT3D script (`first_align_joints` on chunks of 100 frames, Umeyama `align_pcl` on the pooled
    joints of frames 0-1 of the chunk); the paper reports it in cm.
    """
    return _windowed_mpjpe(pred_joints, gt_joints, window, 2)


def wa_mpjpe_per_frame(pred_joints: Any, gt_joints: Any, window: int = WINDOW_FRAMES) -> np.ndarray:
    """WA-MPJPE (..., T) [m]: as `w_mpjpe_per_frame` with the similarity fitted on all frames of each window
    (HaWoR's `global_align_joints` per chunk of 100 frames)."""
    return _windowed_mpjpe(pred_joints, gt_joints, window, None)


def rte_per_sequence(pred_root: Any, gt_root: Any) -> np.ndarray:
    """Root translation error (...,) [%] of root trajectories (..., T, 3) [m].

    Rigid alignment (rotation + translation, no scale) of pred onto gt over the sequence, mean per-frame error
    divided by the GT path length sum_t ||gt[t+1] - gt[t]||, x100. NaN for a sequence whose GT never moves.
    Matches HaWoR's `compute_rte` (rigid `align_pcl(fixed_scale=True)`, error / total displacement) x 100, which
    HaWoR applies to the MANO translation: the wrist differs from it by a per-sequence constant (J0(betas)),
    which the alignment's translation absorbs, so the value is the same.
    """
    p, g = paired_arrays(pred_root, gt_root, "root", (None, 3))
    err = np.linalg.norm(procrustes_align(p, g, with_scale=False) - g, axis=-1).mean(-1)
    length = np.linalg.norm(np.diff(g, axis=-2), axis=-1).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(length > 0, 100.0 * err / np.where(length > 0, length, 1.0), np.nan)


# ------------------------------------------------------------------------------------------------------ object
def pose_arrays(pred_R: Any, pred_t: Any, gt_R: Any, gt_t: Any) -> tuple[np.ndarray, ...]:
    """(Rp, tp, Rg, tg) as checked float64 arrays: R (..., 3, 3), t (..., 3) with one batch shape."""
    Rp, Rg = paired_arrays(pred_R, gt_R, "R", (3, 3))
    tp, tg = paired_arrays(pred_t, gt_t, "t", (3,))
    if Rp.shape[:-2] != tp.shape[:-1]:
        raise ShapeError(f"R has batch shape {Rp.shape[:-2]} but t has {tp.shape[:-1]}; they must match")
    return Rp, tp, Rg, tg


def _model(points: Any) -> np.ndarray:
    m = _f64(points, "model_points")
    if m.ndim != 2 or m.shape[1] != 3 or m.shape[0] < 1:
        raise ShapeError(f"model_points: got shape {m.shape}, expected (P, 3) with P >= 1")
    return m


def pose_points(R: Any, t: Any, model_points: Any) -> np.ndarray:
    """Model points (P, 3) [m] in the object frame posed by R (..., 3, 3), t (..., 3) [m] -> (..., P, 3)."""
    R, t = _f64(R, "R"), _f64(t, "t")
    check_shape("R", R.shape, (3, 3))
    check_shape("t", t.shape, (3,))
    return _model(model_points) @ np.swapaxes(R, -1, -2) + t[..., None, :]


def add_per_frame(pred_R: Any, pred_t: Any, gt_R: Any, gt_t: Any, model_points: Any) -> np.ndarray:
    """ADD (...,) [m]: mean distance between corresponding model points (P, 3) under GT and predicted poses
    (bop_toolkit `pose_error.add`)."""
    Rp, tp, Rg, tg = pose_arrays(pred_R, pred_t, gt_R, gt_t)
    m = _model(model_points)
    diff = m @ np.swapaxes(Rg - Rp, -1, -2) + (tg - tp)[..., None, :]  # (..., P, 3)
    return np.linalg.norm(diff, axis=-1).mean(-1)


def adds_per_frame(pred_R: Any, pred_t: Any, gt_R: Any, gt_t: Any, model_points: Any) -> np.ndarray:
    """ADD-S (...,) [m]: mean over GT-posed points of the distance to the nearest predicted-posed point.

    Distances are invariant under a rigid motion, so each GT-posed point is mapped into the predicted object
    frame, R_pred^T (R_gt p + t_gt - t_pred), and queried against one cKDTree of the model points (P, 3):
    one tree per object, all frames in one query. Matches bop_toolkit `pose_error.adi` (nearest neighbour of
    each GT-posed point among the predicted-posed points).
    """
    Rp, tp, Rg, tg = pose_arrays(pred_R, pred_t, gt_R, gt_t)
    m = _model(model_points)
    tree = cKDTree(m)
    R_rel = np.swapaxes(Rp, -1, -2) @ Rg  # (..., 3, 3)
    t_rel = np.einsum("...ji,...j->...i", Rp, tg - tp)  # R_pred^T (t_gt - t_pred)
    q = m @ np.swapaxes(R_rel, -1, -2) + t_rel[..., None, :]  # (..., P, 3)
    dist, _ = tree.query(q.reshape(-1, 3), k=1)
    return dist.reshape(q.shape[:-1]).mean(-1)


def add_or_adds_per_frame(
    pred_R: Any, pred_t: Any, gt_R: Any, gt_t: Any, model_points: Any, symmetric: bool
) -> np.ndarray:
    """ADD(-S) (...,) [m]: ADD-S for a symmetric object, ADD otherwise."""
    fn = adds_per_frame if symmetric else add_per_frame
    return fn(pred_R, pred_t, gt_R, gt_t, model_points)


def accuracy_auc(distances: Any, max_threshold: float = 0.1, step: float = 0.001) -> float:
    """Area under accuracy-vs-threshold in [0, 1] for pooled distances (...) [m] (ADD / ADD-S of all frames).

    Thresholds 0, step, ..., max_threshold [m] (1 mm steps by default); accuracy = fraction with distance <=
    threshold; trapezoid area normalised by max_threshold. Multiply by 100 for the table's %.
    PoseCNN's `VOCap` integrates the same accuracy curve exactly (a step function of the sorted distances); the
    trapezoid on a grid of `step` differs from it by less than step / max_threshold (1 percentage point at 1 mm
    and 0.1 m).
    """
    d = _f64(distances, "distances").reshape(-1)
    if d.size == 0 or max_threshold <= 0 or step <= 0:
        raise ValidationError(f"accuracy_auc: need distances and positive thresholds; got {d.size}, {max_threshold}, {step}")
    th = np.arange(0.0, max_threshold + 0.5 * step, step)
    acc = _fraction_below(d[:, None], th)[0]
    return float(np.trapezoid(acc, th) / th[-1])


def below_diameter_fraction_per_frame(distances: Any, diameter: float, fraction: float = 0.1) -> np.ndarray:
    """0.1d success (...,) bool: ADD(-S) distance (...) [m] strictly below `fraction` x `diameter` [m]."""
    if not diameter > 0:
        raise ValidationError(f"diameter: must be > 0 m, got {diameter}")
    return _f64(distances, "distances") < fraction * diameter


def rotation_error_rad(pred_R: Any, gt_R: Any) -> np.ndarray:
    """Geodesic rotation error (...,) [rad] = arccos((trace(R_pred^T R_gt) - 1) / 2), clipped to [-1, 1]
    (bop_toolkit `pose_error.re`, in radians)."""
    Rp, Rg = paired_arrays(pred_R, gt_R, "R", (3, 3))
    tr = np.einsum("...ij,...ij->...", Rp, Rg)  # trace(R_pred^T R_gt)
    return np.arccos(np.clip((tr - 1.0) * 0.5, -1.0, 1.0))


def translation_error(pred_t: Any, gt_t: Any) -> np.ndarray:
    """Euclidean translation error (...,) [m] of translations (..., 3) [m]."""
    p, g = paired_arrays(pred_t, gt_t, "t", (3,))
    return np.linalg.norm(p - g, axis=-1)


def five_deg_five_cm_per_frame(
    pred_R: Any, pred_t: Any, gt_R: Any, gt_t: Any, max_deg: float = 5.0, max_m: float = 0.05
) -> np.ndarray:
    """5deg5cm success (...,) bool: rotation error < 5 degrees and translation error < 5 cm (both strict)."""
    Rp, tp, Rg, tg = pose_arrays(pred_R, pred_t, gt_R, gt_t)
    return (np.degrees(rotation_error_rad(Rp, Rg)) < max_deg) & (translation_error(tp, tg) < max_m)


def object_accel_error_per_frame(
    pred_R: Any, pred_t: Any, gt_R: Any, gt_t: Any, model_points: Any
) -> np.ndarray:
    """Object ACCEL (..., T-2) [m / frame^2] on the posed model points (P, 3), not on the centroid.

    R (..., T, 3, 3), t (..., T, 3) [m]; `accel_error_per_frame` of the (..., T, P, 3) posed point trajectories,
    so rotational jitter counts too. Pass a subsample of the model points to bound memory.
    """
    Rp, tp, Rg, tg = pose_arrays(pred_R, pred_t, gt_R, gt_t)
    return accel_error_per_frame(pose_points(Rp, tp, model_points), pose_points(Rg, tg, model_points))


def hand_object_offset_error_per_frame(pred_wrist: Any, pred_obj_t: Any, gt_wrist: Any, gt_obj_t: Any) -> np.ndarray:
    """Hand-object offset error (...,) [m]: |(w - t) - (w* - t*)| of the wrist position w (..., 3) relative to the
    object translation t (..., 3), predicted against GT.

    Not one of the paper's metrics: it is the quantity a grasp depends on (a retargeted reference whose hand sits
    centimetres away from its object misses it, however good the root-relative MPJPE and the ADD-S are), so the
    suite reports it beside them. Invariant to a translation shared by hand and object (e.g. a depth error).
    """
    wp, tp, wg, tg = (np.asarray(a, dtype=np.float64) for a in (pred_wrist, pred_obj_t, gt_wrist, gt_obj_t))
    for name, a in (("pred_wrist", wp), ("pred_obj_t", tp), ("gt_wrist", wg), ("gt_obj_t", tg)):
        if a.shape != wp.shape or a.shape[-1:] != (3,):
            raise ShapeError(f"hand_object_offset_error_per_frame: {name} {a.shape}, expected {wp.shape} (..., 3)")
    return np.linalg.norm((wp - tp) - (wg - tg), axis=-1)


# ------------------------------------------------------------------------------------------------------ policy
def success_per_episode(final_obj_pos: Any, goal_pos: Any, radius: float) -> np.ndarray:
    """SR@radius success (E,) bool: final object centre of mass (E, 3) [m] strictly within `radius` [m] of goal."""
    return translation_error(final_obj_pos, goal_pos) < radius
