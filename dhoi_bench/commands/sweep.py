"""`dhoi-bench sweep`: run a tasks x sources x seeds grid of rl runs (resumable; local or Ray), then print the
grid's SR@10 over seeds: mean ± std [95 % CI] per cell and the mean over tasks (`dhoi_bench.sweep.grid_cells`)."""
from __future__ import annotations

from dhoi_bench.configs import SweepConfig


def run(cfg: SweepConfig) -> int:
    """Run the pending grid points of `cfg` (see `dhoi_bench.sweep`), print one line per run and the grid's table."""
    from dhoi_bench.stats import format_cell
    from dhoi_bench.sweep import grid_cells, run_sweep
    from dhoi_bench.tables import markdown_table

    report = run_sweep(cfg)
    for row in report.ran:
        print(f"{row['task']} source={row['source']} seed={row['seed']}: SR@10 {100 * row['sr10']:.1f}% "
              f"SR@5 {100 * row['sr5']:.1f}% SR@3 {100 * row['sr3']:.1f}%")
    print(f"sweep: {len(report.ran)} runs done, {len(report.skipped)} skipped (rows already in {cfg.results})")
    g = grid_cells(cfg)
    if g is not None:
        print(f"\nSR@10 [%] over seeds, mean ± std [95 % CI] ((n=1): one seed, no spread); "
              f"`dhoi-bench leaderboard --results {cfg.results.parent}` writes the tables\n")
        header = ["source"] + [t.removeprefix("relocate_") for t in g["tasks"]] + ["mean"]
        print(markdown_table(header, [[s] + [format_cell(g["cells"].get((s, t))) for t in g["tasks"] + ["mean"]]
                                      for s in g["sources"]]), end="")
    return 0
