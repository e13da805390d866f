"""Sweeps: a 2-run grid runs locally, is skipped when rerun (resumable), and runs under a local Ray instance."""
from __future__ import annotations

import pytest

from dhoi_bench.configs import SweepConfig
from dhoi_bench.results import read_results
from dhoi_bench.rl import PpoSettings
from dhoi_bench.sweep import grid, run_sweep

TINY = PpoSettings(n_envs=1, n_steps=64, batch_size=64, n_epochs=1, eval_every=0, checkpoint_every=64)


def _cfg(tmp_path, **kw) -> SweepConfig:
    return SweepConfig(**{"tasks": ("relocate_mug",), "sources": ("gt",), "seeds": (0, 1), "timesteps": 64,
                          "eval_episodes": 1, "out": tmp_path / "runs", "results": tmp_path / "policy.csv", **kw})


def test_grid_order():
    cfg = SweepConfig(tasks=("relocate_mug", "relocate_sugar_box"), sources=("gt", "input"), seeds=(0, 1))
    assert [(r.task, r.source, r.seed) for r in grid(cfg)][:3] == [
        ("relocate_mug", "gt", 0), ("relocate_mug", "gt", 1), ("relocate_mug", "input", 0)]
    assert len(grid(cfg)) == 8


def test_local_sweep_runs_the_grid_and_resumes(tmp_path):
    cfg = _cfg(tmp_path)
    report = run_sweep(cfg, TINY)
    assert [r["seed"] for r in report.ran] == [0, 1] and report.skipped == ()
    rows = read_results(cfg.results).rows
    assert sorted(r["seed"] for r in rows) == [0, 1]
    again = run_sweep(cfg, TINY)
    assert again.ran == () and len(again.skipped) == 2
    assert len(read_results(cfg.results).rows) == 2


def test_local_process_pool(tmp_path):
    cfg = _cfg(tmp_path, workers=2)
    report = run_sweep(cfg, TINY)
    assert [r["seed"] for r in report.ran] == [0, 1]
    assert sorted(r["seed"] for r in read_results(cfg.results).rows) == [0, 1]


def test_ray_sweep(tmp_path):
    ray = pytest.importorskip("ray", reason="Ray is the optional extra (pip install 'dhoi-bench[ray]')")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        cfg = _cfg(tmp_path, ray_address="auto")
        report = run_sweep(cfg, TINY)
        assert sorted(r["seed"] for r in report.ran) == [0, 1]
        assert sorted(r["seed"] for r in read_results(cfg.results).rows) == [0, 1]
    finally:
        ray.shutdown()


def test_ray_missing_is_a_clear_error(tmp_path, monkeypatch):
    import sys

    from dhoi_bench.core.errors import NotAvailableError

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(NotAvailableError, match="pip install"):
        run_sweep(_cfg(tmp_path, ray_address="auto"), TINY)


def test_bad_grid_fails_before_any_run(tmp_path):
    from dhoi_bench.core.errors import MissingFileError, ValidationError

    with pytest.raises(ValidationError, match="unknown tasks"):
        run_sweep(_cfg(tmp_path, tasks=("relocate_mug", "relocate_piano")), TINY)
    with pytest.raises(MissingFileError, match="nowhere"):
        run_sweep(_cfg(tmp_path, sources=("gt", str(tmp_path / "nowhere"))), TINY)
    assert not (tmp_path / "policy.csv").exists()


# ------------------------------------------------------------------------ seeds and spread (no training)
def _fake_training(monkeypatch, calls: list):
    """Replace training by a row written at once: SR@10 = 0.1 * (seed + 1) on every task."""
    import dhoi_bench.sweep as sweep
    from dhoi_bench.results import append_result_row
    from dhoi_bench.rl import config_hash

    def train(run, hp):
        calls.append((run.task, run.source, run.seed))
        v = 0.1 * (run.seed + 1)
        row = {"task": run.task, "source": run.source, "seed": run.seed, "action_mode": run.action_mode,
               "timesteps": run.timesteps, "timesteps_run": run.timesteps, "wall_time_s": 0.0, "commit": "c" * 40,
               "config_hash": config_hash(run, hp), "sr10": v, "sr5": v, "sr3": v, "eval_episodes": run.eval_episodes}
        append_result_row(run.results, row)
        return row

    monkeypatch.setattr(sweep, "train_policy", train)


def test_default_grid_has_three_seeds():
    assert SweepConfig().seeds == (0, 1, 2)


def test_resumed_sweep_with_more_seeds_adds_only_the_new_rows(tmp_path, monkeypatch):
    calls: list = []
    _fake_training(monkeypatch, calls)
    first = run_sweep(_cfg(tmp_path, seeds=(0,), tasks=("relocate_mug", "relocate_sugar_box")))
    assert len(first.ran) == 2 and first.skipped == ()
    more = run_sweep(_cfg(tmp_path, seeds=(0, 1, 2), tasks=("relocate_mug", "relocate_sugar_box")))
    assert [(r["task"], r["seed"]) for r in more.ran] == [("relocate_mug", 1), ("relocate_mug", 2),
                                                          ("relocate_sugar_box", 1), ("relocate_sugar_box", 2)]
    assert len(more.skipped) == 2
    rows = read_results(tmp_path / "policy.csv").rows
    keys = sorted((r["task"], r["seed"]) for r in rows)
    assert keys == sorted((t, s) for t in ("relocate_mug", "relocate_sugar_box") for s in (0, 1, 2))  # no duplicate
    assert len(calls) == 6


def test_sweep_aggregates_its_grid_over_seeds(tmp_path, monkeypatch, capsys):
    """The grid's cells come from its own rows (config hashes), with mean, std and the bootstrap CI."""
    from dhoi_bench.commands.sweep import run
    from dhoi_bench.stats import cell_stats, format_cell, mean_over_tasks_stats
    from dhoi_bench.sweep import grid_cells

    _fake_training(monkeypatch, [])
    cfg = _cfg(tmp_path, seeds=(0, 1, 2), tasks=("relocate_mug", "relocate_sugar_box"))
    run_sweep(_cfg(tmp_path, seeds=(0, 1, 2), timesteps=128))  # another budget in the same file: not this grid
    assert grid_cells(cfg) is None
    assert run(cfg) == 0
    g = grid_cells(cfg)
    per_seed = [10.0, 20.0, 30.0]
    assert g["cells"][("gt", "relocate_mug")] == cell_stats(per_seed)
    assert g["cells"][("gt", "mean")] == mean_over_tasks_stats([per_seed, per_seed])
    c = g["cells"][("gt", "relocate_mug")]
    assert (round(c.mean, 9), round(c.std, 9), c.n_seeds, c.ci_low, c.ci_high) == (20.0, 10.0, 3, 10.0, 30.0)
    out = capsys.readouterr().out
    assert f"| gt | {format_cell(c)} | {format_cell(c)} | {format_cell(g['cells'][('gt', 'mean')])} |" in out
    assert "20.0 ± 10.0 [10.0, 30.0]" in out
