"""The pure parts of `benchmarks/reconstruction_tables.py`: the run grid, the aggregation over seeds, the tables.

No training and no scoring: metrics.json contents are fixtures. The benchmark is not a package; it is loaded
from its path (the suite runs with --import-mode=importlib).
"""
from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import pytest

from dhoi_bench.configs import TrainConfig
from dhoi_bench.core.errors import ValidationError


@pytest.fixture(scope="module")
def rt(repo_script):
    with repo_script("benchmarks/reconstruction_tables.py") as mod:
        yield mod


@pytest.fixture
def base(rt, tmp_path):
    return rt.base_config(rt.TablesConfig(out=tmp_path, steps=600))


def _metrics(value: float, **rows) -> dict:
    """A metrics.json fixture: every metric of the DynamicHOI row equal to `value`, plus other rows."""
    return {"rows": {"DynamicHOI": {k: value for k in ("mpjpe_mm", "pa_mpjpe_mm", "accel_mm_f2", "adds_auc10",
                                                        "ho_offset_mm", "auc", "add_auc10", "deg5cm5_pct",
                                                        "obj_accel_mm_f2")}, **rows}, "clips": 48}


# ------------------------------------------------------------------------------------------------ run grid
def test_base_is_the_shipped_recipe_with_grounding_and_physics(rt, base):
    defaults = TrainConfig()
    assert base.features == Path("data/synth/features") and base.steps == 600
    assert base.use_dyn and base.use_act and base.grounding and base.prior == "student_t"
    assert replace(base, root=None, out=defaults.out, features=None, steps=defaults.steps,
                   progress=defaults.progress) == defaults


def test_default_grid_is_variants_x_filters_x_seeds_with_identical_configs_trained_once(rt, base, tmp_path):
    grid = rt.run_grid(base, rt.VARIANTS, (11, 0), (0, 1, 2), tmp_path)
    # 18 rows, of which "L_diff + L_dyn + L_act" and "Student-t, fitted nu" are the full model: 16 configs.
    assert len(rt.VARIANTS) == 18 and len(grid) == 16 * 2 * 3
    assert len({r.name for r in grid}) == len(grid) and len({r.config for r in grid}) == len(grid)
    full = [r for r in grid if r.variants[0] == "full"]
    assert len(full) == 6
    assert all(r.variants == ("full", "L_diff + L_dyn + L_act", "Student-t, fitted nu") for r in full)
    assert {(r.config.smooth_window, r.config.seed) for r in full} == {(w, s) for w in (11, 0) for s in (0, 1, 2)}
    assert all(r.config.out == tmp_path / r.name for r in grid)
    assert [r.config.seed for r in grid] == sorted(r.config.seed for r in grid)  # one seed's pairs at a time
    by_name = {r.name: r for r in grid}
    geo = by_name["w_o_geometric-sg0-seed2"].config
    assert replace(geo, out=base.out) == replace(base, geometric=False, smooth_window=0, seed=2)
    nu5 = by_name["fixed_nu_5-sg11-seed1"].config
    assert (nu5.prior, nu5.prior_nu, nu5.use_dyn, nu5.use_act) == ("student_t_fixed_nu", 5.0, True, True)
    assert by_name["l_diff-sg11-seed0"].variants == ("L_diff",)
    kp = by_name["hand_keypoint_tokens-sg11-seed0"].config
    assert kp.hand_keypoints and replace(kp, out=base.out) == replace(base, hand_keypoints=True)
    assert not by_name["l_diff-sg11-seed0"].config.use_dyn and not by_name["l_diff-sg11-seed0"].config.use_act


def test_dedup_follows_the_configs_not_the_names(rt, base, tmp_path):
    """With L_act off in the base, "L_diff + L_dyn" is the full model and "L_diff + L_act" is "L_diff"."""
    grid = rt.run_grid(replace(base, use_act=False), rt.VARIANTS, (11,), (0,), tmp_path)
    serves = {r.name: r.variants for r in grid}
    assert serves["full-sg11-seed0"] == ("full", "L_diff + L_dyn", "L_diff + L_dyn + L_act", "Student-t, fitted nu")
    assert serves["l_diff-sg11-seed0"] == ("L_diff", "L_diff + L_act")
    assert len(grid) == 14  # "prediction's forces" differs from L_diff in act_forces, unused without L_act


def test_runs_option_selects_the_runs_serving_the_variants(rt, base, tmp_path):
    grid = rt.run_grid(base, rt.VARIANTS, (11, 0), (0, 1), tmp_path)
    assert rt.select_runs(grid, None) == grid
    shared = rt.select_runs(grid, ["L_diff + L_dyn + L_act"])  # trained under the full model's directory
    assert sorted(r.name for r in shared) == sorted(f"full-sg{w}-seed{s}" for w in (11, 0) for s in (0, 1))
    two = rt.select_runs(grid, ["Gaussian", "w/o interaction"])
    assert {r.variants for r in two} == {("Gaussian",), ("w/o interaction",)} and len(two) == 8


def test_run_names(rt):
    assert rt.run_name("w/o geometric", 11, 0) == "w_o_geometric-sg11-seed0"
    assert rt.run_name("fixed nu=5", 0, 2) == "fixed_nu_5-sg0-seed2"
    assert len({rt.run_name(n, 11, 0) for n in rt.VARIANT_NAMES}) == len(rt.VARIANT_NAMES)


def test_options_parse_into_the_config_and_are_validated(rt):
    cfg = rt.parse_args(["--runs", "full", "w/o geometric", "--seeds", "3", "--filters", "0", "--steps", "50",
                         "--max-clips", "4"])
    assert (cfg.runs, cfg.seeds, cfg.filters, cfg.steps, cfg.max_clips) == (("full", "w/o geometric"), (3,), (0,),
                                                                            50, 4)
    assert rt.parse_args([]) == rt.TablesConfig()
    assert rt.command_line(rt.TablesConfig()) == ".venv/bin/python benchmarks/reconstruction_tables.py"
    assert rt.command_line(cfg).endswith("--steps 50 --seeds 3 --filters 0 --max-clips 4")
    only = rt.parse_args(["--tables-only", "--seeds", "3"])
    assert only.tables_only and rt.command_line(only).endswith("reconstruction_tables.py --seeds 3")
    part = rt.parse_args(["--train-only", "--seeds", "3"])
    assert part.train_only and rt.command_line(part).endswith("reconstruction_tables.py --seeds 3")
    for bad, msg in (({"runs": ("fulll",)}, "unknown variant 'fulll'"), ({"filters": (10,)}, "odd window"),
                     ({"seeds": (0, 0)}, "distinct"), ({"steps": 0}, "positive"),
                     ({"tables_only": True, "train_only": True}, "at most one")):
        with pytest.raises(ValidationError, match=msg):
            rt.TablesConfig(**bad)


def test_a_run_directory_of_another_configuration_is_refused(rt, base, tmp_path):
    run = rt.run_grid(base, rt.VARIANTS[:1], (11,), (0,), tmp_path)[0]
    assert not rt.check_run_config(run)
    (tmp_path / run.name).mkdir()
    (tmp_path / run.name / "train_config.json").write_text(json.dumps(rt.plain_config(run.config)))
    assert rt.check_run_config(run)
    other = replace(run, config=replace(run.config, steps=500))
    with pytest.raises(ValidationError, match="trained with steps=600, this grid asks steps=500"):
        rt.check_run_config(other)
    # A record from before a field existed reads that field as its default, and only as its default.
    old = {k: v for k, v in rt.plain_config(run.config).items() if k != "dyn_penalty"}
    (tmp_path / run.name / "train_config.json").write_text(json.dumps(old))
    assert rt.check_run_config(run)
    with pytest.raises(ValidationError, match="trained with dyn_penalty='charbonnier', this grid asks dyn_penalty='squared'"):
        rt.check_run_config(replace(run, config=replace(run.config, dyn_penalty="squared")))


# --------------------------------------------------------------------------------------------- aggregation
def test_mean_and_sample_std_over_the_finished_seeds(rt, base, tmp_path):
    grid = rt.run_grid(base, rt.VARIANTS, (11, 0), (0, 1, 2), tmp_path)
    results = {"w_o_geometric-sg11-seed0": _metrics(10.0), "w_o_geometric-sg11-seed1": _metrics(12.0),
               "w_o_geometric-sg11-seed2": _metrics(17.0), "w_o_geometric-sg0-seed1": _metrics(4.0)}
    results["w_o_geometric-sg11-seed2"]["rows"]["DynamicHOI"]["accel_mm_f2"] = None  # no frame to average
    row = rt.variant_row("w/o geometric", 11, grid, results)
    mpjpe = row.cells[rt.METRICS.index("mpjpe_mm")]
    # mean (10 + 12 + 17) / 3 = 13; sample variance ((-3)^2 + (-1)^2 + 4^2) / (3 - 1) = 13
    assert (row.finished, row.planned, mpjpe.n_seeds) == (3, 3, 3)
    assert mpjpe.mean == pytest.approx(13.0) and mpjpe.std == pytest.approx(math.sqrt(13.0))
    accel = row.cells[rt.METRICS.index("accel_mm_f2")]
    assert (accel.mean, accel.std, accel.n_seeds) == (pytest.approx(11.0), pytest.approx(math.sqrt(2.0)), 2)
    assert rt.format_cell("mpjpe_mm", mpjpe, row.finished) == "13.00 ± 3.61"
    assert rt.format_cell("accel_mm_f2", accel, row.finished) == "11.00 ± 1.41 (n=2)"
    assert rt.format_cell("auc", mpjpe, row.finished) == "13.000 ± 3.606"  # AUC keeps 3 decimals
    one = rt.variant_row("w/o geometric", 0, grid, results)  # n = 1: the value, no spread
    cell = one.cells[0]
    assert (one.finished, one.planned, cell.mean, cell.std) == (1, 3, 4.0, None)
    assert rt.format_cell("mpjpe_mm", cell, one.finished) == "4.00" and rt.format_n(one) == "1 of 3"


def test_a_run_shared_by_variants_counts_for_each(rt, base, tmp_path):
    grid = rt.run_grid(base, rt.VARIANTS, (11,), (0, 1), tmp_path)
    results = {"full-sg11-seed0": _metrics(1.0), "full-sg11-seed1": _metrics(3.0)}
    rows = [rt.variant_row(n, 11, grid, results) for n in ("full", "L_diff + L_dyn + L_act", "Student-t, fitted nu")]
    assert all((r.finished, r.cells[0].mean, r.cells[0].std) == (2, 2.0, pytest.approx(math.sqrt(2.0)))
               for r in rows)


def test_baseline_rows_come_from_a_metrics_json_without_seed(rt):
    shipped = _metrics(5.0, **{"input estimates": {"mpjpe_mm": 12.0}, "smoothing (SG, window 15)": {"mpjpe_mm": 11.5}})
    rows = rt.baseline_rows(shipped)
    assert [r.label for r in rows] == ["input estimates", "smoothing (SG, window 15)"]
    assert rows[0].cells[0].mean == 12.0 and rows[0].cells[1] is None and rt.format_n(rows[0]) == "-"
    assert rt.format_cell("mpjpe_mm", rows[1].cells[0], rows[1].finished) == "11.50"


# ----------------------------------------------------------------------------------------------- rendering
def _rows(md: str, title: str) -> dict[str, list[str]]:
    """{first cell: cells} of the markdown table under `## title`."""
    lines = md.splitlines()
    start = lines.index(f"## {title}") + 2
    table = lines[start:lines.index("", start)]
    return {cells[0]: cells for cells in ([c.strip() for c in line.strip("|").split("|")] for line in table)
            if cells[0] != "---"}


def test_tables_mark_missing_runs(rt, base, tmp_path):
    cfg = rt.TablesConfig(out=tmp_path, seeds=(0, 1, 2), filters=(11, 0))
    grid = rt.run_grid(base, rt.VARIANTS, cfg.filters, cfg.seeds, tmp_path)
    results = {r.name: _metrics(2.0 + r.config.seed) for r in grid if r.name != "cauchy-sg0-seed1"}
    results = {k: v for k, v in results.items() if not k.startswith("w_o_interaction-sg11")}
    baselines = rt.baseline_rows(_metrics(0.0, **{"input estimates": {"mpjpe_mm": 12.0}}))
    nll = {"Cauchy": 1.25, "Student-t, fitted nu": 0.75}
    sections = rt.ablation_sections(grid, results, baselines, cfg.filters, nll)
    assert [s.title for s in sections][:2] == ["Modules, output filter on (Savitzky-Golay, window 11)",
                                               "Modules, output filter off"]
    assert len(sections) == 6 and all(s.rows[0].label == "input estimates" for s in sections)
    missing = rt.missing_runs(grid, results)
    assert missing == ["w_o_interaction-sg11-seed0", "w_o_interaction-sg11-seed1", "cauchy-sg0-seed1",
                       "w_o_interaction-sg11-seed2"]
    prov = rt.provenance("0123456789abcdef", cfg, base, 48, missing, len(grid))
    assert "commit 0123456" in prov and "600 steps" in prov and "seeds 0, 1, 2" in prov and "(48 clips)" in prov
    assert f"PARTIAL: 4 of 96 runs missing ({', '.join(missing)})" in prov
    assert "all 72 runs finished" in rt.provenance("abc", cfg, base, 48, [], 72)
    md = rt.render_markdown(sections, prov, rt.command_line(cfg))
    on = _rows(md, "Modules, output filter on (Savitzky-Golay, window 11)")
    off = _rows(md, "Modules, output filter off")
    assert on["w/o interaction"][1:] == ["-"] * len(rt.METRICS) + ["0 of 3"]  # no seed finished
    # seeds 0, 1, 2 give 2, 3, 4: mean 3, std 1
    assert off["w/o interaction"][1:] == [("3.000 ± 1.000" if k == "auc" else "3.00 ± 1.00")
                                          for k in rt.METRICS] + ["3"]
    assert on["input estimates"][1:3] == ["12.00", "-"] and on["input estimates"][-1] == "-"
    prior_on = _rows(md, "Actuation prior distribution, output filter on (Savitzky-Golay, window 11)")
    prior_off = _rows(md, "Actuation prior distribution, output filter off")
    assert prior_on["Cauchy"][-2:] == ["3", "1.250"] and prior_on["Gaussian"][-1] == "-"
    # Cauchy without the filter lost seed 1: 2 and 4, mean 3, std sqrt(2)
    assert prior_off["Cauchy"][1] == "3.00 ± 1.41" and prior_off["Cauchy"][-2:] == ["2 of 3", "1.250"]
    assert prior_off["Student-t, fitted nu"][-1] == "0.750" and "held-out NLL" in prior_off["method"]
    lines = rt.render_csv(sections, prov).splitlines()
    assert lines[0].startswith("table,smooth_window,method,n,planned,mpjpe_mm_mean,mpjpe_mm_std,")
    cauchy_csv = [line for line in lines if ",Cauchy," in line]
    assert cauchy_csv[1].startswith("distribution,0,Cauchy,2,3,3.0000,1.4142,") and ",1.2500," in cauchy_csv[1]
    assert len(lines) == 1 + sum(len(s.rows) for s in sections)


def test_distribution_priors_follow_the_variants(rt, base):
    priors = rt.variant_priors(base)
    assert list(priors) == ["Student-t, fitted nu", "fixed nu=5", "Gaussian", "Laplace", "Cauchy"]
    assert (priors["fixed nu=5"].family, priors["fixed nu=5"].nu) == ("student_t_fixed_nu", 5.0)
    assert priors["Student-t, fitted nu"].family == "student_t" and priors["Cauchy"].family == "cauchy"


def test_a_kept_record_finishes_a_run_in_a_fresh_checkout(rt, base, tmp_path):
    run = rt.run_grid(base, rt.VARIANTS[:1], (11,), (0,), tmp_path / "runs")[0]
    kept = tmp_path / "kept"
    assert rt.finished_dir(run, kept) is None and rt.load_results([run], kept) == {}
    d = Path(run.config.out)
    (d / "rec").mkdir(parents=True)
    (d / "train_config.json").write_text(json.dumps(rt.plain_config(run.config)))
    (d / "rec" / "metrics.json").write_text(json.dumps(_metrics(7.0)))
    (d / "checkpoint.pt").write_bytes(b"large")
    rt.keep_run(run, kept)
    assert sorted(p.relative_to(kept).as_posix() for p in kept.rglob("*") if p.is_file()) == [
        f"{run.name}/rec/metrics.json", f"{run.name}/train_config.json"]  # no checkpoint; no stats in this run
    shutil.rmtree(d)  # the run directory is gone (a fresh checkout): the kept record still counts
    assert rt.finished_dir(run, kept) == kept / run.name
    assert rt.load_results([run], kept)[run.name] == _metrics(7.0)
    other = replace(run, config=replace(run.config, steps=500))
    with pytest.raises(ValidationError, match="this grid asks steps=500"):
        rt.load_results([other], kept)


def test_a_kept_record_keeps_loadable_physics_statistics(rt, base, tmp_path):
    """The table's L_act optimum loads the full run's PhysicsStats from its kept record: the record must hold
    the two prior files that physics_stats.npz refers to."""
    import numpy as np
    import torch

    from dhoi_bench.core.physics.physics_stats import PhysicsStats
    from dhoi_bench.core.physics.prior import PriorConfig, fit_prior

    run = rt.run_grid(base, rt.VARIANTS[:1], (11,), (0,), tmp_path / "runs")[0]
    d = Path(run.config.out)
    rng = np.random.default_rng(0)
    stats = PhysicsStats(torch.ones(51), torch.ones(6), fit_prior(rng.standard_t(3.0, (200, 4)), PriorConfig()),
                         act_mode="residual", act_forces="truth",
                         prior_loaded=fit_prior(rng.normal(size=(200, 4)), PriorConfig()))
    stats.save(d / "physics_stats.npz")
    (d / "rec").mkdir(parents=True)
    (d / "train_config.json").write_text(json.dumps(rt.plain_config(run.config)))
    (d / "rec" / "metrics.json").write_text(json.dumps(_metrics(7.0)))
    kept = tmp_path / "kept"
    rt.keep_run(run, kept)
    shutil.rmtree(d)
    back = PhysicsStats.load(rt.finished_dir(run, kept) / "physics_stats.npz")
    x = torch.as_tensor(rng.normal(size=(5, 4)))
    assert torch.equal(back.prior.nll(x), stats.prior.nll(x))
    assert torch.equal(back.prior_loaded.nll(x), stats.prior_loaded.nll(x))


def test_a_run_finished_meanwhile_by_another_part_of_the_grid_is_not_trained_again(rt, base, tmp_path,
                                                                                   monkeypatch):
    import dhoi_bench.core.model.train as train_mod
    import dhoi_bench.training as training

    first, second = rt.run_grid(base, rt.VARIANTS[:2], (0,), (0,), tmp_path / "runs")
    kept = tmp_path / "kept"
    trained = []

    def fake_train(cfg, dataset, physics=None):
        trained.append(Path(cfg.out).name)
        if Path(cfg.out).name == first.name:  # meanwhile another process finishes (and keeps) the second run
            (kept / second.name / "rec").mkdir(parents=True)
            (kept / second.name / "train_config.json").write_text(json.dumps(rt.plain_config(second.config)))
            (kept / second.name / "rec" / "metrics.json").write_text(json.dumps(_metrics(3.0)))

    def fake_score(cfg, estimates, checkpoint, out):
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(_metrics(5.0)))
        return _metrics(5.0)

    monkeypatch.setattr(training, "build_pairs", lambda cfg: ([], []))
    monkeypatch.setattr(training, "build_physics", lambda cfg, pairs, clips, cache=None: (None, pairs))
    monkeypatch.setattr(train_mod, "WindowDataset", lambda pairs, window, stride: pairs)
    monkeypatch.setattr(train_mod, "train", fake_train)
    monkeypatch.setattr(rt, "_score", fake_score)
    rt._train_and_score([first, second], rt.TablesConfig(out=tmp_path / "runs", results=kept), tmp_path / "est")
    assert trained == [first.name]
    assert rt.load_results([first, second], kept) == {first.name: _metrics(5.0), second.name: _metrics(3.0)}


def test_train_only_trains_and_keeps_records_but_writes_no_tables(rt, tmp_path, monkeypatch):
    (tmp_path / "features").mkdir()
    trained = []
    monkeypatch.setattr(rt, "_estimates", lambda root, path: path)
    monkeypatch.setattr(rt, "_score", lambda cfg, estimates, checkpoint, out: _metrics(5.0))
    monkeypatch.setattr(rt, "_train_and_score", lambda todo, cfg, estimates: trained.extend(r.name for r in todo))
    cfg = rt.TablesConfig(features=tmp_path / "features", out=tmp_path / "runs", results=tmp_path / "kept",
                          leaderboard=tmp_path / "lb", runs=("L_diff",), seeds=(0,), filters=(0,), train_only=True)
    assert rt.run(cfg) == []
    assert trained == ["l_diff-sg0-seed0"] and not (tmp_path / "lb").exists()
