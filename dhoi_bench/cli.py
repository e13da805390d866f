"""The `dhoi-bench` command line: one subcommand per job, each reading a frozen config dataclass."""
from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence

from dhoi_bench import configs
from dhoi_bench.cliutil import add_dataclass_args, dataclass_from_args
from dhoi_bench.core.errors import DhoiError


def _data_synth(cfg: configs.DataSynthConfig) -> int:
    from dhoi_bench.commands.data import synth
    return synth(cfg)


def _data_estimates(cfg: configs.DataEstimatesConfig) -> int:
    from dhoi_bench.commands.data import estimates
    return estimates(cfg)


def _data_features(cfg: configs.DataFeaturesConfig) -> int:
    from dhoi_bench.commands.features import run
    return run(cfg)


def _train(cfg: configs.TrainConfig) -> int:
    from dhoi_bench.commands.train import run
    return run(cfg)


def _reconstruct(cfg: configs.ReconstructConfig) -> int:
    from dhoi_bench.commands.reconstruct import run
    return run(cfg)


def _retarget(cfg: configs.RetargetConfig) -> int:
    from dhoi_bench.commands.retarget import run
    return run(cfg)


def _rl(cfg: configs.RlConfig) -> int:
    from dhoi_bench.commands.rl import run
    return run(cfg)


def _sweep(cfg: configs.SweepConfig) -> int:
    from dhoi_bench.commands.sweep import run
    return run(cfg)


def _leaderboard(cfg: configs.LeaderboardConfig) -> int:
    from dhoi_bench.commands.leaderboard import run
    return run(cfg)


def _hand_info(cfg: configs.HandInfoConfig) -> int:
    from dhoi_bench.commands.hand import info
    return info(cfg)


def _hand_export(cfg: configs.HandExportConfig) -> int:
    from dhoi_bench.commands.hand import export
    return export(cfg)


# (command, subcommand or None, config class, runner, help)
COMMANDS: list[tuple[str, str | None, type, Callable, str]] = [
    ("data", "synth", configs.DataSynthConfig, _data_synth, "generate the built-in DexYCB-format dataset"),
    ("data", "estimates", configs.DataEstimatesConfig, _data_estimates, "write framewise estimates"),
    ("data", "features", configs.DataFeaturesConfig, _data_features, "cache visual features"),
    ("train", None, configs.TrainConfig, _train, "train the DynamicHOI refinement network"),
    ("reconstruct", None, configs.ReconstructConfig, _reconstruct, "refine estimates and print metrics"),
    ("retarget", None, configs.RetargetConfig, _retarget, "retarget trajectories onto the Adroit hand"),
    ("rl", None, configs.RlConfig, _rl, "train a relocate policy with PPO"),
    ("sweep", None, configs.SweepConfig, _sweep, "run a grid of rl runs"),
    ("leaderboard", None, configs.LeaderboardConfig, _leaderboard, "build the leaderboard tables"),
    ("hand", "info", configs.HandInfoConfig, _hand_info, "print statistics of the hand model"),
    ("hand", "export", configs.HandExportConfig, _hand_export, "export the bundled hand as a MANO pickle"),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dhoi-bench", description=__doc__, allow_abbrev=False)
    top = parser.add_subparsers(dest="command", required=True)
    groups: dict[str, argparse._SubParsersAction] = {}
    for command, sub, cls, runner, help_text in COMMANDS:
        if sub is None:
            p = top.add_parser(command, help=help_text, allow_abbrev=False)
        else:
            if command not in groups:
                groups[command] = top.add_parser(command, help=f"{command} commands").add_subparsers(
                    dest="subcommand", required=True)
            p = groups[command].add_parser(sub, help=help_text, allow_abbrev=False)
        add_dataclass_args(p, cls)
        p.set_defaults(_cls=cls, _run=runner)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = dataclass_from_args(args._cls, args)
        return int(args._run(cfg) or 0)
    except DhoiError as exc:
        print(f"dhoi-bench: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
