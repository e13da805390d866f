"""`benchmarks/bench_dose_response.py` (issue 13, item 1): the perturbation operators produce their documented
error levels on a fixture clip, measured with the suite's own metrics; the intervals, the monotonicity check and
the resumable PPO part (no training: its rows are fixtures).

The benchmark is not a package; it is loaded from its path (the suite runs with --import-mode=importlib).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dhoi_bench.core.eval.metrics import hand_object_offset_error_per_frame
from dhoi_bench.core.rotations import geodesic_angle


@pytest.fixture(scope="module")
def dr(repo_script):
    with repo_script("benchmarks/bench_dose_response.py") as mod:
        yield mod


@pytest.fixture(scope="module")
def clip():
    from dhoi_bench.envs.tasks import synth_clip

    return synth_clip("relocate_mug")


@pytest.fixture(scope="module")
def layer():
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano

    return ManoLayer(load_mano(None, side="right")).double()


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(x ** 2, axis=-1))))


@pytest.mark.parametrize("axis", ["offset", "jitter"])
def test_hand_translation_errors_have_the_documented_rms_and_move_the_hand_object_offset(dr, clip, layer, axis):
    points = np.zeros((1, 3))
    for level in dr.AXES[axis][1:]:
        deg = dr.degrade(clip, axis, level, np.random.default_rng(int(level * 100)))
        assert _rms(1e3 * (deg.hand_trans - clip.hand_trans)) == pytest.approx(level, rel=1e-9)
        np.testing.assert_array_equal(deg.obj_trans, clip.obj_trans)
        np.testing.assert_array_equal(deg.hand_rotmats, clip.hand_rotmats)
        m = dr.clip_metrics(layer, points, deg, clip)
        # A pure translation: every joint moves by the drift, so MPJPE = offset error = the mean drift norm, which
        # is at most its RMS (= level) and, for these smooth / Gaussian draws, not far below it.
        assert m["mpjpe_mm"] == pytest.approx(m["ho_offset_mm"], rel=1e-9)
        assert 0.75 * level < m["ho_offset_mm"] <= level + 1e-9
        assert m["adds_mm"] == 0.0


def test_offset_is_smooth_and_jitter_is_not(dr, clip):
    rough = {}
    for axis in ("offset", "jitter"):
        e = dr.degrade(clip, axis, 10.0, np.random.default_rng(0)).hand_trans - clip.hand_trans
        rough[axis] = _rms(np.diff(e, axis=0)) / _rms(e)  # frame-to-frame change relative to the size
    assert rough["offset"] < 0.1 < 1.0 < rough["jitter"]


def test_object_error_has_the_documented_translation_and_rotation_rms(dr, clip, layer):
    import trimesh

    from dhoi_bench.core.world.objects import load_object

    points = np.asarray(trimesh.sample.sample_surface(load_object("025_mug"), 500, seed=0)[0])
    for level in dr.AXES["object"][1:]:
        deg = dr.degrade(clip, "object", level, np.random.default_rng(int(level * 100)))
        assert _rms(1e3 * (deg.obj_trans - clip.obj_trans)) == pytest.approx(level, rel=1e-9)
        ang = np.degrees(geodesic_angle(_t(deg.obj_rotmat), _t(clip.obj_rotmat)).numpy())
        assert np.sqrt(np.mean(ang ** 2)) == pytest.approx(dr.OBJECT_DEG_PER_MM * level, rel=1e-6)
        np.testing.assert_array_equal(deg.hand_trans, clip.hand_trans)
        m = dr.clip_metrics(layer, points, deg, clip)
        assert m["mpjpe_mm"] == 0.0
        # The wrist-to-object offset error is the object's translation error (mean norm <= RMS).
        off = 1e3 * hand_object_offset_error_per_frame(clip.hand_trans, deg.obj_trans, clip.hand_trans, clip.obj_trans)
        assert m["ho_offset_mm"] == pytest.approx(float(np.mean(off)), rel=1e-6)
        assert 0.75 * level < m["ho_offset_mm"] <= level + 1e-9
        assert 0.0 < m["adds_mm"] < level  # closest-point distances: below the translation RMS for this mug


def test_finger_error_has_the_documented_rms_angle_per_joint_and_leaves_the_wrist(dr, clip, layer):
    for level in dr.AXES["fingers"][1:]:
        deg = dr.degrade(clip, "fingers", level, np.random.default_rng(int(level * 100)))
        ang = np.degrees(geodesic_angle(_t(deg.hand_rotmats[:, 1:]), _t(clip.hand_rotmats[:, 1:])).numpy())
        assert np.sqrt(np.mean(ang ** 2)) == pytest.approx(level, rel=1e-6)
        np.testing.assert_array_equal(deg.hand_rotmats[:, 0], clip.hand_rotmats[:, 0])
        m = dr.clip_metrics(layer, np.zeros((1, 3)), deg, clip)
        assert m["ho_offset_mm"] == 0.0 and m["mpjpe_mm"] > 0.0


def test_level_zero_is_the_truth(dr, clip):
    for axis in dr.AXES:
        assert dr.degrade(clip, axis, 0.0, np.random.default_rng(0)) is clip


def test_interval_is_the_stratified_bootstrap_of_the_task_means(dr):
    from dhoi_bench.stats import BootstrapConfig

    per_task = [[100.0, 50.0, 100.0], [0.0, 0.0, 50.0]]
    got = dr.interval(per_task)
    assert got["mean"] == pytest.approx((250 / 3 + 50 / 3) / 2)
    cfg = BootstrapConfig()
    rng = np.random.default_rng(cfg.seed)
    means = np.mean([np.asarray(t)[rng.integers(0, 3, size=(cfg.resamples, 3))].mean(1) for t in per_task], 0)
    lo, hi = np.percentile(means, [2.5, 97.5])
    assert (got["ci_low"], got["ci_high"]) == pytest.approx((lo, hi))
    assert np.isnan(dr.interval([[100.0], [0.0]])["ci_low"])  # one draw per task: no interval


def test_monotone_within_ci_flags_a_rise_beyond_an_interval(dr):
    row = lambda lv, m, hi: {"level": lv, "sr": m, "sr_ci_high": hi}  # noqa: E731
    ok, breaks = dr.monotone_within_ci([row(0, 100, 100), row(10, 60, 80), row(20, 75, 90), row(30, 10, 30)], "sr")
    assert ok and breaks == []  # 75 rises above 60 but stays inside 10's interval
    ok, breaks = dr.monotone_within_ci([row(0, 100, 100), row(10, 20, 40), row(20, 55, 70)], "sr")
    assert not ok and breaks == ["20 > 10"]


def _t(x):
    import torch

    return torch.as_tensor(x)


def test_ppo_part_names_references_by_content_and_resumes_from_its_rows(dr, clip, tmp_path, monkeypatch):
    from dhoi_bench import rl
    from dhoi_bench.results import append_result_row

    ref = dr.reference("relocate_mug", dr.degrade(clip, "offset", 10.0, np.random.default_rng(0)))
    runs = dr.ppo_runs("relocate_mug", 10.0, ref, 2, tmp_path)
    again = dr.ppo_runs("relocate_mug", 10.0, ref, 2, tmp_path)
    assert [r.source for r in runs] == [r.source for r in again] and len({r.seed for r in runs}) == 2
    other = dr.reference("relocate_mug", dr.degrade(clip, "offset", 10.0, np.random.default_rng(1)))
    assert dr.ppo_runs("relocate_mug", 10.0, other, 1, tmp_path)[0].source != runs[0].source
    assert Path(runs[0].source).name.startswith("relocate_mug-offset10mm-")

    trained = []

    def fake_train(cfg, hp=rl.PpoSettings(), results=None):
        trained.append(cfg.seed)
        row = {"task": cfg.task, "source": cfg.source, "seed": cfg.seed, "action_mode": cfg.action_mode,
               "timesteps": cfg.timesteps, "timesteps_run": cfg.timesteps, "wall_time_s": 1.0, "commit": "x",
               "config_hash": rl.config_hash(cfg, hp), "sr10": 0.5 + 0.25 * cfg.seed, "sr5": 0.0, "sr3": 0.0,
               "eval_episodes": cfg.eval_episodes}
        append_result_row(cfg.results, row)
        return row

    monkeypatch.setattr(rl, "train_policy", fake_train)
    first = dr.run_ppo(runs[:1], workers=1)  # an interrupted benchmark: seed 0 only
    assert trained == [0] and list(first.values()) == [50.0]
    both = dr.run_ppo(runs, workers=1)  # resumed: seed 0's row is kept, only seed 1 trains
    assert trained == [0, 1] and sorted(both.values()) == [50.0, 75.0]


def test_ppo_part_trains_the_unperturbed_level_as_the_gt_source_of_the_grid(dr, clip, tmp_path, monkeypatch):
    from dhoi_bench import rl
    from dhoi_bench.results import append_result_row

    ref = dr.reference("relocate_mug", dr.degrade(clip, "offset", 0.0, np.random.default_rng(0)))
    grid = tmp_path / "grid"
    gt_runs = dr.ppo_runs("relocate_mug", 0.0, ref, 2, tmp_path / "ppo", gt_ref=ref, gt_out=grid)
    assert [(r.source, r.results) for r in gt_runs] == [("gt", grid / "policy.csv")] * 2
    # the grid's own gt run of seed 0 (as `dhoi-bench sweep` configures it) is the same run
    sweep_run = rl.RlConfig(task="relocate_mug", source="gt", seed=0, out=grid, results=grid / "policy.csv")
    assert rl.config_hash(gt_runs[0]) == rl.config_hash(sweep_run)
    shifted = dr.reference("relocate_mug", dr.degrade(clip, "offset", 10.0, np.random.default_rng(0)))
    runs = dr.ppo_runs("relocate_mug", 10.0, shifted, 1, tmp_path / "ppo", gt_ref=ref, gt_out=grid)
    assert runs[0].source.endswith(".npz") and runs[0].results == tmp_path / "ppo" / "policy.csv"

    trained = []

    def fake_train(cfg, hp=rl.PpoSettings(), results=None):
        trained.append((cfg.source, cfg.seed))
        row = {"task": cfg.task, "source": cfg.source, "seed": cfg.seed, "action_mode": cfg.action_mode,
               "timesteps": cfg.timesteps, "timesteps_run": cfg.timesteps, "wall_time_s": 1.0, "commit": "x",
               "config_hash": rl.config_hash(cfg, hp), "sr10": 1.0, "sr5": 0.0, "sr3": 0.0,
               "eval_episodes": cfg.eval_episodes}
        append_result_row(cfg.results, row)
        return row

    monkeypatch.setattr(rl, "train_policy", fake_train)
    fake_train(sweep_run)  # the grid already ran seed 0
    trained.clear()
    sr = dr.run_ppo(gt_runs + runs, workers=1)
    assert trained == [("gt", 1), (runs[0].source, 0)] and len(sr) == 3


def test_ppo_part_writes_its_rows_where_asked(dr, clip, tmp_path):
    ref = dr.reference("relocate_mug", dr.degrade(clip, "offset", 10.0, np.random.default_rng(0)))
    runs = dr.ppo_runs("relocate_mug", 10.0, ref, 1, tmp_path, results=tmp_path / "committed.csv")
    assert runs[0].results == tmp_path / "committed.csv" and Path(runs[0].source).parent == tmp_path / "refs"
    base = dr.reference("relocate_mug", clip)
    gt = dr.ppo_runs("relocate_mug", 0.0, base, 1, tmp_path, gt_ref=base, gt_out=tmp_path / "grid",
                     results=tmp_path / "committed.csv", gt_results=tmp_path / "grid_rows.csv")
    assert (gt[0].source, gt[0].out, gt[0].results) == ("gt", tmp_path / "grid", tmp_path / "grid_rows.csv")


def test_replay_rows_read_back_in_level_order_without_ppo_columns(dr, tmp_path):
    import csv

    cols = ["axis", "level", "mpjpe_mm", "replay_sr10", "replay_sr10_ci_high", "replay_mug", "ppo_sr10"]
    rows = [{"axis": "offset", "level": f"{lv:.2f}", "mpjpe_mm": f"{lv:.2f}", "replay_sr10": f"{100 - lv:.2f}",
             "replay_sr10_ci_high": "100.00", "replay_mug": f"{100 - 2 * lv:.2f}", "ppo_sr10": "1.00" if lv else ""}
            for lv in reversed(dr.AXES["offset"])]
    path = tmp_path / "dose_response_synth.csv"
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        w.writerows(rows)
    (tmp_path / "dose_response_synth.md").write_text("# t\n\nCommit abc1234; `cmd`.\n")
    got = dr.read_replay_rows(path, ["relocate_mug"], ["offset"])
    assert [r["level"] for r in got] == list(dr.AXES["offset"])
    assert got[1] == {"axis": "offset", "level": 10.0, "mpjpe_mm": 10.0, "replay_sr10": 90.0,
                      "replay_sr10_ci_high": 100.0, "replay_mug": 80.0, "replay_commit": "abc1234"}
    with pytest.raises(SystemExit, match="replay_sugar_box"):
        dr.read_replay_rows(path, ["relocate_mug", "relocate_sugar_box"], ["offset"])
    with pytest.raises(SystemExit, match="jitter 0"):
        dr.read_replay_rows(path, ["relocate_mug"], ["jitter"])
