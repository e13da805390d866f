"""Leaderboard aggregation checked cell by cell against hand computations (not against regenerated goldens).

Fixture: gt has 3 seeds on mug but 2 on sugar box (a missing seed), input has one seed and no sugar box (a
missing task), dynamichoi has 2 seeds on both; gt/mug/seed 0 is given twice (the last row of a run counts).
"""
from __future__ import annotations

import math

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


@pytest.mark.parametrize("source, task, values", [
    ("gt", "relocate_mug", [90.0, 80.0, 70.0]),
    ("gt", "relocate_sugar_box", [20.0, 40.0]),
    ("dynamichoi", "relocate_mug", [60.0, 100.0]),
    ("dynamichoi", "relocate_sugar_box", [0.0, 20.0]),
])
def test_task_cells_are_mean_and_sample_std_over_seeds(agg, source, task, values):
    mean, std, n = agg["cells"][(source, task)]
    assert n == len(values)
    assert mean == pytest.approx(sum(values) / len(values), abs=1e-9)
    assert std == pytest.approx(_sample_std(values), abs=1e-9)


def test_one_seed_has_no_std_and_a_missing_task_no_cell(agg):
    assert agg["cells"][("input", "relocate_mug")] == (pytest.approx(50.0), None, 1)
    assert ("input", "relocate_sugar_box") not in agg["cells"]
    assert ("input", "mean") not in agg["cells"]  # no seed has every task


def test_mean_column_uses_only_seeds_with_every_task(agg):
    # gt: seed 2 has no sugar box run, so it is left out (not counted as 0): seeds 0 and 1 only.
    per_seed = [(90.0 + 20.0) / 2, (80.0 + 40.0) / 2]
    mean, std, n = agg["cells"][("gt", "mean")]
    assert (mean, std, n) == (pytest.approx(57.5), pytest.approx(_sample_std(per_seed)), 2)
    per_seed = [(60.0 + 0.0) / 2, (100.0 + 20.0) / 2]
    assert agg["cells"][("dynamichoi", "mean")] == (pytest.approx(45.0), pytest.approx(_sample_std(per_seed)), 2)


def test_rendered_cells(tmp_path):
    policy_tables(_rows(), tmp_path)
    lines = (tmp_path / "policy_sr10.md").read_text().splitlines()
    row = {ln.split("|")[1].strip(): [c.strip() for c in ln.split("|")[2:-1]] for ln in lines if ln.startswith("| ")}
    assert row["source"] == ["mug", "sugar_box", "mean"]
    assert row["gt"] == ["80.0 ± 10.0", f"30.0 ± {_sample_std([20.0, 40.0]):.1f}", f"57.5 ± {_sample_std([55.0, 60.0]):.1f}"]
    assert row["input"] == ["50.0", "-", "-"]
    assert row["dynamichoi"] == [f"80.0 ± {_sample_std([60.0, 100.0]):.1f}", f"10.0 ± {_sample_std([0.0, 20.0]):.1f}",
                                 f"45.0 ± {_sample_std([30.0, 60.0]):.1f}"]
    sr5 = (tmp_path / "policy_sr5.md").read_text()
    assert "| gt | 40.0 ± 5.0 |" in sr5  # SR@5 is its own column: half of SR@10 in the fixture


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
