"""`dhoi-bench leaderboard`: rebuild every leaderboard table from the stored results (see `dhoi_bench.leaderboard`)."""
from __future__ import annotations

from dhoi_bench.configs import LeaderboardConfig


def run(cfg: LeaderboardConfig) -> int:
    """Write the reconstruction and policy tables (markdown, CSV, LaTeX) and the plot under `cfg.out`."""
    from dhoi_bench.leaderboard import build_leaderboard

    for path in build_leaderboard(cfg.results, cfg.out, cfg.skip_bad_rows):
        print(f"wrote {path}")
    return 0
