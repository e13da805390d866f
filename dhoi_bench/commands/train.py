"""`dhoi-bench train`: train the DynamicHOI refinement network (the work is `dhoi_bench.training`)."""
from __future__ import annotations

from pathlib import Path

from dhoi_bench.configs import TrainConfig


def run(cfg: TrainConfig) -> int:
    from dhoi_bench.training import run_training

    result = run_training(cfg)
    if result["rank"] == 0:
        last = result["history"][-1] if result["history"] else None
        msg = f"trained to step {result['step']} on {result['clips']} clips / {result['windows']} windows"
        if last:
            msg += f"; last loss {last['loss']:.4f} (L_diff {last['l_diff']:.4f})"
        print(f"{msg}; checkpoint {Path(cfg.out) / 'checkpoint.pt'}")
    return 0
