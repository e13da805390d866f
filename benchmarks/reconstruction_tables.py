"""Reconstruction ablations on the built-in test split, with and without the output filter, over training seeds.

    .venv/bin/python benchmarks/reconstruction_tables.py                       # the committed tables
    .venv/bin/python benchmarks/reconstruction_tables.py --runs full "w/o geometric" --seeds 0 --filters 11

Tables (one per ablation and output filter setting, one row per variant):
- module: full, w/o geometric, w/o grounding, mean grounding tokens, w/o interaction;
- loss: L_diff, L_diff + L_dyn, L_diff + L_act, L_diff + L_dyn + L_act (= full);
- distribution: Student-t with fitted nu (= full), fixed nu=5, Gaussian, Laplace, Cauchy; each row also gives
  the held-out NLL of its prior family fitted on GT train actuation, on GT val actuation (no training).
Every run trains the shipped recipe, the `TrainConfig` defaults (L_diff + L_dyn + L_act, Student-t prior with
fitted nu, all modules), with visual grounding on the cached features (`--features`), for `--steps` steps, with
one variant's change, for every seed of `--seeds` (`TrainConfig.seed`) and every output filter of `--filters`
(`TrainConfig.smooth_window`: 11 = the Savitzky-Golay output filter, 0 = off). Each is scored like
`dhoi-bench reconstruct` on one set of simulated `dexycb` val / test estimates (seed 0, written once to
OUT/estimates). Identical configurations train once (full serves three rows): 16 configurations x 2 filters x
3 seeds = 96 training runs by default, minutes per run on 2 cores. A "main" section scores the shipped
checkpoint (`core/assets/dynamichoi_default.pt`, `scripts/train_default_model.py`'s recipe) once; its input
estimates and Savitzky-Golay smoothing rows (no training seed) head every table.

Cells: mean ± sample std (ddof 1) over the seeds whose run finished; n counts them ("2 of 3" when some are
missing); one seed gives the value alone. The provenance line names the commit, the schedule, the seeds, the
number of test clips and the missing runs.

Runs: OUT/<variant>-sg<window>-seed<seed> (e.g. full-sg11-seed0, w_o_geometric-sg0-seed2) holds the training
run, its TrainConfig (train_config.json) and its scores (rec/metrics.json); once scored, that record and its
physics_stats.npz are also kept under `--results` (default leaderboards/results/ablations/<run>, committed: run
directories do not outlive a checkout, so a fresh one resumes the grid from them). A run whose metrics.json exists
in either place is skipped (checked again before each run, so parts of the grid may run as parallel processes,
e.g. one per `--seeds` value, each with `--train-only`, then one `--tables-only`), an interrupted one resumes from its checkpoint, and a run recorded with another
configuration (e.g. other `--steps`) is refused rather than mixed in. `--runs` restricts training to some
variants; the tables always show every variant, from the finished runs. `--max-clips` trains on fewer clips (smoke tests:
the test split is always scored whole). Writes `--leaderboard`/reconstruction_ablations_synth.md and `.csv`.
"""
from __future__ import annotations

import argparse
import csv
import io
import itertools
import json
import re
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Mapping, Sequence

from dhoi_bench.configs import ReconstructConfig, TrainConfig
from dhoi_bench.core.errors import DhoiError, MissingFileError, ValidationError
from dhoi_bench.core.files import atomic_write_bytes
from dhoi_bench.stats import CellStats, cell_stats

if TYPE_CHECKING:
    from dhoi_bench.core.physics.prior import PriorConfig

TABLES = {"module": "Modules", "loss": "Loss terms", "distribution": "Actuation prior distribution"}
# The metrics first (MPJPE, PA-MPJPE, ACCEL, ADD-S AUC@0.1, hand-object offset), then the other columns.
METRICS = ("mpjpe_mm", "pa_mpjpe_mm", "accel_mm_f2", "adds_auc10", "ho_offset_mm", "auc", "add_auc10",
           "deg5cm5_pct", "obj_accel_mm_f2")
MODEL_ROW = "DynamicHOI"  # the refined row of `reconstruct`'s metrics.json; its other rows are the baselines
PAIR_FIELDS = ("root", "split", "estimator_profile", "max_clips", "estimate_seeds", "features", "hand_keypoints",
               "seed")
"""The TrainConfig fields `dhoi_bench.training.build_pairs` reads: runs equal in them share training pairs."""
NAME = "reconstruction_ablations_synth"


@dataclass(frozen=True)
class Variant:
    """One ablation row: its table (a key of `TABLES`), its name and its TrainConfig changes against the full
    model, as (field, value) pairs."""

    table: str
    name: str
    changes: tuple[tuple[str, Any], ...] = ()


VARIANTS = (
    Variant("module", "full"),
    Variant("module", "w/o geometric", (("geometric", False),)),
    Variant("module", "w/o grounding", (("grounding", False),)),
    Variant("module", "mean grounding tokens", (("grounding_tokens", "mean"),)),
    Variant("module", "w/o interaction", (("interaction", False),)),
    Variant("module", "+ hand keypoint tokens", (("hand_keypoints", True),)),
    Variant("loss", "L_diff", (("use_dyn", False), ("use_act", False))),
    Variant("loss", "L_diff + L_dyn", (("use_act", False),)),
    Variant("loss", "L_diff + L_dyn, squared penalty", (("use_act", False), ("dyn_penalty", "squared"))),
    Variant("loss", "L_diff + L_act", (("use_dyn", False),)),
    Variant("loss", "L_diff + L_act, prediction's forces", (("use_dyn", False), ("act_forces", "prediction"))),
    Variant("loss", "L_diff + L_dyn + L_act"),
    Variant("loss", "L_diff + L_dyn + L_act, one prior for loaded and free DoFs", (("act_prior_split", False),)),
    Variant("distribution", "Student-t, fitted nu"),
    Variant("distribution", "fixed nu=5", (("prior", "student_t_fixed_nu"), ("prior_nu", 5.0))),
    Variant("distribution", "Gaussian", (("prior", "gaussian"),)),
    Variant("distribution", "Laplace", (("prior", "laplace"),)),
    Variant("distribution", "Cauchy", (("prior", "cauchy"),)),
)
VARIANT_NAMES = tuple(v.name for v in VARIANTS)


def _opt(text: str, **kw):
    return field(metadata={"help": text}, **kw)


@dataclass(frozen=True)
class TablesConfig:
    """Options of this script (the command line is generated from these fields)."""

    root: Path = _opt("dataset root, DexYCB layout", default=Path("data/synth"))
    features: Path = _opt("visual feature cache of ROOT (`dhoi-bench data features`): every run grounds on it, and "
                          "the shipped checkpoint reads it", default=Path("data/synth/features"))
    steps: int = _opt("optimizer steps of every run", default=600)
    seeds: tuple[int, ...] = _opt("training seeds of every variant", default=(0, 1, 2))
    filters: tuple[int, ...] = _opt("output filter settings (TrainConfig.smooth_window: 11 = Savitzky-Golay "
                                    "window 11, 0 = off)", default=(11, 0))
    runs: tuple[str, ...] | None = _opt("train only these variants, each quoted (the tables show every finished "
                                        "run): " + ", ".join(f'"{n}"' for n in VARIANT_NAMES), default=None)
    tables_only: bool = _opt("train nothing: write the tables from the finished runs (a grid run in parts)",
                             default=False)
    train_only: bool = _opt("train and keep the finished runs' records, write no tables (parts of a grid run side "
                            "by side; write the tables once with --tables-only)", default=False)
    max_clips: int | None = _opt("train on at most this many training clips (smoke tests; the test split is "
                                 "always scored whole)", default=None)
    out: Path = _opt("root of the run directories", default=Path("runs/tables"))
    results: Path = _opt("where each finished run's record is kept (train_config.json, rec/metrics.json, "
                         "physics_stats.npz; committed, so that a fresh checkout resumes the grid)",
                         default=Path("leaderboards/results/ablations"))
    leaderboard: Path = _opt("directory of the written tables", default=Path("leaderboards"))

    def __post_init__(self) -> None:
        if self.steps <= 0:
            raise ValidationError(f"--steps: got {self.steps}, expected a positive number of steps")
        for name in ("seeds", "filters"):
            values = getattr(self, name)
            if not values or len(set(values)) != len(values):
                raise ValidationError(f"--{name}: got {list(values)}, expected one or more distinct values")
        if any(s < 0 for s in self.seeds):
            raise ValidationError(f"--seeds: got {list(self.seeds)}, expected seeds >= 0")
        bad = [w for w in self.filters if w < 0 or (w and w % 2 == 0)]
        if bad:
            raise ValidationError(f"--filters: got {bad[0]}, expected 0 (off) or an odd window > 0 [frames]")
        unknown = [n for n in self.runs or () if n not in VARIANT_NAMES]
        if unknown:
            raise ValidationError(f"--runs: unknown variant {unknown[0]!r}; expected some of: "
                                  + ", ".join(repr(n) for n in VARIANT_NAMES))
        if self.tables_only and self.train_only:
            raise ValidationError("--tables-only and --train-only: expected at most one of them")
        if self.max_clips is not None and self.max_clips <= 0:
            raise ValidationError(f"--max-clips: got {self.max_clips}, expected a positive number of clips")


def base_config(cfg: TablesConfig) -> TrainConfig:
    """The full model: the `TrainConfig` defaults with grounding on `cfg.features` and `cfg.steps` steps."""
    return TrainConfig(root=cfg.root, out=cfg.out, features=cfg.features, steps=cfg.steps, max_clips=cfg.max_clips,
                       progress=False)


# ------------------------------------------------------------------------------------------------- run grid
@dataclass(frozen=True)
class Run:
    """One training run: its directory name, the variants it serves (identical configurations train once) and
    its TrainConfig (`config.out` = its directory)."""

    name: str
    variants: tuple[str, ...]
    config: TrainConfig


def run_name(variant: str, smooth_window: int, seed: int) -> str:
    """Directory name of (variant, output filter, seed): "w/o geometric", 11, 0 -> "w_o_geometric-sg11-seed0"."""
    return f"{re.sub(r'[^a-z0-9]+', '_', variant.lower()).strip('_')}-sg{smooth_window}-seed{seed}"


def run_grid(base: TrainConfig, variants: Sequence[Variant], filters: Sequence[int], seeds: Sequence[int],
             out: Path) -> tuple[Run, ...]:
    """Every (variant, filter, seed) run, ordered by seed, then filter, then variant (one seed's training pairs
    at a time). Variants with equal TrainConfigs share one run, named after the first of them."""
    runs: dict[TrainConfig, Run] = {}
    for seed, window, v in itertools.product(seeds, filters, variants):
        cfg = replace(base, seed=seed, smooth_window=window, **dict(v.changes))
        if cfg in runs:
            runs[cfg] = replace(runs[cfg], variants=runs[cfg].variants + (v.name,))
        else:
            name = run_name(v.name, window, seed)
            runs[cfg] = Run(name, (v.name,), replace(cfg, out=out / name))
    names = [r.name for r in runs.values()]
    if len(set(names)) != len(names):
        raise ValidationError(f"run_grid: variant names give equal run directories ({names}); rename a variant")
    return tuple(runs.values())


def select_runs(grid: Iterable[Run], names: Iterable[str] | None) -> tuple[Run, ...]:
    """The runs serving any of the variants `names` (all runs when None)."""
    if names is None:
        return tuple(grid)
    wanted = set(names)
    return tuple(r for r in grid if wanted.intersection(r.variants))


def plain_config(cfg: TrainConfig) -> dict[str, Any]:
    """`cfg` as JSON values, without `out` (a run directory may move with its OUT)."""
    return {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items() if k != "out"}


def check_run_config(run: Run, directory: Path | None = None) -> bool:
    """Whether `run`'s directory (or `directory`, a kept record of it) records a TrainConfig (train_config.json);
    raises ValidationError when it records another configuration than `run.config`. A field the record lacks
    (added to TrainConfig after the run trained) counts as its default: a new field's default keeps the behaviour
    the run trained with."""
    path = Path(run.config.out if directory is None else directory) / "train_config.json"
    if not path.is_file():
        return False
    recorded = {**plain_config(TrainConfig()), **json.loads(path.read_text())}
    wanted = plain_config(run.config)
    diff = [k for k in sorted(set(recorded) | set(wanted)) if recorded.get(k) != wanted.get(k)]
    if diff:
        k = diff[0]
        raise ValidationError(f"{path}: trained with {k}={recorded.get(k)!r}, this grid asks {k}={wanted.get(k)!r}; "
                              f"pass another --out or delete {path.parent}")
    return True


KEPT = ("train_config.json", "rec/metrics.json", "physics_stats.npz", "physics_stats.prior.npz",
        "physics_stats.prior_loaded.npz")
"""A finished run's record, copied to `TablesConfig.results/<run name>/` (kilobytes; the checkpoint stays). The
two prior files belong to physics_stats.npz (`PhysicsStats.load` reads them; the table's L_act optimum needs
them)."""


def finished_dir(run: Run, kept: Path | None = None) -> Path | None:
    """The directory holding `run`'s scores (rec/metrics.json): its run directory, else its kept record under
    `kept`; None when it has not finished."""
    for d in (Path(run.config.out), None if kept is None else kept / run.name):
        if d is not None and (d / "rec" / "metrics.json").is_file():
            return d
    return None


def keep_run(run: Run, kept: Path) -> None:
    """Copy the record (`KEPT`) of a finished run directory to `kept/<run name>/` (atomic writes)."""
    for name in KEPT:
        src = Path(run.config.out) / name
        if src.is_file():
            data = src.read_bytes()
            atomic_write_bytes(kept / run.name / name, lambda f, data=data: f.write(data))


def load_results(grid: Iterable[Run], kept: Path | None = None) -> dict[str, dict]:
    """{run name: its metrics.json} of the finished runs of `grid`, from their run directories or their kept
    records under `kept` (each checked by `check_run_config`)."""
    results = {}
    for run in grid:
        d = finished_dir(run, kept)
        if d is not None:
            if not check_run_config(run, d):
                raise MissingFileError(f"{d}: scored but has no train_config.json; delete it to rerun")
            results[run.name] = json.loads((d / "rec" / "metrics.json").read_text())
    return results


# ---------------------------------------------------------------------------------------------- aggregation
@dataclass(frozen=True)
class Row:
    """One table row: its label and one cell per `METRICS` key (None: no value). `finished` / `planned` count
    the seeds of a trained variant (None for a row without training seed); `nll` the held-out NLL of its prior."""

    label: str
    cells: tuple[CellStats | None, ...]
    finished: int | None = None
    planned: int | None = None
    nll: float | None = None


def _cell(values: Sequence[float | None]) -> CellStats | None:
    """Mean, sample std and count of the non-null values (a metric with no frame to average is null)."""
    present = [v for v in values if v is not None]
    return cell_stats(present) if present else None


def single_row(label: str, metrics: Mapping[str, float | None]) -> Row:
    """A row of one measurement (a baseline, the shipped checkpoint): the values, no spread."""
    return Row(label, tuple(None if metrics.get(k) is None else CellStats(float(metrics[k]), None, 1)
                            for k in METRICS))


def variant_row(variant: str, smooth_window: int, grid: Iterable[Run], results: Mapping[str, dict],
                nll: float | None = None) -> Row:
    """`variant`'s row at one output filter: each metric over the seeds whose run finished (in `results`)."""
    runs = [r for r in grid if variant in r.variants and r.config.smooth_window == smooth_window]
    done = [results[r.name]["rows"][MODEL_ROW] for r in runs if r.name in results]
    return Row(variant, tuple(_cell([m.get(k) for m in done]) for k in METRICS), len(done), len(runs), nll)


def baseline_rows(metrics: Mapping[str, Any]) -> list[Row]:
    """The rows of a metrics.json other than the model's: input estimates and smoothing (no training seed)."""
    return [single_row(name, m) for name, m in metrics["rows"].items() if name != MODEL_ROW]


def missing_runs(grid: Iterable[Run], results: Mapping[str, dict]) -> list[str]:
    """Names of the runs of `grid` that have not finished."""
    return [r.name for r in grid if r.name not in results]


# ------------------------------------------------------------------------------------------------ rendering
@dataclass(frozen=True)
class Section:
    """One table: its title, its table key ("main" or a key of `TABLES`), its output filter (None: the shipped
    checkpoint's own) and its rows."""

    title: str
    table: str
    smooth_window: int | None
    rows: tuple[Row, ...]


def filter_label(smooth_window: int) -> str:
    return f"output filter on (Savitzky-Golay, window {smooth_window})" if smooth_window else "output filter off"


def format_cell(key: str, cell: CellStats | None, finished: int | None) -> str:
    """ "11.84 ± 0.12"; one value: "11.84"; a cell over fewer seeds than its row: "11.84 (n=1)"; none: "-"."""
    from dhoi_bench.core.eval.evaluate import format_metric

    if cell is None:
        return "-"
    text = format_metric(key, cell.mean)
    if cell.std is not None:
        text += f" ± {format_metric(key, cell.std)}"
    return text if finished is None or cell.n_seeds == finished else f"{text} (n={cell.n_seeds})"


def format_n(row: Row) -> str:
    """Seeds of a row: "3"; some missing: "2 of 3"; no training seed: "-"."""
    if row.finished is None:
        return "-"
    return f"{row.finished}" if row.finished == row.planned else f"{row.finished} of {row.planned}"


def render_markdown(sections: Sequence[Section], provenance: str, command: str, notes: Sequence[str] = ()) -> str:
    """The leaderboard page: provenance, the command, one markdown table per section, notes."""
    from dhoi_bench.core.eval.evaluate import METRIC_LABELS

    lines = ["# Reconstruction ablations on the built-in data (DexYCB layout, s0 test split)", "", provenance, "",
             f"`{command}` regenerates these tables.", ""]
    for s in sections:
        nll = s.table == "distribution"
        head = ["method", *(METRIC_LABELS.get(k, k) for k in METRICS), "n"] + (["held-out NLL"] if nll else [])
        lines += [f"## {s.title}", "", "| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
        for r in s.rows:
            cells = [r.label, *(format_cell(k, c, r.finished) for k, c in zip(METRICS, r.cells)), format_n(r)]
            if nll:
                cells.append("-" if r.nll is None else f"{r.nll:.3f}")
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join([*lines, *notes, ""])


def render_csv(sections: Sequence[Section], provenance: str) -> str:
    """One line per row: table, output filter ("-" for the shipped one's), method, n, planned, mean and std of
    each metric (empty when missing), held-out NLL, provenance."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["table", "smooth_window", "method", "n", "planned",
                *(f"{k}_{s}" for k in METRICS for s in ("mean", "std")), "heldout_nll", "provenance"])
    for s in sections:
        for r in s.rows:
            stats = [("" if v is None else f"{v:.4f}") for c in r.cells
                     for v in ((None, None) if c is None else (c.mean, c.std))]
            w.writerow([s.table, "-" if s.smooth_window is None else s.smooth_window, r.label,
                        "" if r.finished is None else r.finished, "" if r.planned is None else r.planned, *stats,
                        "" if r.nll is None else f"{r.nll:.4f}", provenance])
    return buf.getvalue()


def ablation_sections(grid: Sequence[Run], results: Mapping[str, dict], baselines: Sequence[Row],
                      filters: Sequence[int], nll: Mapping[str, float]) -> list[Section]:
    """One section per (table, output filter): the baseline rows, then each variant's `variant_row`."""
    return [Section(f"{title}, {filter_label(w)}", table, w,
                    (*baselines, *(variant_row(v.name, w, grid, results, nll.get(v.name))
                                   for v in VARIANTS if v.table == table)))
            for table, title in TABLES.items() for w in filters]


def provenance(commit: str, cfg: TablesConfig, base: TrainConfig, clips: int, missing: Sequence[str],
               total: int) -> str:
    """The line that says what the tables were made from, and which runs they lack."""
    state = (f"all {total} runs finished" if not missing else
             f"PARTIAL: {len(missing)} of {total} runs missing ({', '.join(missing)})")
    clip_note = "" if cfg.max_clips is None else f", at most {cfg.max_clips} training clips"
    return (f"commit {commit[:7]}, built-in test split of {cfg.root} ({clips} clips), simulated `dexycb` estimates "
            f"(seed 0) shared by every run; every run: the `TrainConfig` defaults (L_diff + L_dyn + L_act, Student-t "
            f"prior with fitted nu, all modules, batch {base.batch_size}, window {base.window}) with visual grounding "
            f"on {cfg.features}, {cfg.steps} steps{clip_note}, one change per row, training seeds "
            f"{', '.join(map(str, cfg.seeds))}; cells: mean ± sample std over the finished seeds (n); {state}.")


# ------------------------------------------------------------------------------------------- runs (I/O)
def _estimates(root: Path, path: Path) -> Path:
    """The simulated `dexycb` val and test estimates (seed 0) every run is scored on, written once to `path`."""
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.inputs.estimators import write_estimates

    if not (path / "source.json").is_file():
        clips = [c for sub in ("val", "test") for c in DexYCB(root, split="s0", subset=sub)]
        write_estimates(clips, "dexycb", path, seed=0)
    return path


def _score(cfg: TablesConfig, estimates: Path, checkpoint: Path | None, out: Path) -> dict:
    """`reconstruct`'s metrics.json of `checkpoint` (None: the shipped one), computed unless `out` has it for
    the same checkpoint file (its sha256 is kept in `out/checkpoint.sha256`, so a replaced asset is rescored)."""
    import hashlib

    from dhoi_bench.reconstruct import default_checkpoint, reconstruct

    digest = hashlib.sha256(Path(checkpoint or default_checkpoint()).read_bytes()).hexdigest()
    stamp = out / "checkpoint.sha256"
    if not ((out / "metrics.json").is_file() and stamp.is_file() and stamp.read_text().strip() == digest):
        reconstruct(ReconstructConfig(root=cfg.root, estimates=estimates, checkpoint=checkpoint,
                                      features=cfg.features, out=out))
        atomic_write_bytes(stamp, lambda f: f.write(digest.encode()))
    return json.loads((out / "metrics.json").read_text())


def _train_and_score(todo: Sequence[Run], cfg: TablesConfig, estimates: Path) -> None:
    """Train and score every unfinished run of `todo`, building the training pairs, their physics contexts and
    GT contact once per `PAIR_FIELDS` group, and the physics statistics once per group and value of
    `dhoi_bench.training.STATS_FIELDS` (`build_physics`'s cache)."""
    from dhoi_bench.core.model.train import CKPT_NAME, WindowDataset, train
    from dhoi_bench.training import build_pairs, build_physics

    pending = [r for r in todo if finished_dir(r, cfg.results) is None]
    for _, group in itertools.groupby(pending, key=lambda r: tuple(getattr(r.config, f) for f in PAIR_FIELDS)):
        group = list(group)
        pairs, clips = build_pairs(group[0].config)
        physics_cache: dict = {}
        for run in group:
            if finished_dir(run, cfg.results) is not None:  # finished meanwhile by another part of the grid
                continue
            print(f"run {run.name} ({', '.join(run.variants)})", flush=True)
            if not check_run_config(run):
                text = json.dumps(plain_config(run.config), indent=2, sort_keys=True)
                atomic_write_bytes(Path(run.config.out) / "train_config.json", lambda f: f.write(text.encode()))
            physics, run_pairs = build_physics(run.config, pairs, clips, physics_cache)
            train(run.config, WindowDataset(run_pairs, run.config.window, run.config.stride), physics=physics)
            _score(cfg, estimates, Path(run.config.out) / CKPT_NAME, Path(run.config.out) / "rec")
            keep_run(run, cfg.results)


def variant_priors(base: TrainConfig) -> dict[str, PriorConfig]:
    """{variant: the actuation prior its training fits} of the distribution table."""
    from dhoi_bench.core.physics.prior import PriorConfig

    configs = {v.name: replace(base, **dict(v.changes)) for v in VARIANTS if v.table == "distribution"}
    return {name: PriorConfig(c.prior, nu=c.prior_nu) for name, c in configs.items()}


def prior_nll(root: Path, priors: Mapping[str, PriorConfig]) -> dict[str, float]:
    """Held-out NLL (mean over DoFs and val contact frames) of each prior ({name: PriorConfig}) fitted on GT
    actuation of every 4th train clip, on the GT actuation of the val clips (frames with >= 2 contacts)."""
    import torch

    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.physics.physics_loss import clip_dynamics, make_context
    from dhoi_bench.core.physics.prior import fit_prior
    from dhoi_bench.core.state import trajectory_to_state
    from dhoi_bench.core.world.objects import get_spec

    layers = {s: ManoLayer(load_mano(None, s)) for s in ("right", "left")}

    def actuation(clips) -> torch.Tensor:
        out = []
        for c in clips:
            ctx = make_context(layers[c.trajectory.side], c.trajectory, c.object_mesh(),
                               get_spec(c.object_name).mass_kg)
            with torch.no_grad():
                d = clip_dynamics(trajectory_to_state(c.trajectory, as_tensor=True, dtype=torch.float64), ctx)
            out.append(d["actuation"][d["gate"].sum(-1) >= 2])
        return torch.cat(out)

    train_a = actuation(list(DexYCB(root, "s0", "train"))[::4]).numpy()
    val_a = actuation(list(DexYCB(root, "s0", "val")))
    return {name: float(fit_prior(train_a, pc).nll(val_a).mean()) for name, pc in priors.items()}


def act_optimum(root: Path, estimates: Path, stats_path: Path) -> dict[str, float]:
    """Mean over the test clips of `physics_loss.act_optimum_scores` (L_act of the truth, of the input estimates
    and of the truth without contact forces) under the prior a run fitted (its physics_stats.npz)."""
    import torch

    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.physics.physics_loss import act_optimum_scores, geometric_contact, make_context
    from dhoi_bench.core.physics.physics_stats import PhysicsStats
    from dhoi_bench.core.state import trajectory_to_state
    from dhoi_bench.core.trajectory import load_source
    from dhoi_bench.core.world.objects import get_spec

    stats = PhysicsStats.load(stats_path)
    source = load_source(estimates)
    layers = {s: ManoLayer(load_mano(None, s)) for s in ("right", "left")}
    scores = []
    for clip in DexYCB(root, "s0", "test"):
        gt = clip.trajectory
        ctx = make_context(layers[gt.side], gt, clip.object_mesh(), get_spec(clip.object_name).mass_kg)
        x = trajectory_to_state(gt, as_tensor=True, dtype=torch.float64)
        y = trajectory_to_state(source.load(gt.clip_id), as_tensor=True, dtype=torch.float64)
        contact = geometric_contact(x, ctx) if gt.contact is None else torch.as_tensor(gt.contact)
        scores.append(act_optimum_scores(x[None], y[None], [ctx], contact[None], stats))
    return {k: sum(s[k] for s in scores) / len(scores) for k in scores[0]}


def command_line(cfg: TablesConfig) -> str:
    """The command that regenerates `cfg`'s tables: the script with the options that differ from the defaults,
    less --runs, --tables-only and --train-only (they only limit what one invocation does)."""
    default, parts = TablesConfig(), [".venv/bin/python benchmarks/reconstruction_tables.py"]
    for f in fields(TablesConfig):
        value = getattr(cfg, f.name)
        if f.name not in ("runs", "tables_only", "train_only") and value != getattr(default, f.name):
            parts.append(f"--{f.name.replace('_', '-')} " + (" ".join(map(str, value)) if isinstance(value, tuple)
                                                           else str(value)))
    return " ".join(parts)


def parse_args(argv: Sequence[str] | None = None) -> TablesConfig:
    """The TablesConfig of a command line."""
    from dhoi_bench.cliutil import add_dataclass_args, dataclass_from_args

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_dataclass_args(ap, TablesConfig)
    return dataclass_from_args(TablesConfig, ap.parse_args(argv))


def run(cfg: TablesConfig) -> list[Path]:
    """Score the shipped checkpoint, train and score the runs, write the tables; returns the written files (none
    with `cfg.train_only`)."""
    from dhoi_bench.rl import git_commit

    if not cfg.features.is_dir():
        raise MissingFileError(f"--features {cfg.features} not found; compute it with `dhoi-bench data features "
                               f"--root {cfg.root}` or pass --features DIR")
    base = base_config(cfg)
    grid = run_grid(base, VARIANTS, cfg.filters, cfg.seeds, cfg.out)
    estimates = _estimates(cfg.root, cfg.out / "estimates")
    shipped = _score(cfg, estimates, None, cfg.out / "shipped")
    if not cfg.tables_only:
        _train_and_score(select_runs(grid, cfg.runs), cfg, estimates)
    for r in grid:  # finished before their records were kept
        if finished_dir(r) is not None and not (cfg.results / r.name / "rec" / "metrics.json").is_file():
            keep_run(r, cfg.results)
    if cfg.train_only:
        return []
    results = load_results(grid, cfg.results)
    baselines = baseline_rows(shipped)
    sections = [Section("Main: the shipped checkpoint", "main", None,
                        (*baselines, single_row("DynamicHOI (shipped checkpoint)", shipped["rows"][MODEL_ROW])))]
    sections += ablation_sections(grid, results, baselines, cfg.filters,
                                  prior_nll(cfg.root, variant_priors(base)))
    prov = provenance(git_commit(), cfg, base, shipped["clips"], missing_runs(grid, results), len(grid))
    notes = ["The shipped checkpoint is trained by `scripts/train_default_model.py` (its own recipe and schedule); "
             f"inference: {shipped['inference_fps']:.0f} refined frames/s on this machine (features excluded)."]
    full = next((r for r in grid if r.variants[0] == "full" and r.name in results), None)
    if full is not None:
        a = act_optimum(cfg.root, estimates, finished_dir(full, cfg.results) / "physics_stats.npz")
        notes.append(f"Where L_act puts its optimum (the prior run {full.name} fitted, mean over the test clips): "
                     f"truth {a['truth']:.2f}, input estimates {a['input']:.2f}, truth without contact forces "
                     f"{a['truth_without_contact']:.2f}.")
    md = render_markdown(sections, prov, command_line(cfg), notes)
    paths = [cfg.leaderboard / f"{NAME}.md", cfg.leaderboard / f"{NAME}.csv"]
    for path, text in zip(paths, (md, render_csv(sections, prov))):
        atomic_write_bytes(path, lambda f, text=text: f.write(text.encode()))
    print(md)
    return paths


def main(argv: Sequence[str] | None = None) -> None:
    try:
        run(parse_args(argv))
    except DhoiError as e:
        raise SystemExit(f"reconstruction_tables: {e}") from None


if __name__ == "__main__":
    main()
