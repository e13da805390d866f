"""Success against training budget: each source's policy success at a few budgets, read from the periodic
evaluations that the runs in the results wrote while training (nothing is trained or evaluated again).

Glossary: B budgets, S seeds, K tasks, E periodic evaluations of one run. Budgets and timesteps are environment
steps; success is in percent in the tables.

A run is a policy results row (the last one of its `dhoi_bench.results.RUN_KEY`). Its periodic evaluations are
`RUNS/<task>/<source label>/seed<S>-<config hash>/evaluations.csv` (`dhoi_bench.rl`), or where that run directory
is gone, the copy kept beside the results, `RESULTS/evaluations/<same path>` (`dhoi_bench.rl.keep_evaluations`; columns
`dhoi_bench.results.EVALUATION_COLUMNS`; RUNS is `dhoi-bench rl --out`, default `runs/rl`). Its success at budget
b is the SR of the last periodic evaluation at or before b + slack steps (`select_evaluation`), for the budgets b
up to the run's own budget (`timesteps`) only: a 200k-step run says nothing about 1M steps. The slack (default
one PPO rollout of `PpoSettings`, n_envs x n_steps = 2,048 steps) is there because PPO steps in whole rollouts
and evaluates at the end of the first rollout at or past each multiple of `eval_every`: the evaluation "at 100k"
runs at 100,352 steps, and with slack 0 budget 100k would take the one at 51,200. The tables say which
evaluation steps and how many episodes each cell used. The periodic evaluation has its own episodes
(`PpoSettings.eval_episodes`, 10 by default, seeds disjoint from the final evaluation), so at the run's own budget
it is a noisier estimate than the results row's SR (100 episodes by default).

Outputs (`budget_outputs`) under OUT, for `BudgetConfig.metric` (SR@10 by default):
- `budget_<metric>.{md,csv,tex}`: per (action mode, run budget) one table, one row per (source, budget), one column
  per task and the mean over tasks; cells are `dhoi_bench.stats` cells over seeds ("mean ± std [95 % CI]",
  "mean (n=1)" for one seed; the mean over tasks resamples the seeds within each task and is given only where
  every task of the table has a value at that budget). CSV in long form: action_mode, timesteps (the run budget),
  budget, source, task, the spread columns of the policy tables, eval_timesteps_min/max (the evaluation steps used)
  and eval_episodes_min (empty when a legacy file did not record its episodes).
- `budget_<metric>.png`: success against budget (log axis), one panel per task and one for the mean, one line per
  source with its CI as a band where there are several seeds; one row of panels per (action mode, run budget).
"""
from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dhoi_bench.core.errors import ValidationError
from dhoi_bench.leaderboard import (HEADER_NOTE, aggregate_frame, format_cell, load_policy, order_sources, order_tasks,
                                    spread_csv_columns, spread_csv_values, spread_note)
from dhoi_bench.results import RUN_KEY, SR_COLUMNS, read_evaluations, results_frame
from dhoi_bench.rl import PpoSettings, source_label
from dhoi_bench.stats import BootstrapConfig
from dhoi_bench.tables import csv_text, latex_table, markdown_table, write_bytes, write_text

DEFAULT_SLACK = PpoSettings().n_envs * PpoSettings().n_steps  # one rollout of the default PPO settings [steps]
_LABELS = {"sr10": "SR@10", "sr5": "SR@5", "sr3": "SR@3"}


@dataclass(frozen=True)
class BudgetConfig:
    """Which budgets the success-against-budget table reads.

    Attributes:
        budgets: (B,) budgets [environment steps], > 0; kept sorted and without repeats.
        slack: an evaluation up to this many steps past a budget still counts for it [steps], >= 0.
        metric: sr10, sr5 or sr3.
    """

    budgets: tuple[int, ...] = (100_000, 300_000, 1_000_000)
    slack: int = DEFAULT_SLACK
    metric: str = "sr10"

    def __post_init__(self) -> None:
        if not self.budgets or any(isinstance(b, bool) or not isinstance(b, int) or b <= 0 for b in self.budgets):
            raise ValidationError(f"--budgets: got {self.budgets!r}, expected one or more integers > 0 [steps]")
        if isinstance(self.slack, bool) or not isinstance(self.slack, int) or self.slack < 0:
            raise ValidationError(f"--budget-slack: got {self.slack!r}, expected an integer >= 0 [steps]")
        if self.metric not in SR_COLUMNS:
            raise ValidationError(f"budget metric: got {self.metric!r}, expected one of {', '.join(SR_COLUMNS)}")
        object.__setattr__(self, "budgets", tuple(sorted(set(self.budgets))))


@dataclass(frozen=True)
class BudgetData:
    """What `load_budget` read.

    Attributes:
        frame: one row per (run, budget) with a value: action_mode, timesteps (the run budget), budget, source,
            task, seed, value [%], eval_timesteps (the evaluation used), episodes (<NA> in a legacy file).
        runs: RUNS, where the evaluations were looked for.
        n_runs: runs in the results (one per `RUN_KEY`).
        missing: evaluations.csv paths of results rows that have none (runs trained elsewhere, or removed).
        skipped: unreadable evaluation lines skipped under `skip_bad_rows` ('path:line: why').
    """

    frame: pd.DataFrame
    runs: Path
    n_runs: int = 0
    missing: tuple[Path, ...] = ()
    skipped: tuple[str, ...] = ()
    cfg: BudgetConfig = field(default_factory=BudgetConfig)


def select_evaluation(timesteps: np.ndarray, budget: int, slack: int = DEFAULT_SLACK) -> int | None:
    """Index of the last periodic evaluation at or before `budget + slack` steps, or None.

    Args:
        timesteps: (E,) increasing environment steps of a run's evaluations.
    """
    t = np.asarray(timesteps, dtype=np.int64)
    if t.ndim != 1 or np.any(np.diff(t) <= 0):
        raise ValidationError(f"evaluation timesteps: got {t.tolist()}, expected (E,) strictly increasing steps")
    i = int(np.searchsorted(t, budget + slack, side="right")) - 1
    return i if i >= 0 else None


def evaluations_path(runs: Path, row: dict[str, Any]) -> Path:
    """`RUNS/<task>/<source label>/seed<S>-<config hash>/evaluations.csv` of a results row (`dhoi_bench.rl.run_dir`)."""
    return Path(runs) / row["task"] / source_label(row["source"]) / f"seed{row['seed']}-{row['config_hash']}" / \
        "evaluations.csv"


def budget_rows(row: dict[str, Any], evals: pd.DataFrame, cfg: BudgetConfig) -> list[dict[str, Any]]:
    """The (run, budget) rows of one run (`BudgetData.frame`) from its evaluations (`read_evaluations`)."""
    out = []
    for b in cfg.budgets:
        if b > row["timesteps"]:
            continue
        i = select_evaluation(evals["timesteps"].to_numpy(), b, cfg.slack)
        if i is None:
            continue
        e = evals.iloc[i]
        out.append({k: row[k] for k in ("action_mode", "timesteps", "source", "task", "seed")} |
                   {"budget": b, "value": 100.0 * float(e[cfg.metric]), "eval_timesteps": int(e["timesteps"]),
                    "episodes": e["episodes"]})
    return out


_FRAME_COLUMNS = ["action_mode", "timesteps", "budget", "source", "task", "seed", "value", "eval_timesteps",
                  "episodes"]


def load_budget(results: Path, runs: Path, cfg: BudgetConfig = BudgetConfig(),
                skip_bad_rows: bool = False) -> BudgetData:
    """Read the periodic evaluations of every run in the policy results under `results` (module docstring).

    Raises:
        FormatError: a results file or an evaluations.csv that does not read (unless `skip_bad_rows`).
    """
    results, runs = Path(results), Path(runs)
    rows = load_policy(results, skip_bad_rows, quiet=True)[0] if results.is_dir() else []  # leaderboard reports
    out, missing, skipped = [], [], []
    runs_df = results_frame(rows).drop_duplicates(RUN_KEY, keep="last") if rows else pd.DataFrame()
    if rows:
        for row in runs_df.astype(object).to_dict("records"):
            path = evaluations_path(runs, row)
            if not path.is_file() and evaluations_path(results / "evaluations", row).is_file():
                path = evaluations_path(results / "evaluations", row)  # kept beside the results (`rl.keep_evaluations`)
            if not path.is_file():
                missing.append(path)
                continue
            evals, bad = read_evaluations(path, skip_bad_rows)
            skipped += bad
            out += budget_rows(row, evals, cfg)
    frame = pd.DataFrame.from_records(out, columns=_FRAME_COLUMNS).astype(
        {"timesteps": "int64", "budget": "int64", "seed": "int64", "value": "float64", "eval_timesteps": "int64",
         "episodes": "Int64"})
    return BudgetData(frame, runs, len(runs_df), tuple(missing), tuple(skipped), cfg)


def steps_label(steps: int) -> str:
    """100000 -> "100k", 1000000 -> "1M", 51200 -> "51.2k"."""
    for unit, div in (("M", 1_000_000), ("k", 1_000)):
        if steps >= div:
            return f"{steps / div:.4g}{unit}"
    return str(steps)


def _sections(data: BudgetData, boot: BootstrapConfig) -> dict[tuple[str, int], dict[str, Any]]:
    """{(mode, run budget): {"tasks", "sources", "budgets", "cells": {(source, budget, task | "mean"): CellStats},
    "evals": {(source, budget, task | "mean"): (min step, max step, min episodes or None)}}}."""
    f = data.frame
    agg = aggregate_frame(f, ["action_mode", "timesteps", "budget"], boot)
    out: dict[tuple[str, int], dict[str, Any]] = {}
    for (mode, steps), sub in f.groupby(["action_mode", "timesteps"], sort=True):
        steps = int(steps)
        tasks, sources = order_tasks(sub["task"]), order_sources(sub["source"])
        sec: dict[str, Any] = {"tasks": tasks, "sources": sources, "budgets": [], "cells": {}, "evals": {}}
        for (m, s, b), g in agg.items():
            if (m, s) != (mode, steps):
                continue
            sec["budgets"].append(b)
            for (src, task), c in g["cells"].items():
                if task == "mean" and g["tasks"] != tasks:
                    continue  # a mean over fewer tasks is not the table's mean over tasks
                sec["cells"][(src, b, task)] = c
                used = sub[(sub["budget"] == b) & (sub["source"] == src)]
                if task != "mean":
                    used = used[used["task"] == task]
                eps = used["episodes"].dropna()
                sec["evals"][(src, b, task)] = (int(used["eval_timesteps"].min()), int(used["eval_timesteps"].max()),
                                                int(eps.min()) if len(eps) == len(used) else None)
        out[(mode, steps)] = sec
    return out


def budget_tables(data: BudgetData, out: Path, boot: BootstrapConfig = BootstrapConfig()) -> list[Path]:
    """Write `budget_<metric>.{md,csv,tex}` (module docstring); returns the paths."""
    metric, label = data.cfg.metric, _LABELS[data.cfg.metric]
    md = [f"# Policy success {label} [%] against training budget, mean ± std [{100 * boot.confidence:g} % CI] over "
          f"seeds ({HEADER_NOTE})\n\nFrom the periodic evaluations of the runs (`dhoi_bench.budget`): at budget b, "
          f"the last evaluation at or before b + {data.cfg.slack} steps, for runs of at least b steps.\n"]
    tex, long_rows = [], []
    for (mode, steps), sec in _sections(data, boot).items():
        header = ["source", "budget"] + [t.removeprefix("relocate_") for t in sec["tasks"]] + ["mean"]
        cells = [[s, steps_label(b)] + [format_cell(sec["cells"].get((s, b, t))) for t in sec["tasks"] + ["mean"]]
                 for s in sec["sources"] for b in sec["budgets"]]
        eps = sorted({v[2] for v in sec["evals"].values() if v[2] is not None})
        md.append(f"\n## {mode} actions, runs of {steps} steps\n\n" + markdown_table(header, cells) +
                  "\nEvaluation steps used: " + ", ".join(
                      f"{steps_label(b)} -> {_span([v for k, v in sec['evals'].items() if k[1] == b])}"
                      for b in sec["budgets"]) +
                  f"; episodes per evaluation: {', '.join(map(str, eps)) if eps else 'not recorded'}.\n")
        tex.append(latex_table(header, cells, f"Policy success {label} [%] against budget ({mode} actions, runs of "
                                              f"{steps} steps)"))
        for s in sec["sources"]:
            for b in sec["budgets"]:
                for t in sec["tasks"] + ["mean"]:
                    if (s, b, t) in sec["cells"]:
                        lo, hi, ep = sec["evals"][(s, b, t)]
                        long_rows.append([mode, str(steps), str(b), s, t, *spread_csv_values(sec["cells"][(s, b, t)]),
                                          str(lo), str(hi), "" if ep is None else str(ep)])
    md.append("\n" + spread_note(boot))
    stem = Path(out) / f"budget_{metric}"
    return [write_text(stem.with_suffix(".md"), "".join(md)),
            write_text(stem.with_suffix(".csv"), csv_text(
                ["action_mode", "timesteps", "budget", "source", "task", *spread_csv_columns(metric),
                 "eval_timesteps_min", "eval_timesteps_max", "eval_episodes_min"], long_rows)),
            write_text(stem.with_suffix(".tex"), "\n".join(tex))]


def _span(evals: list[tuple[int, int, int | None]]) -> str:
    lo, hi = min(v[0] for v in evals), max(v[1] for v in evals)
    return f"{lo:,}" if lo == hi else f"{lo:,}-{hi:,}"


def budget_plot(data: BudgetData, out: Path, boot: BootstrapConfig = BootstrapConfig()) -> Path | None:
    """Write `budget_<metric>.png` (module docstring); None (with a message) without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print(f"leaderboard: matplotlib is not installed; skipped budget_{data.cfg.metric}.png (`pip install "
              "matplotlib`)")
        return None
    sections = _sections(data, boot)
    ncols = max(len(sec["tasks"]) + 1 for sec in sections.values())
    fig, axes = plt.subplots(len(sections), ncols, figsize=(2.6 * ncols, 2.6 * len(sections)), squeeze=False,
                             sharey=True)
    for row, ((mode, steps), sec) in zip(axes, sections.items()):
        for ax, task in zip(row, sec["tasks"] + ["mean"]):
            for i, s in enumerate(sec["sources"]):
                pts = [(b, sec["cells"][(s, b, task)]) for b in sec["budgets"] if (s, b, task) in sec["cells"]]
                if not pts:
                    continue
                xs, cs = [p[0] for p in pts], [p[1] for p in pts]
                ax.plot(xs, [c.mean for c in cs], "o-", color=f"C{i}", label=s, ms=3)
                band = [(x, c.ci_low, c.ci_high) for x, c in zip(xs, cs) if c.ci_low is not None]
                if band:
                    ax.fill_between([p[0] for p in band], [p[1] for p in band], [p[2] for p in band],
                                    color=f"C{i}", alpha=0.2, lw=0)
            ax.set_xscale("log")
            ax.set_xticks(sec["budgets"], [steps_label(b) for b in sec["budgets"]])
            ax.minorticks_off()
            ax.set_ylim(-5, 105)
            ax.set_title(f"{'mean over tasks' if task == 'mean' else task.removeprefix('relocate_')}", fontsize=8)
            ax.tick_params(labelsize=7)
        for ax in row[len(sec["tasks"]) + 1:]:
            ax.axis("off")
        row[0].set_ylabel(f"{_LABELS[data.cfg.metric]} [%]\n{mode}, {steps_label(steps)} runs", fontsize=8)
        row[0].legend(fontsize=6, loc="best", title=f"band: {100 * boot.confidence:g} % CI", title_fontsize=6)
    fig.supxlabel("training budget [environment steps]", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, metadata={"Software": None})
    plt.close(fig)
    return write_bytes(Path(out) / f"budget_{data.cfg.metric}.png", buf.getvalue())


def budget_outputs(data: BudgetData, out: Path, boot: BootstrapConfig = BootstrapConfig()) -> list[Path]:
    """Write the tables and the plot when any run has periodic evaluations at a budget; say what was left out."""
    n_runs = data.n_runs
    if data.skipped:
        print(f"leaderboard: skipped {len(data.skipped)} unreadable periodic evaluation lines (--skip-bad-rows):")
        for where in data.skipped:
            print(f"  {where}")
    if data.frame.empty:
        if n_runs:
            print(f"leaderboard: no periodic evaluations under {data.runs} at budgets "
                  f"{', '.join(map(steps_label, data.cfg.budgets))} for the {n_runs} runs in the results "
                  f"(--runs names the rl run directories); no budget_{data.cfg.metric} table")
        return []
    if data.missing:
        print(f"leaderboard: budget table: {len(data.missing)} of {n_runs} runs have no periodic evaluations (e.g. "
              f"{data.missing[0]}); left out")
    paths = budget_tables(data, out, boot)
    plot = budget_plot(data, out, boot)
    return paths + ([plot] if plot is not None else [])

