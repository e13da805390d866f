"""`dhoi-bench sweep`: run a tasks x sources x seeds grid of rl runs (resumable; local or Ray)."""
from __future__ import annotations

from dhoi_bench.configs import SweepConfig


def run(cfg: SweepConfig) -> int:
    """Run the pending grid points of `cfg` (see `dhoi_bench.sweep`) and print one line per run."""
    from dhoi_bench.sweep import run_sweep

    report = run_sweep(cfg)
    for row in report.ran:
        print(f"{row['task']} source={row['source']} seed={row['seed']}: SR@10 {100 * row['sr10']:.1f}% "
              f"SR@5 {100 * row['sr5']:.1f}% SR@3 {100 * row['sr3']:.1f}%")
    print(f"sweep: {len(report.ran)} runs done, {len(report.skipped)} skipped (rows already in {cfg.results})")
    return 0
