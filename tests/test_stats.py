"""Spread over seeds (`dhoi_bench.stats`): the bootstrap intervals against scipy.stats.bootstrap (percentile) and
an independent loop, hand-computed means and stds, no invented spread for one seed, coverage, bad input refused."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as st

from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.stats import (BootstrapConfig, CellStats, bootstrap_ci, cell_stats, format_cell, mean_over_tasks_stats,
                              stratified_bootstrap_ci)


def _scipy_ci(samples: list[np.ndarray], seed: int, resamples: int = 10_000, confidence: float = 0.95):
    def mean_of_means(*xs, axis):
        return np.mean([x.mean(axis=axis) for x in xs], axis=0)

    r = st.bootstrap(tuple(samples), mean_of_means, n_resamples=resamples, method="percentile", paired=False,
                     confidence_level=confidence, vectorized=True, rng=np.random.default_rng(seed))
    return float(r.confidence_interval.low), float(r.confidence_interval.high)


@pytest.mark.parametrize("values", [[97.0, 94.0, 100.0], [12.0, 40.0, 3.0, 77.0, 50.0], [0.0, 100.0, 100.0, 100.0]])
def test_cell_ci_equals_scipy_percentile_bootstrap(values):
    """Same Generator seed: scipy draws the same (R, S) index array, so the intervals agree to rounding."""
    got = bootstrap_ci(values)
    assert got == pytest.approx(_scipy_ci([np.array(values)], seed=0), abs=1e-9)


def test_cell_ci_agrees_with_scipy_under_other_draws():
    """Another seed for scipy: the two intervals differ only by Monte Carlo error (R = 10,000)."""
    x = np.random.default_rng(5).normal(50.0, 15.0, 12)
    assert bootstrap_ci(x) == pytest.approx(_scipy_ci([x], seed=123), abs=1.0)


def test_stratified_ci_equals_scipy_with_one_sample_per_task():
    tasks = [np.array([90.0, 70.0, 80.0]), np.array([100.0, 96.0, 98.0, 97.0]), np.array([5.0, 0.0])]
    assert stratified_bootstrap_ci(tasks) == pytest.approx(_scipy_ci(tasks, seed=0), abs=1e-9)
    cfg = BootstrapConfig(resamples=2_000, confidence=0.9, seed=7)
    assert stratified_bootstrap_ci(tasks, cfg) == pytest.approx(
        _scipy_ci(tasks, seed=7, resamples=2_000, confidence=0.9), abs=1e-9)


def test_stratified_ci_equals_an_independent_loop():
    """Resample the seeds of each task, average per task, then over tasks; percentiles 2.5 / 97.5 (numpy's linear
    interpolation), one resample at a time."""
    tasks = [[90.0, 70.0, 80.0], [10.0, 40.0]]
    rng = np.random.default_rng(0)
    draws = [rng.integers(0, len(t), (10_000, len(t))) for t in tasks]  # task by task, as documented
    means = [sum(sum(t[i] for i in d[r]) / len(t) for t, d in zip(tasks, draws)) / len(tasks) for r in range(10_000)]
    assert stratified_bootstrap_ci(tasks) == pytest.approx(tuple(np.percentile(means, [2.5, 97.5])), abs=1e-9)


def test_known_fixture_1_0_1():
    c = cell_stats([100.0, 0.0, 100.0])  # SR@10 1, 0, 1 in percent
    assert round(c.mean, 3) == 66.667 and c.n_seeds == 3
    assert c.std == pytest.approx(math.sqrt(((100 - 200 / 3) ** 2 * 2 + (200 / 3) ** 2) / 2))  # 57.735
    assert (c.ci_low, c.ci_high) == (0.0, 100.0)


@pytest.mark.parametrize("values", [[30.0, 80.0], [10.0, 55.0, 20.0], [3.0, 3.0, 9.0]])
def test_two_or_three_seeds_give_their_range(values):
    """With S <= 3 a resample of S copies of the smallest (largest) seed has probability >= 1/27 > 2.5 %: the 95 %
    percentile interval is exactly [min, max]."""
    assert bootstrap_ci(values) == (min(values), max(values))


def test_single_seed_has_no_spread():
    c = cell_stats([97.0])
    assert c == CellStats(97.0, None, 1, None, None)
    assert bootstrap_ci([97.0]) is None
    assert format_cell(c) == "97.0 (n=1)"
    m = mean_over_tasks_stats([[90.0, 80.0, 70.0], [40.0]])  # one task with a single seed: no spread in the mean
    assert (m.mean, m.std, m.n_seeds, m.ci_low, m.ci_high) == (60.0, None, 1, None, None)
    assert format_cell(m) == "60.0 (n=1)"


def test_mean_over_tasks_by_hand():
    m = mean_over_tasks_stats([[90.0, 70.0, 80.0], [100.0, 96.0, 98.0]])
    assert m.mean == pytest.approx(89.0)
    assert m.std == pytest.approx(math.sqrt(10.0 ** 2 + 2.0 ** 2) / 2)
    assert m.n_seeds == 3
    assert 80.0 < m.ci_low < 89.0 < m.ci_high < 98.0  # narrower than the mean of the task ranges [85, 95]
    assert (m.ci_low, m.ci_high) == stratified_bootstrap_ci([[90.0, 70.0, 80.0], [100.0, 96.0, 98.0]])


def test_intervals_are_deterministic_and_per_cell():
    x = np.random.default_rng(3).uniform(0.0, 100.0, 8)  # distinct values: other draws move the quantiles
    assert bootstrap_ci(x) == bootstrap_ci(x.copy()) == bootstrap_ci(x.tolist())
    assert bootstrap_ci(x, BootstrapConfig(seed=1)) != bootstrap_ci(x)  # the Generator seed decides the draws


def test_format():
    assert format_cell(CellStats(97.0, 2.1, 3, 93.0, 100.0)) == "97.0 ± 2.1 [93.0, 100.0]"
    assert format_cell(None) == "-"


def test_coverage_of_the_mean_on_normal_samples():
    """An instrument check: over 300 samples of 20 N(50, 10) values, the 95 % interval holds the true mean in
    about 95 % of them (the percentile bootstrap undercovers slightly at S = 20; binomial sd 1.3 %)."""
    rng = np.random.default_rng(2024)
    cfg = BootstrapConfig(resamples=1_000)
    hits = 0
    for _ in range(300):
        lo, hi = bootstrap_ci(rng.normal(50.0, 10.0, 20), cfg)
        hits += lo <= 50.0 <= hi
    assert 0.88 <= hits / 300 <= 0.98


@pytest.mark.parametrize("bad, err", [([], ShapeError), ([[1.0, 2.0]], ShapeError),
                                      ([1.0, float("nan")], ValidationError), ([float("inf"), 2.0], ValidationError)])
def test_bad_values_are_refused(bad, err):
    with pytest.raises(err):
        cell_stats(bad)
    with pytest.raises(err):
        mean_over_tasks_stats([[1.0, 2.0], bad])


@pytest.mark.parametrize("kw", [{"resamples": 10}, {"resamples": 1.5e4}, {"confidence": 1.0}, {"confidence": 0.0},
                                {"confidence": 95}, {"seed": -1}])
def test_bad_bootstrap_settings_are_refused(kw):
    with pytest.raises(ValidationError):
        BootstrapConfig(**kw)
    with pytest.raises(ShapeError, match="no task"):
        mean_over_tasks_stats([])
