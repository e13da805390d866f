"""PPO relocate policies on the `dhoi/Relocate-*` tasks, their evaluation, and the policy results table.

One *run* = one (task, trajectory source, seed, action mode, budget): SB3 PPO on a `DummyVecEnv` of training-mode
`RelocateEnv`s, then a deterministic evaluation over seeded evaluation-mode episodes giving SR@10/5/3, then one
row appended to the results CSV (`dhoi_bench.results.RESULT_COLUMNS`).

Trajectory sources (`SOURCE_DIRS`): `gt` = the task's built-in held-out reference (`make_task(name)` default);
`input`, `smoothing`, `dynamichoi` = the trajectory source directories `dhoi-bench reconstruct` writes (relative to
the working directory); anything else is taken as a trajectory source directory (or a RobotReference .npz).

Hyperparameters (`PpoSettings`), starting from ViViDex's GPU settings (32 envs x 128 steps, batch 256, 5 epochs,
lr 1e-5, gamma 0.95, lambda 0.95, clip 0.2, entropy 0.001, separate [256, 128] tanh MLPs, log-std -1.6, 60M-300M
steps). Changed for a budget of a few hundred thousand steps on two CPU cores:
- 8 envs x 256 steps (2,048 steps per update instead of 4,096): a DummyVecEnv of 4-8 envs with one torch thread
  is the fastest layout measured on 2 cores (SubprocVecEnv is slower); 256 steps per env keep whole episodes
  (~60-100 control steps) inside one rollout and give ~100 updates in 200k steps.
- lr 3e-4 instead of 1e-5: 1e-5 is tuned for 60M+ steps; at 200k steps (~100 updates x 5 epochs x 8 minibatches)
  it would move the policy very little (not measured here). 3e-4 is the usual PPO rate for MuJoCo budgets of
  1e5-1e6 steps; with it the approximate KL per update is ~0.03-0.05 (clip fraction ~0.3), high but stable, and
  relocate_mug/gt reaches SR@10 = 100 % on the periodic evaluation by 100k steps. No other rate was tried.
- Residual actions by default (the env's default): zero action = follow the reference, which is what makes a few
  hundred thousand steps enough (see shared/reference/relocate_tasks.md). SB3's orthogonal init with gain 0.01 on
  the action head already puts the initial action mean at ~0, i.e. at the reference pose (ViViDex's warm start).
- Everything else as ViViDex (batch 256, 5 epochs, gamma 0.95, lambda 0.95, clip 0.2, entropy 0.001, nets,
  log-std -1.6).

Default budget: `RlConfig.timesteps` = 200,000, so that `dhoi-bench rl --task relocate_mug` ends in under
10 minutes on 2 cores even when another job shares them. Measured (relocate_mug, gt, residual, these settings):
~1,000 PPO steps/s at best and 520-790 steps/s with the cores shared (load average 3-8); the 300k-step default
first tried took 605 s in all (SR@10/5/3 = 97/94/92 % over 100 episodes; periodic SR@10 = 100 % from 100k steps
on), i.e. over the limit under contention. 200k steps: ~230 s alone at ~880 steps/s, ~450 s at the ~450 steps/s
each of two runs sharing the cores; plus ~10 s for the final 100-episode evaluation.

Evaluation: episode i (0-based) is reset with seed `EVAL_SEED + i`, the same episodes for every run, source and
training seed, so rows are comparable; the policy acts deterministically (the Gaussian mean). Periodic evaluations
during training use a disjoint seed block (`PERIODIC_EVAL_SEED`) so that they never look at the scored episodes.

Run directory `OUT/<task>/<source label>/seed<S>-<config hash>`: `checkpoint.zip` (written to a temporary file,
then `os.replace`d), `state.json` (accumulated wall time), `logs/<segment>/progress.csv` (and TensorBoard event files
when tensorboard is installed), `evaluations.csv` (the periodic evaluations: one line per evaluation with the
environment steps so far, SR@10/5/3 and the episodes, `dhoi_bench.results.EVALUATION_COLUMNS`; read by
`dhoi_bench.budget` for success against budget), `eval.mp4` with `--video`. The periodic evaluation runs at the end of
the first rollout at or after each multiple of `eval_every` (51,200, 100,352, 151,552, 200,704 steps with the
defaults), over 100 episodes (about 10 s each), so that a budget point of the success-against-budget table is as
precise as the final score.
`--resume` rebuilds the model from the run's settings and reads only the checkpoint's JSON counters and weights
(`load_checkpoint`): nothing in a checkpoint is unpickled, so a tampered one cannot run code.
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from dhoi_bench.configs import RlConfig
from dhoi_bench.core.errors import FormatError, MissingFileError, ValidationError
from dhoi_bench.core.trajectory import atomic_write_bytes
from dhoi_bench.results import append_evaluation_row, append_result_row

SOURCE_DIRS: dict[str, Path | None] = {
    "gt": None,  # the task's built-in held-out reference
    "input": Path("runs/reconstruct/input"),
    "smoothing": Path("runs/reconstruct/smoothing"),
    "dynamichoi": Path("runs/reconstruct/dynamichoi"),
}
EVAL_SEED = 1_000_000
PERIODIC_EVAL_SEED = 2_000_000
VIDEO_EPISODES = 2


@dataclass(frozen=True)
class PpoSettings:
    """PPO and run-loop settings (see the module docstring for why each differs from ViViDex).

    Attributes:
        n_envs: DummyVecEnv size; n_steps: rollout steps per env and update; batch_size: minibatch size.
        eval_every: periodic evaluation every this many env steps (0 = off), over `eval_episodes` episodes.
        checkpoint_every: atomic checkpoint every this many env steps (and always at the end).
        torch_threads: torch intra-op threads (1 measured fastest on 2 cores).
    """

    n_envs: int = 8
    n_steps: int = 256
    batch_size: int = 256
    n_epochs: int = 5
    learning_rate: float = 3e-4
    gamma: float = 0.95
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.001
    net_arch: tuple[int, ...] = (256, 128)
    log_std_init: float = -1.6
    eval_every: int = 50_000
    eval_episodes: int = 100
    checkpoint_every: int = 25_000
    torch_threads: int = 1

    def __post_init__(self) -> None:
        for name in ("n_envs", "n_steps", "batch_size", "n_epochs", "learning_rate", "checkpoint_every",
                     "torch_threads", "eval_episodes"):
            if getattr(self, name) <= 0:
                raise ValidationError(f"PpoSettings.{name}: got {getattr(self, name)}, expected a positive value")
        if self.eval_every < 0:
            raise ValidationError(f"PpoSettings.eval_every: got {self.eval_every}, expected >= 0 (0 = off)")
        if self.batch_size > self.n_envs * self.n_steps:
            raise ValidationError(f"PpoSettings.batch_size {self.batch_size} exceeds the rollout size "
                                  f"{self.n_envs} x {self.n_steps}")


# ------------------------------------------------------------------------------------------------ sources
def resolve_source(source: str) -> Path | None:
    """The reference source `make_task` gets for `source` (None = built-in); raises MissingFileError if absent."""
    if source in SOURCE_DIRS:
        path = SOURCE_DIRS[source]
        if path is None:
            return None
        if not path.is_dir():
            raise MissingFileError(f"--source {source}: {path} not found (relative to {Path.cwd()}); produce it with "
                                   "`dhoi-bench reconstruct` (it writes runs/reconstruct/{input,smoothing,dynamichoi}) "
                                   "or pass a trajectory source directory")
        return path
    path = Path(source)
    if not path.exists():
        raise MissingFileError(f"--source {source}: neither one of {', '.join(SOURCE_DIRS)} nor an existing trajectory "
                               "source directory / RobotReference .npz")
    return path


def source_label(source: str) -> str:
    """Short filesystem-safe name of a source (the known names, else the directory name)."""
    if source in SOURCE_DIRS:
        return source
    name = Path(source).name or "source"
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def make_env(task: str, source: Path | None, action_mode: str, training: bool, render: bool = False):
    """One `RelocateEnv` of `task` (training or evaluation mode)."""
    from dhoi_bench.envs import RelocateConfig, make_task

    return make_task(task, source=source, config=RelocateConfig(action_mode=action_mode, training=training),
                     render_mode="rgb_array" if render else None)


# ---------------------------------------------------------------------------------------------- identity
def config_hash(cfg: RlConfig, hp: PpoSettings = PpoSettings()) -> str:
    """12 hex digits identifying what a run computes (task, source, seed, mode, budget, evaluation, PPO settings,
    how its reference is built: the retargeting config with its pipeline version, and the refinement; the
    training env's version; and, for a source other than the built-in clip, the content it is built from:
    `envs.tasks.source_fingerprint`, the selected clip's id and file hash, so a regenerated source reruns).
    Raises MissingFileError when the source does not exist."""
    from dhoi_bench.envs.refine import RefineConfig
    from dhoi_bench.envs.relocate import TRAINING_ENV_VERSION
    from dhoi_bench.envs.tasks import refine_key, source_fingerprint
    from dhoi_bench.retarget.reference import RetargetConfig

    key = {"task": cfg.task, "source": cfg.source, "seed": cfg.seed, "action_mode": cfg.action_mode,
           "timesteps": cfg.timesteps, "eval_episodes": cfg.eval_episodes, "ppo": asdict(hp),
           "reference": [RetargetConfig().hash(), refine_key(RefineConfig())], "env": TRAINING_ENV_VERSION}
    content = source_fingerprint(cfg.task, resolve_source(cfg.source))
    if content is not None:  # absent for the built-in clip, whose rows keep their hashes
        key["source_content"] = content
    return hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:12]


def run_dir(cfg: RlConfig, hp: PpoSettings = PpoSettings()) -> Path:
    return Path(cfg.out) / cfg.task / source_label(cfg.source) / f"seed{cfg.seed}-{config_hash(cfg, hp)}"


def git_commit() -> str:
    """`git rev-parse HEAD` of the checkout holding this file, or "unknown"."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


# -------------------------------------------------------------------------------------------- evaluation
def evaluate_policy(
    predict: Callable[[np.ndarray], np.ndarray], task: str, source: Path | None, action_mode: str, episodes: int,
    seed0: int = EVAL_SEED, video: Path | None = None,
) -> dict[str, Any]:
    """Roll out `episodes` evaluation-mode episodes (episode i reset with seed `seed0 + i`).

    Args:
        predict: obs (146,) -> action (30,), e.g. `lambda o: model.predict(o, deterministic=True)[0]`.
        video: write the first `VIDEO_EPISODES` episodes to this mp4 (skipped with a message when no renderer or
            encoder is available).
    Returns:
        {"sr10", "sr5", "sr3": success fractions at the final step, "object_to_goal": (episodes,) [m],
         "video": path written or None}.
    """
    frames: list[np.ndarray] | None = [] if video is not None else None
    env = make_env(task, source, action_mode, training=False, render=video is not None)
    dist = np.empty(episodes)
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed0 + i)
            done, info = False, {}
            while not done:
                obs, _, term, trunc, info = env.step(predict(obs))
                done = term or trunc
                if frames is not None and i < VIDEO_EPISODES:
                    frames = _grab(env, frames)
            dist[i] = info["object_to_goal"]
    finally:
        env.close()
    written = _write_video(video, frames) if video is not None and frames else None
    return {"sr10": float(np.mean(dist < 0.10)), "sr5": float(np.mean(dist < 0.05)),
            "sr3": float(np.mean(dist < 0.03)), "object_to_goal": dist, "video": written}


def _grab(env, frames: list) -> list | None:
    from dhoi_bench.core.errors import NotAvailableError

    try:
        frames.append(env.render())
        return frames
    except NotAvailableError as exc:
        print(f"--video: skipped, {exc}")
        return None


def _write_video(path: Path, frames: list[np.ndarray]) -> Path | None:
    try:
        import imageio.v2 as imageio

        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.tmp.mp4")
        with imageio.get_writer(tmp, fps=40, format="FFMPEG") as w:  # type: ignore[arg-type]
            for f in frames:
                w.append_data(f)
        os.replace(tmp, path)
        return path
    except Exception as exc:  # noqa: BLE001 - no imageio, no ffmpeg backend, codec errors
        print(f"--video: skipped, no mp4 encoder available ({exc!r}); `pip install imageio imageio-ffmpeg`")
        return None


# ------------------------------------------------------------------------------------------ training loop
def _callbacks(cfg: RlConfig, hp: PpoSettings, rdir: Path, source: Path | None, wall0: float, t_start: float):
    from stable_baselines3.common.callbacks import BaseCallback

    class RunLoop(BaseCallback):
        """Progress bar, atomic checkpoints and periodic evaluations, checked after each rollout."""

        def _on_training_start(self) -> None:
            self._bar = None
            if cfg.progress:
                from tqdm import tqdm

                self._bar = tqdm(total=cfg.timesteps, initial=min(self.num_timesteps, cfg.timesteps),
                                 desc=f"ppo {cfg.task}/{source_label(cfg.source)}/seed{cfg.seed}", unit="step")
            self._last_ckpt = self._last_eval = self.num_timesteps

        def _on_step(self) -> bool:
            if self._bar is not None:
                self._bar.update(min(self.training_env.num_envs, max(0, cfg.timesteps - self._bar.n)))
            return True

        def _on_rollout_end(self) -> None:
            n = self.num_timesteps
            if hp.eval_every and n // hp.eval_every > self._last_eval // hp.eval_every:
                self._last_eval = n
                res = evaluate_policy(lambda o: self.model.predict(o, deterministic=True)[0], cfg.task, source,
                                      cfg.action_mode, hp.eval_episodes, PERIODIC_EVAL_SEED)
                for k in ("sr10", "sr5", "sr3"):
                    self.logger.record(f"eval/{k}", res[k])
                append_evaluation_row(rdir / "evaluations.csv", {"timesteps": n, "episodes": hp.eval_episodes,
                                                                 **{k: res[k] for k in ("sr10", "sr5", "sr3")}})
            if n // hp.checkpoint_every > self._last_ckpt // hp.checkpoint_every:
                self._last_ckpt = n
                save_checkpoint(self.model, rdir, wall0 + time.perf_counter() - t_start)

        def _on_training_end(self) -> None:
            if self._bar is not None:
                self._bar.close()

    return RunLoop()


def save_checkpoint(model, rdir: Path, wall_time_s: float) -> Path:
    """Save `model` to `rdir/checkpoint.zip` atomically (temporary file, then os.replace), with state.json."""
    rdir.mkdir(parents=True, exist_ok=True)
    tmp = rdir / f".checkpoint.{os.getpid()}.tmp.zip"
    model.save(tmp)
    os.replace(tmp, rdir / "checkpoint.zip")
    state = json.dumps({"num_timesteps": int(model.num_timesteps), "wall_time_s": wall_time_s}, sort_keys=True)
    atomic_write_bytes(rdir / "state.json", lambda f: f.write(state.encode()))
    return rdir / "checkpoint.zip"


def new_model(venv, cfg: RlConfig, hp: PpoSettings):
    """A fresh SB3 PPO of this run's settings on `venv` (seeded with `cfg.seed`)."""
    import torch
    from stable_baselines3 import PPO

    arch = list(hp.net_arch)
    return PPO("MlpPolicy", venv, n_steps=hp.n_steps, batch_size=hp.batch_size, n_epochs=hp.n_epochs,
               learning_rate=hp.learning_rate, gamma=hp.gamma, gae_lambda=hp.gae_lambda, clip_range=hp.clip_range,
               ent_coef=hp.ent_coef, seed=cfg.seed, device="cpu", verbose=0,
               policy_kwargs=dict(net_arch=dict(pi=arch, vf=arch), activation_fn=torch.nn.Tanh,
                                  log_std_init=hp.log_std_init))


# plain-JSON entries of the checkpoint's `data` that must equal the fresh model's (a checkpoint of another run)
_CHECKED = ("seed", "n_envs", "n_steps", "batch_size", "n_epochs", "learning_rate", "gamma", "gae_lambda",
            "ent_coef", "vf_coef", "max_grad_norm", "use_sde", "normalize_advantage", "clip_range_vf", "target_kl")
# plain-JSON counters copied into the model (the rest of its state is rebuilt or reset, see load_checkpoint)
_RESTORED = ("num_timesteps", "_n_updates", "_episode_num")


def load_checkpoint(model, path: Path) -> None:
    """Put the training state of the SB3 checkpoint `path` into `model` (a `new_model` of the same run) in place.

    Nothing in the file is unpickled, so nothing in it can run: the zip's `data` entry is parsed as JSON and its
    cloudpickled fields (`{":serialized:": ...}`: policy class and kwargs, spaces, schedules, `_last_obs`,
    the episode-info buffers) are never decoded; `policy.pth` and `policy.optimizer.pth` are read with
    `torch.load(weights_only=True)`, which refuses any pickled global other than tensors and plain containers;
    other members (`pytorch_variables.pth`, empty for PPO; the version and system-info texts) are not read.

    Restored: the policy weights (both MLPs, the value head, the log-std), the Adam state (moments, step counts),
    `num_timesteps`, `_n_updates`, `_episode_num`. Not restored, with why results do not change:
    - settings (spaces, network, schedules, PPO coefficients): `model` was built from the run's own
      configuration, which the run directory's config hash names; the plain-JSON coefficients are compared
      with the checkpoint's (`FormatError` when they differ) and the weights' shapes must match exactly.
    - `_last_obs`, `_last_episode_starts`: SB3's own `PPO.load` drops them too (`force_reset`), so `learn`
      resets the envs; the random generators are not in a checkpoint at all and both paths reseed them with
      the run's seed when the model is built -- the continuation is the one `PPO.load` gave.
    - learning-rate / clip schedules: constants here, and SB3 recomputes the progress from `num_timesteps` and
      the budget before each update.
    - `ep_info_buffer` (the last 100 episodes' return/length): only feeds the `rollout/ep_*_mean` log lines,
      which after a resume average the episodes finished since then.
    - VecNormalize statistics: `rl` does not normalise (no `_vec_normalize_env`).

    Raises:
        FormatError: not a readable SB3 checkpoint, a refused pickle in a `.pth` member, settings or shapes
            that are not this run's.
    """
    import io
    import pickle
    import re
    import zipfile

    import torch

    path = Path(path)
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
            raw = {name: z.read(f"{name}.pth") for name in ("policy", "policy.optimizer")}
    except Exception as exc:  # noqa: BLE001 - not a zip, missing members, not JSON
        raise FormatError(f"{path}: not a readable stable-baselines3 checkpoint ({type(exc).__name__}: {exc}); "
                          "delete it to start the run afresh") from exc
    params = {}
    for name, blob in raw.items():
        try:
            params[name] = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as exc:  # a global torch's weights_only unpickler does not allow
            found = re.search(r"Unsupported global: (.*?)(?: was not an allowed global|$)", str(exc), re.M)
            what = found.group(1) if found else str(exc).splitlines()[0]
            raise FormatError(f"{path}: {name}.pth holds a pickled global that is not a tensor ({what}); nothing in "
                              "the checkpoint was run. Delete it to start the run afresh") from None
        except Exception as exc:  # noqa: BLE001 - a corrupt member
            raise FormatError(f"{path}: {name}.pth is not a torch file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(data, dict):
        raise FormatError(f"{path}: its `data` entry is {type(data).__name__}, expected a JSON object")
    for key in _RESTORED:
        if not isinstance(data.get(key), int) or isinstance(data[key], bool) or data[key] < 0:
            raise FormatError(f"{path}: `data.{key}` is {data.get(key)!r}, expected an integer >= 0")
    differ = [f"{k} {data[k]!r} != {getattr(model, k)!r}" for k in _CHECKED
              if k in data and data[k] != getattr(model, k)]
    if differ:
        raise FormatError(f"{path}: a checkpoint of other settings ({', '.join(differ)}); resume only in the run "
                          "directory that wrote it")
    try:
        model.set_parameters(params, exact_match=True, device="cpu")
    except Exception as exc:  # noqa: BLE001 - shape / key mismatches of another network
        raise FormatError(f"{path}: weights of another network ({type(exc).__name__}: {exc})") from exc
    for key in _RESTORED:
        setattr(model, key, data[key])


def _make_model(venv, cfg: RlConfig, hp: PpoSettings, rdir: Path):
    model = new_model(venv, cfg, hp)
    ckpt = rdir / "checkpoint.zip"
    if cfg.resume and ckpt.is_file():
        print(f"resuming from {ckpt}")
        load_checkpoint(model, ckpt)
    return model


def _logger(rdir: Path, segment: int):
    from stable_baselines3.common.logger import configure

    formats = ["csv"]
    try:
        import tensorboard  # noqa: F401

        formats.append("tensorboard")
    except ImportError:
        pass
    return configure(str(rdir / "logs" / f"from{segment:09d}"), formats)


def train_policy(cfg: RlConfig, hp: PpoSettings = PpoSettings(), results: Path | None = None) -> dict[str, Any]:
    """Train (or resume) one run, evaluate it, append its row to `results` (default `cfg.results`); return the row.

    The row's `timesteps` is the requested budget (the run's identity); `timesteps_run` the environment steps PPO
    actually took (whole rollouts of `n_envs * n_steps`, so at least the budget)."""
    import torch
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(hp.torch_threads)
    source = resolve_source(cfg.source)
    rdir = run_dir(cfg, hp)
    rdir.mkdir(parents=True, exist_ok=True)
    state_path = rdir / "state.json"
    wall0 = json.loads(state_path.read_text())["wall_time_s"] if cfg.resume and state_path.is_file() else 0.0
    t_start = time.perf_counter()
    venv = DummyVecEnv([lambda: Monitor(make_env(cfg.task, source, cfg.action_mode, training=True))] * hp.n_envs)
    model = _make_model(venv, cfg, hp, rdir)
    remaining = cfg.timesteps - model.num_timesteps
    if remaining > 0:
        model.set_logger(_logger(rdir, model.num_timesteps))
        model.learn(remaining, callback=_callbacks(cfg, hp, rdir, source, wall0, t_start),
                    reset_num_timesteps=False)
        save_checkpoint(model, rdir, wall0 + time.perf_counter() - t_start)
    venv.close()
    res = evaluate_policy(lambda o: model.predict(o, deterministic=True)[0], cfg.task, source, cfg.action_mode,
                          cfg.eval_episodes, EVAL_SEED, rdir / "eval.mp4" if cfg.video else None)
    row = {"task": cfg.task, "source": cfg.source, "seed": cfg.seed, "action_mode": cfg.action_mode,
           "timesteps": cfg.timesteps, "timesteps_run": int(model.num_timesteps), "wall_time_s": wall0 + time.perf_counter() - t_start, "commit": git_commit(),
           "config_hash": config_hash(cfg, hp), "sr10": res["sr10"], "sr5": res["sr5"], "sr3": res["sr3"],
           "eval_episodes": cfg.eval_episodes}
    results = Path(results) if results is not None else Path(cfg.results)
    append_result_row(results, row)
    keep_evaluations(rdir / "evaluations.csv", results, row)
    return row


def keep_evaluations(path: Path, results: Path, row: dict[str, Any]) -> None:
    """Copy a finished run's periodic evaluations (`path`) beside its results CSV, to
    `<results dir>/evaluations/<task>/<source label>/seed<S>-<config hash>/evaluations.csv` (the run directory's
    layout: `dhoi_bench.budget` reads it when the run directory is gone, e.g. in a fresh clone of committed rows)."""
    if path.is_file():
        data = path.read_bytes()
        dest = (results.parent / "evaluations" / row["task"] / source_label(row["source"])
                / f"seed{row['seed']}-{row['config_hash']}" / "evaluations.csv")
        atomic_write_bytes(dest, lambda f: f.write(data))
