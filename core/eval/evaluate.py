"""Score a set of predicted clips against ground truth with the paper's metrics (frames pooled over clips).

Glossary: T frames of a clip, J = 21 keypoints, V = 778 vertices, P object model points.

Hand joints and vertices come from the MANO layer of each clip's side with the clip's own betas (prediction and
ground truth each with their own). Per-frame values of every clip are concatenated before averaging, and the
PCK / ADD(-S) curves are computed once on the pooled frames (see `dhoi_bench.core.eval.metrics`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dhoi_bench.core.eval import metrics as M
from dhoi_bench.core.errors import ValidationError
from dhoi_bench.core.trajectory import HOITrajectory

N_MODEL_POINTS = 500

HAND_COLUMNS = ("mpjpe_mm", "pa_mpjpe_mm", "auc", "accel_mm_f2", "pa_v_mm", "f5", "f15")
OBJECT_COLUMNS = ("adds_auc10", "add_auc10", "adds_auc30", "d01_pct", "deg5cm5_pct", "obj_accel_mm_f2")


@dataclass
class _Pool:
    values: dict

    def add(self, key: str, arr) -> None:
        self.values.setdefault(key, []).append(np.asarray(arr, dtype=np.float64).reshape(-1, *np.shape(arr)[1:]))

    def cat(self, key: str) -> np.ndarray:
        return np.concatenate(self.values[key], axis=0)


def hand_outputs(layer, traj: HOITrajectory):
    """Joints (T, 21, 3) and vertices (T, V, 3) [m] of a trajectory."""
    T = traj.num_frames
    with torch.no_grad():
        out = layer.forward_rotmats(torch.as_tensor(traj.hand_rotmats), torch.as_tensor(traj.betas).expand(T, 10),
                                    torch.as_tensor(traj.hand_trans))
    return out.joints.double().numpy(), out.verts.double().numpy()


def evaluate(preds: list[HOITrajectory], gts: list[HOITrajectory], layers: dict, object_info) -> dict[str, float]:
    """Metrics of `preds` against `gts` (paired by position).

    Args:
        layers: {"right": ManoLayer, "left": ManoLayer}.
        object_info: callable name -> (model_points (P, 3), diameter [m], symmetric: bool).

    Returns:
        {column: value} with the units in the names: mpjpe_mm (root-relative), pa_mpjpe_mm, auc (PCK 0-50 mm),
        accel_mm_f2 [mm/frame^2], pa_v_mm, f5, f15, adds_auc10 / add_auc10 / adds_auc30 [%], d01_pct [%]
        (ADD for asymmetric, ADD-S for symmetric objects below 10% of the diameter), deg5cm5_pct [%],
        obj_accel_mm_f2 [mm/frame^2, on model points], ho_offset_mm (wrist relative to the object, see
        `metrics.hand_object_offset_error_per_frame`), frames.
    """
    if len(preds) != len(gts):
        raise ValidationError(f"evaluate: {len(preds)} predictions for {len(gts)} ground-truth clips")
    pool = _Pool({})
    for pred, gt in zip(preds, gts):
        if pred.num_frames != gt.num_frames:
            raise ValidationError(f"evaluate: clip {gt.clip_id} has {pred.num_frames} predicted frames, {gt.num_frames} in GT")
        jp, vp = hand_outputs(layers[pred.side], pred)
        jg, vg = hand_outputs(layers[gt.side], gt)
        pool.add("mpjpe", M.mpjpe_per_frame(jp, jg, root_index=0))
        pool.add("pa", M.pa_mpjpe_per_frame(jp, jg))
        pool.add("errs", M.point_errors(jp, jg, root_index=0))
        pool.add("pa_v", M.pa_mpvpe_per_frame(vp, vg))
        pool.add("f", M.f_score_per_frame(vp, vg))
        if gt.num_frames >= 3:
            pool.add("accel", M.accel_error_per_frame(jp, jg))
        pts, diam, sym = object_info(gt.object_name)
        adds = M.adds_per_frame(pred.obj_rotmat, pred.obj_trans, gt.obj_rotmat, gt.obj_trans, pts)
        add = M.add_per_frame(pred.obj_rotmat, pred.obj_trans, gt.obj_rotmat, gt.obj_trans, pts)
        pool.add("adds", adds)
        pool.add("add", add)
        pool.add("d01", M.below_diameter_fraction_per_frame(adds if sym else add, diam))
        pool.add("ho", M.hand_object_offset_error_per_frame(jp[:, 0], pred.obj_trans, jg[:, 0], gt.obj_trans))
        pool.add("5d5", M.five_deg_five_cm_per_frame(pred.obj_rotmat, pred.obj_trans, gt.obj_rotmat, gt.obj_trans))
        if gt.num_frames >= 3:
            pool.add("oacc", M.object_accel_error_per_frame(pred.obj_rotmat, pred.obj_trans, gt.obj_rotmat,
                                                            gt.obj_trans, pts))
    f = pool.cat("f")
    return {
        "mpjpe_mm": 1000 * pool.cat("mpjpe").mean(),
        "pa_mpjpe_mm": 1000 * pool.cat("pa").mean(),
        "auc": M.pck_auc(pool.cat("errs")),
        "accel_mm_f2": 1000 * pool.cat("accel").mean(),
        "pa_v_mm": 1000 * pool.cat("pa_v").mean(),
        "f5": f[:, 0].mean(),
        "f15": f[:, 1].mean(),
        "adds_auc10": 100 * M.accuracy_auc(pool.cat("adds"), 0.1),
        "add_auc10": 100 * M.accuracy_auc(pool.cat("add"), 0.1),
        "adds_auc30": 100 * M.accuracy_auc(pool.cat("adds"), 0.3),
        "d01_pct": 100 * pool.cat("d01").mean(),
        "deg5cm5_pct": 100 * pool.cat("5d5").mean(),
        "obj_accel_mm_f2": 1000 * pool.cat("oacc").mean(),
        "ho_offset_mm": 1000 * pool.cat("ho").mean(),
        "frames": float(len(pool.cat("mpjpe"))),
    }


def object_info_from_meshes(root=None, n_points: int = N_MODEL_POINTS):
    """`object_info` callable backed by `dhoi_bench.core.world.objects` (real meshes under `root` when present)."""
    from dhoi_bench.core.world.objects import diameter, get_spec, load_object, sample_surface_points

    cache: dict = {}

    def info(name: str):
        if name not in cache:
            mesh = load_object(name, root)
            cache[name] = (sample_surface_points(mesh, n_points, seed=0), diameter(mesh), get_spec(name).symmetric)
        return cache[name]
    return info
