"""The pure parts of `benchmarks/plot_recon_vs_success.py`: policy means from a results file and the rank
correlations over the variants that have a success value. Loaded from its path (not a package)."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.stats import spearmanr

from dhoi_bench.results import append_result_row


@pytest.fixture(scope="module")
def rvs(repo_script):
    with repo_script("benchmarks/plot_recon_vs_success.py") as mod:
        yield mod


def _row(task, source, seed, sr10, timesteps=200_000, mode="residual"):
    return {"task": task, "source": source, "seed": seed, "action_mode": mode, "timesteps": timesteps,
            "timesteps_run": timesteps, "wall_time_s": 1.0, "commit": "c" * 40, "config_hash": f"{hash((task, source, seed, timesteps, mode)) & 0xffffffffffff:012x}",
            "sr10": sr10, "sr5": 0.0, "sr3": 0.0, "eval_episodes": 100}


def test_policy_means_average_seeds_per_task_at_the_default_budget(rvs, tmp_path):
    path = tmp_path / "policy.csv"
    for r in (_row("relocate_mug", "gt", 0, 1.0), _row("relocate_mug", "gt", 1, 0.5),
              _row("relocate_mug", "input", 0, 0.25), _row("relocate_mug", "input", 1, 0.9, timesteps=50_000),
              _row("relocate_mug", "input", 2, 0.9, mode="absolute")):
        append_result_row(path, r)
    assert rvs.policy_means(path) == {"gt": {"relocate_mug": 75.0}, "input": {"relocate_mug": 25.0}}


def test_correlations_use_only_the_variants_with_that_success(rvs):
    v = pd.DataFrame({"ho_offset_mm": [0.0, 10.0, 20.0, 40.0], "mpjpe_mm": [0.0, 5.0, 1.0, 9.0],
                      "replay_sr10": [100.0, 70.0, 80.0, 10.0], "ppo_sr10": [100.0, np.nan, 60.0, 0.0]})
    rho = rvs.correlations(v)
    assert rho["replay_sr10", "ho_offset_mm"] == (pytest.approx(spearmanr(v.ho_offset_mm, v.replay_sr10).statistic), 4)
    assert rho["ppo_sr10", "ho_offset_mm"] == (pytest.approx(-1.0), 3)
    assert rho["ppo_sr10", "mpjpe_mm"][0] == pytest.approx(spearmanr([0.0, 1.0, 9.0], [100.0, 60.0, 0.0]).statistic)
    short = rvs.correlations(v.iloc[:2])
    assert np.isnan(short["ppo_sr10", "ho_offset_mm"][0]) and short["ppo_sr10", "ho_offset_mm"][1] == 1
