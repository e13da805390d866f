"""Per-dataset reconstruction tables: the paper's columns and units per dataset, the AUC column as the AUC of the
Procrustes-aligned errors, the published rows (checked against the paper's LaTeX when it is present) shown only
for the real datasets, and the committed tables regenerated from the committed results."""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dhoi_bench.core.eval import metrics as M
from dhoi_bench.core.eval.evaluate import (
    DATASET_TABLES, evaluate, format_metric, object_info_from_meshes, table_blocks)
from dhoi_bench.core.eval.reported import REPORTED, reported_rows
from dhoi_bench.core.hand.mano import ManoLayer, load_mano
from dhoi_bench.core.trajectory import HOITrajectory
from dhoi_bench.leaderboard import load_reconstruction, reconstruction_tables

REPO = Path(__file__).resolve().parents[1]
PAPER = Path("/work/shared/paper/DynamicHOI.tex")
ALL_KEYS = ("mpjpe_mm", "pa_mpjpe_mm", "pa_auc", "auc", "accel_mm_f2", "pa_v_mm", "auc_v", "f5", "f15",
            "w_mpjpe_cm", "wa_mpjpe_cm", "rte_pct", "add_auc10", "add_auc30", "adds_auc10", "adds_auc30", "d01_pct",
            "deg5cm5_pct", "obj_accel_mm_f2", "ho_offset_mm", "frames")


def _cols(dataset, keys=ALL_KEYS):
    return [[k for k, _ in b.columns] for b in table_blocks(dataset, keys)]


def test_columns_per_dataset_follow_the_paper():
    obj = ["add_auc10", "add_auc30", "adds_auc10", "adds_auc30", "d01_pct", "obj_accel_mm_f2", "deg5cm5_pct"]
    dex = ["mpjpe_mm", "pa_mpjpe_mm", "pa_auc", "accel_mm_f2"]
    assert _cols("dexycb") == [dex, obj, ["ho_offset_mm", "auc", "frames", "pa_v_mm", "auc_v", "f5", "f15",
                                          "w_mpjpe_cm", "wa_mpjpe_cm", "rte_pct"]]
    assert _cols("synth") == _cols("dexycb")  # the built-in data is in the DexYCB layout
    assert _cols("ho3d")[0] == ["pa_mpjpe_mm", "pa_auc", "pa_v_mm", "auc_v", "f5", "f15", "accel_mm_f2"]
    assert _cols("ho3d")[1] == obj
    assert _cols("hot3d")[:2] == [["w_mpjpe_cm", "wa_mpjpe_cm", "pa_mpjpe_mm", "accel_mm_f2", "rte_pct"], obj]
    assert [b.paper for b in table_blocks("hot3d", ALL_KEYS)] == [True, True, False]
    assert [b.paper for b in table_blocks("dexycb", ALL_KEYS)] == [True, False, False]
    labels = {k: label for b in table_blocks("hot3d", ALL_KEYS) for k, label in b.columns}
    assert labels["w_mpjpe_cm"] == "W-MPJPE [cm]" and labels["wa_mpjpe_cm"] == "WA-MPJPE [cm]"
    assert labels["pa_mpjpe_mm"] == "PA-MPJPE [mm]" and labels["rte_pct"] == "RTE [%]"
    assert labels["accel_mm_f2"] == labels["obj_accel_mm_f2"].replace("Obj ", "") == "ACCEL [mm/f^2]"
    # a paper block is shown even when the results lack its keys; suite blocks only with values; other keys kept
    assert _cols("hot3d", ["mpjpe_mm", "my_metric"]) == [
        ["w_mpjpe_cm", "wa_mpjpe_cm", "pa_mpjpe_mm", "accel_mm_f2", "rte_pct"], obj, ["mpjpe_mm", "my_metric"]]
    assert _cols("somewhere", ["mpjpe_mm"]) == [dex]


def test_format_metric():
    assert [format_metric(k, v) for k, v in (("pa_auc", 0.89349), ("f5", 0.5), ("w_mpjpe_cm", 5.255),
                                             ("frames", 5086.0), ("rte_pct", None), ("accel_mm_f2", math.nan))] \
        == ["0.893", "0.500", "5.25", "5086", "-", "-"]


def _traj(R, trans, betas, obj_t):
    T = len(R)
    return HOITrajectory(hand_rotmats=R, hand_trans=trans, betas=betas, side="right",
                         obj_rotmat=np.tile(np.eye(3), (T, 1, 1)), obj_trans=obj_t, object_name="025_mug", fps=30.0,
                         frame="camera", gravity=np.array([0.0, 9.81, 0.0]), K=np.eye(3), T_world_cam=None,
                         contact=None, valid=None, clip_id="c")


def test_auc_column_is_the_auc_of_the_procrustes_errors():
    """A rigid rotation of the whole hand about its wrist: zero PA error (AUC 1) but a large root-relative error;
    then a noisy hand, where AUC = 1 - PA-MPJPE / 50 mm up to the grid (all errors < 50 mm), as the paper's
    values satisfy (1 - 5.33 / 50 = 0.893)."""
    layers = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}
    rng = np.random.default_rng(0)
    T = 6
    R = Rotation.from_rotvec(0.3 * rng.standard_normal((T * 16, 3))).as_matrix().reshape(T, 16, 3, 3)
    trans = np.array([0.0, 0.0, 0.5]) + 0.01 * rng.standard_normal((T, 3))
    betas = 0.3 * rng.standard_normal(10)
    obj_t = trans + 0.05
    gt = _traj(R, trans, betas, obj_t)
    turned = R.copy()
    turned[:, 0] = Rotation.from_rotvec([0.0, 0.6, 0.0]).as_matrix() @ R[:, 0]  # root rotates about J0(betas)
    m = evaluate([gt.replace(hand_rotmats=turned)], [gt], layers, object_info_from_meshes())
    assert m["pa_mpjpe_mm"] < 1e-6 and m["pa_auc"] >= 1 - 0.5 / 99 - 1e-12  # round-off misses only threshold 0
    assert m["mpjpe_mm"] > 20 and m["auc"] < 0.7
    noisy = R @ Rotation.from_rotvec(0.15 * rng.standard_normal((T * 16, 3))).as_matrix().reshape(T, 16, 3, 3)
    m = evaluate([gt.replace(hand_rotmats=noisy)], [gt], layers, object_info_from_meshes())
    with torch.no_grad():
        jp = layers["right"].forward_rotmats(torch.as_tensor(noisy), torch.as_tensor(betas).expand(T, 10),
                                             torch.as_tensor(trans)).joints.numpy()
        jg = layers["right"].forward_rotmats(torch.as_tensor(R), torch.as_tensor(betas).expand(T, 10),
                                             torch.as_tensor(trans)).joints.numpy()
    pa = M.pa_point_errors(jp, jg)
    assert pa.max() < 0.05
    assert m["pa_auc"] == pytest.approx(M.pck_auc(pa), abs=1e-12)
    assert m["pa_auc"] == pytest.approx(1.0 - m["pa_mpjpe_mm"] / 50.0, abs=1.0 / 99)
    assert m["pa_auc"] != pytest.approx(m["auc"], abs=1e-3)


def _results(tmp_path, datasets):
    rows = {"input estimates": {k: 1.0 + i for i, k in enumerate(ALL_KEYS)},
            "DynamicHOI": {k: 0.5 + i for i, k in enumerate(ALL_KEYS)}}
    rows["DynamicHOI"]["rte_pct"] = None  # a metric with no frame to average
    res = tmp_path / "results"
    (res / "reconstruction").mkdir(parents=True)
    for d in datasets:
        (res / "reconstruction" / f"{d}.json").write_text(json.dumps({"rows": rows, "dataset": d}))
    return res, rows


def test_one_table_per_dataset_with_its_columns_and_reported_rows_only_for_real_data(tmp_path):
    res, rows = _results(tmp_path, ("synth", "ho3d", "hot3d", "dexycb"))
    recon = load_reconstruction(res)
    assert "rte_pct" not in recon["hot3d"]["DynamicHOI"]
    written = reconstruction_tables(recon, tmp_path / "out")
    assert sorted(p.name for p in written) == sorted(f"reconstruction_{d}.{e}" for d in ("synth", "ho3d", "hot3d",
                                                                                         "dexycb")
                                                      for e in ("md", "csv", "tex"))
    hot = (tmp_path / "out" / "reconstruction_hot3d.md").read_text()
    section = hot.split("## Hand (the paper's HOT3D columns, Table 1a)\n")[1].split("\n## ")[0]
    assert "| method | W-MPJPE [cm] | WA-MPJPE [cm] | PA-MPJPE [mm] | ACCEL [mm/f^2] | RTE [%] |" in section
    w, wa, pa, acc, rte = (rows["input estimates"][k] for k in ("w_mpjpe_cm", "wa_mpjpe_cm", "pa_mpjpe_mm",
                                                                 "accel_mm_f2", "rte_pct"))
    assert f"| input estimates | {w:.2f} | {wa:.2f} | {pa:.2f} | {acc:.2f} | {rte:.2f} |" in section
    assert f"| DynamicHOI | {rows['DynamicHOI']['w_mpjpe_cm']:.2f} |" in section and " | - |\n" in section
    assert "| DynamicHOI [reported in DynamicHOI Table 1a (tab:hot3d)] | 5.26 | 1.83 | 4.15 | 1.68 | 73.49 |" \
        in section
    assert "FoundationPose" not in section  # a published row only where it has a value
    obj = hot.split("## Object (the paper's HOT3D columns, Table 1a)\n")[1].split("\n## ")[0]
    assert "| FoundationPose* [reported in DynamicHOI Table 1a (tab:hot3d)] | 12.80 | 38.90 | 25.30 | 52.80 | " \
           "6.50 | 70.15 | 6.70 |" in obj
    extra = hot.split("## Suite extras (not in the paper)\n")[1]
    assert "H-O offset [mm]" in extra and "[reported" not in extra.split("\n\n")[0]
    for d in ("ho3d", "dexycb"):
        assert "[reported in DynamicHOI" in (tmp_path / "out" / f"reconstruction_{d}.md").read_text()
    synth = {e: (tmp_path / "out" / f"reconstruction_synth.{e}").read_text() for e in ("md", "csv", "tex")}
    assert all("reported" not in text and "WiLoR" not in text for text in synth.values())
    assert "## Object (suite; the paper reports objects on HOT3D only)" in synth["md"]
    csv = (tmp_path / "out" / "reconstruction_hot3d.csv").read_text().splitlines()
    assert csv[0].startswith("method,source,w_mpjpe_cm,wa_mpjpe_cm,pa_mpjpe_mm,accel_mm_f2,rte_pct,add_auc10,")
    assert csv[1].startswith("input estimates,measured,") and any(
        line.startswith("DynamicHOI,reported: DynamicHOI Table 1a (tab:hot3d),5.26,1.83,4.15,1.68,73.49")
        for line in csv)


def _paper_rows(label: str) -> dict[str, list[float | None]]:
    """{method: cells} of a subtable of the paper's Table 1, parsed from its LaTeX."""
    tex = PAPER.read_text()
    body = tex.split(f"\\label{{{label}}}")[1].split("\\bottomrule")[0]
    rows = {}
    for raw in body.replace("\n", "").split("\\\\"):
        raw = re.sub(r"\\(textbf|underline)\{([^}]*)\}", r"\2", raw).replace("$\\repro$", "*")
        raw = raw.replace("\\method", "DynamicHOI").replace("\\midrule", "").strip()
        cells = [c.strip() for c in raw.split("&")]
        if len(cells) < 4 or "Method" in cells[0]:
            continue
        rows[cells[0]] = [None if c == "--" else float(c) for c in cells[1:]]
    return rows


@pytest.mark.skipif(not PAPER.is_file(), reason="the paper's LaTeX is not on this machine")
@pytest.mark.parametrize("dataset,label", [("hot3d", "tab:hot3d"), ("ho3d", "tab:ho3d"), ("dexycb", "tab:dexycb")])
def test_reported_rows_are_the_papers_numbers(dataset, label):
    paper = _paper_rows(label)
    keys = [k for b in DATASET_TABLES[dataset] if b.paper for k, _ in b.columns]
    assert [r.method for r in REPORTED[dataset]] == list(paper)
    for row in REPORTED[dataset]:
        assert label in row.table
        assert [row.values.get(k) for k in keys] == paper[row.method], row.method


def test_no_reported_rows_for_the_built_in_data():
    assert reported_rows("synth") == () and reported_rows("anything") == ()
    assert set(REPORTED) == {"dexycb", "ho3d", "hot3d"}


def test_committed_tables_are_generated_from_the_committed_results(tmp_path):
    recon = load_reconstruction(REPO / "leaderboards" / "results")
    for path in reconstruction_tables(recon, tmp_path):
        assert path.read_bytes() == (REPO / "leaderboards" / path.name).read_bytes(), path.name
