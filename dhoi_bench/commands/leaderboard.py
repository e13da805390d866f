"""`dhoi-bench leaderboard`: rebuild every leaderboard table from the stored results (see `dhoi_bench.leaderboard`)
and, where the run directories hold periodic evaluations, success against budget (`dhoi_bench.budget`)."""
from __future__ import annotations

from dhoi_bench.configs import LeaderboardConfig


def run(cfg: LeaderboardConfig) -> int:
    """Write the reconstruction and policy tables (markdown, CSV, LaTeX), the plots and the budget table under
    `cfg.out`; every input is read (and refused when unreadable) before anything is written."""
    from dhoi_bench.budget import BudgetConfig, budget_outputs, load_budget
    from dhoi_bench.leaderboard import build_leaderboard
    from dhoi_bench.stats import BootstrapConfig

    boot = BootstrapConfig(cfg.bootstrap_resamples, cfg.confidence, cfg.bootstrap_seed)
    budget = load_budget(cfg.results, cfg.runs, BudgetConfig(cfg.budgets, cfg.budget_slack), cfg.skip_bad_rows)
    written = build_leaderboard(cfg.results, cfg.out, cfg.skip_bad_rows, boot)
    written += budget_outputs(budget, cfg.out, boot)
    for path in written:
        print(f"wrote {path}")
    return 0
