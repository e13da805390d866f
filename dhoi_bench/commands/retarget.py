"""`dhoi-bench retarget`: every clip of a trajectory source onto the Adroit hand (one RobotReference .npz each).

Prints each clip's realizability report and refuses (no file written, exit 2) a reference outside the documented
limits (`dhoi_bench.retarget.realizability.LIMITS`) unless `--allow-unrealizable`.
"""
from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from dhoi_bench.configs import RetargetConfig


def run(cfg: RetargetConfig) -> int:
    """Retarget `cfg.source` into `cfg.out/<clip_id>.npz`; clips already there are skipped (resumable)."""
    from dhoi_bench.core.errors import ValidationError
    from dhoi_bench.core.trajectory import load_source
    from dhoi_bench.core.world.objects import load_object
    from dhoi_bench.retarget import RetargetConfig as IKRetargetConfig
    from dhoi_bench.retarget import retarget_hoi_trajectory
    from dhoi_bench.retarget.realizability import LIMITS

    source = load_source(cfg.source)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = [c for c in source.clip_ids if not (out / f"{c}.npz").is_file()]
    print(f"retargeting {len(todo)} of {len(source)} clips of source '{source.name}' into {out}")
    rows, refused = [], []
    for clip_id in tqdm(todo, desc="retarget", unit="clip"):
        traj = source.load(clip_id)
        ref = retarget_hoi_trajectory(traj, load_object(traj.object_name), IKRetargetConfig(), source=source.name)
        r = ref.realizability
        bad = [] if r is None else r.violations()
        rows.append(f"| {clip_id} | {r.tip_error_median_mm:.1f} / {r.tip_error_max_mm:.1f} | "
                    f"{r.penetration_max_mm:.1f} | {r.coupling_violation_rad:.3f} | {r.tips_in_contact} | "
                    f"{', '.join(bad) or 'ok'} |" if r is not None else f"| {clip_id} | - | - | - | - | no report |")
        if bad and not cfg.allow_unrealizable:
            refused.append(f"{clip_id} ({', '.join(bad)})")
            continue
        ref.save(out / f"{clip_id}.npz")
    if rows:
        print("\n| clip | tip error median / max [mm] | penetration [mm] | coupling [rad] | tips in contact | limits |")
        print("|---|---:|---:|---:|---:|---|")
        print("\n".join(rows))
    if refused:
        limits = ", ".join(f"{k} {v:g}" for k, v in LIMITS.items())
        raise ValidationError(f"{len(refused)} of {len(todo)} references exceed the realizability limits ({limits}) "
                              f"and were not written: {'; '.join(refused[:3])}{' ...' if len(refused) > 3 else ''}; "
                              "pass --allow-unrealizable to write them anyway")
    return 0
