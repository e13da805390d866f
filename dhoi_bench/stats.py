"""Spread of policy success over training seeds: mean, sample std and percentile-bootstrap confidence intervals.

Glossary: S = seeds of one (task, source) cell, K = tasks averaged in a source's mean, R = bootstrap resamples.
Every value is a success rate in percent (any unit works: nothing here depends on it).

One cell (a task x source, `cell_stats`): the S per-seed values x_1..x_S give
- mean = (1/S) sum_s x_s; std = the sample standard deviation (ddof = 1);
- the CI: R resamples of S seeds drawn with replacement, the mean of each, and the (1 - c)/2 and (1 + c)/2
  quantiles (linear interpolation) of those R means for confidence c (95 %): the percentile bootstrap, as
  `scipy.stats.bootstrap(..., method="percentile")` computes it.

A source's mean over K tasks (`mean_over_tasks_stats`), with S_k seeds on task k (the S_k may differ, and a seed
number on one task has nothing to do with the same number on another: each (task, seed) is its own training run):
- mean M = (1/K) sum_k mean_k, the mean over tasks of the task cells' means;
- std = sqrt(sum_k std_k^2) / K: the seed-to-seed std of the task average of one run per task, the runs of
  different tasks being independent (needs std_k, i.e. S_k >= 2, on every task);
- the CI is stratified: each resample draws S_k seeds with replacement *within each task k* (tasks in the given
  order, one generator), averages them per task and then over the K tasks; the quantiles of those R averages
  bound the CI (= `scipy.stats.bootstrap` with one sample per task, `paired=False`, statistic mean of means).
- n_seeds = min_k S_k.

One seed (S = 1, or some task with S_k = 1 in a mean) has no spread: std and the CI are None, never invented.
Every bootstrap uses a fresh `numpy.random.Generator(PCG64(seed))` per cell, so a cell's interval depends only
on its own values and `BootstrapConfig`, not on the other cells of a table: tables regenerate byte-identically.
The percentile interval never leaves [min, max] of the seeds, and with S = 2 or 3 seeds a 95 % interval is in
practice exactly [min, max] (a resample of S copies of the smallest value has probability >= 1/S^S >= 1/27, more
than the 2.5 % tail): it shows the seeds' range, what resampling so few seeds supports, not a parametric guess,
and it undercovers. The mean over tasks averages K independent resamples and is narrower than the task ranges.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from dhoi_bench.core.errors import ShapeError, ValidationError


@dataclass(frozen=True)
class BootstrapConfig:
    """Percentile bootstrap settings.

    Attributes:
        resamples: R, resamples per interval (>= 100).
        confidence: c in (0, 1), e.g. 0.95 for a 95 % interval.
        seed: seed of the `numpy.random.Generator` each interval starts from.
    """

    resamples: int = 10_000
    confidence: float = 0.95
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.resamples, bool) or not isinstance(self.resamples, int) or self.resamples < 100:
            raise ValidationError(f"BootstrapConfig.resamples: got {self.resamples!r}, expected an integer >= 100")
        if not (isinstance(self.confidence, (int, float)) and 0.0 < self.confidence < 1.0):
            raise ValidationError(f"BootstrapConfig.confidence: got {self.confidence!r}, expected a fraction in "
                                  "(0, 1), e.g. 0.95")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValidationError(f"BootstrapConfig.seed: got {self.seed!r}, expected an integer >= 0")


@dataclass(frozen=True)
class CellStats:
    """Mean, spread and interval of one table cell (units of the values, e.g. percent).

    `std`, `ci_low` and `ci_high` are None when the cell has no spread (a single seed somewhere in it)."""

    mean: float
    std: float | None
    n_seeds: int
    ci_low: float | None = None
    ci_high: float | None = None


def _values(values: Sequence[float] | np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or x.size == 0:
        raise ShapeError(f"{what}: got shape {x.shape}, expected (S,) with S >= 1 seeds")
    if not np.all(np.isfinite(x)):
        raise ValidationError(f"{what}: non-finite value in {x.tolist()}")
    return x


def _interval(means: np.ndarray, cfg: BootstrapConfig) -> tuple[float, float]:
    alpha = (1.0 - cfg.confidence) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def bootstrap_means(values: Sequence[float] | np.ndarray, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """Means of `resamples` resamples of `values` (S,) with replacement -> (R,). Draws one (R, S) integer array
    from `rng`, the same draw `scipy.stats.bootstrap` makes for one sample."""
    x = _values(values, "bootstrap values")
    idx = rng.integers(0, x.size, (resamples, x.size))  # (R, S)
    return x[idx].mean(axis=1)


def bootstrap_ci(values: Sequence[float] | np.ndarray,
                 cfg: BootstrapConfig = BootstrapConfig()) -> tuple[float, float] | None:
    """Percentile bootstrap interval of the mean of `values` (S,) (module docstring); None when S == 1."""
    x = _values(values, "bootstrap values")
    if x.size < 2:
        return None
    return _interval(bootstrap_means(x, cfg.resamples, np.random.default_rng(cfg.seed)), cfg)


def stratified_bootstrap_ci(per_task: Sequence[Sequence[float] | np.ndarray],
                            cfg: BootstrapConfig = BootstrapConfig()) -> tuple[float, float] | None:
    """Interval of the mean over tasks of the task means, resampling seeds within each task (module docstring).

    Args:
        per_task: K arrays, (S_k,) values of task k, in a fixed task order (the draws follow it).
    Returns:
        (low, high), or None when K == 0 or some task has a single seed.
    """
    tasks = [_values(v, f"task {k} values") for k, v in enumerate(per_task)]
    if not tasks or min(t.size for t in tasks) < 2:
        return None
    rng = np.random.default_rng(cfg.seed)
    means = np.mean([bootstrap_means(t, cfg.resamples, rng) for t in tasks], axis=0)  # (K, R) -> (R,)
    return _interval(means, cfg)


def cell_stats(values: Sequence[float] | np.ndarray, cfg: BootstrapConfig = BootstrapConfig()) -> CellStats:
    """Mean, sample std, seed count and bootstrap CI of one cell's per-seed values (S,)."""
    x = _values(values, "cell values")
    ci = bootstrap_ci(x, cfg)
    std = float(np.std(x, ddof=1)) if x.size > 1 else None
    return CellStats(float(x.mean()), std, int(x.size), *(ci if ci is not None else (None, None)))


def mean_over_tasks_stats(per_task: Sequence[Sequence[float] | np.ndarray],
                          cfg: BootstrapConfig = BootstrapConfig()) -> CellStats:
    """A source's mean over K tasks from each task's per-seed values (K arrays (S_k,)); module docstring."""
    tasks = [_values(v, f"task {k} values") for k, v in enumerate(per_task)]
    if not tasks:
        raise ShapeError("mean over tasks: got no task, expected K >= 1 arrays of per-seed values")
    n = min(t.size for t in tasks)
    mean = float(np.mean([t.mean() for t in tasks]))
    std = math.sqrt(sum(float(np.var(t, ddof=1)) for t in tasks)) / len(tasks) if n > 1 else None
    ci = stratified_bootstrap_ci(tasks, cfg)
    return CellStats(mean, std, n, *(ci if ci is not None else (None, None)))


def format_cell(cell: CellStats | None, digits: int = 1) -> str:
    """Table text of a cell: "97.0 ± 2.1 [93.0, 100.0]"; one seed: "97.0 (n=1)"; no cell: "-"."""
    if cell is None:
        return "-"
    if cell.ci_low is None or cell.ci_high is None or cell.std is None:
        return f"{cell.mean:.{digits}f} (n={cell.n_seeds})"
    return f"{cell.mean:.{digits}f} ± {cell.std:.{digits}f} [{cell.ci_low:.{digits}f}, {cell.ci_high:.{digits}f}]"
