"""Calibrate the `SimulatedEstimator` profiles on the built-in DexYCB-like test split; print and write the table.

With `--root DIR` (a dataset in the DexYCB layout, e.g. `data/synth` from `dhoi-bench data synth`) the s0 test
clips of that dataset are used; without it, the s0 test sequences of `SynthConfig(subjects=S, sequences=5,
num_cameras=2, 160x120)` (subjects >= 2, index % 5 == 4) are generated into a temporary directory, rendered (so
occlusion comes from the segmentation). Each profile runs with several seeds and is scored with
`dhoi_bench.core.eval.calibration.calibration_metrics`: the paper's metrics against `calibration.TARGETS` (each
with its source) and the structure statistics of the error; the profiles' parameters are listed with
`estimator_profiles.PARAMETER_SOURCES`.

    .venv/bin/python benchmarks/calibrate_estimators.py --root data/synth [--seeds 0 1 2 3]
    .venv/bin/python benchmarks/calibrate_estimators.py [--subjects 10]          # generated small split

Writes leaderboards/estimator_calibration.md.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

PAPER = (("mpjpe_mm", "MPJPE [mm] (root-relative)"), ("pa_mpjpe_mm", "PA-MPJPE [mm]"),
         ("pa_auc_j", "AUC (of PA errors, 0-50 mm)"), ("accel_mm_per_frame2", "hand ACCEL [mm/frame^2]"),
         ("w_mpjpe_cm", "W-MPJPE [cm]"), ("wa_mpjpe_cm", "WA-MPJPE [cm]"), ("rte_pct", "RTE [%]"),
         ("add_auc_10cm_pct", "ADD AUC@0.1 [%]"), ("add_auc_30cm_pct", "ADD AUC@0.3 [%]"),
         ("adds_auc_10cm_pct", "ADD-S AUC@0.1 [%]"), ("adds_auc_30cm_pct", "ADD-S AUC@0.3 [%]"),
         ("add_s_auc_10cm_pct", "ADD(-S) AUC@0.1 [%]"), ("add_0_1d_pct", "0.1d of ADD(-S) [%]"),
         ("obj_accel_mm_per_frame2", "object ACCEL [mm/frame^2] (model points)"),
         ("five_deg_five_cm_pct", "5deg5cm [%]"))
STRUCTURE = (("hand_reproj_px", "hand keypoint reprojection error [ref px]"),
             ("hand_depth_mm", "wrist error along the ray, RMS [mm]"),
             ("hand_lateral_mm", "wrist error across the ray, RMS per axis [mm]"),
             ("hand_rot_in_deg", "hand orientation error in-plane (about the ray), RMS [deg]"),
             ("hand_rot_out_deg", "hand orientation error out-of-plane, RMS per axis [deg]"),
             ("obj_proj2d_px", "object 2D projection error (model points) [ref px]"),
             ("obj_depth_mm", "object error along the ray, RMS [mm]"),
             ("obj_lateral_mm", "object error across the ray, RMS per axis [mm]"),
             ("obj_rot_in_deg", "object rotation error in-plane, RMS [deg] (modulo symmetry)"),
             ("obj_rot_out_deg", "object rotation error out-of-plane, RMS per axis [deg] (modulo symmetry)"),
             ("contact_frames_pct", "GT contact frames [% of frames]"),
             ("penetration_pct", "penetrating > 5 mm [% of GT contact frames]"),
             ("floating_pct", "floating > 10 mm [% of GT contact frames]"),
             ("contact_dist_mm", "hand-object distance on GT contact frames, mean [mm] (< 0 inside)"),
             ("offset_mm", "hand-object offset error (wrist vs object origin) [mm]"))
PROFILE_NAMES = ("dexycb", "hot3d", "gt")
VARIANT = "dexycb, template-limited object"
"""Sensitivity variant (not a profile): `dexycb` with the object's apparent-size error set to its 2D point error
(`size_px_slow = point_px`), i.e. FoundationPose measuring the template's image size as precisely as it places it."""


def _profiles():
    from dataclasses import replace
    from dhoi_bench.core.inputs.estimators import PROFILES
    d = PROFILES["dexycb"]
    return {**{n: PROFILES[n] for n in PROFILE_NAMES},
            VARIANT: replace(d, name="dexycb_template_limited", obj=replace(d.obj, size_px_slow=d.obj.point_px))}


def build_test_split(root: Path, subjects: int, render: bool = True):
    """Write the s0 test sequences of the built-in world under `root`; return (clips, hand layers)."""
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.data.dexycb_writer import write_sequence
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.world.synth import SynthConfig, make_camera_rig, make_sequence_or_fallback, object_assignment
    cfg = SynthConfig(subjects=subjects, sequences=5, num_cameras=2, width=160, height=120)
    layers = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}
    if not (root / "manifest.json").is_file():
        cams = make_camera_rig(cfg, np.random.default_rng([cfg.seed, 7]))
        objs = object_assignment(cfg)
        for s in range(2, cfg.subjects):
            seq = make_sequence_or_fallback(cfg, lambda side: layers[side], s, 4, objs[(s, 4)], cams)
            write_sequence(root, seq, layers[seq.side], render=render)
    return list(DexYCB(root, "s0", "all", hand_models=layers)), layers


def load_test_split(root: Path):
    """The s0 test clips of an existing DexYCB-layout dataset and the bundled hand layers."""
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    layers = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}
    return list(DexYCB(root, "s0", "test", hand_models=layers)), layers


def _cell(v: np.ndarray, digits: int = 2) -> str:
    if not np.all(np.isfinite(v)):
        return "n/a"
    return f"{v.mean():.{digits}f} [{v.min():.{digits}f}..{v.max():.{digits}f}]" if v.size > 1 else f"{v[0]:.{digits}f}"


def _fmt(x) -> str:
    if isinstance(x, dict):   # an Episodes
        return f"rate {x['rate']:.4g}, mean {x['mean_frames']:g}, max {x['max_frames']:g} frames"
    return f"{x:.4g}" if isinstance(x, float) else str(x)


def calibration_table(clips, layers, seeds, description: str) -> str:
    """The markdown calibration report of the named profiles on `clips` (occlusion from each clip's seg)."""
    from dhoi_bench.core.eval.calibration import TARGETS, calibration_metrics
    from dhoi_bench.core.inputs.estimator_profiles import PARAMETER_SOURCES
    from dhoi_bench.core.inputs.estimators import PROFILES, SimulatedEstimator
    occ_est = SimulatedEstimator("gt", 0, layers)
    occ = {c.clip_id: occ_est.occlusion(c) for c in clips}
    results, speed = {}, {}
    for name, profile in _profiles().items():
        rows = []
        for seed in seeds:
            est = SimulatedEstimator(profile, seed, layers)
            t0 = time.perf_counter()
            ests = [est.estimate(c.trajectory, *occ[c.clip_id]) for c in clips]
            speed.setdefault(name, []).append((time.perf_counter() - t0) / len(clips))
            rows.append(calibration_metrics(list(zip(ests, [c.trajectory for c in clips])), layers))
        results[name] = {k: np.array([r[k] for r in rows], dtype=float) for k in rows[0]}
    n_frames = sum(c.num_frames for c in clips)
    out = ["# Simulated frozen-estimator calibration (built-in test split)", "",
           f"{len(clips)} clips ({n_frames} frames): {description}. Occlusion from the rendered segmentation. "
           f"Every value is the mean over seeds {list(seeds)} with [min..max]. Generated by "
           "`benchmarks/calibrate_estimators.py`; the error model is documented in "
           "`core/inputs/estimator_profiles.py`, the metrics in `core/eval/calibration.py`.", "",
           "## Paper metrics against the published input rows", ""]
    for name in ("dexycb", "hot3d"):
        targets = {t.metric: t for t in TARGETS[name]}
        extra = name == "dexycb"
        out += [f"### `{name}`", "", "| metric | simulated | paper | band | in band | source |"
                + (" template-limited variant |" if extra else ""), "|---|---:|---:|---:|:---:|---|"
                + ("---:|" if extra else "")]
        for key, label in PAPER:
            v, t = results[name][key], targets.get(key)
            tail = f" {_cell(results[VARIANT][key])} |" if extra else ""
            if t is None:
                out.append(f"| {label} | {_cell(v)} | - | - | | no published figure |{tail}")
                continue
            band = "-" if t.band is None else f"{t.band[0]:g}-{t.band[1]:g}"
            ok = "" if t.band is None else ("yes" if t.band[0] <= v.mean() <= t.band[1] else "**no**")
            src = t.source + (f" ({t.note})" if t.note else "")
            out.append(f"| {label} | {_cell(v)} | {t.value:g} | {band} | {ok} | {src} |{tail}")
        out.append("")
    out += ["The `dexycb` object has no target: no DexYCB figure of FoundationPose run on RGB frames with the "
            "template is published. Its levels are the `hot3d` object's image-space levels divided by the "
            "HOT3D / DexYCB ratios of the paper's WiLoR rows (6.52 / 5.33 = 1.22 for slow px errors and event "
            "rates, 16.22 / 6.88 = 2.36 for white px errors); its metric errors follow from the object sizes and "
            "distances through the known-size template (depth error ~ size error x z^2 / (f D)). The "
            "*template-limited variant* (not a profile) shows how much rides on that derivation: the same "
            "estimator with its apparent-size error as small as its 2D point error (`size_px_slow = point_px`), "
            "i.e. the depth a known-size template would give if RGB-only FoundationPose measured its image size "
            "as precisely as it places it; no published figure decides between the two.", "",
            "`gt` (identity): " + ", ".join(
                f"{t.metric} {results['gt'][t.metric].max():.2g} "
                f"({'yes' if t.band[0] <= results['gt'][t.metric].max() <= t.band[1] else '**no**'}, band "
                f"{t.band[0]:g}-{t.band[1]:g})" for t in TARGETS["gt"]) + ".", "",
            "MPJPE is root-relative (wrist); AUC is that of the Procrustes-aligned errors (DexYCB's table); ACCEL "
            "on absolute joints / posed model points, interior frames; W-MPJPE / WA-MPJPE in 100-frame windows; "
            "ADD(-S) = ADD-S for objects the catalog marks symmetric, ADD otherwise.", "",
            "## Structure of the error", "",
            "| statistic | " + " | ".join(f"`{n}`" for n in PROFILE_NAMES) + " | template-limited variant |",
            "|---|" + "---:|" * (len(PROFILE_NAMES) + 1)]
    for key, label in STRUCTURE:
        out.append(f"| {label} | " + " | ".join(_cell(results[n][key], 1) for n in (*PROFILE_NAMES, VARIANT))
                   + " |")
    out += ["", "ref px = pixels at focal length 615 (DexYCB's 640x480 cameras); RMS per axis makes an isotropic "
            "error read equal along and across the ray, in and out of the image plane. Contact statistics use "
            "the estimated hand against the estimated object (GT against GT for `gt`, whose own rates come from "
            "the built-in grasp synthesis and the approximate surface distance); thresholds are this project's "
            "(`calibration.CONTACT_M`, `PENETRATION_M`, `FLOATING_M`), not a published convention.", "",
            "## Parameters and their sources", "", "| parameter | `dexycb` | `hot3d` | source |", "|---|---|---|---|"]
    flat = {}
    for name in ("dexycb", "hot3d"):
        d = asdict(PROFILES[name])
        for part in ("hand", "obj"):
            for k, v in d[part].items():
                flat.setdefault(f"{part}.{k}", {})[name] = v
        flat.setdefault("time_constant_s", {})[name] = d["time_constant_s"]
    for key, vals in flat.items():
        out.append(f"| `{key}` | {_fmt(vals['dexycb'])} | {_fmt(vals['hot3d'])} | {PARAMETER_SOURCES[key]} |")
    out += ["", "Table numbers refer to DynamicHOI (1a: HOT3D, 1c: DexYCB input rows).", "",
            "## Speed", "", "`SimulatedEstimator.estimate` per clip (one thread, occlusion given): " +
            ", ".join(f"`{n}` {1e3 * np.mean(speed[n]):.0f} ms" for n in PROFILE_NAMES) +
            f" (mean clip {n_frames / len(clips):.0f} frames).", ""]
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=None, help="a DexYCB-layout dataset: use its s0 test clips")
    ap.add_argument("--subjects", type=int, default=10, help="without --root: subjects of the generated split")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "leaderboards" /
                    "estimator_calibration.md")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.root is not None:
            clips, layers = load_test_split(args.root)
            desc = f"the s0 test split of `{args.root}`"
            manifest = args.root / "manifest.json"
            if manifest.is_file():
                import json
                cfg = json.loads(manifest.read_text()).get("config", {})
                desc += " (" + ", ".join(f"{k} {v}" for k, v in cfg.items()) + ")"
        else:
            clips, layers = build_test_split(Path(tmp) / "dexycb", args.subjects)
            desc = (f"s0 test sequences of SynthConfig(subjects={args.subjects}, sequences=5, num_cameras=2, "
                    "160x120)")
        text = calibration_table(clips, layers, args.seeds, desc)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)


if __name__ == "__main__":
    main()
