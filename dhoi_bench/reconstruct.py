"""Reconstruction of a dataset's test clips: refine framewise estimates and score them with the paper's metrics.

Rows: the input estimates, the Savitzky-Golay smoothing baseline (window tuned on the validation clips) and
DynamicHOI (the shipped or a given checkpoint). Writes each row's predictions as a trajectory source under
`--out` (`input/`, `smoothing/`, `dynamichoi/`), and the numbers as `--out/metrics.json` (and `--json`).
Inference runs no physics: its speed is measured and reported as refined frames per second.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from tqdm import tqdm

from dhoi_bench.configs import ReconstructConfig
from dhoi_bench.core.errors import MissingFileError, NotAvailableError
from dhoi_bench.core.trajectory import atomic_write_bytes, load_source, write_source_meta

DEFAULT_ROOT = Path("data/synth")
TABLE_COLUMNS = (("mpjpe_mm", "MPJPE [mm]"), ("pa_mpjpe_mm", "PA-MPJPE [mm]"), ("auc", "AUC"),
                 ("accel_mm_f2", "ACCEL [mm/f^2]"), ("pa_v_mm", "PA-V [mm]"), ("f5", "F@5"), ("f15", "F@15"),
                 ("adds_auc10", "ADD-S@0.1 [%]"), ("add_auc10", "ADD@0.1 [%]"), ("d01_pct", "0.1d [%]"),
                 ("deg5cm5_pct", "5deg5cm [%]"), ("obj_accel_mm_f2", "Obj ACCEL [mm/f^2]"),
                 ("ho_offset_mm", "H-O offset [mm]"))


def default_checkpoint() -> Path:
    """The shipped DynamicHOI checkpoint (`core/assets/dynamichoi_default.pt`)."""
    from importlib.resources import files

    return Path(str(files("dhoi_bench.core") / "assets" / "dynamichoi_default.pt"))


def _checkpoint_path(cfg: ReconstructConfig) -> Path:
    return cfg.checkpoint if cfg.checkpoint is not None else default_checkpoint()


def _clips(cfg: ReconstructConfig, subset: str):
    if cfg.dataset in ("ho3d", "hot3d"):
        raise NotAvailableError(f"--dataset {cfg.dataset}: reconstruct is not yet wired to the {cfg.dataset.upper()} "
                                f"loader (dhoi_bench.core.data.{cfg.dataset} reads it; its objects are not in the YCB "
                                "catalog the model's keypoints and metrics use); use --dataset dexycb --root DIR or "
                                "the built-in data")
    from dhoi_bench.core.data.dexycb import DexYCB

    root = cfg.root or DEFAULT_ROOT
    if not Path(root).is_dir():
        raise MissingFileError(f"dataset root {root} not found; generate the built-in data with "
                               "`dhoi-bench data synth` or pass --root")
    return list(DexYCB(root, split="s0", subset=subset))


def _feature_dir(cfg: ReconstructConfig, ckpt: Path) -> Path | None:
    """The feature cache a checkpoint trained with visual grounding needs (None for one trained without)."""
    from dhoi_bench.core.model.train import load_checkpoint

    ck = load_checkpoint(ckpt)
    if not (ck["model_config"].get("grounding") and (ck.get("config") or {}).get("features")):
        return None
    path = Path(cfg.features) if cfg.features is not None else Path(cfg.root or DEFAULT_ROOT) / "features"
    if not path.is_dir():
        raise MissingFileError(f"checkpoint {ckpt.name} was trained with visual grounding and needs cached features: "
                               f"{path} not found; compute them with `dhoi-bench data features --root ROOT` or "
                               "pass --features DIR")
    return path


def _estimates(cfg: ReconstructConfig, clips, desc: str, subset: str):
    if cfg.estimates is not None:
        source = load_source(cfg.estimates)
        missing = [c.clip_id for c in clips if c.clip_id not in set(source.clip_ids)]
        if missing:
            raise MissingFileError(f"--estimates {cfg.estimates}: no estimates for {len(missing)} of the {len(clips)} "
                                   f"{subset} clips of split s0 (e.g. {', '.join(missing[:3])}); reconstruct reads the "
                                   f"val and test clips: write both with `dhoi-bench data estimates --root ROOT "
                                   f"--subset eval --out {cfg.estimates}`")
        return [source.load(c.clip_id) for c in clips]
    from dhoi_bench.core.inputs.estimators import SimulatedEstimator

    est = SimulatedEstimator(cfg.estimator_profile or "dexycb", seed=0)
    return [est.estimate(c) for c in tqdm(clips, desc=desc, unit="clip")]


def _write_source(root: Path, name: str, method: str, trajs, config: dict) -> None:
    root.mkdir(parents=True, exist_ok=True)
    for t in trajs:
        t.save(root / f"{t.clip_id}.npz")
    write_source_meta(root, name=name, method=method, config=config)


def format_table(rows: dict[str, dict[str, float]]) -> str:
    """Markdown table, one row per method."""
    head = "| method | " + " | ".join(label for _, label in TABLE_COLUMNS) + " |"
    sep = "|---|" + "---|" * len(TABLE_COLUMNS)
    lines = [head, sep]
    for name, m in rows.items():
        cells = [f"{m[k]:.3f}" if k in ("auc", "f5", "f15") else f"{m[k]:.2f}" for k, _ in TABLE_COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def reconstruct(cfg: ReconstructConfig) -> dict:
    """Refine and score the test clips; writes the sources and `metrics.json` under `cfg.out`.

    Returns the `metrics.json` content: rows {method: metrics}, clips, frames, inference_fps, smoothing_window and
    the provenance keys (dataset, root, checkpoint, estimates, features).
    """
    from dhoi_bench.core.model.baselines import smooth_trajectory, tune_window
    import torch

    from dhoi_bench.core.eval.evaluate import evaluate, object_info_from_meshes
    from dhoi_bench.core.inputs.features import find_features, load_features
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.world.objects import keypoints, load_object
    from dhoi_bench.core.model.train import ClipCond, load_model, refine_clip

    ckpt = _checkpoint_path(cfg)
    if not ckpt.is_file():
        raise MissingFileError(f"checkpoint {ckpt} not found; train one with `dhoi-bench train` or pass --checkpoint")
    layers = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}
    info = object_info_from_meshes(cfg.root)
    test = _clips(cfg, "test")
    val = _clips(cfg, "val")
    gts = [c.trajectory for c in test]
    inputs = _estimates(cfg, test, "estimates (test)", "test")
    val_inputs = _estimates(cfg, val, "estimates (val)", "val")
    window = tune_window(val_inputs, [c.trajectory for c in val],
                         lambda p, g: evaluate(p, g, layers, info)["mpjpe_mm"]) if val else 11
    smoothed = [smooth_trajectory(y, window) for y in inputs]

    model, diffusion = load_model(ckpt)
    model.eval()
    feat_dir = _feature_dir(cfg, ckpt)
    conds = []
    for clip in test:  # features are read from the cache before timing: extraction is not inference
        feats = None if feat_dir is None else torch.from_numpy(load_features(find_features(feat_dir, clip.clip_id))[0])
        conds.append(ClipCond(keypoints(load_object(clip.object_name, cfg.root)), feats, (clip.width, clip.height)))
    t0, frames, refined = time.perf_counter(), 0, []
    for cond, y in tqdm(list(zip(conds, inputs)), desc="DynamicHOI", unit="clip"):
        refined.append(refine_clip(model, y, cond, diffusion))
        frames += y.num_frames
    fps = frames / (time.perf_counter() - t0)

    rows = {"input estimates": evaluate(inputs, gts, layers, info),
            f"smoothing (SG, window {window})": evaluate(smoothed, gts, layers, info),
            "DynamicHOI": evaluate(refined, gts, layers, info)}
    out = Path(cfg.out)
    meta = {"dataset": cfg.dataset, "root": str(cfg.root or DEFAULT_ROOT), "checkpoint": ckpt.name,
            "estimates": str(cfg.estimates) if cfg.estimates else f"simulated:{cfg.estimator_profile or 'dexycb'}",
            "features": None if feat_dir is None else str(feat_dir)}
    _write_source(out / "input", "input", "framewise estimates", inputs, meta)
    _write_source(out / "smoothing", "smoothing", "savitzky-golay", smoothed, {**meta, "window": window})
    _write_source(out / "dynamichoi", "dynamichoi", "DynamicHOI", refined, meta)
    result = {"rows": rows, "clips": len(test), "inference_fps": fps, "smoothing_window": window, **meta}
    text = json.dumps(result, indent=2, sort_keys=True)
    for path in [out / "metrics.json"] + ([cfg.json] if cfg.json else []):
        atomic_write_bytes(Path(path), lambda f: f.write(text.encode()))
    return {**result, "frames": frames}
