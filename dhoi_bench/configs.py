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


@dataclass(frozen=True)
class DataSynthConfig:
    out: Path = _help("output dataset root (DexYCB layout)", default=Path("data/synth"))
    subjects: int = _help("number of subjects", default=10)
    sequences: int = _help("sequences per subject (>= 15 puts every object in the s0 test split)", default=15)
    seed: int = _help("random seed", default=0)
    cameras: int = _help("cameras per sequence", default=2)
    width: int = _help("image width [px] (intrinsics scaled from 640x480)", default=320)
    height: int = _help("image height [px]", default=240)
    render: bool = _help("render color/seg/depth images", default=True)
    workers: int = _help("parallel worker processes", default=2)

    def __post_init__(self) -> None:
        for name in ("subjects", "sequences", "cameras", "width", "height", "workers"):
            _positive(name, getattr(self, name))


@dataclass(frozen=True)
class DataEstimatesConfig:
    dataset: Path = _help("dataset root")
    out: Path = _help("output trajectory source directory")
    profile: Literal["gt", "dexycb", "hot3d"] = _help("simulated estimator profile", default="dexycb")
    seed: int = _help("random seed", default=0)


@dataclass(frozen=True)
class DataFeaturesConfig:
    dataset: Path = _help("dataset root")
    encoder: Literal["default", "dinov2"] = _help("visual encoder", default="default")


@dataclass(frozen=True)
class TrainConfig:
    dataset: Path | None = _help("dataset root (built-in data if omitted)", default=None)
    out: Path = _help("run directory", default=Path("runs/train"))
    device: str = _help("torch device", default="cpu")
    seed: int = _help("random seed", default=0)


@dataclass(frozen=True)
class ReconstructConfig:
    dataset: Dataset = _help("dataset kind", default="synth")
    root: Path | None = _help("dataset root (built-in data if omitted)", default=None)
    estimates: Path | None = _help("trajectory source of framewise estimates", default=None)
    estimator_profile: str | None = _help("simulated estimator profile", default=None)
    checkpoint: Path | None = _help("model checkpoint (the shipped one if omitted)", default=None)
    out: Path = _help("output directory", default=Path("runs/reconstruct"))
    json: Path | None = _help("also write the metrics as JSON here", default=None)


@dataclass(frozen=True)
class RetargetConfig:
    source: Path = _help("trajectory source directory")
    out: Path = _help("output directory of robot references")


@dataclass(frozen=True)
class RlConfig:
    task: str = _help("task name, e.g. relocate_mug", default="relocate_mug")
    source: str = _help("gt | input | dynamichoi | a trajectory source directory", default="gt")
    timesteps: int = _help("PPO environment steps", default=500_000)
    seed: int = _help("random seed", default=0)
    eval_episodes: int = _help("final evaluation episodes", default=100)
    video: bool = _help("write an mp4 of evaluation episodes", default=False)

    def __post_init__(self) -> None:
        _positive("timesteps", self.timesteps)
        _positive("eval_episodes", self.eval_episodes)


@dataclass(frozen=True)
class SweepConfig:
    tasks: tuple[str, ...] = _help("task names", default=("relocate_mug",))
    sources: tuple[str, ...] = _help("trajectory sources", default=("gt",))
    seeds: tuple[int, ...] = _help("seeds", default=(0,))
    ray_address: str | None = _help("Ray cluster address; local runs if omitted", default=None)


@dataclass(frozen=True)
class LeaderboardConfig:
    results: Path = _help("results directory", default=Path("leaderboards/results"))
    out: Path = _help("output directory", default=Path("leaderboards"))
