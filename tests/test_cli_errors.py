"""One error path: every bad input to the CLI is exit status 2 and one line on stderr naming what is wrong.

Also: results never touch committed files with the defaults, and `leaderboard` writes nothing from a results
file it cannot fully read.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from dhoi_bench.cli import main
from dhoi_bench.core.errors import FormatError
from dhoi_bench.core.files import read_npz
from dhoi_bench.core.trajectory import HOITrajectory, write_source_meta
from dhoi_bench.results import RESULT_COLUMNS

REPO = Path(__file__).resolve().parents[1]
GOOD_ROW = "relocate_mug,gt,0,residual,2048,2048,1.5,abc,0123456789ab,0.5000,0.2500,0.0000,4\n"


def _run(argv: list[str], capsys) -> tuple[int, str]:
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    return rc, err


def _assert_one_line_error(rc: int, err: str, *needles: str) -> None:
    assert rc == 2
    assert err.startswith("dhoi-bench: error: ") and "\n" not in err and "Traceback" not in err
    for n in needles:
        assert n in err, (n, err)


# ---------------------------------------------------------------------------------------- bad paths
def test_hand_export_bad_destinations(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    (tmp_path / "a_dir").mkdir()
    for out, needle in [(blocker / "MANO_RIGHT.pkl", str(blocker)),
                        (Path("/proc/dhoi-nowhere/MANO_RIGHT.pkl"), "/proc"),
                        (tmp_path / "a_dir", "a_dir")]:
        rc, err = _run(["hand", "export", "--out", str(out)], capsys)
        _assert_one_line_error(rc, err, needle)
    assert (tmp_path / "a_dir").is_dir() and not list((tmp_path / "a_dir").iterdir())


def test_debug_shows_the_traceback(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(OSError):
        main(["--debug", "hand", "export", "--out", str(blocker / "x.pkl")])


def test_hand_info_refuses_a_file_of_the_other_side(tmp_path, capsys):
    right = tmp_path / "MANO_RIGHT.pkl"
    assert main(["hand", "export", "--out", str(right)]) == 0
    capsys.readouterr()
    rc, err = _run(["hand", "info", "--mano-path", str(right), "--side", "left"], capsys)
    _assert_one_line_error(rc, err, "right hand", "--side right")


# ------------------------------------------------------------------------------------- corrupt archives
def _clip(clip_id: str = "c0") -> HOITrajectory:
    T = 5
    return HOITrajectory(hand_rotmats=np.tile(np.eye(3), (T, 16, 1, 1)), hand_trans=np.zeros((T, 3)),
                         betas=np.zeros(10), side="right", obj_rotmat=np.tile(np.eye(3), (T, 1, 1)),
                         obj_trans=np.zeros((T, 3)), object_name="025_mug", fps=30.0, clip_id=clip_id)


def _damage(path: Path, how: str) -> None:
    raw = bytearray(path.read_bytes())
    if how == "flipped":
        for i in range(len(raw) // 3, len(raw) // 3 + 8):
            raw[i] ^= 0xFF
    elif how == "truncated":
        raw = raw[: len(raw) // 2]
    elif how == "trailing":
        raw += b"garbage after the archive"
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize("how", ["flipped", "truncated", "trailing"])
def test_corrupt_npz_is_reported_as_corrupt(tmp_path, how):
    path = tmp_path / "c0.npz"
    _clip().save(path)
    _damage(path, how)
    with pytest.raises(FormatError, match="corrupt"):
        HOITrajectory.load(path)
    with pytest.raises(FormatError, match="corrupt"):
        read_npz(path)


@pytest.mark.parametrize("how", ["flipped", "trailing"])
def test_rl_on_a_corrupt_source_is_one_line(tmp_path, capsys, monkeypatch, how):
    src = tmp_path / "src"
    src.mkdir()
    _clip("20200709-subject-01__20200709_141754__836212060125").save(src / "c.npz")
    write_source_meta(src, name="broken", method="test", config={})
    _damage(src / "c.npz", how)
    monkeypatch.chdir(tmp_path)
    rc, err = _run(["rl", "--task", "relocate_mug", "--source", str(src), "--timesteps", "1", "--no-progress"],
                   capsys)
    _assert_one_line_error(rc, err, "c.npz", "corrupt")
    assert not (tmp_path / "runs" / "results").exists()


# ----------------------------------------------------------------------------------------- leaderboard
HEADER = ",".join(RESULT_COLUMNS) + "\n"


@pytest.mark.parametrize("content, needle", [
    (b"\x89PNG\r\n\x1a\n\x00\xff\xfe garbage", "not UTF-8"),
    (b"", "empty results file"),
    (HEADER.encode(), "no rows"),
    ((HEADER + GOOD_ROW + GOOD_ROW[:30]).encode(), ":3:"),
    ((HEADER + GOOD_ROW.replace("0.5000,0.2500,0.0000", "97,94,92")).encode(), "not percent"),
    ((HEADER + GOOD_ROW.replace("0.5000,0.2500,0.0000", "nan,0.2500,0.0000")).encode(), "finite"),
])
def test_leaderboard_refuses_an_unreadable_results_file_and_writes_nothing(tmp_path, capsys, content, needle):
    res = tmp_path / "results"
    res.mkdir()
    (res / "policy.csv").write_bytes(content)
    rc, err = _run(["leaderboard", "--results", str(res), "--out", str(tmp_path / "out")], capsys)
    _assert_one_line_error(rc, err, "policy.csv", needle)
    assert not (tmp_path / "out").exists()


def test_leaderboard_skip_bad_rows_says_how_many(tmp_path, capsys):
    res = tmp_path / "results"
    res.mkdir()
    (res / "policy.csv").write_text(HEADER + GOOD_ROW + "relocate_mug,gt,1,resid\n" + GOOD_ROW.replace(",0,", ",2,", 1))
    assert main(["leaderboard", "--results", str(res), "--out", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()
    capsys.readouterr()
    assert main(["leaderboard", "--results", str(res), "--out", str(tmp_path / "out"), "--skip-bad-rows"]) == 0
    out = capsys.readouterr().out
    assert "skipped 1 unreadable results rows" in out and "policy.csv:3" in out
    assert "50.0" in (tmp_path / "out" / "policy_sr10.md").read_text()


def test_the_committed_results_still_read():
    from dhoi_bench.results import read_results

    path = REPO / "leaderboards" / "results" / "policy.csv"
    got = read_results(path)
    assert len(got.rows) == len(path.read_text().splitlines()) - 1 > 0 and not got.skipped


def test_help_lists_tasks_without_doubled_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["rl", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "relocate_potted_meat_can" in text and text.count("(default:") == text.count("default:")


def test_unknown_task_leaves_no_run_directory(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, err = _run(["rl", "--task", "relocate_piano"], capsys)
    _assert_one_line_error(rc, err, "relocate_piano", "relocate_mug")
    assert not (tmp_path / "runs").exists()


# ---------------------------------------------------------------------------------- committed files
def test_rl_and_leaderboard_defaults_leave_a_checkout_clean(tmp_path, capsys, monkeypatch):
    """In a git checkout holding committed results and tables, `rl` then `leaderboard` with default paths write
    only under the ignored runs/."""
    repo = tmp_path / "checkout"
    shutil.copytree(REPO / "leaderboards", repo / "leaderboards")
    shutil.copy(REPO / ".gitignore", repo / ".gitignore")
    env = {**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t"}
    for cmd in (["init", "-q"], ["add", "-A"], ["commit", "-qm", "fixture"]):
        subprocess.run(["git", *cmd], cwd=repo, check=True, env=env)
    monkeypatch.chdir(repo)
    assert main(["rl", "--task", "relocate_mug", "--source", "gt", "--timesteps", "1", "--eval-episodes", "1",
                 "--no-progress"]) == 0
    assert main(["leaderboard"]) == 0
    status = subprocess.run(["git", "status", "--porcelain"], cwd=repo, capture_output=True, text=True, check=True)
    assert status.stdout == ""
    rows = (repo / "runs" / "results" / "policy.csv").read_text().splitlines()
    assert rows[0] == ",".join(RESULT_COLUMNS) and rows[1].split(",")[4:6] == ["1", "2048"]  # budget, steps run
    assert (repo / "runs" / "leaderboard" / "policy_sr10.md").is_file()
