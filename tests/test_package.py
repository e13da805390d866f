"""Packaging: the installed names, no stray top-level modules, the CLI surface."""
from __future__ import annotations

import subprocess
import sys

import pytest

from dhoi_bench.cli import COMMANDS, main


def test_subpackages_are_importable_by_their_installed_names():
    import dhoi_bench.core.rotations
    import dhoi_bench.envs
    import dhoi_bench.retarget

    assert dhoi_bench.core.rotations.__name__ == "dhoi_bench.core.rotations"
    assert dhoi_bench.envs.__name__ == "dhoi_bench.envs" and dhoi_bench.retarget.__name__ == "dhoi_bench.retarget"


def test_no_top_level_core_envs_retarget(tmp_path):
    # Run from an unrelated directory so the repository root is not on sys.path.
    code = "import importlib.util as u; print([u.find_spec(m) is None for m in ('core', 'envs', 'retarget')])"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[True, True, True]"


def test_cli_has_every_subcommand():
    names = {c for c, *_ in COMMANDS}
    assert names == {"data", "train", "reconstruct", "retarget", "rl", "sweep", "leaderboard", "hand", "viz"}


def test_cli_rejects_bad_config_cleanly(capsys):
    assert main(["rl", "--timesteps", "0"]) == 2
    assert "timesteps: got 0" in capsys.readouterr().err


def test_cli_unknown_option_is_an_argparse_error():
    with pytest.raises(SystemExit) as exc:
        main(["rl", "--timestep", "5"])
    assert exc.value.code == 2
