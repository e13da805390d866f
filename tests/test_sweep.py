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
