"""Grids of `dhoi-bench rl` runs: tasks x sources x seeds, locally or on a Ray cluster.

Every run appends its own row to the shared results CSV (under a file lock, `dhoi_bench.results.append_result_row`),
so a sweep is resumable: a grid point whose config hash (`dhoi_bench.rl.config_hash`) already has a row is
skipped, and an interrupted run resumes from its run directory's checkpoint.

When it has run, the sweep reads back the rows of its grid (config hashes of its points, whichever sweep wrote
them) and aggregates SR@10 over the seeds of each (task, source) cell and over tasks (`grid_cells`): mean, sample
std and a 95 % percentile-bootstrap interval, computed as the leaderboard does (`dhoi_bench.stats`).

Local: sequential by default; `workers > 1` runs a process pool (spawned processes, one torch thread each). On two
cores two concurrent runs each go at about half speed, so a pool only pays off on bigger machines.
Ray (`ray_address`, the optional extra `pip install dhoi-bench[ray]`): one task per run with `num_cpus=1`; every
node must see the same working tree and results file (a shared file system) since rows are appended by the
workers; each worker changes to the driver's working directory first, so relative paths mean the same. When Ray
is already initialised in this process (e.g. `ray.init(num_cpus=2)`), that instance is used.
"""
from __future__ import annotations

import itertools
import os
from dataclasses import dataclass
from typing import Any

from dhoi_bench.configs import RlConfig, SweepConfig
from dhoi_bench.core.errors import NotAvailableError
from dhoi_bench.leaderboard import aggregate_policy
from dhoi_bench.results import read_results
from dhoi_bench.rl import PpoSettings, config_hash, resolve_source, train_policy
from dhoi_bench.stats import BootstrapConfig


@dataclass(frozen=True)
class SweepReport:
    """What a sweep did: rows of the runs it ran (in grid order) and the config hashes it skipped."""

    ran: tuple[dict[str, Any], ...]
    skipped: tuple[str, ...]


def grid(cfg: SweepConfig) -> list[RlConfig]:
    """The run configs of the grid, ordered task-major, then source, then seed."""
    points = dict.fromkeys(itertools.product(cfg.tasks, cfg.sources, cfg.seeds))  # repeated values run once
    return [RlConfig(task=t, source=s, seed=seed, timesteps=cfg.timesteps, eval_episodes=cfg.eval_episodes,
                     action_mode=cfg.action_mode, out=cfg.out, results=cfg.results, progress=False)
            for t, s, seed in points]


def pending(cfg: SweepConfig, hp: PpoSettings = PpoSettings()) -> tuple[list[RlConfig], list[str]]:
    """(runs without a results row, config hashes of those that have one)."""
    done = {r["config_hash"] for r in read_results(cfg.results).rows}
    todo, skipped = [], []
    for run in grid(cfg):
        h = config_hash(run, hp)
        if h in done:
            skipped.append(h)
        else:
            todo.append(run)
    return todo, skipped


def grid_cells(cfg: SweepConfig, hp: PpoSettings = PpoSettings(), metric: str = "sr10",
               boot: BootstrapConfig = BootstrapConfig()) -> dict[str, Any] | None:
    """{"tasks", "sources", "cells": {(source, task | "mean"): CellStats}} of `metric` [%] over the seeds of the
    grid's rows in `cfg.results` (the rows whose config hash is a point of the grid; the last row of a run
    wins), as `dhoi_bench.leaderboard.aggregate_policy` computes them; None when the grid has no row yet."""
    hashes = {config_hash(run, hp) for run in grid(cfg)}
    rows = [r for r in read_results(cfg.results).rows if r["config_hash"] in hashes]
    agg = aggregate_policy(rows, metric, boot)
    return agg.get((cfg.action_mode, cfg.timesteps))


def _run_one(run: RlConfig, hp: PpoSettings, cwd: str | None = None) -> dict[str, Any]:
    if cwd is not None and os.path.isdir(cwd):
        os.chdir(cwd)  # relative paths (runs/rl, leaderboards/results, runs/reconstruct/*) as on the driver
    return train_policy(run, hp)


def run_sweep(cfg: SweepConfig, hp: PpoSettings = PpoSettings()) -> SweepReport:
    """Run every pending grid point (see the module docstring); return what ran and what was skipped."""
    for source in cfg.sources:  # fail before the first run, not in the middle of the grid
        resolve_source(source)
    todo, skipped = pending(cfg, hp)
    print(f"sweep: {len(todo)} runs to do, {len(skipped)} already in {cfg.results}")
    if not todo:
        return SweepReport((), tuple(skipped))
    if cfg.ray_address is not None:
        rows = _run_ray(cfg.ray_address, todo, hp)
    elif cfg.workers > 1 and len(todo) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(cfg.workers, len(todo)), mp_context=mp.get_context("spawn")) as pool:
            rows = list(pool.map(_run_one, todo, [hp] * len(todo)))
    else:
        rows = []
        for i, run in enumerate(todo):
            print(f"sweep: run {i + 1}/{len(todo)}: {run.task} source={run.source} seed={run.seed}")
            rows.append(_run_one(run, hp))
    return SweepReport(tuple(rows), tuple(skipped))


def _run_ray(address: str, todo: list[RlConfig], hp: PpoSettings) -> list[dict[str, Any]]:
    try:
        import ray
    except ImportError as exc:
        raise NotAvailableError("--ray-address needs Ray, the optional extra: `pip install 'dhoi-bench[ray]'` "
                                "(or `pip install ray`); omit --ray-address to run locally") from exc
    if not ray.is_initialized():
        ray.init(address=address)
    remote = ray.remote(num_cpus=1)(_run_one)
    return list(ray.get([remote.remote(run, hp, os.getcwd()) for run in todo]))
