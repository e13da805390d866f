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


def _viz_recon(cfg: configs.VizReconConfig) -> int:
    from dhoi_bench.commands.viz import recon
    return recon(cfg)


def _viz_retarget(cfg: configs.VizRetargetConfig) -> int:
    from dhoi_bench.commands.viz import retarget
    return retarget(cfg)


def _hand_info(cfg: configs.HandInfoConfig) -> int:
    from dhoi_bench.commands.hand import info
    return info(cfg)


def _hand_export(cfg: configs.HandExportConfig) -> int:
    from dhoi_bench.commands.hand import export
    return export(cfg)


# (command, subcommand or None, config class, runner, help)
COMMANDS: list[tuple[str, str | None, type, Callable, str]] = [
    ("data", "synth", configs.DataSynthConfig, _data_synth, "generate the built-in dataset (DexYCB layout; HOT3D-Clips with --camera egocentric)"),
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
    ("viz", "recon", configs.VizReconConfig, _viz_recon, "overlay every source's hand and object on a clip's frames"),
    ("viz", "retarget", configs.VizRetargetConfig, _viz_retarget, "a human clip beside its robot replay and policy"),
]


def _list_task_names(parser: argparse.ArgumentParser) -> None:
    """Append the task names to the help of a --task / --tasks option (imports the envs: only for --help)."""
    from dhoi_bench.envs.tasks import TASK_NAMES

    for action in parser._actions:
        if action.dest in ("task", "tasks"):
            action.help = f"{action.help}; one of: {', '.join(TASK_NAMES)}"


def build_parser(task_names: bool = False) -> argparse.ArgumentParser:
    """The argument parser; `task_names` lists the relocate tasks in the help of rl and sweep."""
    parser = argparse.ArgumentParser(prog="dhoi-bench", description=__doc__, allow_abbrev=False)
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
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
        if task_names and command in ("rl", "sweep"):
            _list_task_names(p)
        p.set_defaults(_cls=cls, _run=runner)
    return parser


def _os_error_message(exc: OSError) -> str:
    """One line for a failed file operation: the path, what went wrong, what to do."""
    path = exc.filename if exc.filename is not None else "a path"
    what = exc.strerror or type(exc).__name__
    hint = {IsADirectoryError: "name a file, not a directory", NotADirectoryError: "a parent of it is a file, not a "
            "directory", FileNotFoundError: "check the path (or create its directory)", PermissionError: "choose a "
            "location you can write to"}.get(type(exc), "check the path and the option that names it")
    return f"{path}: {what}; {hint}"


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; every failure on bad input is one line on stderr and exit status 2 (`--debug`: traceback)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(task_names=any(a in ("-h", "--help") for a in argv)).parse_args(argv)
    try:
        cfg = dataclass_from_args(args._cls, args)
        return int(args._run(cfg) or 0)
    except KeyboardInterrupt:
        print("dhoi-bench: interrupted", file=sys.stderr)
        return 130
    except (DhoiError, OSError) as exc:
        if args.debug:
            raise
        msg = str(exc) if isinstance(exc, DhoiError) else _os_error_message(exc)
        print(f"dhoi-bench: error: {' '.join(msg.split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
