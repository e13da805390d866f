"""Leaderboard aggregation checked cell by cell against hand computations (not against regenerated goldens).

Fixture: gt has 3 seeds on mug but 2 on sugar box (a missing seed), input has one seed and no sugar box (a
missing task), dynamichoi has 2 seeds on both; gt/mug/seed 0 is given twice (the last row of a run counts).
The bootstrap intervals are checked against an independent numpy computation under the same Generator seed.
"""
from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from dhoi_bench.leaderboard import aggregate_policy, policy_tables

SR10 = {("gt", "relocate_mug"): {0: 0.9, 1: 0.8, 2: 0.7}, ("gt", "relocate_sugar_box"): {0: 0.2, 1: 0.4},
        ("input", "relocate_mug"): {0: 0.5},
        ("dynamichoi", "relocate_mug"): {0: 0.6, 1: 1.0}, ("dynamichoi", "relocate_sugar_box"): {0: 0.0, 1: 0.2}}


def _rows() -> list[dict]:
    rows = [{"task": "relocate_mug", "source": "gt", "seed": 0, "action_mode": "residual", "timesteps": 1000,
             "sr10": 0.1, "sr5": 0.0, "sr3": 0.0}]  # stale: overwritten by the later row of the same run
    for (source, task), by_seed in SR10.items():
        for seed, v in by_seed.items():
            rows.append({"task": task, "source": source, "seed": seed, "action_mode": "residual",
                         "timesteps": 1000, "sr10": v, "sr5": v / 2, "sr3": 0.0})
    return rows


def _sample_std(xs: list[float]) -> float:
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


@pytest.fixture(scope="module")
def agg():
    out = aggregate_policy(_rows(), "sr10")
    assert list(out) == [("residual", 1000)]
    return out[("residual", 1000)]


def test_order_of_tasks_and_sources(agg):
    assert agg["tasks"] == ["relocate_mug", "relocate_sugar_box"]
    assert agg["sources"] == ["gt", "input", "dynamichoi"]


def _percentile_ci(values: list[float], resamples: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """Independent percentile bootstrap: R resamples of the seeds drawn one resample at a time."""
    rng = np.random.default_rng(seed)
    x = np.array(values)
    draws = rng.integers(0, len(x), (resamples, len(x)))
    means = np.array([sum(x[i] for i in row) / len(x) for row in draws])
    return tuple(np.percentile(means, [2.5, 97.5]))


@pytest.mark.parametrize("source, task, values", [
    ("gt", "relocate_mug", [90.0, 80.0, 70.0]),
    ("gt", "relocate_sugar_box", [20.0, 40.0]),
    ("dynamichoi", "relocate_mug", [60.0, 100.0]),
    ("dynamichoi", "relocate_sugar_box", [0.0, 20.0]),
])
def test_task_cells_are_mean_and_sample_std_over_seeds(agg, source, task, values):
    c = agg["cells"][(source, task)]
    assert c.n_seeds == len(values)
    assert c.mean == pytest.approx(sum(values) / len(values), abs=1e-9)
    assert c.std == pytest.approx(_sample_std(values), abs=1e-9)
    # `values` are in seed order: a cell bootstraps its seeds sorted by seed, whatever the order of the rows
    assert (c.ci_low, c.ci_high) == pytest.approx(_percentile_ci(values), abs=1e-9)
    assert min(values) <= c.ci_low <= c.mean <= c.ci_high <= max(values)


def test_one_seed_has_no_std_no_ci_and_a_missing_task_no_cell(agg):
    c = agg["cells"][("input", "relocate_mug")]
    assert (c.mean, c.std, c.n_seeds, c.ci_low, c.ci_high) == (pytest.approx(50.0), None, 1, None, None)
    assert ("input", "relocate_sugar_box") not in agg["cells"]
    assert ("input", "mean") not in agg["cells"]  # a source without every task has no mean over tasks


def test_mean_column_is_the_mean_of_the_task_means(agg):
    # gt: mug 90, 80, 70 -> 80 (var 100); sugar box 20, 40 -> 30 (var 200); seeds need not line up across tasks
    c = agg["cells"][("gt", "mean")]
    assert (c.mean, c.std, c.n_seeds) == (pytest.approx(55.0), pytest.approx(math.sqrt(100 + 200) / 2), 2)
    c = agg["cells"][("dynamichoi", "mean")]  # mug 60, 100 -> 80 (var 800); sugar box 0, 20 -> 10 (var 200)
    assert (c.mean, c.std, c.n_seeds) == (pytest.approx(45.0), pytest.approx(math.sqrt(800 + 200) / 2), 2)


def test_mean_column_ci_resamples_seeds_within_each_task(agg):
    """Stratified bootstrap by hand: per resample, S_k draws with replacement within task k (tasks in table
    order, one generator), the mean over tasks of the task means; then the 2.5 / 97.5 percentiles."""
    rng = np.random.default_rng(0)
    tasks = [np.array([90.0, 80.0, 70.0]), np.array([20.0, 40.0])]
    draws = [rng.integers(0, len(t), (10_000, len(t))) for t in tasks]
    means = [(tasks[0][draws[0][r]].mean() + tasks[1][draws[1][r]].mean()) / 2 for r in range(10_000)]
    c = agg["cells"][("gt", "mean")]
    assert (c.ci_low, c.ci_high) == pytest.approx(tuple(np.percentile(means, [2.5, 97.5])), abs=1e-9)


def _md_rows(path) -> dict[str, list[str]]:
    lines = path.read_text().splitlines()
    return {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]] for ln in lines if ln.startswith("| ")}


def test_rendered_cells(tmp_path, agg):
    policy_tables(_rows(), tmp_path)
    row = _md_rows(tmp_path / "policy_sr10.md")
    assert row["source"] == ["mug", "sugar_box", "mean"]

    def text(source, task):
        c = agg["cells"][(source, task)]
        return f"{c.mean:.1f} ± {c.std:.1f} [{c.ci_low:.1f}, {c.ci_high:.1f}]"

    assert row["gt"] == [text("gt", t) for t in ("relocate_mug", "relocate_sugar_box", "mean")]
    assert row["gt"][0].startswith("80.0 ± 10.0 [")
    assert row["input"] == ["50.0 (n=1)", "-", "-"]  # one seed: its value and n, no invented spread
    assert row["dynamichoi"] == [text("dynamichoi", t) for t in ("relocate_mug", "relocate_sugar_box", "mean")]
    assert "Seeds per cell: 1-3." in (tmp_path / "policy_sr10.md").read_text()
    sr5 = (tmp_path / "policy_sr5.md").read_text()
    assert "| gt | 40.0 ± 5.0 [" in sr5  # SR@5 is its own column: half of SR@10 in the fixture


def test_csv_has_the_spread_columns(tmp_path, agg):
    policy_tables(_rows(), tmp_path)
    with open(tmp_path / "policy_sr10.csv") as f:
        got = {(r["source"], r["task"]): r for r in csv.DictReader(f)}
    assert list(next(iter(got.values()))) == ["action_mode", "timesteps", "source", "task", "sr10_mean_pct",
                                              "sr10_std_pct", "sr10_ci_low_pct", "sr10_ci_high_pct", "n_seeds"]
    c = agg["cells"][("gt", "relocate_mug")]
    r = got[("gt", "relocate_mug")]
    assert (r["sr10_mean_pct"], r["sr10_std_pct"], r["n_seeds"]) == ("80.0000", "10.0000", "3")
    assert (float(r["sr10_ci_low_pct"]), float(r["sr10_ci_high_pct"])) == pytest.approx((c.ci_low, c.ci_high),
                                                                                        abs=5e-5)
    one = got[("input", "relocate_mug")]
    assert (one["sr10_mean_pct"], one["sr10_std_pct"], one["sr10_ci_low_pct"], one["sr10_ci_high_pct"],
            one["n_seeds"]) == ("50.0000", "", "", "", "1")
    assert got[("gt", "mean")]["n_seeds"] == "2"  # the fewest seeds of any task


def test_known_fixture_seeds_1_0_1(tmp_path):
    """Three seeds at SR@10 = 1, 0, 1: mean 66.7 %, sample std 57.7 %, and the interval spans [0, 100]."""
    rows = [{"task": "relocate_mug", "source": "gt", "seed": s, "action_mode": "residual", "timesteps": 1000,
             "sr10": v, "sr5": v, "sr3": v} for s, v in enumerate([1.0, 0.0, 1.0])]
    c = aggregate_policy(rows, "sr10")[("residual", 1000)]["cells"][("gt", "relocate_mug")]
    assert (round(c.mean, 3), round(c.std, 3), c.n_seeds) == (66.667, 57.735, 3)
    assert (c.ci_low, c.ci_high) == (0.0, 100.0)


@pytest.mark.parametrize("bad", [1.5, -0.1, float("nan"), float("inf")])
def test_results_frame_rejects_out_of_range_and_non_finite(bad):
    from dhoi_bench.core.errors import ValidationError
    from dhoi_bench.results import results_frame

    rows = _rows()
    rows[2] = {**rows[2], "sr5": bad}
    with pytest.raises(ValidationError, match="row 2: sr5"):
        results_frame(rows)


def test_results_frame_is_typed_by_the_schema():
    from dhoi_bench.results import SCHEMA, results_frame

    df = results_frame(_rows())
    assert {c: str(df[c].dtype) for c in df.columns} == {c: SCHEMA[c] for c in df.columns}
