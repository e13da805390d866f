"""`dhoi-bench rl`: train one PPO relocate policy, evaluate it, append its results row (see `dhoi_bench.rl`)."""
from __future__ import annotations

import os
import sys

from dhoi_bench.configs import RlConfig


def run(cfg: RlConfig) -> int:
    """Train (resuming the run directory's checkpoint), evaluate over `cfg.eval_episodes` seeded episodes, print
    SR@10/5/3 and append the row to `cfg.results`."""
    if cfg.video and "mujoco" not in sys.modules:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; must precede `import mujoco`
    from dhoi_bench.rl import run_dir, train_policy

    row = train_policy(cfg)
    print(f"{cfg.task} source={cfg.source} seed={cfg.seed} {cfg.action_mode} {cfg.timesteps} steps: "
          f"SR@10 {100 * row['sr10']:.1f}%  SR@5 {100 * row['sr5']:.1f}%  SR@3 {100 * row['sr3']:.1f}%  "
          f"({row['eval_episodes']} episodes, {row['wall_time_s']:.0f} s)")
    print(f"run directory {run_dir(cfg)}; results row appended to {cfg.results}")
    return 0
