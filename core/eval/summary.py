"""Summary tables of the paper's metrics over a batch of frames: `hand_metrics` (MPJPE, PA-MPJPE, AUC, F-scores,
ACCEL, W-/WA-MPJPE, RTE), `object_metrics` (ADD(-S) AUCs, 0.1d, 5deg5cm, object ACCEL) and `policy_metrics`
(SR@10/5/3), built from the per-frame metrics of `dhoi_bench.core.eval.metrics` (their definitions and sources
are there). Means over frames [mm, %].
"""
from __future__ import annotations

from typing import Any

import numpy as np

from dhoi_bench.core.errors import ShapeError, ValidationError, check_shape
from dhoi_bench.core.eval.metrics import (
    WINDOW_FRAMES, accel_error_per_frame, accuracy_auc, add_per_frame, adds_per_frame,
    below_diameter_fraction_per_frame, f_score_per_frame, five_deg_five_cm_per_frame, object_accel_error_per_frame,
    pa_point_errors, paired_arrays, pck_auc, point_errors, pose_arrays, rotation_error_rad, rte_per_sequence,
    success_per_episode, translation_error, w_mpjpe_per_frame, wa_mpjpe_per_frame)

__all__ = ["hand_metrics", "object_metrics", "policy_metrics"]


def hand_metrics(
    pred_joints: Any,
    gt_joints: Any,
    pred_verts: Any | None = None,
    gt_verts: Any | None = None,
    *,
    root_index: int = 0,
    root_relative: bool = True,
    auc_thresholds: Any | None = None,
    temporal: bool = True,
    window: int = WINDOW_FRAMES,
) -> dict[str, float]:
    """The hand table's columns for joints (..., J, 3) [m] (and optionally vertices (..., V, 3) [m]).

    Every frame of ... is pooled. With `temporal` (default) the axis right before J is time (..., T, J, 3) and
    the trajectory metrics are added (ACCEL needs T >= 3; RTE uses joint `root_index` as the root, averaged over
    the sequences in the leading dims). `root_relative` subtracts joint `root_index` for MPJPE and its AUC.
    `auc_thresholds` (L,) [m]: None = DexYCB's linspace(0, 50 mm, 100). ACCEL is on the absolute joints.
    RTE is NaN when no sequence's GT root moves; W/WA windows are `window` frames (the last may be shorter).
    Keys: mpjpe_mm, pa_mpjpe_mm, auc_j, pa_auc_j (fractions in [0, 1]); with vertices pa_v_mm, auc_v (of the
    PA-aligned vertex errors), f_at_5mm, f_at_15mm; with `temporal` accel_mm_per_frame2, w_mpjpe_cm,
    wa_mpjpe_cm, rte_pct.
    """
    pj, gj = paired_arrays(pred_joints, gt_joints, "joints", (None, 3))
    err = point_errors(pj, gj, root_index if root_relative else None)
    pa_err = pa_point_errors(pj, gj)
    out = {
        "mpjpe_mm": 1e3 * float(err.mean()),
        "pa_mpjpe_mm": 1e3 * float(pa_err.mean()),
        "auc_j": pck_auc(err, auc_thresholds),
        "pa_auc_j": pck_auc(pa_err, auc_thresholds),
    }
    if (pred_verts is None) != (gt_verts is None):
        raise ValidationError("hand_metrics: give both pred_verts and gt_verts, or neither")
    if pred_verts is not None:
        pv, gv = paired_arrays(pred_verts, gt_verts, "verts", (None, 3))
        if pv.shape[:-2] != pj.shape[:-2]:
            raise ShapeError(f"verts batch shape {pv.shape[:-2]} differs from joints batch shape {pj.shape[:-2]}")
        v_err = pa_point_errors(pv, gv)
        f = f_score_per_frame(pv, gv, (0.005, 0.015))
        out |= {"pa_v_mm": 1e3 * float(v_err.mean()), "auc_v": pck_auc(v_err, auc_thresholds),
                "f_at_5mm": float(f[..., 0].mean()), "f_at_15mm": float(f[..., 1].mean())}
    if temporal:
        check_shape("pred_joints", pj.shape, (None, None, 3))
        out |= {
            "accel_mm_per_frame2": 1e3 * float(accel_error_per_frame(pj, gj).mean()),
            "w_mpjpe_cm": 1e2 * float(w_mpjpe_per_frame(pj, gj, window).mean()),
            "wa_mpjpe_cm": 1e2 * float(wa_mpjpe_per_frame(pj, gj, window).mean()),
        }
        rte = rte_per_sequence(pj[..., root_index, :], gj[..., root_index, :])
        out["rte_pct"] = float(np.nanmean(rte)) if np.any(np.isfinite(rte)) else float("nan")
    return out


def object_metrics(
    pred_R: Any,
    pred_t: Any,
    gt_R: Any,
    gt_t: Any,
    model_points: Any,
    diameter: float,
    symmetric: bool,
    *,
    temporal: bool = True,
) -> dict[str, float]:
    """The object table's columns for poses R (..., 3, 3), t (..., 3) [m] of one object, all frames pooled.

    Keys: add_mm, adds_mm, add_auc_10cm_pct, add_auc_30cm_pct, adds_auc_10cm_pct, adds_auc_30cm_pct (AUC of ADD
    and ADD-S whatever `symmetric`), add_s_auc_10cm_pct / add_s_auc_30cm_pct (ADD(-S): ADD-S if symmetric else
    ADD), add_0_1d_pct (ADD(-S) < 0.1 diameter), five_deg_five_cm_pct, rot_err_deg, trans_err_cm; with
    `temporal` (axis before the 3x3 is time, T >= 3) obj_accel_mm_per_frame2 on the model points.
    Several objects: pool the per-frame values yourself (see the module docstring).
    """
    Rp, tp, Rg, tg = pose_arrays(pred_R, pred_t, gt_R, gt_t)
    add = add_per_frame(Rp, tp, Rg, tg, model_points)
    adds = adds_per_frame(Rp, tp, Rg, tg, model_points)
    add_s = adds if symmetric else add
    out = {
        "add_mm": 1e3 * float(add.mean()),
        "adds_mm": 1e3 * float(adds.mean()),
        "add_auc_10cm_pct": 100 * accuracy_auc(add, 0.1),
        "add_auc_30cm_pct": 100 * accuracy_auc(add, 0.3),
        "adds_auc_10cm_pct": 100 * accuracy_auc(adds, 0.1),
        "adds_auc_30cm_pct": 100 * accuracy_auc(adds, 0.3),
        "add_s_auc_10cm_pct": 100 * accuracy_auc(add_s, 0.1),
        "add_s_auc_30cm_pct": 100 * accuracy_auc(add_s, 0.3),
        "add_0_1d_pct": 100 * float(below_diameter_fraction_per_frame(add_s, diameter).mean()),
        "five_deg_five_cm_pct": 100 * float(five_deg_five_cm_per_frame(Rp, tp, Rg, tg).mean()),
        "rot_err_deg": float(np.degrees(rotation_error_rad(Rp, Rg)).mean()),
        "trans_err_cm": 1e2 * float(translation_error(tp, tg).mean()),
    }
    if temporal:
        acc = object_accel_error_per_frame(Rp, tp, Rg, tg, model_points)
        out["obj_accel_mm_per_frame2"] = 1e3 * float(acc.mean())
    return out


def policy_metrics(final_obj_pos: Any, goal_pos: Any) -> dict[str, float]:
    """SR@10 / SR@5 / SR@3 [%] of episodes (E, 3) [m] of one task: sr_at_10cm_pct, sr_at_5cm_pct, sr_at_3cm_pct.

    Average the dicts over tasks for the table.
    """
    return {f"sr_at_{cm}cm_pct": 100 * float(success_per_episode(final_obj_pos, goal_pos, cm / 100).mean())
            for cm in (10, 5, 3)}
