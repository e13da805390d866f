"""`dhoi-bench retarget`: every clip of a trajectory source onto the Adroit hand (one RobotReference .npz each)."""
from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from dhoi_bench.configs import RetargetConfig


def run(cfg: RetargetConfig) -> int:
    """Retarget `cfg.source` into `cfg.out/<clip_id>.npz`; clips already there are skipped (resumable)."""
    from dhoi_bench.core.world.objects import load_object
    from dhoi_bench.core.trajectory import load_source
    from dhoi_bench.retarget import RetargetConfig as IKRetargetConfig
    from dhoi_bench.retarget import retarget_hoi_trajectory

    source = load_source(cfg.source)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = [c for c in source.clip_ids if not (out / f"{c}.npz").is_file()]
    print(f"retargeting {len(todo)} of {len(source)} clips of source '{source.name}' into {out}")
    for clip_id in tqdm(todo, desc="retarget", unit="clip"):
        traj = source.load(clip_id)
        ref = retarget_hoi_trajectory(traj, load_object(traj.object_name), IKRetargetConfig(), source=source.name)
        ref.save(out / f"{clip_id}.npz")
    return 0
