"""Success against budget (`dhoi_bench.budget`): read from fixture periodic-evaluation files (no training), the
right evaluation per budget, budgets past a run left out, tables by hand, the leaderboard command, bad files."""
from __future__ import annotations

import csv
import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from dhoi_bench.budget import BudgetConfig, budget_outputs, evaluations_path, load_budget, select_evaluation
from dhoi_bench.cli import main
from dhoi_bench.core.errors import FormatError, ValidationError
from dhoi_bench.results import (EVALUATION_COLUMNS, append_evaluation_row, append_result_row, read_evaluations,
                                validate_evaluation_row)
from dhoi_bench.stats import cell_stats, format_cell, mean_over_tasks_stats

ROLLOUT = 2048
# where `dhoi-bench rl` evaluates with the default settings: the first rollout end at or past each 50k multiple
EVAL_STEPS = [math.ceil(k * 50_000 / ROLLOUT) * ROLLOUT for k in range(1, 21)]  # 51200, 100352, ..., 1001472
TASKS = ("relocate_mug", "relocate_sugar_box")


def sr10(t: int, seed: int, task: str) -> float:
    """The fixture's SR@10 of the evaluation at `t` steps: grows with steps, differs by seed and task."""
    return min(1.0, round(t / 1_100_000 + 0.05 * seed + (0.1 if task == "relocate_sugar_box" else 0.0), 4))


def _row(task: str, source: str, seed: int, timesteps: int) -> dict:
    h = hashlib.sha256(f"{task} {source} {seed} {timesteps}".encode()).hexdigest()[:12]
    return {"task": task, "source": source, "seed": seed, "action_mode": "residual", "timesteps": timesteps,
            "timesteps_run": math.ceil(timesteps / ROLLOUT) * ROLLOUT, "wall_time_s": 1.0, "commit": "c" * 40,
            "config_hash": h, "sr10": 0.5, "sr5": 0.25, "sr3": 0.0, "eval_episodes": 100}


@pytest.fixture()
def fixture(tmp_path):
    """1M-step runs: gt 3 seeds and input 1 seed on two tasks; a 200k-step gt run; a row with no run directory."""
    results, runs = tmp_path / "results", tmp_path / "runs"
    plan = [(t, "gt", s, 1_000_000) for t in TASKS for s in (0, 1, 2)] + \
        [(t, "input", 0, 1_000_000) for t in TASKS] + [("relocate_mug", "gt", 0, 200_000)]
    for task, source, seed, steps in plan:
        row = _row(task, source, seed, steps)
        append_result_row(results / "policy.csv", row)
        path = evaluations_path(runs, row)
        path.parent.mkdir(parents=True)
        for t in [t for t in EVAL_STEPS if t <= row["timesteps_run"]]:
            v = sr10(t, seed, task)
            append_evaluation_row(path, {"timesteps": t, "sr10": v, "sr5": v / 2, "sr3": 0.0, "episodes": 10})
    append_result_row(results / "policy.csv", _row("relocate_mug", "smoothing", 0, 1_000_000))  # no run dir
    return results, runs


def test_select_evaluation_is_the_last_at_or_before_the_budget():
    t = np.array(EVAL_STEPS[:4])  # 51200, 100352, 151552, 200704
    assert select_evaluation(t, 100_000, slack=0) == 0
    assert select_evaluation(t, 100_000) == 1  # default slack: one rollout, 100352 <= 102048
    assert select_evaluation(t, 100_352, slack=0) == 1  # "at or before" includes the budget itself
    assert select_evaluation(t, 51_199, slack=0) is None
    assert select_evaluation(t, 10 ** 9) == 3
    with pytest.raises(ValidationError, match="increasing"):
        select_evaluation(np.array([100, 100]), 200)


@pytest.mark.parametrize("slack, used", [(2048, {100_000: 100_352, 300_000: 301_056, 1_000_000: 1_001_472}),
                                         (0, {100_000: 51_200, 300_000: 251_904, 1_000_000: 950_272})])
def test_each_budget_reads_the_right_evaluation(fixture, slack, used):
    data = load_budget(*fixture, BudgetConfig(slack=slack))
    f = data.frame
    long = f[f["timesteps"] == 1_000_000]
    assert set(long["budget"]) == set(used)
    for b, t in used.items():
        at = long[long["budget"] == b]
        assert set(at["eval_timesteps"]) == {t}
        for r in at.itertuples():
            assert r.value == pytest.approx(100.0 * sr10(t, r.seed, r.task))
            assert r.episodes == 10
    assert data.n_runs == 10 and len(data.missing) == 1 and data.missing[0].parts[-3] == "smoothing"


def test_budgets_past_a_run_are_not_reported(fixture):
    f = load_budget(*fixture).frame
    short = f[f["timesteps"] == 200_000]
    assert list(short["budget"]) == [100_000]  # not 300k or 1M from a 200k-step run


def _md_rows(path: Path) -> dict[tuple[str, str], list[str]]:
    lines = [ln for ln in path.read_text().splitlines() if ln.startswith("| ")]
    return {(ln.split("|")[1].strip(), ln.split("|")[2].strip()): [c.strip() for c in ln.split("|")[3:-1]]
            for ln in lines}


def test_tables_and_plot_by_hand(fixture, tmp_path):
    data = load_budget(*fixture)
    written = budget_outputs(data, tmp_path / "out")
    assert sorted(p.name for p in written) == ["budget_sr10.csv", "budget_sr10.md", "budget_sr10.png",
                                               "budget_sr10.tex"]
    md = (tmp_path / "out" / "budget_sr10.md").read_text()
    long_section = md[md.index("runs of 1000000 steps"):]
    rows = _md_rows(tmp_path / "out" / "budget_sr10.md")  # the last section's rows win: the 1M-step runs
    assert rows[("source", "budget")] == ["mug", "sugar_box", "mean"]
    for b, t in ((100_000, 100_352), (300_000, 301_056), (1_000_000, 1_001_472)):
        label = {100_000: "100k", 300_000: "300k", 1_000_000: "1M"}[b]
        per_task = [[100 * sr10(t, s, task) for s in (0, 1, 2)] for task in TASKS]
        assert f"| gt | {label} | " in long_section
        assert rows[("gt", label)] == [format_cell(cell_stats(v)) for v in per_task] + \
            [format_cell(mean_over_tasks_stats(per_task))]
        assert rows[("input", label)] == [f"{100 * sr10(t, 0, task):.1f} (n=1)" for task in TASKS] + \
            [f"{np.mean([100 * sr10(t, 0, task) for task in TASKS]):.1f} (n=1)"]
    assert "1M -> 1,001,472" in md and "episodes per evaluation: 10" in md
    with open(tmp_path / "out" / "budget_sr10.csv") as fh:
        got = list(csv.DictReader(fh))
    assert list(got[0]) == ["action_mode", "timesteps", "budget", "source", "task", "sr10_mean_pct", "sr10_std_pct",
                            "sr10_ci_low_pct", "sr10_ci_high_pct", "n_seeds", "eval_timesteps_min",
                            "eval_timesteps_max", "eval_episodes_min"]
    cell = next(r for r in got if (r["timesteps"], r["budget"], r["source"], r["task"]) ==
                ("1000000", "300000", "gt", "relocate_mug"))
    want = cell_stats([100 * sr10(301_056, s, "relocate_mug") for s in (0, 1, 2)])
    assert float(cell["sr10_mean_pct"]) == pytest.approx(want.mean, abs=5e-5)
    assert (float(cell["sr10_ci_low_pct"]), float(cell["sr10_ci_high_pct"])) == pytest.approx(
        (want.ci_low, want.ci_high), abs=5e-5)
    assert (cell["n_seeds"], cell["eval_timesteps_min"], cell["eval_episodes_min"]) == ("3", "301056", "10")
    one = next(r for r in got if r["source"] == "input" and r["task"] == "mean" and r["budget"] == "100000")
    assert (one["sr10_std_pct"], one["sr10_ci_low_pct"], one["n_seeds"]) == ("", "", "1")
    # regenerating gives the same tables
    budget_outputs(load_budget(*fixture), tmp_path / "again")
    for name in ("budget_sr10.md", "budget_sr10.csv", "budget_sr10.tex"):
        assert (tmp_path / "out" / name).read_bytes() == (tmp_path / "again" / name).read_bytes()


def test_leaderboard_command_reads_the_evaluations_without_training(fixture, tmp_path, capsys, monkeypatch):
    import dhoi_bench.rl as rl

    def no_training(*a, **k):
        raise AssertionError("the budget table must not train or evaluate")

    monkeypatch.setattr(rl, "train_policy", no_training)
    monkeypatch.setattr(rl, "evaluate_policy", no_training)
    results, runs = fixture
    assert main(["leaderboard", "--results", str(results), "--runs", str(runs), "--out", str(tmp_path / "out"),
                 "--budgets", "300000", "100000"]) == 0
    out = capsys.readouterr().out
    assert "budget_sr10.md" in out and "1 of 10 runs have no periodic evaluations" in out
    rows = _md_rows(tmp_path / "out" / "budget_sr10.md")
    assert ("gt", "100k") in rows and ("gt", "300k") in rows and ("gt", "1M") not in rows


def test_without_run_directories_no_budget_table(fixture, tmp_path, capsys):
    results, _ = fixture
    assert main(["leaderboard", "--results", str(results), "--runs", str(tmp_path / "none"), "--out",
                 str(tmp_path / "out")]) == 0
    assert "no periodic evaluations under" in capsys.readouterr().out
    assert (tmp_path / "out" / "policy_sr10.md").is_file() and not list((tmp_path / "out").glob("budget_*"))


def test_a_bad_evaluations_file_writes_nothing(fixture, tmp_path, capsys):
    results, runs = fixture
    path = next(runs.rglob("evaluations.csv"))
    with open(path, "a") as f:
        f.write("409600,0.1,0.5,0.0,10\n")  # sr5 > sr10
    rc = main(["leaderboard", "--results", str(results), "--runs", str(runs), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and "evaluations.csv:" in err and "sr10 >= sr5" in err and "\n" == err[-1] and err.count("\n") == 1
    assert not (tmp_path / "out").exists()
    assert main(["leaderboard", "--results", str(results), "--runs", str(runs), "--out", str(tmp_path / "out"),
                 "--skip-bad-rows"]) == 0
    assert "skipped 1 unreadable periodic evaluation lines" in capsys.readouterr().out


def test_evaluations_file_schema(tmp_path):
    path = tmp_path / "evaluations.csv"
    path.write_text("timesteps,sr10,sr5,sr3\n2048,0.5,0.2,0.1\n4096,0.6,0.2,0.0\n")  # written before `episodes`
    df, skipped = read_evaluations(path)
    assert list(df["timesteps"]) == [2048, 4096] and df["episodes"].isna().all() and skipped == ()
    append_evaluation_row(path, {"timesteps": 6144, "sr10": 0.7, "sr5": 0.3, "sr3": 0.0, "episodes": 10})
    assert path.read_text().splitlines()[0] == ",".join(EVALUATION_COLUMNS)
    df, _ = read_evaluations(path)
    assert list(df["episodes"]) == [10, 10, 10]  # the run's episodes: fixed by its config hash
    append_evaluation_row(path, {"timesteps": 4096, "sr10": 0.9, "sr5": 0.3, "sr3": 0.0, "episodes": 10})
    df, _ = read_evaluations(path)  # a step evaluated again after a resume: the last line counts
    assert list(df["timesteps"]) == [2048, 4096, 6144] and df["sr10"].iloc[1] == 0.9
    (tmp_path / "other.csv").write_text("step,success\n1,0.5\n")
    with pytest.raises(FormatError, match="header"):
        read_evaluations(tmp_path / "other.csv")


@pytest.mark.parametrize("bad", [{"timesteps": 0}, {"timesteps": True}, {"episodes": 0}, {"episodes": 2.0},
                                 {"sr10": 1.5, "sr5": 0.1}, {"sr3": -0.1}, {"sr10": float("nan")}, {"sr5": 0.9}])
def test_invalid_evaluations_are_refused(tmp_path, bad):
    row = {"timesteps": 2048, "sr10": 0.5, "sr5": 0.2, "sr3": 0.0, "episodes": 10, **bad}
    with pytest.raises(ValidationError):
        validate_evaluation_row(row)
    with pytest.raises(ValidationError):
        append_evaluation_row(tmp_path / "e.csv", row)
    assert not (tmp_path / "e.csv").exists()


@pytest.mark.parametrize("kw", [{"budgets": ()}, {"budgets": (0,)}, {"budgets": (100_000, -5)}, {"slack": -1},
                                {"metric": "sr7"}])
def test_bad_budget_settings_are_refused(kw):
    with pytest.raises(ValidationError):
        BudgetConfig(**kw)
    assert BudgetConfig(budgets=(300, 100, 300)).budgets == (100, 300)


@pytest.mark.parametrize("argv, needle", [(["--budgets", "0"], "--budgets"),
                                          (["--budget-slack", "-1"], "--budget-slack"),
                                          (["--confidence", "1.5"], "--confidence"),
                                          (["--bootstrap-resamples", "5"], "--bootstrap-resamples")])
def test_bad_leaderboard_options_are_one_line_errors(tmp_path, capsys, argv, needle):
    assert main(["leaderboard", "--results", str(tmp_path), "--out", str(tmp_path / "out"), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dhoi-bench: error: ") and needle in err and err.count("\n") == 1


def test_evaluations_kept_beside_the_results_stand_in_for_a_removed_run_directory(fixture, tmp_path):
    import shutil

    from dhoi_bench.rl import keep_evaluations

    results, runs = fixture
    full = load_budget(results, runs, BudgetConfig((100_000, 300_000)))
    for row in csv.DictReader(open(results / "policy.csv")):
        row["seed"] = int(row["seed"])
        keep_evaluations(evaluations_path(runs, row), results / "policy.csv", row)  # no-op for the row without a run
    kept = sorted(p.relative_to(results).as_posix() for p in results.rglob("evaluations.csv"))
    assert len(kept) == 9 and all(p.startswith("evaluations/relocate_") for p in kept)
    shutil.rmtree(runs)
    again = load_budget(results, runs, BudgetConfig((100_000, 300_000)))
    assert again.frame.equals(full.frame) and len(again.missing) == len(full.missing) == 1
