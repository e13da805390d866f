"""Calibration metrics of simulated estimates: the paper's hand and object metrics of (estimate, GT) pairs.

Used by `benchmarks/calibrate_estimators.py` and the estimator tests to check a simulated profile against the
published accuracy of the real estimator it stands for (`dhoi_bench.core.inputs.estimators.PROFILES`).
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from dhoi_bench.core.errors import ShapeError
from dhoi_bench.core.trajectory import HOITrajectory


def calibration_metrics(pairs: Iterable[tuple[HOITrajectory, HOITrajectory]], hand_layers=None,
                        max_model_points: int = 1000) -> dict[str, float]:
    """Hand and object metrics (`dhoi_bench.core.eval.metrics`) of (estimate, GT) pairs, all frames of all clips pooled.

    Hand joints: `ManoLayer.forward_rotmats(...).joints` (21, common order); MPJPE root-relative (wrist), PA-MPJPE,
    ACCEL [mm/frame^2] on absolute joints (interior frames of each clip). Object: model points = the mesh vertices
    of `objects.load_object` (at most `max_model_points`, evenly strided), ADD / ADD-S / ADD(-S) (ADD-S when the
    catalog marks the object symmetric) AUC@0.1 m [%], 5deg5cm [%]. Frames whose GT is not valid are skipped
    (ACCEL: interior frames whose three frames are all GT-valid).
    """
    import torch
    from dhoi_bench.core.eval import metrics as M
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.world.objects import get_spec, load_object
    layers = dict(hand_layers or {})
    err, pa, acc, add, adds, add_s, five = [], [], [], [], [], [], []
    for est, gt in pairs:
        if est.num_frames != gt.num_frames:
            raise ShapeError(f"{gt.clip_id}: estimate has {est.num_frames} frames, GT {gt.num_frames}")
        if gt.side not in layers:
            layers[gt.side] = ManoLayer(load_mano(None, side=gt.side)).double()
        with torch.no_grad():
            j = [layers[gt.side].forward_rotmats(torch.as_tensor(x.hand_rotmats), torch.as_tensor(x.betas),
                                                 torch.as_tensor(x.hand_trans)).joints.double().numpy()
                 for x in (est, gt)]
        ok = np.ones(gt.num_frames, bool) if gt.valid is None else gt.valid
        err.append(M.point_errors(j[0][ok], j[1][ok], 0))
        pa.append(M.pa_point_errors(j[0][ok], j[1][ok]))
        ok3 = ok[:-2] & ok[1:-1] & ok[2:]
        acc.append(M.accel_error_per_frame(j[0], j[1])[ok3])
        mesh = load_object(gt.object_name)
        pts = np.asarray(mesh.vertices)[:: max(1, -(-len(mesh.vertices) // max_model_points))]
        args = (est.obj_rotmat[ok], est.obj_trans[ok], gt.obj_rotmat[ok], gt.obj_trans[ok])
        add.append(M.add_per_frame(*args, pts))
        adds.append(M.adds_per_frame(*args, pts))
        add_s.append(adds[-1] if get_spec(gt.object_name).symmetric else add[-1])
        five.append(M.five_deg_five_cm_per_frame(*args))
    cat = np.concatenate
    return {
        "frames": int(sum(len(e) for e in err)),
        "mpjpe_mm": 1e3 * float(cat(err).mean()), "pa_mpjpe_mm": 1e3 * float(cat(pa).mean()),
        "auc_j": M.pck_auc(cat(err)), "accel_mm_per_frame2": 1e3 * float(cat(acc).mean()),
        "add_auc_10cm_pct": 100 * M.accuracy_auc(cat(add), 0.1), "adds_auc_10cm_pct": 100 * M.accuracy_auc(cat(adds), 0.1),
        "add_s_auc_10cm_pct": 100 * M.accuracy_auc(cat(add_s), 0.1),
        "five_deg_five_cm_pct": 100 * float(cat(five).mean()),
    }
