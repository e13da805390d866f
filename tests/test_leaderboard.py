"""Leaderboard: fixture results -> golden tables (byte for byte), hand-computed cells, determinism, errors.

Regenerate the golden files after an intended format change with
`DHOI_UPDATE_GOLDEN=1 pytest tests/test_leaderboard.py` and review the diff.
"""
from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path

import pytest

from dhoi_bench.core.errors import FormatError, MissingFileError
from dhoi_bench.leaderboard import aggregate_policy, build_leaderboard, method_source, source_mpjpe
from dhoi_bench.rl import append_result_row

GOLDEN = Path(__file__).parent / "golden" / "leaderboard"
SR = {  # (source, task) -> SR@10 per seed 0, 1, 2; SR@5 = SR@10 / 2, SR@3 = SR@10 / 4
    ("gt", "relocate_mug"): (0.9, 0.7, 0.8), ("gt", "relocate_sugar_box"): (1.0, 0.96, 0.98),
    ("input", "relocate_mug"): (0.5, 0.3, 0.4), ("input", "relocate_sugar_box"): (0.62, 0.58, 0.6),
    ("smoothing", "relocate_mug"): (0.6, 0.5, 0.55), ("smoothing", "relocate_sugar_box"): (0.7, 0.66, 0.7),
    ("dynamichoi", "relocate_mug"): (0.85, 0.75, 0.8), ("dynamichoi", "relocate_sugar_box"): (0.9, 0.94, 0.92),
}
RECON_SYNTH = {
    "input estimates": {"mpjpe_mm": 18.4321, "pa_mpjpe_mm": 7.9, "auc": 0.61234, "accel_mm_f2": 9.87, "f5": 0.41},
    "smoothing (SG, window 11)": {"mpjpe_mm": 16.0, "pa_mpjpe_mm": 7.1, "auc": 0.655, "accel_mm_f2": 2.5, "f5": 0.45},
    "DynamicHOI": {"mpjpe_mm": 12.25, "pa_mpjpe_mm": 5.5, "auc": 0.7, "accel_mm_f2": 1.75, "f5": 0.52,
                   "extra_metric": 3.0},
}


def _rows() -> list[dict]:
    rows = []
    for (source, task), values in SR.items():
        for seed, v in enumerate(values):
            rows.append({"task": task, "source": source, "seed": seed, "action_mode": "residual",
                         "timesteps": 300000, "timesteps_run": 301056, "wall_time_s": 360.0, "commit": "c" * 40, "config_hash": "abcdef012345",
                         "sr10": v, "sr5": v / 2, "sr3": v / 4, "eval_episodes": 100})
    # a stale earlier row of gt/mug/seed 0 (the last row of a run counts), and a second budget with one seed
    rows.insert(0, {**rows[0], "sr10": 0.1, "sr5": 0.0, "sr3": 0.0})
    rows.append({**rows[1], "timesteps": 100000, "seed": 0, "sr10": 0.5, "sr5": 0.2, "sr3": 0.1})
    return rows


def _results(root: Path, rows: list[dict]) -> Path:
    res = root / "results"
    for r in rows:
        append_result_row(res / "policy.csv", r)
    (res / "reconstruction").mkdir(parents=True)
    (res / "reconstruction" / "synth.json").write_text(json.dumps(
        {"rows": RECON_SYNTH, "dataset": "synth", "clips": 40, "inference_fps": 123.4}))
    (res / "reconstruction" / "dexycb-s0.json").write_text(json.dumps(
        {"rows": {"DynamicHOI": {"mpjpe_mm": 10.0, "auc": 0.8}, "input estimates": {"mpjpe_mm": 15.5, "auc": 0.7}},
         "dataset": "dexycb"}))
    (res / "notes.csv").write_text("something,else\n1,2\n")  # not a policy file: ignored
    return res


def test_leaderboard_matches_the_golden_tables(tmp_path):
    out = tmp_path / "out"
    written = build_leaderboard(_results(tmp_path, _rows()), out)
    tables = sorted(p.name for p in written if p.suffix in (".md", ".csv", ".tex"))
    assert tables == sorted(f"{stem}.{ext}" for stem in ("reconstruction_dexycb", "reconstruction_synth",
                                                          "policy_sr10", "policy_sr5", "policy_sr3")
                            for ext in ("md", "csv", "tex"))
    if os.environ.get("DHOI_UPDATE_GOLDEN"):
        GOLDEN.mkdir(parents=True, exist_ok=True)
        for name in tables:
            shutil.copy(out / name, GOLDEN / name)
    for name in tables:
        assert (out / name).read_bytes() == (GOLDEN / name).read_bytes(), f"{name} differs from tests/golden"


def test_cells_by_hand():
    agg = aggregate_policy(_rows(), "sr10")
    g = agg[("residual", 300000)]
    assert g["tasks"] == ["relocate_mug", "relocate_sugar_box"]
    assert g["sources"] == ["gt", "input", "smoothing", "dynamichoi"]
    c = g["cells"][("gt", "relocate_mug")]  # seeds 90, 70, 80 %
    assert (round(c.mean, 9), round(c.std, 9), c.n_seeds) == (80.0, 10.0, 3)
    # mean column: task means 80 and 98 -> 89; std sqrt(10^2 + 2^2) / 2
    c = g["cells"][("gt", "mean")]
    assert (round(c.mean, 9), round(c.std, 9), c.n_seeds) == (89.0, round(104 ** 0.5 / 2, 9), 3)
    one = agg[("residual", 100000)]["cells"][("gt", "relocate_mug")]
    assert (one.mean, one.std, one.n_seeds, one.ci_low, one.ci_high) == (50.0, None, 1, None, None)


def test_regenerating_is_byte_identical_whatever_the_row_order(tmp_path):
    rows = _rows()
    a = build_leaderboard(_results(tmp_path / "a", rows), tmp_path / "out_a")
    shuffled = rows[1:]  # keep the stale row first: only the order of distinct runs may change
    random.Random(0).shuffle(shuffled)
    build_leaderboard(_results(tmp_path / "b", rows[:1] + shuffled), tmp_path / "out_b")
    build_leaderboard(tmp_path / "a" / "results", tmp_path / "out_a2")
    for p in a:
        if p.suffix != ".png":
            assert p.read_bytes() == (tmp_path / "out_b" / p.name).read_bytes(), p.name
            assert p.read_bytes() == (tmp_path / "out_a2" / p.name).read_bytes(), p.name


def test_source_names_and_mpjpe():
    assert [method_source(m) for m in RECON_SYNTH] == ["input", "smoothing", "dynamichoi"]
    assert source_mpjpe({"synth": RECON_SYNTH}) == {"gt": 0.0, "input": 18.4321, "smoothing": 16.0,
                                                    "dynamichoi": 12.25}


def test_errors(tmp_path):
    with pytest.raises(MissingFileError):
        build_leaderboard(tmp_path / "nowhere", tmp_path / "out")
    (tmp_path / "r" / "reconstruction").mkdir(parents=True)
    (tmp_path / "r" / "reconstruction" / "bad.json").write_text('{"no_rows": 1}')
    with pytest.raises(FormatError, match="rows"):
        build_leaderboard(tmp_path / "r", tmp_path / "out")


def test_leaderboard_command(tmp_path, capsys):
    from dhoi_bench.commands.leaderboard import run
    from dhoi_bench.configs import LeaderboardConfig

    assert run(LeaderboardConfig(results=_results(tmp_path, _rows()), out=tmp_path / "out")) == 0
    out = capsys.readouterr().out
    assert "policy_sr10.md" in out and "reconstruction_synth.tex" in out
    assert "matplotlib" in out or (tmp_path / "out" / "policy_vs_mpjpe.png").is_file()
