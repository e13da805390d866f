"""Score a set of predicted clips against ground truth with the paper's metrics (frames pooled over clips), and
the per-dataset table layouts those scores are shown in.

Glossary: T frames of a clip, J = 21 keypoints, V = 778 vertices, P object model points.

Hand joints and vertices come from the MANO layer of each clip's side with the clip's own betas (prediction and
ground truth each with their own). Per-frame values of every clip are concatenated before averaging, and the
PCK / ADD(-S) curves are computed once on the pooled frames (see `dhoi_bench.core.eval.metrics`).

Which frames count: only frames whose ground truth is annotated (`gt.valid`, all frames when None); loaders fill
the others with the nearest annotated frame, which must not be scored. The trajectory metrics (ACCEL, W-MPJPE,
WA-MPJPE, RTE, object ACCEL) run on each maximal run of consecutive annotated frames, as HaWoR's HOT3D script
evaluates contiguous chunks: ACCEL on the interior frames of a run (VIBE's `compute_error_accel` with its
visibility mask drops the same frames), W/WA windows of 100 frames restart at each run's first frame, RTE is one
value per run of >= 2 frames weighted by the run's frame count (HaWoR pools RTE per frame).

Frame of the trajectory metrics: the clips' own (camera) frame, or the world frame when `world_from_cam` gives
per-frame camera poses (HOT3D: the camera moves, and HaWoR scores W/WA/RTE/ACCEL on world-frame joints; both
prediction and ground truth are mapped with the ground-truth camera poses, so the numbers isolate the hand and
object estimates from camera tracking). Per-frame metrics (MPJPE, PA, F, ADD(-S), 5deg5cm, H-O offset) do not
depend on that choice except root-relative MPJPE, which stays in the camera frame.

Keys of `evaluate` (units in the names):
    mpjpe_mm      root-relative MPJPE (wrist subtracted from both)
    pa_mpjpe_mm   PA-MPJPE (per-frame similarity Procrustes)
    pa_auc        AUC of the PCK curve of the PA joint errors, 0-50 mm, 100 thresholds (the paper's AUC column
                  on DexYCB and HO3D: dex-ycb-toolkit's "procrustes" AUC, FreiHAND/HO3D eval.py's aligned AUC)
    auc           AUC of the root-relative joint errors (dex-ycb-toolkit's "root-relative" AUC; not a paper column,
                  kept because earlier results files hold it under this key)
    accel_mm_f2   hand ACCEL [mm/frame^2] on the 21 keypoints
    pa_v_mm, auc_v, f5, f15   PA-V [mm], AUC-V (of the PA vertex errors), F@5 mm, F@15 mm (fractions)
    w_mpjpe_cm, wa_mpjpe_cm, rte_pct   W-MPJPE [cm], WA-MPJPE [cm], RTE [%] (root = wrist keypoint)
    add_auc10, add_auc30, adds_auc10, adds_auc30   ADD / ADD-S AUC [%] up to 0.1 / 0.3 m
    d01_pct       ADD(-S) below 10 % of the diameter [%] (ADD-S for symmetric objects)
    deg5cm5_pct   5deg5cm [%];  obj_accel_mm_f2   object ACCEL [mm/frame^2] on the model points
    ho_offset_mm  hand-object offset error (wrist relative to the object; suite metric, not the paper's)
    frames        scored (annotated) frames
A metric with no frame to average (e.g. ACCEL when no run has 3 frames) is NaN.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import numpy as np
import torch

from dhoi_bench.core.eval import metrics as M
from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.core.trajectory import HOITrajectory

N_MODEL_POINTS = 500


# --------------------------------------------------------------------------------------------- table layouts
@dataclass(frozen=True)
class TableBlock:
    """One block of a dataset's table: a title and its (metric key, column label) columns. `paper` blocks are
    the paper's columns for that dataset and always shown; the others only when some row has one of their keys."""

    title: str
    columns: tuple[tuple[str, str], ...]
    paper: bool


HAND_DEXYCB = TableBlock("Hand (the paper's DexYCB columns, Table 1c)", (
    ("mpjpe_mm", "MPJPE [mm]"), ("pa_mpjpe_mm", "PA-MPJPE [mm]"), ("pa_auc", "AUC"),
    ("accel_mm_f2", "ACCEL [mm/f^2]")), paper=True)
HAND_HO3D = TableBlock("Hand (the paper's HO3D-v2 columns, Table 1b)", (
    ("pa_mpjpe_mm", "PA-MPJPE [mm]"), ("pa_auc", "AUC"), ("pa_v_mm", "PA-V [mm]"), ("auc_v", "AUC-V"),
    ("f5", "F@5"), ("f15", "F@15"), ("accel_mm_f2", "ACCEL [mm/f^2]")), paper=True)
HAND_HOT3D = TableBlock("Hand (the paper's HOT3D columns, Table 1a)", (
    ("w_mpjpe_cm", "W-MPJPE [cm]"), ("wa_mpjpe_cm", "WA-MPJPE [cm]"), ("pa_mpjpe_mm", "PA-MPJPE [mm]"),
    ("accel_mm_f2", "ACCEL [mm/f^2]"), ("rte_pct", "RTE [%]")), paper=True)
_OBJECT_COLUMNS = (("add_auc10", "ADD@0.1 [%]"), ("add_auc30", "ADD@0.3 [%]"), ("adds_auc10", "ADD-S@0.1 [%]"),
                   ("adds_auc30", "ADD-S@0.3 [%]"), ("d01_pct", "0.1d [%]"), ("obj_accel_mm_f2", "Obj ACCEL [mm/f^2]"),
                   ("deg5cm5_pct", "5deg5cm [%]"))
OBJECT_HOT3D = TableBlock("Object (the paper's HOT3D columns, Table 1a)", _OBJECT_COLUMNS, paper=True)
OBJECT_SUITE = TableBlock("Object (suite; the paper reports objects on HOT3D only)", _OBJECT_COLUMNS, paper=False)
EXTRA = TableBlock("Suite extras (not in the paper)", (
    ("ho_offset_mm", "H-O offset [mm]"), ("auc", "RR-AUC"), ("frames", "frames")), paper=False)

DATASET_TABLES: dict[str, tuple[TableBlock, ...]] = {
    "dexycb": (HAND_DEXYCB, OBJECT_SUITE, EXTRA),
    "synth": (HAND_DEXYCB, OBJECT_SUITE, EXTRA),  # the built-in data is in the DexYCB layout
    "ho3d": (HAND_HO3D, OBJECT_SUITE, EXTRA),
    "hot3d": (HAND_HOT3D, OBJECT_HOT3D, EXTRA),
}
"""Blocks of each dataset's table; a dataset not listed gets the built-in data's ("synth")."""

METRIC_LABELS: dict[str, str] = {k: label for b in DATASET_TABLES.values() for blk in b for k, label in blk.columns}
"""Column label of every key `evaluate` returns (keys shown outside their own dataset's blocks use these)."""
_THREE_DECIMALS = frozenset({"pa_auc", "auc", "auc_v", "f5", "f15"})


def layout(dataset: str) -> tuple[TableBlock, ...]:
    """The blocks of `dataset`'s table (`DATASET_TABLES`, the built-in data's for an unknown name)."""
    return DATASET_TABLES.get(dataset, DATASET_TABLES["synth"])


def table_blocks(dataset: str, keys: Iterable[str]) -> list[TableBlock]:
    """The blocks to show for `dataset` given the metric keys present in its rows: the paper blocks always; the
    suite blocks when some column has a value; the extras block also lists every present key that no block of
    the layout shows (e.g. PA-V on DexYCB; known keys in `METRIC_LABELS` order, then others by name), so no
    measured number is dropped."""
    present = set(keys)
    blocks = layout(dataset)
    shown = {k for b in blocks for k, _ in b.columns}
    out = []
    for b in blocks:
        cols = b.columns
        if b is EXTRA:
            known = list(METRIC_LABELS)
            rest = sorted(present - shown, key=lambda k: (known.index(k) if k in known else len(known), k))
            cols = tuple(c for c in cols if c[0] in present) + tuple((k, METRIC_LABELS.get(k, k)) for k in rest)
        if b.paper or any(k in present for k, _ in cols):
            out.append(TableBlock(b.title, cols, b.paper))
    return out


def format_metric(key: str, value: float | None) -> str:
    """A table cell: "-" for a missing or NaN value, frames as an integer, AUC and F-scores with 3 decimals,
    everything else with 2."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if key == "frames":
        return f"{value:.0f}"
    return f"{value:.3f}" if key in _THREE_DECIMALS else f"{value:.2f}"


# ------------------------------------------------------------------------------------------------ scoring
@dataclass
class _Pool:
    values: dict

    def add(self, key: str, arr) -> None:
        a = np.asarray(arr, dtype=np.float64)
        self.values.setdefault(key, []).append(a.reshape(-1, *a.shape[1:]) if a.ndim else a.reshape(1))

    def cat(self, key: str) -> np.ndarray:
        parts = self.values.get(key)
        return np.concatenate(parts, axis=0) if parts else np.zeros((0,))

    def mean(self, key: str, scale: float = 1.0) -> float:
        a = self.cat(key)
        return scale * float(a.mean()) if a.size else float("nan")


def hand_outputs(layer, traj: HOITrajectory):
    """Joints (T, 21, 3) and vertices (T, V, 3) [m] of a trajectory."""
    T = traj.num_frames
    with torch.no_grad():
        out = layer.forward_rotmats(torch.as_tensor(traj.hand_rotmats), torch.as_tensor(traj.betas).expand(T, 10),
                                    torch.as_tensor(traj.hand_trans))
    return out.joints.double().numpy(), out.verts.double().numpy()


def valid_runs(valid: np.ndarray) -> list[slice]:
    """Maximal runs of consecutive True frames of valid (T,), as slices."""
    v = np.concatenate([[False], np.asarray(valid, dtype=bool), [False]])
    edges = np.flatnonzero(v[1:] != v[:-1])
    return [slice(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def _gt_valid(gt: HOITrajectory) -> np.ndarray:
    return np.ones(gt.num_frames, bool) if gt.valid is None else np.asarray(gt.valid, dtype=bool)


def _world(T_world_cam: np.ndarray | None, n: int, clip_id: str) -> tuple[np.ndarray, np.ndarray]:
    """(R (T, 3, 3), t (T, 3)) of world-from-camera poses; identity when None."""
    if T_world_cam is None:
        return np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3))
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (n, 4, 4):
        raise ShapeError(f"evaluate: world_from_cam of clip {clip_id} has shape {T.shape}, expected ({n}, 4, 4)")
    return T[:, :3, :3], T[:, :3, 3]


def evaluate(preds: list[HOITrajectory], gts: list[HOITrajectory], layers: dict, object_info,
             world_from_cam: Sequence[np.ndarray | None] | None = None) -> dict[str, float]:
    """Metrics of `preds` against `gts` (paired by position), with the keys of the module docstring.

    Args:
        layers: {"right": ManoLayer, "left": ManoLayer}.
        object_info: callable name -> (model_points (P, 3) [m], diameter [m], symmetric: bool).
        world_from_cam: optional per-clip (T, 4, 4) world-from-camera poses (None entries: the clip's frame);
            the trajectory metrics then run in the world frame (module docstring).
    """
    if len(preds) != len(gts):
        raise ValidationError(f"evaluate: {len(preds)} predictions for {len(gts)} ground-truth clips")
    worlds = [None] * len(gts) if world_from_cam is None else list(world_from_cam)
    if len(worlds) != len(gts):
        raise ValidationError(f"evaluate: {len(worlds)} camera trajectories for {len(gts)} ground-truth clips")
    pool = _Pool({})
    for pred, gt, T_wc in zip(preds, gts, worlds):
        if pred.num_frames != gt.num_frames:
            raise ValidationError(f"evaluate: clip {gt.clip_id} has {pred.num_frames} predicted frames, {gt.num_frames} in GT")
        v = _gt_valid(gt)
        if not v.any():
            continue
        jp, vp = hand_outputs(layers[pred.side], pred)
        jg, vg = hand_outputs(layers[gt.side], gt)
        pool.add("mpjpe", M.mpjpe_per_frame(jp[v], jg[v], root_index=0))
        pool.add("rr_errs", M.point_errors(jp[v], jg[v], root_index=0))
        pool.add("pa_errs", M.pa_point_errors(jp[v], jg[v]))
        pool.add("pa_v_errs", M.pa_point_errors(vp[v], vg[v]))
        pool.add("f", M.f_score_per_frame(vp[v], vg[v]))
        pts, diam, sym = object_info(gt.object_name)
        Rp, tp, Rg, tg = pred.obj_rotmat, pred.obj_trans, gt.obj_rotmat, gt.obj_trans
        adds = M.adds_per_frame(Rp[v], tp[v], Rg[v], tg[v], pts)
        add = M.add_per_frame(Rp[v], tp[v], Rg[v], tg[v], pts)
        pool.add("adds", adds)
        pool.add("add", add)
        pool.add("d01", M.below_diameter_fraction_per_frame(adds if sym else add, diam))
        pool.add("5d5", M.five_deg_five_cm_per_frame(Rp[v], tp[v], Rg[v], tg[v]))
        pool.add("ho", M.hand_object_offset_error_per_frame(jp[v, 0], tp[v], jg[v, 0], tg[v]))
        # trajectory metrics: world frame when camera poses are given, per run of annotated frames
        Rw, tw = _world(T_wc, gt.num_frames, gt.clip_id)
        jpw = np.einsum("tij,tkj->tki", Rw, jp) + tw[:, None]
        jgw = np.einsum("tij,tkj->tki", Rw, jg) + tw[:, None]
        Rpw, tpw = Rw @ Rp, np.einsum("tij,tj->ti", Rw, tp) + tw
        Rgw, tgw = Rw @ Rg, np.einsum("tij,tj->ti", Rw, tg) + tw
        for run in valid_runs(v):
            n = run.stop - run.start
            pool.add("w", M.w_mpjpe_per_frame(jpw[run], jgw[run]))
            pool.add("wa", M.wa_mpjpe_per_frame(jpw[run], jgw[run]))
            if n >= 3:
                pool.add("accel", M.accel_error_per_frame(jpw[run], jgw[run]))
                pool.add("oacc", M.object_accel_error_per_frame(Rpw[run], tpw[run], Rgw[run], tgw[run], pts))
            if n >= 2:
                rte = float(M.rte_per_sequence(jpw[run, 0], jgw[run, 0]))
                if np.isfinite(rte):
                    pool.add("rte_x_n", rte * n)
                    pool.add("rte_n", float(n))
    f = pool.cat("f")
    rr, pa, pav = pool.cat("rr_errs"), pool.cat("pa_errs"), pool.cat("pa_v_errs")
    adds_all, add_all = pool.cat("adds"), pool.cat("add")
    rte_n = pool.cat("rte_n").sum()

    def auc(errs):
        return M.pck_auc(errs) if errs.size else float("nan")

    def acc_auc(d, m):
        return 100 * M.accuracy_auc(d, m) if d.size else float("nan")

    return {
        "mpjpe_mm": pool.mean("mpjpe", 1000),
        "pa_mpjpe_mm": pool.mean("pa_errs", 1000),
        "pa_auc": auc(pa),
        "auc": auc(rr),
        "accel_mm_f2": pool.mean("accel", 1000),
        "pa_v_mm": pool.mean("pa_v_errs", 1000),
        "auc_v": auc(pav),
        "f5": float(f[:, 0].mean()) if f.size else float("nan"),
        "f15": float(f[:, 1].mean()) if f.size else float("nan"),
        "w_mpjpe_cm": pool.mean("w", 100),
        "wa_mpjpe_cm": pool.mean("wa", 100),
        "rte_pct": float(pool.cat("rte_x_n").sum() / rte_n) if rte_n > 0 else float("nan"),
        "add_auc10": acc_auc(add_all, 0.1),
        "add_auc30": acc_auc(add_all, 0.3),
        "adds_auc10": acc_auc(adds_all, 0.1),
        "adds_auc30": acc_auc(adds_all, 0.3),
        "d01_pct": pool.mean("d01", 100),
        "deg5cm5_pct": pool.mean("5d5", 100),
        "obj_accel_mm_f2": pool.mean("oacc", 1000),
        "ho_offset_mm": pool.mean("ho", 1000),
        "frames": float(len(pool.cat("mpjpe"))),
    }


# ------------------------------------------------------------------------------------------- object models
def object_info_from(mesh_of: Callable[[str], object], symmetric_of: Callable[[str], bool],
                     n_points: int = N_MODEL_POINTS):
    """`object_info` callable from any mesh source: name -> (n_points surface samples (seed 0) [m], diameter of
    the mesh [m], symmetric_of(name)); cached per name."""
    from dhoi_bench.core.world.objects import diameter, sample_surface_points

    cache: dict = {}

    def info(name: str):
        if name not in cache:
            mesh = mesh_of(name)
            cache[name] = (sample_surface_points(mesh, n_points, seed=0), diameter(mesh), bool(symmetric_of(name)))
        return cache[name]
    return info


def object_info_from_meshes(root=None, n_points: int = N_MODEL_POINTS):
    """`object_info` callable backed by `dhoi_bench.core.world.objects` (real meshes under `root` when present;
    symmetry from the catalog)."""
    from dhoi_bench.core.world.objects import get_spec, load_object

    return object_info_from(lambda name: load_object(name, root), lambda name: get_spec(name).symmetric, n_points)
