"""Typed, frozen configurations of every `dhoi-bench` command; the CLI is generated from these fields."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from dhoi_bench.core.errors import ValidationError

Side = Literal["right", "left"]
Dataset = Literal["synth", "dexycb", "ho3d", "hot3d"]


def _help(text: str, **kw):
    return field(metadata={"help": text}, **kw)


def _check_tasks(tasks: tuple[str, ...], option: str) -> None:
    from dhoi_bench.envs.tasks import TASK_NAMES

    unknown = [t for t in tasks if t not in TASK_NAMES]
    if unknown:
        what = f"unknown task {unknown[0]!r}" if len(tasks) == 1 else f"unknown tasks {unknown}"
        raise ValidationError(f"{option}: {what}; expected one of {', '.join(TASK_NAMES)}")


def _positive(name: str, value: float) -> None:
    if value <= 0:
        raise ValidationError(f"{name}: got {value}, expected a positive value")


@dataclass(frozen=True)
class HandInfoConfig:
    side: Side = _help("which hand", default="right")
    mano_path: Path | None = _help("a real MANO_RIGHT.pkl / MANO_LEFT.pkl; the bundled hand if omitted", default=None)


@dataclass(frozen=True)
class HandExportConfig:
    out: Path = _help("output pickle, e.g. DIR/mano/MANO_RIGHT.pkl")
    format: Literal["mano-pkl"] = _help("output format", default="mano-pkl")
    side: Side = _help("which hand", default="right")


SYNTH_ROOTS = {"dexycb": Path("data/synth"), "egocentric": Path("data/synth_ego")}


@dataclass(frozen=True)
class DataSynthConfig:
    """`dhoi-bench data synth`. A root records `identity()` and resumes only under the same one (workers may vary).

    camera: "dexycb" = the static DexYCB-like rig (`--cameras` cameras, DexYCB layout); "egocentric" = one
    head-mounted camera that moves with the head (`core/world/egocentric.py`), HOT3D-Clips layout
    (`core/data/hot3d_writer.py`). `out` left as None becomes `SYNTH_ROOTS[camera]`.
    """

    out: Path | None = _help("output dataset root, resumed when it exists (only with the configuration it was made "
                             "with); default data/synth, or data/synth_ego with --camera egocentric", default=None)
    camera: Literal["dexycb", "egocentric"] = _help(
        "dexycb: static DexYCB-like cameras, DexYCB layout; egocentric: one head-mounted camera moving with the "
        "head, HOT3D-Clips layout (read with --dataset hot3d)", default="dexycb")
    subjects: int = _help("number of subjects", default=10)
    sequences: int = _help("sequences per subject (>= 15 puts every object in the s0 test split)", default=15)
    seed: int = _help("random seed", default=0)
    cameras: int = _help("cameras per sequence (dexycb; egocentric has one)", default=2)
    width: int = _help("image width [px] (intrinsics scaled from 640x480; egocentric: from Aria RGB 1408x1408)",
                       default=320)
    height: int = _help("image height [px]", default=240)
    render: bool = _help("render color/seg/depth images", default=True)
    workers: int = _help("parallel worker processes (any number can resume a dataset)", default=2)

    def __post_init__(self) -> None:
        for name in ("subjects", "sequences", "cameras", "width", "height", "workers"):
            _positive(name, getattr(self, name))
        if self.camera not in SYNTH_ROOTS:
            raise ValidationError(f"--camera: got {self.camera!r}, expected one of {', '.join(SYNTH_ROOTS)}")
        if self.out is None:
            object.__setattr__(self, "out", SYNTH_ROOTS[self.camera])

    def identity(self) -> dict[str, int | bool | str]:
        """The fields that decide the files written, as ROOT/synth_config.json holds them: all but `out` and
        `workers`; the DexYCB rig's without `camera` (as before the egocentric camera existed), the egocentric
        one's with `camera` and without `cameras`."""
        names = ("subjects", "sequences", "seed", "cameras", "width", "height", "render")
        if self.camera == "dexycb":
            return {name: getattr(self, name) for name in names}
        return {"camera": self.camera, **{name: getattr(self, name) for name in names if name != "cameras"}}


@dataclass(frozen=True)
class DataEstimatesConfig:
    root: Path = _help("dataset root (DexYCB layout)")
    out: Path = _help("output trajectory source directory")
    profile: Literal["gt", "dexycb", "hot3d"] = _help("simulated estimator profile", default="dexycb")
    seed: int = _help("random seed", default=0)
    split: str = _help("DexYCB split (s0..s3)", default="s0")
    subset: Literal["train", "val", "test", "eval", "all"] = _help(
        "which clips of the split; eval = val and test, what `reconstruct --estimates` reads", default="eval")


@dataclass(frozen=True)
class DataFeaturesConfig:
    root: Path = _help("dataset root (DexYCB layout; a HOT3D-Clips clip directory with --dataset hot3d)")
    dataset: Literal["dexycb", "hot3d"] = _help("layout of --root: dexycb (also the built-in data) or hot3d "
                                                "(every clip `reconstruct --dataset hot3d` scores; --split and "
                                                "--subset do not apply)", default="dexycb")
    encoder: Literal["default", "dinov2"] = _help("visual encoder", default="default")
    checkpoint: Path | None = _help("encoder weights: DINOv2 ViT-S/14 state dict or torch hub dir (required for "
                                    "dinov2); other default-encoder weights (optional)", default=None)
    out: Path | None = _help("cache directory (ROOT/features if omitted)", default=None)
    split: str = _help("DexYCB split (s0..s3)", default="s0")
    subset: str = _help("subset of the split: train, val, test or all", default="all")
    device: str = _help("torch device", default="cpu")
    hand_keypoints: bool = _help("with the default encoder, also cache its hand-crop stage's 2D hand keypoints "
                                 "(OUT/hand_keypoints/)", default=True)


@dataclass(frozen=True)
class TrainConfig:
    root: Path | None = _help("dataset root, DexYCB layout (built-in data if omitted)", default=None)
    out: Path = _help("run directory", default=Path("runs/train"))
    features: Path | None = _help("visual feature cache of the dataset (`dhoi-bench data features`); visual "
                                  "grounding reads it, and is off when omitted", default=None)
    device: str = _help("torch device", default="cpu")
    seed: int = _help("random seed", default=0)
    split: str = _help("DexYCB split (s0..s3); training uses its train subset", default="s0")
    estimator_profile: str = _help("simulated estimator profile giving the estimates y", default="dexycb")
    max_clips: int | None = _help("use at most this many training clips (all if omitted)", default=None)
    estimate_seeds: int = _help("independent simulated estimates per training clip (augmentation)", default=4)
    window: int = _help("window length T [frames]", default=32)
    stride: int = _help("window stride [frames]", default=16)
    batch_size: int = _help("windows per batch (per process under DDP)", default=8)
    steps: int = _help("optimizer steps", default=2000)
    lr: float = _help("peak AdamW learning rate", default=3e-4)
    weight_decay: float = _help("AdamW weight decay", default=0.01)
    warmup: int = _help("linear warm-up steps before the cosine decay", default=100)
    grad_clip: float = _help("gradient-norm clipping threshold", default=1.0)
    ckpt_every: int = _help("checkpoint every this many steps (and at the end)", default=200)
    log_every: int = _help("CSV/TensorBoard log every this many steps", default=10)
    resume: bool = _help("resume from OUT/checkpoint.pt when it exists", default=True)
    progress: bool = _help("show a progress bar", default=True)
    lambda_dyn: float = _help("weight lambda_d of L_dyn (on 256 built-in training windows the input estimates "
                              "give L_diff 1.04, L_dyn 0.45, L_act 37: the defaults give the physics terms 0.45 "
                              "and 0.18 of L_diff there)", default=1.0)
    lambda_act: float = _help("weight lambda_a of L_act (see lambda_dyn)", default=5e-3)
    use_dyn: bool = _help("use the dynamics loss L_dyn (loss ablation)", default=True)
    dyn_penalty: Literal["charbonnier", "squared"] = _help(
        "L_dyn's penalty of the scaled errors: robust Charbonnier, or squared (the paper's form; ablation)",
        default="charbonnier")
    use_act: bool = _help("use the actuation loss L_act (loss ablation)", default=True)
    prior: Literal["student_t", "student_t_fixed_nu", "gaussian", "laplace", "cauchy"] = _help(
        "actuation prior family (distribution ablation)", default="student_t")
    prior_nu: float = _help("nu of the student_t_fixed_nu prior", default=4.0)
    act_prior_split: bool = _help(
        "fit the residual actuation prior separately on DoFs a gated contact force acts through and on the others "
        "(see fit_physics_stats in core/physics/physics_stats.py)", default=True)
    act_forces: Literal["truth", "prediction"] = _help(
        "the contact forces of L_act explain the ground-truth object wrench (about the GT centre of mass) or the "
        "prediction's own (the paper's literal form; ablation); see core/physics/physics_loss.py", default="truth")
    geometric: bool = _help("geometric encoding in mesh space (module ablation)", default=True)
    grounding: bool = _help("visual grounding (module ablation; needs features)", default=True)
    grounding_tokens: Literal["anchor", "mean"] = _help(
        "grounding features: one token per anchor, or their mean over the anchors (ablation)", default="anchor")
    hand_keypoints: bool = _help(
        "the hand anchor tokens also carry the default encoder's detected 2D hand keypoints (read from "
        "FEATURES/hand_keypoints, cached by `dhoi-bench data features`); needs --features", default=False)
    interaction: bool = _help("hand-object interaction attention (module ablation)", default=True)
    smooth_window: int = _help("Savitzky-Golay output filter of the network [frames, odd; 0 = off]; see "
                               "core/model/network.py", default=11)
    width: int = _help("token width", default=128)
    layers: int = _help("attention layers per stage", default=2)
    heads: int = _help("attention heads", default=4)
    diffusion_steps: int = _help("diffusion steps N", default=4)
    kappa: float = _help("diffusion noise magnitude kappa (state units, see core/model/diffusion.py)", default=0.25)
    step_sampling: Literal["eta", "uniform"] = _help(
        "training diffusion steps drawn in proportion to eta_n (the noisy steps) or uniformly", default="eta")

    def __post_init__(self) -> None:
        for name in ("window", "stride", "batch_size", "steps", "ckpt_every", "log_every", "width", "layers",
                     "heads", "diffusion_steps", "lr", "grad_clip", "kappa"):
            _positive(name, getattr(self, name))
        if self.warmup < 0 or self.lambda_dyn < 0 or self.lambda_act < 0:
            raise ValidationError("TrainConfig: warmup, lambda_dyn and lambda_act must be >= 0")


@dataclass(frozen=True)
class ReconstructConfig:
    dataset: Dataset = _help("dataset kind: synth / dexycb (DexYCB layout), ho3d (HO3D-v2 root), hot3d (a "
                             "directory of HOT3D-Clips clip-<ID>.tar)", default="synth")
    root: Path | None = _help("dataset root (built-in data if omitted; required for ho3d and hot3d)", default=None)
    split: str | None = _help("which clips are scored: DexYCB split s0..s3 (default s0; its test clips, val "
                              "tunes the smoothing window); HO3D-v2 train | evaluation (default evaluation; its "
                              "released evaluation split has no hand annotations); HOT3D: every clip under "
                              "--root (no split)", default=None)
    models: Path | None = _help("object meshes: HOT3D obj_<bop_id>.glb directory (default ROOT/../object_models_eval, "
                                "then ROOT/../object_models, then both inside ROOT); HO3D a root with "
                                "models/<ycb_name>/textured_simple.obj (default: the catalog's meshes)", default=None)
    estimates: Path | None = _help("trajectory source of framewise estimates", default=None)
    estimator_profile: str | None = _help("simulated estimator profile (default: hot3d for --dataset hot3d, else "
                                          "dexycb)", default=None)
    checkpoint: Path | None = _help("model checkpoint (the shipped one if omitted)", default=None)
    features: Path | None = _help("visual feature cache (`dhoi-bench data features`), needed by a checkpoint "
                                  "trained with grounding (ROOT/features if omitted)", default=None)
    sampler: Literal["posterior", "renoise", "mean"] = _help(
        "reverse-process sampler (core/model/diffusion.py): posterior (ResShift; seeded noise at every step), "
        "renoise (DIP-Hand), mean (the posterior sampler without noise: deterministic)", default="posterior")
    out: Path = _help("output directory", default=Path("runs/reconstruct"))
    json: Path | None = _help("also write the metrics as JSON here", default=None)

    def __post_init__(self) -> None:
        if self.split is not None:
            allowed = {"synth": ("s0", "s1", "s2", "s3"), "dexycb": ("s0", "s1", "s2", "s3"),
                       "ho3d": ("train", "evaluation"), "hot3d": ()}[self.dataset]
            if self.split not in allowed:
                raise ValidationError(f"--split {self.split!r} for --dataset {self.dataset}: expected one of "
                                      f"{', '.join(allowed)}" if allowed else
                                      f"--split for --dataset hot3d: HOT3D has no split here; every clip under "
                                      f"--root is scored (point --root at the evaluation clips)")
        if self.dataset in ("ho3d", "hot3d") and self.root is None:
            raise ValidationError(f"--dataset {self.dataset} needs --root (the {self.dataset.upper()} data); the "
                                  "built-in data is --dataset synth")


@dataclass(frozen=True)
class RetargetConfig:
    source: Path = _help("trajectory source directory")
    out: Path = _help("output directory of robot references")
    allow_unrealizable: bool = _help("write references whose realizability report exceeds the documented limits "
                                     "(dhoi_bench.retarget.realizability.LIMITS) instead of refusing them",
                                     default=False)


@dataclass(frozen=True)
class RlConfig:
    task: str = _help("task name, e.g. relocate_mug", default="relocate_mug")
    source: str = _help("gt | input | smoothing | dynamichoi | a trajectory source directory", default="gt")
    timesteps: int = _help("PPO environment steps; PPO trains whole rollouts of 2048 steps, and the results row "
                           "records the steps actually run (200k: under 10 min on 2 cores, see dhoi_bench/rl.py)",
                           default=200_000)
    seed: int = _help("random seed", default=0)
    eval_episodes: int = _help("final evaluation episodes", default=100)
    video: bool = _help("write an mp4 of evaluation episodes", default=False)
    action_mode: Literal["residual", "absolute"] = _help("RelocateEnv action mode", default="residual")
    out: Path = _help("root of the run directories (OUT/<task>/<source>/seed<S>-<hash>)", default=Path("runs/rl"))
    results: Path = _help("results CSV the final row is appended to (the committed one is "
                          "leaderboards/results/policy.csv)", default=Path("runs/results/policy.csv"))
    resume: bool = _help("resume from the run directory's latest checkpoint when it exists", default=True)
    progress: bool = _help("show a progress bar", default=True)

    def __post_init__(self) -> None:
        _positive("timesteps", self.timesteps)
        _positive("eval_episodes", self.eval_episodes)
        _check_tasks((self.task,), "--task")


@dataclass(frozen=True)
class SweepConfig:
    tasks: tuple[str, ...] = _help("task names", default=("relocate_mug",))
    sources: tuple[str, ...] = _help("trajectory sources", default=("gt",))
    seeds: tuple[int, ...] = _help("training seeds of every (task, source) cell; the sweep ends with their mean, "
                                   "std and 95 %% bootstrap CI per cell, as `leaderboard` tabulates them (3 seeds: "
                                   "the committed grid)", default=(0, 1, 2))
    ray_address: str | None = _help("Ray cluster address; local runs if omitted", default=None)
    timesteps: int = _help("PPO environment steps per run", default=200_000)
    eval_episodes: int = _help("final evaluation episodes per run", default=100)
    action_mode: Literal["residual", "absolute"] = _help("RelocateEnv action mode", default="residual")
    workers: int = _help("local worker processes (1 = sequential)", default=1)
    out: Path = _help("root of the run directories (each keeps its periodic evaluations, evaluations.csv: "
                      "`leaderboard --runs`)", default=Path("runs/rl"))
    results: Path = _help("results CSV (runs with a row there are skipped; the committed one is "
                          "leaderboards/results/policy.csv)", default=Path("runs/results/policy.csv"))

    def __post_init__(self) -> None:
        for name in ("timesteps", "eval_episodes", "workers"):
            _positive(name, getattr(self, name))
        if not (self.tasks and self.sources and self.seeds):
            raise ValidationError("SweepConfig: tasks, sources and seeds each need at least one value")
        _check_tasks(self.tasks, "--tasks")


@dataclass(frozen=True)
class LeaderboardConfig:
    results: Path = _help("results directory (the committed results: leaderboards/results)",
                          default=Path("runs/results"))
    out: Path = _help("output directory (the committed tables: leaderboards)", default=Path("runs/leaderboard"))
    skip_bad_rows: bool = _help("build the tables even when some results rows cannot be read (they are "
                                "skipped and counted); without it such a file is an error", default=False)
    runs: Path = _help("root of the rl run directories (`rl --out`); their evaluations.csv (periodic evaluations) "
                       "give the success-against-budget table, written when they exist", default=Path("runs/rl"))
    budgets: tuple[int, ...] = _help("budgets of the success-against-budget table [environment steps]: the last "
                                     "periodic evaluation at or before each (plus --budget-slack)",
                                     default=(100_000, 300_000, 1_000_000))
    budget_slack: int = _help("an evaluation up to this many steps past a budget still counts for it (PPO "
                              "evaluates at the end of a 2048-step rollout: 'at 100k' runs at 100352) [steps]",
                              default=2048)
    bootstrap_resamples: int = _help("bootstrap resamples of each confidence interval", default=10_000)
    bootstrap_seed: int = _help("seed of the bootstrap's numpy Generator (tables are deterministic)", default=0)
    confidence: float = _help("confidence level of the percentile-bootstrap intervals", default=0.95)

    def __post_init__(self) -> None:
        if any(b <= 0 for b in self.budgets) or not self.budgets:
            raise ValidationError(f"--budgets: got {list(self.budgets)}, expected one or more steps > 0")
        if self.budget_slack < 0:
            raise ValidationError(f"--budget-slack: got {self.budget_slack}, expected >= 0 [steps]")
        if self.bootstrap_resamples < 100:
            raise ValidationError(f"--bootstrap-resamples: got {self.bootstrap_resamples}, expected >= 100")
        if self.bootstrap_seed < 0:
            raise ValidationError(f"--bootstrap-seed: got {self.bootstrap_seed}, expected >= 0")
        if not 0.0 < self.confidence < 1.0:
            raise ValidationError(f"--confidence: got {self.confidence}, expected a fraction in (0, 1), e.g. 0.95")


@dataclass(frozen=True)
class VizReconConfig:
    clip: str = _help("clip id <subject>_<sequence>_<serial> (an unknown id lists some valid ones)")
    root: Path = _help("dataset root (DexYCB layout)", default=Path("data/synth"))
    sources: tuple[str, ...] = _help("one panel per source, in order: gt = the dataset's ground truth, any other "
                                     "name = the trajectory source RECON_DIR/<name> (or --source-dirs)",
                                     default=("gt", "input", "smoothing", "dynamichoi"))
    source_dirs: tuple[Path, ...] | None = _help("trajectory source directories, one per non-gt name of --sources "
                                                 "in the same order (the names stay the captions)", default=None)
    recon_dir: Path = _help("where named sources live (`dhoi-bench reconstruct --out`)",
                            default=Path("runs/reconstruct"))
    out: Path = _help("output: .mp4 (every frame, or --frames) or .png (one row per frame of --frames)",
                      default=Path("runs/viz/recon.mp4"))
    frames: tuple[int, ...] | None = _help("frame indices to draw (png default: 4 evenly spaced; mp4 default: all)",
                                           default=None)
    width: int = _help("panel width [px]; the image and its intrinsics are scaled, the height keeps the aspect",
                       default=320)
    progress: bool = _help("show a progress bar", default=True)

    def __post_init__(self) -> None:
        if not 16 <= self.width <= 4096:
            raise ValidationError(f"--width: got {self.width}, expected 16..4096 [px]")


@dataclass(frozen=True)
class VizRetargetConfig:
    task: str = _help("task name, e.g. relocate_mug", default="relocate_mug")
    source: str = _help("gt | input | smoothing | dynamichoi | a trajectory source directory (as `rl --source`)",
                        default="gt")
    clip_id: str | None = _help("clip of the source (default: its first clip of the task's object, the one `rl` "
                                "retargets)", default=None)
    policy: Path | None = _help("an `rl` run directory: add its policy's evaluation episode (RUN_DIR/checkpoint.zip)",
                                default=None)
    action_mode: Literal["residual", "absolute"] = _help("action mode the policy was trained with",
                                                         default="residual")
    episode_seed: int = _help("reset seed of the policy's episode (1000000 = the first episode `rl` scores)",
                              default=1_000_000)
    out: Path = _help("output .mp4", default=Path("runs/viz/retarget.mp4"))
    camera: Literal["side", "view"] = _help("robot panels: side = beside the object's start, view = the scene's "
                                            "camera (behind the forearm)", default="side")
    width: int = _help("panel width [px]", default=320)
    height: int = _help("panel height [px]", default=240)
    progress: bool = _help("show a progress bar", default=True)

    def __post_init__(self) -> None:
        for name, top in (("width", 640), ("height", 480)):
            if not 16 <= getattr(self, name) <= top:
                raise ValidationError(f"--{name}: got {getattr(self, name)}, expected 16..{top} [px] (MuJoCo's "
                                      "offscreen buffer is 640 x 480)")
        _check_tasks((self.task,), "--task")
