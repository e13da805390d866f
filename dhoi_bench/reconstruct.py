"""Reconstruction of a dataset's test clips: refine framewise estimates and score them with the paper's metrics.

Rows: the input estimates, the Savitzky-Golay smoothing baseline (window tuned on the validation clips) and
DynamicHOI (the shipped or a given checkpoint). Writes each row's predictions as a trajectory source under
`--out` (`input/`, `smoothing/`, `dynamichoi/`), and the numbers as `--out/metrics.json` (and `--json`).
Inference runs no physics: its speed is measured and reported as refined frames per second.

Datasets (`--dataset`, read from `--root`):
- synth / dexycb: the DexYCB layout (`core/data/dexycb.py`); the test clips of `--split` (s0 by default), its val
  clips tune the smoothing window; objects from ROOT/models or the catalog.
- ho3d: HO3D-v2 (`core/data/ho3d.py`), one clip per sequence of `--split` (evaluation by default); no validation
  split, so the smoothing window is 11; YCB objects from the catalog (`dhoi_bench.core.world.objects`, or real
  models under `--models`); keypoints with HO3D's fingertip vertices. The released evaluation split has no hand
  annotations (HO3D scores it on its server): it is refused, use `--split train` for sequences you hold out.
- hot3d: HOT3D-Clips (`core/data/hot3d.py`), every (clip, hand, grasped object) of the clip-<ID>.tar under
  ROOT; objects from the dataset's own meshes (`--models`, default ROOT/../object_models_eval); keypoints with
  the smplx fingertips HOT3D uses; W-MPJPE, WA-MPJPE, RTE and ACCEL in the world frame (GT camera poses; see
  `dhoi_bench.core.eval.evaluate`). No validation split: window 11.
Only annotated ground-truth frames are scored (`evaluate`). The model's object keypoints come from the mesh
(`objects.keypoints`), so any mesh works. Simulated estimates (no `--estimates`) use the `hot3d` profile on
HOT3D and `dexycb` otherwise; on HO3D / HOT3D their occlusion is re-rendered from the GT meshes (the datasets'
segmentation images are not in DexYCB's label format).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from tqdm import tqdm

from dhoi_bench.configs import ReconstructConfig
from dhoi_bench.core.errors import FormatError, MissingFileError, NotAvailableError
from dhoi_bench.core.trajectory import HOITrajectory, atomic_write_bytes, load_source, write_source_meta

DEFAULT_ROOT = Path("data/synth")
DEFAULT_WINDOW = 11  # smoothing window when a dataset has no validation clips


def default_checkpoint() -> Path:
    """The shipped DynamicHOI checkpoint (`core/assets/dynamichoi_default.pt`)."""
    from importlib.resources import files

    return Path(str(files("dhoi_bench.core") / "assets" / "dynamichoi_default.pt"))


def _checkpoint_path(cfg: ReconstructConfig) -> Path:
    return cfg.checkpoint if cfg.checkpoint is not None else default_checkpoint()


@dataclass
class _Data:
    """What reconstruct needs of a dataset: test and val clips (`.trajectory`, `.clip_id`, `.object_name`,
    `.width`, `.height`), the object mesh of a name, `evaluate`'s object_info, the fingertip convention of the
    keypoints, the per-clip world-from-camera poses (None: score in the clips' frame) and the default profile."""

    test: list
    val: list
    mesh: Callable[[str], Any]
    info: Callable
    tips: str
    world: list | None
    profile: str
    split: str | None


@dataclass(frozen=True)
class _GTClip:
    """A ground-truth clip as `SimulatedEstimator` reads it, without a segmentation (occlusion re-rendered)."""

    trajectory: HOITrajectory
    mesh: Any
    width: int
    height: int

    def object_mesh(self):
        return self.mesh


def _root(cfg: ReconstructConfig) -> Path:
    root = Path(cfg.root or DEFAULT_ROOT)
    if not root.is_dir():
        hint = ("generate the built-in data with `dhoi-bench data synth` or pass --root" if cfg.root is None
                else f"pass the {cfg.dataset} data's directory")
        raise MissingFileError(f"dataset root {root} not found; {hint}")
    return root


def _cached(fn: Callable[[str], Any]) -> Callable[[str], Any]:
    cache: dict[str, Any] = {}

    def get(name: str):
        if name not in cache:
            cache[name] = fn(name)
        return cache[name]
    return get


def _dexycb(cfg: ReconstructConfig) -> _Data:
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.eval.evaluate import object_info_from_meshes
    from dhoi_bench.core.world.objects import load_object

    root, split = _root(cfg), cfg.split or "s0"
    test, val = (list(DexYCB(root, split=split, subset=s)) for s in ("test", "val"))
    return _Data(test, val, _cached(lambda n: load_object(n, root)), object_info_from_meshes(root), "manopth",
                 None, "dexycb", split)


def _ho3d(cfg: ReconstructConfig) -> _Data:
    from dhoi_bench.core.data.ho3d import HO3D
    from dhoi_bench.core.eval.evaluate import object_info_from_meshes
    from dhoi_bench.core.world.objects import load_object

    root, split = _root(cfg), cfg.split or "evaluation"
    test = list(HO3D(root, split, models_root=cfg.models))
    if not any(c.hand_valid.any() for c in test):
        raise NotAvailableError(f"HO3D {root / split}: no frame has a hand annotation (the released HO3D-v2 "
                                "evaluation split keeps its hand ground truth for the HO3D server); score sequences "
                                "with annotations, e.g. --split train")
    return _Data(test, [], _cached(lambda n: load_object(n, cfg.models)), object_info_from_meshes(cfg.models),
                 "ho3d", None, "dexycb", split)


def _hot3d(cfg: ReconstructConfig) -> _Data:
    from dhoi_bench.core.data.hot3d import HOT3D, default_models_dir, load_object_model, model_symmetric
    from dhoi_bench.core.eval.evaluate import object_info_from

    root = _root(cfg)
    test = list(HOT3D(root))
    if not test:
        raise NotAvailableError(f"HOT3D {root}: no clip has a hand holding a moving object (the loader's grasp "
                                "rule, core/data/hot3d.py); nothing to reconstruct")
    models = cfg.models if cfg.models is not None else default_models_dir(root)
    if models is None or not Path(models).is_dir():
        raise MissingFileError(f"HOT3D object models not found ({models or root.resolve().parent / 'object_models_eval'});"
                               " pass --models DIR (HOT3D-Clips object_models_eval/ with obj_<bop_id>.glb)")
    bop = {}
    for c in test:
        if c.object_bop_id is None:
            raise FormatError(f"{c.tar_path}: object {c.object_uid!r} has no numeric object_bop_id; its mesh "
                              f"obj_<bop_id>.glb cannot be found")
        bop[c.object_name] = c.object_bop_id
    mesh = _cached(lambda n: load_object_model(models, bop[n]))
    info = object_info_from(mesh, lambda n: model_symmetric(models, bop[n]))
    return _Data(test, [], mesh, info, "smplx", [c.T_world_cam for c in test], "hot3d", None)


def _data(cfg: ReconstructConfig) -> _Data:
    return {"ho3d": _ho3d, "hot3d": _hot3d}.get(cfg.dataset, _dexycb)(cfg)


def _feature_dir(cfg: ReconstructConfig, ckpt: Path) -> Path | None:
    """The feature cache a checkpoint trained with visual grounding needs (None for one trained without)."""
    from dhoi_bench.core.model.checkpoint import load_checkpoint

    ck = load_checkpoint(ckpt)
    if not (ck["model_config"].get("grounding") and (ck.get("config") or {}).get("features")):
        return None
    path = Path(cfg.features) if cfg.features is not None else Path(cfg.root or DEFAULT_ROOT) / "features"
    if not path.is_dir():
        raise MissingFileError(f"checkpoint {ckpt.name} was trained with visual grounding and needs cached features: "
                               f"{path} not found; compute them with `dhoi-bench data features --root ROOT"
                               f"{' --dataset hot3d' if cfg.dataset == 'hot3d' else ''}` or pass --features DIR")
    return path


def _estimates(cfg: ReconstructConfig, data: _Data, clips, desc: str, subset: str):
    if cfg.estimates is not None:
        source = load_source(cfg.estimates)
        missing = [c.clip_id for c in clips if c.clip_id not in set(source.clip_ids)]
        if missing:
            raise MissingFileError(f"--estimates {cfg.estimates}: no estimates for {len(missing)} of the {len(clips)} "
                                   f"{subset} clips of --dataset {cfg.dataset} (e.g. {', '.join(missing[:3])}); "
                                   f"reconstruct reads the val and test clips: write both with `dhoi-bench data "
                                   f"estimates --root ROOT --subset eval --out {cfg.estimates}` (DexYCB layout), "
                                   "or name each clip's file <clip_id>.npz")
        return [source.load(c.clip_id) for c in clips]
    from dhoi_bench.core.inputs.estimators import SimulatedEstimator

    est = SimulatedEstimator(cfg.estimator_profile or data.profile, seed=0)
    if cfg.dataset in ("ho3d", "hot3d"):
        clips = [_GTClip(c.trajectory, data.mesh(c.object_name), c.width, c.height) for c in clips]
    return [est.estimate(c) for c in tqdm(clips, desc=desc, unit="clip")]


def _write_source(root: Path, name: str, method: str, trajs, config: dict) -> None:
    root.mkdir(parents=True, exist_ok=True)
    for t in trajs:
        t.save(root / f"{t.clip_id}.npz")
    write_source_meta(root, name=name, method=method, config=config)


def format_table(rows: dict[str, dict[str, float]], dataset: str = "synth") -> str:
    """Markdown tables of `dataset`'s blocks (`evaluate.table_blocks`), one row per method; tables of the real
    datasets add the paper's published rows in its own columns (`dhoi_bench.core.eval.reported`)."""
    from dhoi_bench.core.eval.evaluate import format_metric, table_blocks
    from dhoi_bench.core.eval.reported import REPORTED_NOTE, reported_rows

    reported = reported_rows(dataset)
    out = []
    for b in table_blocks(dataset, {k for m in rows.values() for k in m}):
        keys = [k for k, _ in b.columns]
        lines = [f"{b.title}", "| method | " + " | ".join(label for _, label in b.columns) + " |",
                 "|---|" + "---:|" * len(keys)]
        named = list(rows.items())
        if b.paper:
            named += [(r.label, dict(r.values)) for r in reported if any(k in r.values for k in keys)]
        lines += [f"| {name} | " + " | ".join(format_metric(k, m.get(k)) for k in keys) + " |" for name, m in named]
        out.append("\n".join(lines))
    if reported:
        out.append(REPORTED_NOTE)
    return "\n\n".join(out)


def _json_value(v: float) -> float | None:
    return None if isinstance(v, float) and math.isnan(v) else v


def reconstruct(cfg: ReconstructConfig) -> dict:
    """Refine and score the test clips; writes the sources and `metrics.json` under `cfg.out`.

    Returns the `metrics.json` content: rows {method: metrics} (a metric with no frame to average is null),
    clips, frames, inference_fps, smoothing_window and the provenance keys (dataset, root, split, models,
    checkpoint, estimates, features).
    """
    from dhoi_bench.core.model.baselines import smooth_trajectory, tune_window
    import torch

    from dhoi_bench.core.eval.evaluate import evaluate
    from dhoi_bench.core.inputs.features import find_features, load_features
    from dhoi_bench.core.inputs.hand_keypoints import find_hand_keypoints, load_hand_keypoints
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.world.objects import keypoints
    from dhoi_bench.core.model.checkpoint import load_model
    from dhoi_bench.core.model.train import ClipCond, refine_clip

    ckpt = _checkpoint_path(cfg)
    if not ckpt.is_file():
        raise MissingFileError(f"checkpoint {ckpt} not found; train one with `dhoi-bench train` or pass --checkpoint")
    data = _data(cfg)
    layers = {s: ManoLayer(load_mano(None, side=s), tip_convention=data.tips).double() for s in ("right", "left")}
    test, val = data.test, data.val
    gts = [c.trajectory for c in test]
    inputs = _estimates(cfg, data, test, "estimates (test)", "test")
    val_inputs = _estimates(cfg, data, val, "estimates (val)", "val")
    window = tune_window(val_inputs, [c.trajectory for c in val],
                         lambda p, g: evaluate(p, g, layers, data.info)["mpjpe_mm"]) if val else DEFAULT_WINDOW
    smoothed = [smooth_trajectory(y, window) for y in inputs]

    model, diffusion = load_model(ckpt)
    model.eval()
    feat_dir = _feature_dir(cfg, ckpt)
    conds = []
    for clip in test:  # features are read from the cache before timing: extraction is not inference
        feats = None if feat_dir is None else torch.from_numpy(load_features(find_features(feat_dir, clip.clip_id))[0])
        hkp = None
        if model.cfg.hand_keypoint_tokens and feat_dir is not None:
            hkp = torch.from_numpy(load_hand_keypoints(find_hand_keypoints(feat_dir, clip.clip_id))[0])
        conds.append(ClipCond(keypoints(data.mesh(clip.object_name)), feats, (clip.width, clip.height), hkp))
    t0, frames, refined = time.perf_counter(), 0, []
    for cond, y in tqdm(list(zip(conds, inputs)), desc="DynamicHOI", unit="clip"):
        refined.append(refine_clip(model, y, cond, diffusion, sampler=cfg.sampler))
        frames += y.num_frames
    fps = frames / (time.perf_counter() - t0)

    def score(preds):
        return {k: _json_value(v) for k, v in evaluate(preds, gts, layers, data.info, data.world).items()}

    rows = {"input estimates": score(inputs), f"smoothing (SG, window {window})": score(smoothed),
            "DynamicHOI": score(refined)}
    out = Path(cfg.out)
    meta = {"dataset": cfg.dataset, "root": str(cfg.root or DEFAULT_ROOT), "split": data.split,
            "models": None if cfg.models is None else str(cfg.models), "checkpoint": ckpt.name,
            "estimates": str(cfg.estimates) if cfg.estimates else f"simulated:{cfg.estimator_profile or data.profile}",
            "features": None if feat_dir is None else str(feat_dir), "sampler": cfg.sampler}
    _write_source(out / "input", "input", "framewise estimates", inputs, meta)
    _write_source(out / "smoothing", "smoothing", "savitzky-golay", smoothed, {**meta, "window": window})
    _write_source(out / "dynamichoi", "dynamichoi", "DynamicHOI", refined, meta)
    result = {"rows": rows, "clips": len(test), "inference_fps": fps, "smoothing_window": window, **meta}
    text = json.dumps(result, indent=2, sort_keys=True)
    for path in [out / "metrics.json"] + ([cfg.json] if cfg.json else []):
        atomic_write_bytes(Path(path), lambda f: f.write(text.encode()))
    return {**result, "frames": frames}
