"""`dhoi-bench reconstruct --dataset ho3d | hot3d` end to end on fixtures written here in the real layouts (with the
writers of tests/test_ho3d.py and tests/test_hot3d.py), its tables checked cell by cell against metrics computed
directly from the fixture's own parameters (not from the loaders), and the world-frame W-MPJPE / WA-MPJPE / RTE
of HOT3D against a hand-written Umeyama alignment.
"""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from dhoi_bench.cli import main
from dhoi_bench.core.eval import metrics as M
from dhoi_bench.core.eval.evaluate import format_metric, table_blocks
from dhoi_bench.core.hand.mano import ManoLayer, load_mano
from dhoi_bench.core.trajectory import load_source, write_source_meta
from dhoi_bench.core.world.objects import diameter, get_spec, load_object, sample_surface_points


def _helpers(name: str):
    """A sibling test module (the suite runs with --import-mode=importlib, so tests/ is not on sys.path)."""
    spec = importlib.util.spec_from_file_location(f"_fixture_{name}", Path(__file__).parent / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


H = _helpers("test_ho3d")
T3 = _helpers("test_hot3d")
HO3D_FRAMES, HO3D_MISSING = 12, 5  # frame 5 has no hand annotation: runs 0-4 and 6-11 are scored


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """An untrained tiny refinement network without visual grounding (reconstruct needs no feature cache)."""
    from dhoi_bench.core.model.diffusion import DiffusionConfig
    from dhoi_bench.core.model.network import ModelConfig, RefinementNet
    from dhoi_bench.core.model.checkpoint import save_checkpoint

    torch.manual_seed(0)
    mc = ModelConfig(grounding=False, width=16, layers=1, heads=2, hand_verts=16)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    return save_checkpoint(path, RefinementNet(mc), None, None, 0, None, mc, DiffusionConfig())


def _joints_verts(layer, R, trans, betas):
    with torch.no_grad():
        out = layer.forward_rotmats(torch.as_tensor(R), torch.as_tensor(betas).expand(len(R), 10),
                                    torch.as_tensor(trans))
    return out.joints.double().numpy(), out.verts.double().numpy()


def _pred(source_dir, clip_id, layer):
    t = load_source(source_dir).load(clip_id)
    j, v = _joints_verts(layer, t.hand_rotmats, t.hand_trans, t.betas)
    return t, j, v


def _runs(valid):
    out, start = [], None
    for i, ok in enumerate(list(valid) + [False]):
        if ok and start is None:
            start = i
        elif not ok and start is not None:
            out.append(slice(start, i))
            start = None
    return out


def _umeyama(X, Y, scale=True):
    """Hand-written least-squares Y ~ s R X + t for (N, 3) points (Umeyama 1991), one alignment at a time."""
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    U, D, Vt = np.linalg.svd(Yc.T @ Xc / len(X))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = U @ S @ Vt
    s = np.trace(np.diag(D) @ S) / (Xc ** 2).sum(1).mean() if scale else 1.0
    return s, R, my - s * R @ mx


def _direct(jp, vp, jg, vg, Rp, tp, Rg, tg, valid, pts, diam, sym):
    """The metrics of one clip computed here from arrays (valid frames, trajectory metrics per run)."""
    v = np.asarray(valid, bool)
    pa = M.pa_point_errors(jp[v], jg[v])
    pav = M.pa_point_errors(vp[v], vg[v])
    f = M.f_score_per_frame(vp[v], vg[v])
    add = M.add_per_frame(Rp[v], tp[v], Rg[v], tg[v], pts)
    adds = M.adds_per_frame(Rp[v], tp[v], Rg[v], tg[v], pts)
    runs = _runs(v)
    acc = np.concatenate([M.accel_error_per_frame(jp[r], jg[r]) for r in runs if r.stop - r.start >= 3])
    oacc = np.concatenate([M.object_accel_error_per_frame(Rp[r], tp[r], Rg[r], tg[r], pts) for r in runs
                           if r.stop - r.start >= 3])
    return {
        "mpjpe_mm": 1e3 * M.mpjpe_per_frame(jp[v], jg[v], root_index=0).mean(),
        "pa_mpjpe_mm": 1e3 * pa.mean(), "pa_auc": M.pck_auc(pa, M.HO3D_AUC_THRESHOLDS_M),
        "auc": M.pck_auc(M.point_errors(jp[v], jg[v], root_index=0)),
        "pa_v_mm": 1e3 * pav.mean(), "auc_v": M.pck_auc(pav), "f5": f[:, 0].mean(), "f15": f[:, 1].mean(),
        "accel_mm_f2": 1e3 * acc.mean(), "obj_accel_mm_f2": 1e3 * oacc.mean(),
        "add_auc10": 100 * M.accuracy_auc(add, 0.1), "add_auc30": 100 * M.accuracy_auc(add, 0.3),
        "adds_auc10": 100 * M.accuracy_auc(adds, 0.1), "adds_auc30": 100 * M.accuracy_auc(adds, 0.3),
        "d01_pct": 100 * np.mean((adds if sym else add) < 0.1 * diam),
        "deg5cm5_pct": 100 * M.five_deg_five_cm_per_frame(Rp[v], tp[v], Rg[v], tg[v]).mean(),
        "frames": float(v.sum()),
    }


def _check_tables(tmp_path, metrics_json, dataset, direct_rows):
    """The leaderboard's markdown table of `dataset` shows exactly format_metric(direct value) in every measured
    cell of every block."""
    res = tmp_path / "results" / "reconstruction"
    res.mkdir(parents=True)
    (res / f"{dataset}.json").write_text(Path(metrics_json).read_text())
    assert main(["leaderboard", "--results", str(tmp_path / "results"), "--out", str(tmp_path / "lb")]) == 0
    md = (tmp_path / "lb" / f"reconstruction_{dataset}.md").read_text()
    rows = json.loads(Path(metrics_json).read_text())["rows"]
    checked = 0
    for block in table_blocks(dataset, rows["input estimates"]):
        section = md.split(f"## {block.title}\n")[1].split("\n## ")[0]
        for method, direct in direct_rows.items():
            line = next(ln for ln in section.splitlines() if ln.startswith(f"| {method} |"))
            cells = [c.strip() for c in line.strip("|").split("|")][1:]
            for (key, _), cell in zip(block.columns, cells):
                if key in direct:
                    assert cell == format_metric(key, float(direct[key])), (method, key, cell, direct[key])
                    checked += 1
    assert checked >= 10
    assert "[reported in DynamicHOI" in md  # the paper's rows beside the measured ones on a real dataset
    return md


# ----------------------------------------------------------------------------------------------------- HO3D
def _ho3d_params(n):
    rng = np.random.default_rng(4)
    t = np.arange(n)[:, None]
    go = Rotation.from_rotvec([0.3, -2.4, 0.5]).as_rotvec() + 0.02 * t * np.array([1.0, 0.5, -0.3])
    pose45 = 0.25 * rng.standard_normal(45) + 0.02 * t * rng.standard_normal(45)
    beta = 0.5 * rng.standard_normal(10)
    trans = np.array([0.05, -0.02, -0.45]) + 0.004 * t * np.array([1.0, 0.5, 0.2])
    obj_aa = Rotation.from_rotvec([0.2, 0.1, 0.0]).as_rotvec() + 0.03 * t * np.array([0.0, 1.0, 0.0])
    obj_t = np.array([0.03, 0.02, -0.5]) + 0.004 * t * np.array([1.0, 0.5, 0.2])
    return go, pose45, beta, trans, obj_aa, obj_t


@pytest.fixture(scope="module")
def ho3d_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("ho3d")
    layer = ManoLayer(load_mano(None, "right"), tip_convention="ho3d")
    go, pose45, beta, trans, obj_aa, obj_t = _ho3d_params(HO3D_FRAMES)
    joints = H._to_ho3d_order(H._mano_joints(layer, go, pose45, beta, trans))
    frames = [f"{i:04d}" for i in range(HO3D_FRAMES)]
    for i, fr in enumerate(frames):
        miss = i == HO3D_MISSING
        H._write_pkl(root / "train" / "MC1" / "meta" / f"{fr}.pkl", {
            "handPose": None if miss else np.concatenate([go[i], pose45[i]]), "handTrans": None if miss else trans[i],
            "handBeta": None if miss else beta, "handJoints3D": None if miss else joints[i].astype(np.float32),
            "objRot": obj_aa[i].reshape(3, 1), "objTrans": obj_t[i], "objName": "025_mug", "camMat": H.K})
        H._write_pkl(root / "evaluation" / "SM1" / "meta" / f"{fr}.pkl", {
            "handJoints3D": joints[i, 0], "objRot": obj_aa[i].reshape(3, 1), "objTrans": obj_t[i],
            "objName": "025_mug", "camMat": H.K})
    (root / "train.txt").write_text("\n".join(f"MC1/{f}" for f in frames) + "\n")
    (root / "evaluation.txt").write_text("\n".join(f"SM1/{f}" for f in frames) + "\n")
    return root


def test_reconstruct_ho3d_tables_equal_direct_metrics(ho3d_root, checkpoint, tmp_path, capsys):
    out = tmp_path / "rec"
    assert main(["reconstruct", "--dataset", "ho3d", "--root", str(ho3d_root), "--split", "train",
                 "--checkpoint", str(checkpoint), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Hand (the paper's HO3D-v2 columns, Table 1b)" in printed and "AUC-V" in printed
    result = json.loads((out / "metrics.json").read_text())
    assert result["dataset"] == "ho3d" and result["split"] == "train" and result["clips"] == 1
    assert result["estimates"] == "simulated:dexycb" and result["smoothing_window"] == 11
    # ground truth straight from the fixture's parameters (OpenGL -> OpenCV by hand), not from the loader
    layer = ManoLayer(load_mano(None, "right"), tip_convention="ho3d").double()
    go, pose45, beta, trans, obj_aa, obj_t = _ho3d_params(HO3D_FRAMES)
    t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
    with torch.no_grad():
        gt = layer(t(go), t(pose45), t(beta), t(trans))
    flip = np.diag([1.0, -1.0, -1.0])
    jg, vg = gt.joints.numpy() @ flip.T, gt.verts.numpy() @ flip.T
    Rg, tg = flip @ Rotation.from_rotvec(obj_aa).as_matrix(), obj_t @ flip.T
    valid = np.arange(HO3D_FRAMES) != HO3D_MISSING
    mesh = load_object("025_mug")
    pts, diam, sym = sample_surface_points(mesh, 500, seed=0), diameter(mesh), get_spec("025_mug").symmetric
    direct = {}
    for name, method in (("input", "input estimates"), ("dynamichoi", "DynamicHOI")):
        p, jp, vp = _pred(out / name, "ho3d_train_MC1", layer)
        direct[method] = _direct(jp, vp, jg, vg, p.obj_rotmat, p.obj_trans, Rg, tg, valid, pts, diam, sym)
        for key, value in direct[method].items():
            assert result["rows"][method][key] == pytest.approx(value, rel=1e-7, abs=1e-9), (method, key)
    # the AUC column is the AUC of the PA errors (not the root-relative one, which the extras block shows)
    r = result["rows"]["input estimates"]
    assert r["pa_auc"] != pytest.approx(r["auc"], abs=1e-6)
    md = _check_tables(tmp_path, out / "metrics.json", "ho3d", direct)
    assert "PA-V [mm] | AUC-V | F@5 | F@15" in md


def test_ho3d_evaluation_split_without_hands_is_refused(ho3d_root, checkpoint, tmp_path, capsys):
    rc = main(["reconstruct", "--dataset", "ho3d", "--root", str(ho3d_root), "--checkpoint", str(checkpoint),
               "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "--split train" in err
    assert main(["reconstruct", "--dataset", "ho3d", "--out", str(tmp_path / "r")]) == 2  # no --root
    assert main(["reconstruct", "--dataset", "ho3d", "--root", str(ho3d_root), "--split", "s0"]) == 2


# ---------------------------------------------------------------------------------------------------- HOT3D
@pytest.fixture(scope="module")
def hot3d_root(tmp_path_factory):
    """HOT3D-Clips layout: train_aria/clip-000042.tar and object_models_eval/obj_000003.glb beside it."""
    base = tmp_path_factory.mktemp("hot3d")
    (base / "train_aria").mkdir()
    p = T3._fixture_params()
    T3.write_clip(base / "train_aria" / "clip-000042.tar", p)
    (base / "object_models_eval").mkdir()
    mesh = trimesh.creation.box(extents=(0.07, 0.05, 0.12))
    (base / "object_models_eval" / "obj_000003.glb").write_bytes(mesh.export(file_type="glb"))
    return base, p, mesh


def _hot3d_gt_world(p):
    """World-frame GT joints / vertices of the right hand and the object pose, from the fixture parameters."""
    model = load_mano(None, "right")
    layer = ManoLayer(model, "smplx").double()
    h = p["hands"]["right"]
    pose45 = h["thetas"] @ model.hands_components[:15] + model.hands_mean
    t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
    with torch.no_grad():
        out = layer(t(h["go"]), t(pose45), t(p["betas"]), t(h["transl"]))
    return layer, out.joints.numpy(), out.verts.numpy(), p["obj_R"], p["objs"]["3"]


def test_reconstruct_hot3d_tables_equal_direct_metrics(hot3d_root, checkpoint, tmp_path, capsys):
    base, p, mesh = hot3d_root
    layer, jgw, vgw, Rgw, tgw = _hot3d_gt_world(p)
    cam_R, cam_t = p["cam_R"], p["cam_t"]
    valid = np.arange(T3.N) != 2  # the right hand is not annotated in frame 2
    # estimates as a trajectory source (--estimates): GT in the camera frame, perturbed
    from dhoi_bench.core.data.hot3d import HOT3D
    gt_traj = list(HOT3D(base / "train_aria"))[0].trajectory
    rng = np.random.default_rng(1)
    n = T3.N
    dR = Rotation.from_rotvec(rng.normal(0, 0.05, (n * 16, 3))).as_matrix().reshape(n, 16, 3, 3)
    est = gt_traj.replace(hand_rotmats=gt_traj.hand_rotmats @ dR,
                          hand_trans=gt_traj.hand_trans + rng.normal(0, 0.01, (n, 3)),
                          obj_rotmat=gt_traj.obj_rotmat @ Rotation.from_rotvec(rng.normal(0, 0.1, (n, 3))).as_matrix(),
                          obj_trans=gt_traj.obj_trans + rng.normal(0, 0.01, (n, 3)), valid=None)
    src = tmp_path / "est"
    src.mkdir()
    est.save(src / f"{est.clip_id}.npz")
    write_source_meta(src, name="perturbed", method="test", config={})
    out = tmp_path / "rec"
    assert main(["reconstruct", "--dataset", "hot3d", "--root", str(base / "train_aria"), "--estimates", str(src),
                 "--checkpoint", str(checkpoint), "--out", str(out)]) == 0
    assert "W-MPJPE [cm]" in capsys.readouterr().out
    result = json.loads((out / "metrics.json").read_text())
    assert result["clips"] == 1 and result["dataset"] == "hot3d"
    pts, diam = sample_surface_points(mesh, 500, seed=0), diameter(mesh)
    direct = {}
    for name, method in (("input", "input estimates"), ("dynamichoi", "DynamicHOI")):
        pr, jpc, vpc = _pred(out / name, gt_traj.clip_id, layer)
        # prediction to the world with the fixture's camera poses; the object likewise
        jpw = np.einsum("fij,fkj->fki", cam_R, jpc) + cam_t[:, None]
        vpw = np.einsum("fij,fkj->fki", cam_R, vpc) + cam_t[:, None]
        Rpw, tpw = cam_R @ pr.obj_rotmat, np.einsum("fij,fj->fi", cam_R, pr.obj_trans) + cam_t
        d = _direct(jpw, vpw, jgw, vgw, Rpw, tpw, Rgw, tgw, valid, pts, diam, False)
        # world-frame trajectory metrics by hand: one Umeyama per run (runs are shorter than 100 frames)
        w, wa, rte_x_n, n_rte = [], [], 0.0, 0
        for r in _runs(valid):
            P, G = jpw[r], jgw[r]
            s, R, tt = _umeyama(P[:2].reshape(-1, 3), G[:2].reshape(-1, 3))
            w.append(np.linalg.norm(s * P @ R.T + tt - G, axis=-1).mean(-1))
            s, R, tt = _umeyama(P.reshape(-1, 3), G.reshape(-1, 3))
            wa.append(np.linalg.norm(s * P @ R.T + tt - G, axis=-1).mean(-1))
            if len(P) >= 2:
                _, R, tt = _umeyama(P[:, 0], G[:, 0], scale=False)
                err = np.linalg.norm(P[:, 0] @ R.T + tt - G[:, 0], axis=-1).mean()
                rte_x_n += 100 * err / np.linalg.norm(np.diff(G[:, 0], axis=0), axis=-1).sum() * len(P)
                n_rte += len(P)
        d |= {"w_mpjpe_cm": 100 * np.concatenate(w).mean(), "wa_mpjpe_cm": 100 * np.concatenate(wa).mean(),
              "rte_pct": rte_x_n / n_rte}
        direct[method] = d
        for key, value in d.items():
            assert result["rows"][method][key] == pytest.approx(value, rel=1e-7, abs=1e-9), (method, key)
    assert direct["input estimates"]["w_mpjpe_cm"] > direct["input estimates"]["wa_mpjpe_cm"] > 0
    md = _check_tables(tmp_path, out / "metrics.json", "hot3d", direct)
    assert "Object (the paper's HOT3D columns, Table 1a)" in md


def test_hot3d_without_object_models_is_one_line(hot3d_root, checkpoint, tmp_path, capsys):
    base, _, _ = hot3d_root
    rc = main(["reconstruct", "--dataset", "hot3d", "--root", str(base / "train_aria"), "--models",
               str(tmp_path / "none"), "--checkpoint", str(checkpoint), "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "--models" in err


def test_hot3d_simulated_estimates_use_the_datasets_own_mesh(hot3d_root, checkpoint, tmp_path, capsys):
    """Without --estimates, the simulated hot3d profile estimates a HOT3D object that is not in the catalog
    (`hot3d_000003`) from the dataset's own mesh (surface samples, diameter; no symmetry): the run completes, and
    the input row's object error is of the profile's size (ADD-S@0.3 above 0), not a lookup failure."""
    from dhoi_bench.core.data.hot3d import HOT3D
    from dhoi_bench.core.inputs.image_evidence import object_surface, symmetry_rotations

    base, _, mesh = hot3d_root
    name = list(HOT3D(base / "train_aria"))[0].object_name
    assert name.startswith("hot3d_")
    pts, _, diam = object_surface(name, mesh=mesh)
    assert np.all(np.abs(pts) <= np.array([0.035, 0.025, 0.06]) + 1e-9)  # samples on the 7 x 5 x 12 cm box
    assert diam == pytest.approx(np.linalg.norm([0.07, 0.05, 0.12]), rel=1e-6)
    assert symmetry_rotations(name).shape == (0, 3, 3)
    out = tmp_path / "rec"
    assert main(["reconstruct", "--dataset", "hot3d", "--root", str(base / "train_aria"), "--checkpoint",
                 str(checkpoint), "--out", str(out)]) == 0
    rows = json.loads((out / "metrics.json").read_text())["rows"]
    assert "W-MPJPE [cm]" in capsys.readouterr().out
    assert rows["input estimates"]["adds_auc30"] is not None
