"""Calibration metrics of simulated estimates: the paper's hand and object metrics of (estimate, GT) pairs, and the
structure of the error (where it lies with respect to the camera, how it sits against the object).

Used by `benchmarks/calibrate_estimators.py` and the estimator tests to check a simulated profile against the
published accuracy of the real estimator it stands for (`dhoi_bench.core.inputs.estimators.PROFILES`) and against
the image-formation structure its error model documents (`dhoi_bench.core.inputs.estimator_profiles`).

Glossary: T frames, K = 21 hand keypoints, V hand vertices, P object model points.
Units: the keys say them (mm, cm, deg, ref px = pixels at focal length `REFERENCE_FOCAL_PX`, %).

Structure statistics (not paper metrics; thresholds are this project's choices, no published convention):
* reprojection: mean 2D distance [ref px] between estimated and GT projections of the 21 hand keypoints
  (`hand_reproj_px`) and of the object model points (`obj_proj2d_px`, the LINEMOD "2D projection" error).
* depth vs lateral: wrist (object origin) position error split along the GT camera ray and across it, both as a
  per-axis RMS [mm] (an isotropic error gives equal values).
* in-plane vs out-of-plane: rotation error omega = log(R_est R_gt^T) (trajectory frame) split along the ray
  (in-plane: turning in the image) and across it, per-axis RMS [deg]; hand: the global orientation; object: the
  error modulo the object's symmetries (the smallest over its discrete group's elements; without the component
  about a continuous symmetry axis).
* contact: on GT contact frames (some GT hand vertex within `CONTACT_M` of the GT object surface), the share of
  frames whose estimated hand penetrates its estimated object deeper than `PENETRATION_M` and the share whose
  estimated hand is farther than `FLOATING_M` from it; the mean signed hand-object distance there [mm].
* offset: hand-object offset error [mm] (`metrics.hand_object_offset_error_per_frame`, wrist vs object origin).
"""
from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from dhoi_bench.core.errors import ShapeError
from dhoi_bench.core.trajectory import HOITrajectory



@dataclass(frozen=True)
class Target:
    """A published number a simulated profile is calibrated to: metric key of `calibration_metrics`, the paper's
    value, the accepted band [low, high] on the built-in data, where the number comes from; `band` None = reported
    beside the profile's value but not targeted (`note` says why)."""

    metric: str
    value: float
    band: tuple[float, float] | None
    source: str
    note: str = ""


_T1C = "DynamicHOI Table 1c (DexYCB), WiLoR input row"
_T1A_H = "DynamicHOI Table 1a (HOT3D), WiLoR input row"
_T1A_O = "DynamicHOI Table 1a (HOT3D), FoundationPose input row"
_STATIC = ("world-frame drift under HOT3D's moving head-mounted camera; the built-in cameras are static, so not "
           "targeted")
TARGETS: Mapping[str, tuple[Target, ...]] = MappingProxyType({
    "dexycb": (Target("mpjpe_mm", 11.52, (10.0, 13.0), _T1C), Target("pa_mpjpe_mm", 5.33, (4.3, 6.3), _T1C),
               Target("pa_auc_j", 0.893, (0.87, 0.91), _T1C),
               Target("accel_mm_per_frame2", 6.88, (5.4, 8.4), _T1C)),
    "hot3d": (Target("pa_mpjpe_mm", 6.52, (5.5, 7.5), _T1A_H),
              Target("accel_mm_per_frame2", 16.22, (13.0, 19.0), _T1A_H),
              Target("wa_mpjpe_cm", 3.70, (2.7, 4.7), _T1A_H), Target("w_mpjpe_cm", 11.74, None, _T1A_H, _STATIC),
              Target("rte_pct", 75.16, None, _T1A_H, _STATIC),
              Target("add_auc_10cm_pct", 12.8, (8.0, 19.0), _T1A_O),
              Target("add_auc_30cm_pct", 38.9, (30.0, 48.0), _T1A_O),
              Target("adds_auc_10cm_pct", 25.3, (18.0, 33.0), _T1A_O),
              Target("adds_auc_30cm_pct", 52.8, (42.0, 63.0), _T1A_O),
              Target("add_0_1d_pct", 6.5, (3.0, 11.0), _T1A_O),
              Target("obj_accel_mm_per_frame2", 70.15, (50.0, 90.0), _T1A_O),
              Target("five_deg_five_cm_pct", 6.7, (3.0, 11.0), _T1A_O)),
    "gt": (Target("mpjpe_mm", 0.0, (0.0, 1e-6), "identity"), Target("pa_mpjpe_mm", 0.0, (0.0, 1e-6), "identity"),
           Target("accel_mm_per_frame2", 0.0, (0.0, 1e-6), "identity")),
})
"""Per profile, the published numbers it is calibrated to. Bands: the paper's value +- what a 16-48-clip built-in
test split and 4 seeds resolve (hand +-1-1.5 mm; object about +-35 %). The `dexycb` object has no published
DexYCB figure (its levels are derived, `estimator_profiles`), so it has no target."""

CONTACT_M = 0.005       # GT contact: a hand vertex within 5 mm of the object surface
PENETRATION_M = 0.005   # penetrating: deeper than 5 mm inside
FLOATING_M = 0.010      # floating: no hand vertex within 10 mm


@functools.lru_cache(maxsize=32)
def _sdf(name: str):
    from dhoi_bench.core.world.objects import load_object
    from dhoi_bench.core.world.grasp import SurfaceSDF
    return SurfaceSDF(load_object(name), n=20000)


def _axis_rms(e: np.ndarray, ray: np.ndarray) -> tuple[float, float]:
    """Per-axis RMS of vectors e (F, 3) along unit rays (F, 3) and across them (2 axes)."""
    along = (e * ray).sum(-1)
    across = e - along[:, None] * ray
    return float(np.sqrt((along**2).mean())), float(np.sqrt((across**2).sum(-1).mean() / 2))


def _rotvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def _project(p_cam: np.ndarray) -> np.ndarray:
    from dhoi_bench.core.inputs.estimator_profiles import REFERENCE_FOCAL_PX
    return REFERENCE_FOCAL_PX * p_cam[..., :2] / np.maximum(p_cam[..., 2:], 1e-2)


def calibration_metrics(pairs: Iterable[tuple[HOITrajectory, HOITrajectory]], hand_layers=None,
                        max_model_points: int = 1000, structure: bool = True) -> dict[str, float]:
    """Hand and object metrics (`dhoi_bench.core.eval.metrics`) of (estimate, GT) pairs, all frames of all clips
    pooled, and (with `structure`) the structure statistics of the module docstring.

    Hand joints: `ManoLayer.forward_rotmats(...).joints` (21, common order); MPJPE root-relative (wrist), PA-MPJPE,
    AUC (of the PA errors, DexYCB's table), ACCEL [mm/frame^2] on absolute joints (interior frames of each clip),
    W-MPJPE / WA-MPJPE [cm] (100-frame windows), RTE [%] per clip. Object: model points = the mesh vertices of
    `objects.load_object` (at most `max_model_points`, evenly strided), ADD / ADD-S / ADD(-S) (ADD-S when the
    catalog marks the object symmetric) AUC@0.1 and @0.3 m [%], 0.1d [%] of ADD(-S), 5deg5cm [%], object ACCEL
    [mm/frame^2] on the model points. Frames whose GT is not valid are skipped (ACCEL: interior frames whose three
    frames are all GT-valid; W/WA/RTE use clips whose frames are all GT-valid).
    """
    import torch
    from dhoi_bench.core.eval import metrics as M
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.inputs.image_evidence import continuous_symmetry_axis, symmetry_rotations
    from dhoi_bench.core.inputs.estimators import camera_of
    from dhoi_bench.core.world.objects import diameter, get_spec, load_object
    layers = dict(hand_layers or {})
    acc: dict[str, list] = {}

    def put(key, value):
        acc.setdefault(key, []).append(np.asarray(value, dtype=np.float64).reshape(-1))

    for est, gt in pairs:
        if est.num_frames != gt.num_frames:
            raise ShapeError(f"{gt.clip_id}: estimate has {est.num_frames} frames, GT {gt.num_frames}")
        if gt.side not in layers:
            layers[gt.side] = ManoLayer(load_mano(None, side=gt.side)).double()
        with torch.no_grad():
            outs = [layers[gt.side].forward_rotmats(torch.as_tensor(x.hand_rotmats), torch.as_tensor(x.betas),
                                                    torch.as_tensor(x.hand_trans)) for x in (est, gt)]
        j = [o.joints.double().numpy() for o in outs]
        ok = np.ones(gt.num_frames, bool) if gt.valid is None else gt.valid
        put("err", M.point_errors(j[0][ok], j[1][ok], 0))
        put("pa", M.pa_point_errors(j[0][ok], j[1][ok]))
        ok3 = ok[:-2] & ok[1:-1] & ok[2:]
        put("acc", M.accel_error_per_frame(j[0], j[1])[ok3])
        if ok.all():
            put("w", M.w_mpjpe_per_frame(j[0], j[1]))
            put("wa", M.wa_mpjpe_per_frame(j[0], j[1]))
            put("rte", M.rte_per_sequence(j[0][:, 0], j[1][:, 0]))
        mesh = load_object(gt.object_name)
        pts = np.asarray(mesh.vertices)[:: max(1, -(-len(mesh.vertices) // max_model_points))]
        spec = get_spec(gt.object_name)
        args = (est.obj_rotmat[ok], est.obj_trans[ok], gt.obj_rotmat[ok], gt.obj_trans[ok])
        add, adds = M.add_per_frame(*args, pts), M.adds_per_frame(*args, pts)
        add_s = adds if spec.symmetric else add
        put("add", add)
        put("adds", adds)
        put("add_s", add_s)
        put("d01", M.below_diameter_fraction_per_frame(add_s, diameter(mesh)))
        put("five", M.five_deg_five_cm_per_frame(*args))
        put("oacc", M.object_accel_error_per_frame(est.obj_rotmat, est.obj_trans, gt.obj_rotmat, gt.obj_trans,
                                                   pts[:: max(1, len(pts) // 100)])[ok3])
        wrist = [jj[:, 0] for jj in j]
        put("offset", M.hand_object_offset_error_per_frame(wrist[0][ok], est.obj_trans[ok], wrist[1][ok],
                                                           gt.obj_trans[ok]))
        if not structure:
            continue
        R_cam, centre = camera_of(gt)
        cam = lambda p: (p - centre) @ R_cam.T  # noqa: E731
        put("h_px", np.linalg.norm(_project(cam(j[0][ok])) - _project(cam(j[1][ok])), axis=-1).mean(-1))
        ray = cam(wrist[1][ok])
        ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
        put("h_dpos", cam(wrist[0][ok]) - cam(wrist[1][ok]))
        put("h_ray", ray)
        put("h_rot", _rotvec(est.hand_rotmats[ok, 0] @ np.swapaxes(gt.hand_rotmats[ok, 0], -1, -2)) @ R_cam.T)
        po = [M.pose_points(x.obj_rotmat[ok], x.obj_trans[ok], pts[:: max(1, len(pts) // 200)]) for x in (est, gt)]
        put("o_px", np.linalg.norm(_project(cam(po[0])) - _project(cam(po[1])), axis=-1).mean(-1))
        oray = cam(gt.obj_trans[ok])
        oray /= np.linalg.norm(oray, axis=-1, keepdims=True)
        put("o_dpos", cam(est.obj_trans[ok]) - cam(gt.obj_trans[ok]))
        put("o_ray", oray)
        group = np.concatenate([np.eye(3)[None], symmetry_rotations(gt.object_name)])
        Rg = gt.obj_rotmat[ok][:, None] @ group[None]                      # (F, G, 3, 3) equivalent GT poses
        w = _rotvec(est.obj_rotmat[ok][:, None] @ np.swapaxes(Rg, -1, -2))
        w = w[np.arange(len(w)), np.linalg.norm(w, axis=-1).argmin(1)]
        axis = continuous_symmetry_axis(gt.object_name)
        if axis is not None:   # modulo the continuous symmetry: drop the turn about the GT axis
            a = gt.obj_rotmat[ok] @ axis
            w = w - (w * a).sum(-1, keepdims=True) * a
        put("o_rot", w @ R_cam.T)
        # contact with the object: signed distances of hand vertices (every 3rd) to the object surface
        sdf = _sdf(gt.object_name)
        v = [o.verts.double().numpy()[ok][:, ::3] for o in outs]
        d = [sdf(np.einsum("tvc,tcd->tvd", vv - x.obj_trans[ok][:, None], x.obj_rotmat[ok])).min(1)
             for vv, x in zip(v, (est, gt))]
        contact = d[1] <= CONTACT_M
        put("contact", contact)
        put("pen", d[0][contact] < -PENETRATION_M)
        put("float", d[0][contact] > FLOATING_M)
        put("cdist", d[0][contact])
    cat = {k: np.concatenate(v) for k, v in acc.items()}
    out = {
        "frames": int(cat["err"].size // 21),
        "mpjpe_mm": 1e3 * float(cat["err"].mean()), "pa_mpjpe_mm": 1e3 * float(cat["pa"].mean()),
        "auc_j": M.pck_auc(cat["err"].reshape(-1, 21)), "pa_auc_j": M.pck_auc(cat["pa"].reshape(-1, 21)),
        "accel_mm_per_frame2": 1e3 * float(cat["acc"].mean()),
        "w_mpjpe_cm": 1e2 * float(cat["w"].mean()) if "w" in cat else float("nan"),
        "wa_mpjpe_cm": 1e2 * float(cat["wa"].mean()) if "wa" in cat else float("nan"),
        "rte_pct": float(np.nanmean(cat["rte"])) if "rte" in cat else float("nan"),
    }
    for key, name in (("add", "add"), ("adds", "adds"), ("add_s", "add_s")):
        out[f"{name}_auc_10cm_pct"] = 100 * M.accuracy_auc(cat[key], 0.1)
        out[f"{name}_auc_30cm_pct"] = 100 * M.accuracy_auc(cat[key], 0.3)
    out |= {"add_0_1d_pct": 100 * float(cat["d01"].mean()), "five_deg_five_cm_pct": 100 * float(cat["five"].mean()),
            "obj_accel_mm_per_frame2": 1e3 * float(cat["oacc"].mean()),
            "offset_mm": 1e3 * float(cat["offset"].mean())}
    if structure:
        hd, hl = _axis_rms(cat["h_dpos"].reshape(-1, 3), cat["h_ray"].reshape(-1, 3))
        od, ol = _axis_rms(cat["o_dpos"].reshape(-1, 3), cat["o_ray"].reshape(-1, 3))
        hi, ho = _axis_rms(cat["h_rot"].reshape(-1, 3), cat["h_ray"].reshape(-1, 3))
        oi, oo = _axis_rms(cat["o_rot"].reshape(-1, 3), cat["o_ray"].reshape(-1, 3))
        n_c = cat["pen"].size
        out |= {"hand_reproj_px": float(cat["h_px"].mean()), "hand_depth_mm": 1e3 * hd, "hand_lateral_mm": 1e3 * hl,
                "hand_rot_in_deg": float(np.degrees(hi)), "hand_rot_out_deg": float(np.degrees(ho)),
                "obj_proj2d_px": float(cat["o_px"].mean()), "obj_depth_mm": 1e3 * od, "obj_lateral_mm": 1e3 * ol,
                "obj_rot_in_deg": float(np.degrees(oi)), "obj_rot_out_deg": float(np.degrees(oo)),
                "contact_frames_pct": 100 * float(cat["contact"].mean()),
                "penetration_pct": 100 * float(cat["pen"].mean()) if n_c else float("nan"),
                "floating_pct": 100 * float(cat["float"].mean()) if n_c else float("nan"),
                "contact_dist_mm": 1e3 * float(cat["cdist"].mean()) if n_c else float("nan")}
    return out
