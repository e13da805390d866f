"""Benchmark: does the downstream score fall as the reconstruction error grows? (issue 13, item 1)

The ground-truth clip of each relocate task (`envs.tasks.synth_clip`) is degraded by one controlled error at a
time, at five levels, before the reference is built as the suite builds every reference (`envs.tasks.retarget_clip`,
then the physics-aware refinement `envs.tasks.refine_task_reference`, whose 5 mm shift must not absorb the
errors):

| axis | error | levels |
|---|---|---|
| offset | smooth random drift of the hand relative to the object (hand translation; RMS norm = level) | 0-40 mm |
| jitter | independent per-frame hand translation noise (RMS norm = level) | 0-10 mm |
| object | smooth object pose error: translation (RMS norm = level) and rotation (RMS angle = level) | 0-20 mm, 0-15 deg |
| fingers | smooth per-joint rotation error of the 15 finger joints (RMS angle = level, random axes) | 0-15 deg |

"Smooth" is a cubic spline through independent Gaussian knots every `KNOT_S` seconds, scaled so that its RMS over
the clip is exactly the level (so the level is the error's size, whatever the draw). For each level this reports
the degraded clips' reconstruction metrics against the ground truth (hand MPJPE [mm] in the world frame, the
hand-object offset error [mm], object ADD-S [mm], means over the clip and tasks) and open-loop replay SR@10 [%]
(zero residual action, `--episodes` evaluation episodes as `benchmarks/bench_replay.py`) on every task, averaged
over `--draws` independent draws, with a 95 % bootstrap interval of the mean over tasks (draws resampled within
each task, `dhoi_bench.stats.mean_over_tasks_stats`). Each axis is checked for monotonicity within the intervals:
no level's mean above the interval's upper end of any smaller level.

`--ppo` also trains PPO (`dhoi-bench rl` settings, the default budget unless `--ppo-timesteps`) along the offset
axis on `--ppo-tasks` with `--ppo-seeds` seeds (~5 min per run on a free core), `--ppo-workers` runs at a time.
The degraded references are saved under `--ppo-out` (`refs/<task>-offset<level>mm-<content hash>.npz`) and each
run appends its row to `--ppo-results` (default `--ppo-out/policy.csv`) as `dhoi-bench sweep` does, so an
interrupted benchmark resumes: finished runs are skipped, an unfinished one continues from its checkpoint. The
committed PPO rows are `leaderboards/results/dose_response/policy.csv` (pass it as `--ppo-results` to reuse
them; a row is matched by its config hash, which names the reference by content, so a changed reference trains
again; not directly under leaderboards/results, whose CSVs are the policy grid's). The
unperturbed level's reference is the ground-truth reference itself (checked by content), so it trains as the `gt`
source; with `--ppo-gt-out` naming the policy grid's run directory its runs are the grid's `gt` runs and their rows
are reused (`--ppo-gt-results leaderboards/results/policy.csv`: the committed grid's rows). The PPO runs train in
spawned processes while the replay part runs in the main one (with 2 cores and 2 workers: about 95 min in all for
the default 32 runs, 8 of them the grid's). `--replay-from` an earlier `dose_response_synth.csv` of this script
takes its metrics and replay columns instead of recomputing them (the table says at which commit they were
computed), so that adding the PPO column does not rerun the ~70 core-minutes of replay. The committed table, from
the committed rows (no training):

    .venv/bin/python benchmarks/bench_dose_response.py --ppo --ppo-gt-out runs/grid3 \
        --ppo-gt-results leaderboards/results/policy.csv --ppo-results leaderboards/results/dose_response/policy.csv \
        --replay-from leaderboards/dose_response_synth.csv

    .venv/bin/python benchmarks/bench_dose_response.py [--draws 3] [--episodes 10] [--ppo [--ppo-workers 2]]

Writes `leaderboards/dose_response_synth.{md,csv,png}`.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import dataclasses
import io
import tempfile
import warnings
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

warnings.filterwarnings("ignore", message=".*reward functions were updated.*")

from dhoi_bench.configs import RlConfig  # noqa: E402
from dhoi_bench.core.files import atomic_write_bytes  # noqa: E402
from dhoi_bench.envs.tasks import TASKS, refine_task_reference, retarget_clip, synth_clip  # noqa: E402
from dhoi_bench.rl import evaluate_policy, git_commit  # noqa: E402
from dhoi_bench.stats import mean_over_tasks_stats  # noqa: E402

KNOT_S = 1.0
AXES: dict[str, tuple[float, ...]] = {
    "offset": (0.0, 10.0, 20.0, 30.0, 40.0),      # mm
    "jitter": (0.0, 2.5, 5.0, 7.5, 10.0),         # mm
    "object": (0.0, 5.0, 10.0, 15.0, 20.0),       # mm; the rotation is 0.75 deg per mm (0-15 deg)
    "fingers": (0.0, 3.75, 7.5, 11.25, 15.0),     # deg
}
UNITS = {"offset": "mm", "jitter": "mm", "object": "mm / deg", "fingers": "deg"}
OBJECT_DEG_PER_MM = 0.75


def smooth_noise(rng: np.random.Generator, T: int, fps: float, dims: int, rms: float) -> np.ndarray:
    """(T, dims) cubic spline through Gaussian knots every KNOT_S s, scaled to RMS vector norm `rms`."""
    n = max(2, int(np.ceil(T / fps / KNOT_S)) + 1)
    knots = np.linspace(0, T - 1, n)
    x = CubicSpline(knots, rng.normal(size=(n, dims)))(np.arange(T))
    norm = np.sqrt(np.mean(np.sum(x ** 2, axis=1)))
    return x * (rms / max(norm, 1e-12))


def degrade(traj, axis: str, level: float, rng: np.random.Generator):
    """`traj` (world-frame HOITrajectory) with one error of `axis` at `level` (module docstring)."""
    T, fps = traj.num_frames, traj.fps
    if level == 0:
        return traj
    if axis == "offset":
        return dataclasses.replace(traj, hand_trans=traj.hand_trans + 1e-3 * smooth_noise(rng, T, fps, 3, level))
    if axis == "jitter":
        e = rng.normal(size=(T, 3))
        e *= level / np.sqrt(np.mean(np.sum(e ** 2, axis=1)))
        return dataclasses.replace(traj, hand_trans=traj.hand_trans + 1e-3 * e)
    if axis == "object":
        dt = 1e-3 * smooth_noise(rng, T, fps, 3, level)
        dR = Rotation.from_rotvec(smooth_noise(rng, T, fps, 3, np.radians(OBJECT_DEG_PER_MM * level))).as_matrix()
        return dataclasses.replace(traj, obj_rotmat=dR @ traj.obj_rotmat, obj_trans=traj.obj_trans + dt)
    if axis == "fingers":
        rot = traj.hand_rotmats.copy()
        e = smooth_noise(rng, T, fps, 45, np.radians(level) * np.sqrt(15)).reshape(T, 15, 3)  # RMS per joint = level
        rot[:, 1:] = Rotation.from_rotvec(e.reshape(-1, 3)).as_matrix().reshape(T, 15, 3, 3) @ rot[:, 1:]
        return dataclasses.replace(traj, hand_rotmats=rot)
    raise ValueError(axis)


def clip_metrics(layer, model_points: np.ndarray, deg, gt) -> dict[str, float]:
    """Mean hand MPJPE, hand-object offset error and ADD-S [mm] of a degraded clip against its ground truth."""
    from dhoi_bench.core.eval.evaluate import hand_outputs
    from dhoi_bench.core.eval.metrics import adds_per_frame, hand_object_offset_error_per_frame

    jp, _ = hand_outputs(layer, deg)
    jg, _ = hand_outputs(layer, gt)
    return {"mpjpe_mm": 1e3 * float(np.mean(np.linalg.norm(jp - jg, axis=-1))),
            "ho_offset_mm": 1e3 * float(np.mean(hand_object_offset_error_per_frame(jp[:, 0], deg.obj_trans, jg[:, 0], gt.obj_trans))),
            "adds_mm": 1e3 * float(np.mean(adds_per_frame(deg.obj_rotmat, deg.obj_trans, gt.obj_rotmat, gt.obj_trans, model_points)))}


def replay_sr10(task: str, ref, episodes: int, tmp: Path) -> float:
    path = tmp / f"{task}.npz"
    ref.save(path)
    return 100 * float(evaluate_policy(lambda obs: np.zeros(30), task, path, "residual", episodes)["sr10"])


def reference_digest(ref) -> str:
    """10 hex digits of a reference's content (what a policy trains on)."""
    digest = hashlib.sha256()
    for name in ("robot_qpos", "robot_keypoints", "object_pose", "contact"):
        digest.update(np.ascontiguousarray(getattr(ref, name), dtype=np.float64).tobytes())
    digest.update(f"{ref.pregrasp_step} {ref.fps}".encode())
    return digest.hexdigest()[:10]


def ppo_runs(task: str, level: float, ref, seeds: int, ppo_out: Path, timesteps: int = 200_000,
             gt_ref=None, gt_out: Path | None = None, results: Path | None = None,
             gt_results: Path | None = None) -> list:
    """The `dhoi-bench rl` configs of the PPO runs of one (task, offset level): the reference saved under
    `ppo_out/refs`, named by its content so that a changed reference never reuses another's rows.

    A reference with the content of `gt_ref` (the task's ground-truth reference, `envs.tasks.load_reference`) is
    trained as the `gt` source instead, in `gt_out` (default `ppo_out/rl`) with its results CSV `gt_out/policy.csv`:
    these are the very runs of the policy grid's `gt` cells, whose rows a grid in `gt_out` already has (or
    `gt_results`, e.g. the committed `leaderboards/results/policy.csv`). The other runs append their rows to
    `results` (default `ppo_out/policy.csv`)."""
    if gt_ref is not None and reference_digest(ref) == reference_digest(gt_ref):
        out = gt_out if gt_out is not None else ppo_out / "rl"
        gt_results = gt_results if gt_results is not None else (gt_out if gt_out is not None else ppo_out) / "policy.csv"
        return [RlConfig(task=task, source="gt", seed=s, timesteps=timesteps, out=out, results=gt_results,
                         progress=False) for s in range(seeds)]
    path = ppo_out / "refs" / f"{task}-offset{level:g}mm-{reference_digest(ref)}.npz"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        ref.save(path)
    return [RlConfig(task=task, source=str(path), seed=s, timesteps=timesteps, out=ppo_out / "rl",
                     results=results if results is not None else ppo_out / "policy.csv", progress=False)
            for s in range(seeds)]


def run_ppo(runs: list, workers: int, pool: bool = False) -> dict[str, float]:
    """Train the runs without a row in their results file (resumable, as `dhoi-bench sweep`); {config hash: SR@10 %}
    of all of them, read back from their results files. `workers` runs at a time, in spawned processes when
    `workers > 1` or `pool` (so that the caller's thread keeps its core, e.g. for the replay part)."""
    from dhoi_bench.results import read_results
    from dhoi_bench.rl import config_hash, train_policy

    files = list(dict.fromkeys(Path(r.results) for r in runs))
    done = {r["config_hash"] for f in files for r in read_results(f).rows}
    todo = [r for r in runs if config_hash(r) not in done]
    print(f"PPO: {len(todo)} runs to do, {len(runs) - len(todo)} already in {', '.join(map(str, files))}", flush=True)
    if (workers > 1 or pool) and todo:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(workers, len(todo)), mp_context=mp.get_context("spawn")) as ex:
            for row in ex.map(train_policy, todo):
                print(f"PPO: {row['task']} {Path(row['source']).name} seed {row['seed']}: SR@10 {row['sr10']:.2f}",
                      flush=True)
    else:
        for run in todo:
            train_policy(run)
    rows = {r["config_hash"]: 100 * float(r["sr10"]) for f in files for r in read_results(f).rows}
    return {config_hash(r): rows[config_hash(r)] for r in runs}


def interval(per_task: list[list[float]]) -> dict[str, float]:
    """Mean over tasks and its 95 % bootstrap interval (draws or seeds resampled within each task)."""
    cell = mean_over_tasks_stats(per_task)
    return {"mean": cell.mean, "ci_low": np.nan if cell.ci_low is None else cell.ci_low,
            "ci_high": np.nan if cell.ci_high is None else cell.ci_high}


def monotone_within_ci(rows: list[dict], key: str) -> tuple[bool, list[str]]:
    """Whether no level's mean of `key` lies above the upper interval end of a smaller level (rows of one axis in
    level order), and the pairs that break it."""
    breaks = [f"{b['level']:g} > {a['level']:g}" for i, a in enumerate(rows) for b in rows[i + 1:]
              if np.isfinite(b.get(key, np.nan)) and b[key] > a[f"{key}_ci_high"] + 1e-9]
    return not breaks, breaks


def plot(rows: list[dict], out: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("bench_dose_response: matplotlib is not installed; no plot")
        return
    axes_run = list(dict.fromkeys(r["axis"] for r in rows))
    fig, axes = plt.subplots(1, len(axes_run), figsize=(4 * len(axes_run), 3.2), squeeze=False)
    for ax, axis in zip(axes[0], axes_run):
        rs = [r for r in rows if r["axis"] == axis]
        lv = [r["level"] for r in rs]
        for key, style, label in (("replay_sr10", "o-", "open-loop replay"), ("ppo_sr10", "s--", "PPO")):
            y = np.array([r.get(key, np.nan) for r in rs])
            if not np.isfinite(y).any():
                continue
            lo = np.array([r.get(f"{key}_ci_low", np.nan) for r in rs])
            hi = np.array([r.get(f"{key}_ci_high", np.nan) for r in rs])
            ax.plot(lv, y, style, label=label)
            ax.fill_between(lv, lo, hi, alpha=0.2)
        ax.set_xlabel(f"{axis} error [{UNITS[axis]}]")
        ax.set_ylabel("SR@10 [%] (mean over tasks, 95 % CI)")
        ax.set_ylim(-5, 105)
        ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})
    plt.close(fig)
    atomic_write_bytes(out / "dose_response_synth.png", lambda f: f.write(buf.getvalue()))


def read_replay_rows(path: Path, tasks: list[str], axes: list[str]) -> list[dict]:
    """The reconstruction and replay rows of an earlier `dose_response_synth.csv` of this script (`--replay-from`),
    for `axes` in the script's level order, without its PPO columns. Their commit is the CSV's `replay_commit`
    column or, for a file written before it existed, the `Commit <hash>` of the .md beside it.

    Raises SystemExit naming what is missing when the file lacks a task's column or an (axis, level) row."""
    with open(path, newline="") as f:
        found = list(csv.DictReader(f))
    need = [f"replay_{t.removeprefix('relocate_')}" for t in tasks]
    if not found or (missing := [c for c in need if c not in found[0]]):
        raise SystemExit(f"--replay-from {path}: no rows or no column for {missing or need} (rerun without "
                         "--replay-from to compute the replay part)")
    commit = None
    if "replay_commit" not in found[0]:
        md = path.with_suffix(".md")
        words = md.read_text().split() if md.is_file() else []
        commit = next((w.rstrip(";") for a, w in zip(words, words[1:]) if a == "Commit"), "unknown")
    by_key = {(r["axis"], float(r["level"])): r for r in found}
    rows = []
    for axis in axes:
        for level in AXES[axis]:
            r = by_key.get((axis, level))
            if r is None:
                raise SystemExit(f"--replay-from {path}: no row for {axis} {level:g}; rerun without --replay-from")
            keep = {k: v for k, v in r.items() if not k.startswith("ppo_") and v != ""}
            rows.append({k: (v if k in ("axis", "replay_commit") else float(v)) for k, v in keep.items()}
                        | ({"replay_commit": commit} if commit else {}))
    return rows


def reference(task: str, clip):
    """The task's reference of a (degraded) clip as the suite builds it: retargeted, then refined."""
    return refine_task_reference(task, retarget_clip(task, clip))[0]


def main() -> None:
    import trimesh

    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.world.objects import load_object

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=list(TASKS))
    ap.add_argument("--axes", nargs="+", default=list(AXES), choices=list(AXES))
    ap.add_argument("--draws", type=int, default=3, help="independent error draws per (task, level) (>= 2 for an interval)")
    ap.add_argument("--episodes", type=int, default=10, help="replay evaluation episodes per draw")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ppo", action="store_true", help="also train PPO along the offset axis (long)")
    ap.add_argument("--ppo-tasks", nargs="+", default=["relocate_mug", "relocate_sugar_box", "relocate_mustard_bottle",
                                                       "relocate_potted_meat_can"])
    ap.add_argument("--ppo-seeds", type=int, default=2)
    ap.add_argument("--ppo-levels", nargs="+", type=float, default=[0.0, 10.0, 20.0, 40.0])
    ap.add_argument("--ppo-workers", type=int, default=1, help="PPO runs at a time (one core each)")
    ap.add_argument("--ppo-timesteps", type=int, default=RlConfig().timesteps, help="PPO budget per run")
    ap.add_argument("--ppo-out", type=Path, default=Path("runs/dose_response_ppo"),
                    help="degraded references, run directories and the PPO results CSV (resumable)")
    ap.add_argument("--ppo-results", type=Path, default=None,
                    help="the PPO results CSV (default --ppo-out/policy.csv; leaderboards/results/dose_response/policy.csv "
                         "holds the committed rows)")
    ap.add_argument("--ppo-gt-results", type=Path, default=None,
                    help="the results CSV holding the gt runs' rows (default --ppo-gt-out/policy.csv; the committed "
                         "grid's rows are leaderboards/results/policy.csv)")
    ap.add_argument("--replay-from", type=Path, default=None,
                    help="take the reconstruction metrics and replay SR of an earlier dose_response_synth.csv of this "
                         "script (same --draws, --episodes, --seed) instead of recomputing them; only the PPO part runs")
    ap.add_argument("--ppo-gt-out", type=Path, default=None,
                    help="a policy grid's run directory (e.g. runs/grid3): the unperturbed level trains there as the "
                         "gt source, reusing the grid's gt rows of the same seeds (default: under --ppo-out)")
    ap.add_argument("--out", type=Path, default=Path("leaderboards"))
    args = ap.parse_args()
    if min(args.draws, args.episodes, args.ppo_seeds, args.ppo_workers, args.ppo_timesteps) < 1:
        ap.error("--draws, --episodes, --ppo-seeds, --ppo-workers and --ppo-timesteps must be >= 1")
    if args.ppo and "offset" not in args.axes:
        ap.error("--ppo trains along the offset axis: include offset in --axes")

    clips = {task: synth_clip(task) for task in args.tasks}
    layers = {side: ManoLayer(load_mano(None, side=side)).double() for side in {c.side for c in clips.values()}}
    points = {task: np.asarray(trimesh.sample.sample_surface(load_object(TASKS[task]), 2000, seed=0)[0])
              for task in args.tasks}
    ppo_sr: dict[str, float] = {}
    if args.ppo:  # planned first and trained in the background (spawned processes) while the replay part runs
        import threading

        from dhoi_bench.envs.tasks import load_reference
        from dhoi_bench.rl import config_hash

        levels = [lv for lv in AXES["offset"] if lv in args.ppo_levels]
        plan = {}
        for level in levels:
            for task in args.ppo_tasks:
                rng = np.random.default_rng([args.seed, 0, int(level * 100), list(TASKS).index(task), 0])
                plan[level, task] = ppo_runs(task, level, reference(task, degrade(synth_clip(task), "offset", level, rng)),
                                             args.ppo_seeds, args.ppo_out, args.ppo_timesteps,
                                             gt_ref=load_reference(task), gt_out=args.ppo_gt_out,
                                             results=args.ppo_results, gt_results=args.ppo_gt_results)
        ppo = threading.Thread(target=lambda: ppo_sr.update(
            run_ppo([r for runs in plan.values() for r in runs], args.ppo_workers, pool=True)))
        ppo.start()
    rows: list[dict] = [] if args.replay_from is None else read_replay_rows(args.replay_from, args.tasks, args.axes)
    base: dict | None = None
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        for axis in args.axes if args.replay_from is None else []:
            for level in AXES[axis]:
                if level == 0 and base is not None:
                    rows.append({**base, "axis": axis})
                    continue
                per_task: dict[str, list[float]] = {}
                mets = []
                for task in args.tasks:
                    vals = []
                    for d in range(args.draws if level else 1):
                        rng = np.random.default_rng([args.seed, list(AXES).index(axis), int(level * 100), list(TASKS).index(task), d])
                        deg = degrade(clips[task], axis, level, rng)
                        mets.append(clip_metrics(layers[deg.side], points[task], deg, clips[task]))
                        vals.append(replay_sr10(task, reference(task, deg), args.episodes, tmp))
                    per_task[task] = vals * (args.draws if not level else 1)  # level 0: every draw is the truth
                ci = interval(list(per_task.values()))
                row = {"axis": axis, "level": level, **{k: float(np.mean([m[k] for m in mets])) for k in mets[0]},
                       "replay_sr10": ci["mean"], "replay_sr10_ci_low": ci["ci_low"], "replay_sr10_ci_high": ci["ci_high"],
                       **{f"replay_{t.removeprefix('relocate_')}": float(np.mean(v)) for t, v in per_task.items()},
                       "replay_commit": git_commit()[:7]}
                if level == 0:
                    base = {k: v for k, v in row.items() if k != "axis"}
                rows.append(row)
                print(f"{axis:8s} {level:6.2f}  MPJPE {row['mpjpe_mm']:6.1f}  offset {row['ho_offset_mm']:6.1f}  "
                      f"ADD-S {row['adds_mm']:6.1f}  replay SR@10 {row['replay_sr10']:5.1f} "
                      f"[{row['replay_sr10_ci_low']:5.1f}, {row['replay_sr10_ci_high']:5.1f}]  "
                      + " ".join(f"{np.mean(v):4.0f}" for v in per_task.values()), flush=True)
    if args.ppo:
        ppo.join()
        if len(ppo_sr) != sum(len(runs) for runs in plan.values()):
            raise SystemExit("bench_dose_response: the PPO part failed (see above); rerun to resume it")
        for row in rows:
            if row["axis"] == "offset" and row["level"] in levels:
                ci = interval([[ppo_sr[config_hash(r)] for r in plan[row["level"], t]] for t in args.ppo_tasks])
                row.update(ppo_sr10=ci["mean"], ppo_sr10_ci_low=ci["ci_low"], ppo_sr10_ci_high=ci["ci_high"])

    short = [t.removeprefix("relocate_") for t in args.tasks]
    default = ap.parse_args([])
    ppo_flags = "" if not args.ppo else " --ppo" + "".join(
        f" --{name.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
        for name in ("ppo_tasks", "ppo_seeds", "ppo_levels", "ppo_timesteps", "ppo_results", "ppo_gt_results")
        if (v := getattr(args, name)) != getattr(default, name))
    if args.tasks != default.tasks:
        ppo_flags += " --tasks " + " ".join(args.tasks)
    fmt_ci = lambda r, k: (f"{r[k]:.1f} [{r[k + '_ci_low']:.1f}, {r[k + '_ci_high']:.1f}]"  # noqa: E731
                           if k in r and np.isfinite(r[k + "_ci_low"]) else (f"{r[k]:.1f}" if k in r else ""))
    lines = ["# Dose-response of the downstream score (generated by `benchmarks/bench_dose_response.py`, do not edit)", "",
             f"Commit {git_commit()[:7]}; `.venv/bin/python benchmarks/bench_dose_response.py --draws {args.draws} "
             f"--episodes {args.episodes}{ppo_flags}"
             f"{'' if list(args.axes) == list(AXES) else ' --axes ' + ' '.join(args.axes)}"
             f"{'' if args.replay_from is None else ' --replay-from ' + str(args.replay_from)}`"
             + ("" if args.replay_from is None else
                f" (the metrics and replay columns computed at commit "
                f"{', '.join(sorted({str(r.get('replay_commit')) for r in rows}))} and read back from that file)")
             + ". The ground-truth clip of "
             "each task degraded by one error at a time (see the script's docstring), retargeted, refined "
             "(`envs.refine`) and replayed open loop (zero residual, "
             f"{args.episodes} evaluation episodes, {args.draws} draws per level). Metrics against the "
             "ground truth, means over frames and tasks [mm]; SR@10 [%], mean over tasks with its 95 % bootstrap "
             "interval (draws resampled within each task); per task the mean over draws."
             + (f" PPO: {args.ppo_seeds} seeds on {', '.join(t.removeprefix('relocate_') for t in args.ppo_tasks)} at "
                f"{args.ppo_timesteps} steps, interval over seeds within each task." if args.ppo else ""), "",
             "| axis | level | MPJPE | H-O offset | ADD-S | replay SR@10 (mean) | " + " | ".join(short)
             + (" | PPO SR@10 |" if args.ppo else " |"),
             "|---|---:|---:|---:|---:|---:|" + "---:|" * len(short) + ("---:|" if args.ppo else "")]
    for r in rows:
        lines.append(f"| {r['axis']} | {r['level']:g} {UNITS[r['axis']].split(' ')[0]} | {r['mpjpe_mm']:.1f} | {r['ho_offset_mm']:.1f} | "
                     f"{r['adds_mm']:.1f} | {fmt_ci(r, 'replay_sr10')} | "
                     + " | ".join(f"{r[f'replay_{s}']:.0f}" for s in short)
                     + (f" | {fmt_ci(r, 'ppo_sr10')} |" if args.ppo else " |"))
    lines += ["", "Monotone within the intervals (no level's mean above the upper end of a smaller level's interval):", ""]
    for axis in args.axes:
        for key, name in (("replay_sr10", "replay"), ("ppo_sr10", "PPO")):
            rs = [r for r in rows if r["axis"] == axis and key in r]
            if len(rs) > 1:
                ok, breaks = monotone_within_ci(rs, key)
                drop = rs[0][key] - rs[-1][key]
                lines.append(f"- {axis}, {name}: {'yes' if ok else 'no (' + ', '.join(breaks) + ')'}; "
                             f"largest level {drop:.1f} points below the truth")
    text = "\n".join(lines) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out / "dose_response_synth.md", lambda f: f.write(text.encode()))
    buf = io.StringIO()
    fields = list(dict.fromkeys(k for r in rows for k in r))
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    w.writerows({k: (f"{v:.2f}" if isinstance(v, float) else v) for k, v in r.items()} for r in rows)
    atomic_write_bytes(args.out / "dose_response_synth.csv", lambda f: f.write(buf.getvalue().encode()))
    plot(rows, args.out)
    print(text)


if __name__ == "__main__":
    main()
