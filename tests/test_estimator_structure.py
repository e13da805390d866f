"""The simulated estimators' error structure: every component of `estimator_profiles` produces the statistic its
docstring documents (reprojection error, depth along the ray vs lateral, in-plane vs out-of-plane rotation,
jitter level, the size / template depth laws, the regression-to-the-mean bias, symmetry flips, independence).

Fixture: a tiny built-in dataset (1 subject, 3 sequences, 1 camera, rendered) written by the CLI.
"""
from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dhoi_bench.core.inputs import estimator_profiles as EP
from dhoi_bench.core.inputs import image_evidence as IE
from dhoi_bench.core.inputs import estimators as E

F = EP.REFERENCE_FOCAL_PX


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    from dhoi_bench.cli import main
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    root = tmp_path_factory.mktemp("tiny")
    assert main(["data", "synth", "--out", str(root), "--subjects", "1", "--sequences", "3", "--cameras", "1",
                 "--workers", "1"]) == 0
    layers = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}
    clips = list(DexYCB(root, "s0", "all", hand_models=layers))
    assert len(clips) == 3 and all(c.trajectory.frame == "camera" for c in clips)
    return [c.trajectory for c in clips], layers


def _rotvec(R):
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def _zeros(gt):
    return np.zeros(gt.num_frames), np.zeros(gt.num_frames)


def _proj(p):
    return F * p[..., :2] / p[..., 2:]


def _split(v, ray):
    """Mean squares of vectors v (F, 3) along unit rays (F, 3) and per axis across them."""
    along = (v * ray).sum(-1)
    return float((along**2).mean()), float(((v**2).sum(-1) - along**2).mean() / 2)


HAND = dict(keypoint_px=5.0, orient_prior=0.4, pose_prior=0.12, jitter=0.3)
OBJ = dict(point_px=4.0, rot_prior=0.6, lateral_prior=0.1, jitter=0.4)


def test_every_parameter_and_target_has_a_source():
    from dhoi_bench.core.eval.calibration import TARGETS
    fields = {f"hand.{k}" for k in asdict(E.HandNoise())} | {f"obj.{k}" for k in asdict(E.ObjectNoise())}
    assert set(EP.PARAMETER_SOURCES) == fields | {"time_constant_s"}
    assert all(len(s) > 10 for s in EP.PARAMETER_SOURCES.values())
    for name in ("dexycb", "hot3d"):
        for t in TARGETS[name]:
            assert t.source.startswith("DynamicHOI Table 1")
            assert t.band is None and t.note or t.band[0] <= t.value <= t.band[1], t
    # the dexycb object is derived from the hot3d one by the paper's WiLoR HOT3D / DexYCB ratios
    h, d = E.PROFILES["hot3d"].obj, E.PROFILES["dexycb"].obj
    assert d.size_px_slow == pytest.approx(h.size_px_slow * 5.33 / 6.52)
    assert d.size_px_jitter == pytest.approx(h.size_px_jitter * 6.88 / 16.22)
    assert d.point_px * d.jitter == pytest.approx(h.point_px * h.jitter * 6.88 / 16.22)


# ------------------------------------------------------------------------------------------------ hand
def test_hand_error_whitens_to_slow_noise_plus_jitter(fixture):
    """delta(t) = S(t) (s(t) + jitter w(t)): S^-1 delta has variance 1 + jitter^2, its second difference
    6 jitter^2 (the slow part's is negligible) -- the jitter level that sets ACCEL."""
    gts, layers = fixture
    j = HAND["jitter"]
    z, d2 = [], []
    for seed in range(3):
        est = E.SimulatedEstimator(E.EstimatorProfile("h", hand=E.HandNoise(**HAND)), seed, layers)
        for gt in gts:
            y = est.estimate(gt, *_zeros(gt))
            delta = _rotvec(y.hand_rotmats @ np.swapaxes(gt.hand_rotmats, -1, -2)).reshape(gt.num_frames, 48)
            S = est.hand_posterior(gt, np.zeros(gt.num_frames))[1].S
            w = np.linalg.solve(S, delta[..., None])[..., 0]
            z.append(w)
            d2.append(np.diff(w, 2, axis=0))
    z, d2 = np.concatenate(z), np.concatenate(d2)
    assert z.var() == pytest.approx(1 + j**2, rel=0.08)
    assert d2.var() == pytest.approx(6 * j**2, rel=0.08)
    # without jitter the error is slow: its second difference is < 2 % of the jittered one
    est = E.SimulatedEstimator(E.EstimatorProfile("h", hand=E.HandNoise(**{**HAND, "jitter": 0.0})), 0, layers)
    gt = gts[0]
    y = est.estimate(gt, *_zeros(gt))
    delta = _rotvec(y.hand_rotmats @ np.swapaxes(gt.hand_rotmats, -1, -2)).reshape(gt.num_frames, 48)
    w = np.linalg.solve(est.hand_posterior(gt, np.zeros(gt.num_frames))[1].S, delta[..., None])[..., 0]
    assert np.diff(w, 2, axis=0).var() < 0.02 * 6 * j**2


def test_hand_reprojection_error_matches_the_posterior(fixture):
    """The keypoints reproject mean-square tr(J C J^T) (1 + jitter^2) / 21 px^2 off, a few px, while their 3D error
    lies mostly along the viewing rays."""
    gts, layers = fixture
    emp, ana, along, across = [], [], [], []
    for seed in range(3):
        est = E.SimulatedEstimator(E.EstimatorProfile("h", hand=E.HandNoise(**HAND)), seed, layers)
        for gt in gts:
            y = est.estimate(gt, *_zeros(gt))
            geo, post = est.hand_posterior(gt, np.zeros(gt.num_frames))
            kp = E.hand_geometry(layers[gt.side], y).keypoints
            emp.append(((_proj(kp) - _proj(geo.keypoints)) ** 2).sum(-1).mean(-1))
            J = E.hand_image_jacobian(geo, *E.camera_of(gt))
            ana.append(np.einsum("tmp,tpq,tmq->t", J, post.C, J) * (1 + HAND["jitter"] ** 2) / 21)
            e = (kp - geo.keypoints).reshape(-1, 3)
            ray = geo.keypoints.reshape(-1, 3) / np.linalg.norm(geo.keypoints.reshape(-1, 3), axis=-1, keepdims=True)
            a, c = _split(e, ray)
            along.append(a)
            across.append(c)
    rms_emp, rms_ana = np.sqrt(np.concatenate(emp).mean()), np.sqrt(np.concatenate(ana).mean())
    assert rms_emp == pytest.approx(rms_ana, rel=0.15)
    assert 1.0 < rms_emp < HAND["keypoint_px"]
    assert np.mean(along) > 1.5 * np.mean(across)          # per-axis mean squares


def _one_frame(gt, t, R0=None, trans=None):
    g = gt.slice(t, t + 1)
    return g.replace(hand_rotmats=g.hand_rotmats if R0 is None else
                     np.concatenate([R0[None, None], g.hand_rotmats[:, 1:]], axis=1),
                     hand_trans=g.hand_trans if trans is None else trans[None])


def test_hand_rotation_split_follows_the_view(fixture):
    """Global orientation error: the measured in-plane / out-of-plane split equals the posterior's; a hand lying
    across the viewing ray is surer of its in-plane rotation, one pointing along the ray of its out-of-plane one."""
    gts, layers = fixture
    emp_in, emp_out, ana_in, ana_out = [], [], [], []
    for seed in range(12):
        est = E.SimulatedEstimator(E.EstimatorProfile("h", hand=E.HandNoise(**HAND)), seed, layers)
        for gt in gts:
            y = est.estimate(gt, *_zeros(gt))
            geo, post = est.hand_posterior(gt, np.zeros(gt.num_frames))
            ray = geo.keypoints[:, 0] / np.linalg.norm(geo.keypoints[:, 0], axis=-1, keepdims=True)
            a, c = _split(_rotvec(y.hand_rotmats[:, 0] @ np.swapaxes(gt.hand_rotmats[:, 0], -1, -2)), ray)
            emp_in.append(a)
            emp_out.append(c)
            C = post.C[:, :3, :3] * (1 + HAND["jitter"] ** 2)
            cin = np.einsum("ti,tij,tj->t", ray, C, ray)
            ana_in.append(cin.mean())
            ana_out.append(((np.trace(C, axis1=1, axis2=2) - cin) / 2).mean())
    # Monte Carlo check: the slow error is nearly constant within a clip, so each (seed, clip) square is one
    # heavy-tailed draw (0.1-7x its expectation); the mean must match within 3 standard errors
    for emp, ana in ((emp_in, ana_in), (emp_out, ana_out)):
        se = np.std(emp, ddof=1) / np.sqrt(len(emp))
        assert abs(np.mean(emp) - np.mean(ana)) < 3 * se + 0.1 * np.mean(ana), (np.mean(emp), np.mean(ana), se)
    # dose-response on the view: turn one frame's hand so its wrist-to-middle axis lies across / along the ray
    gt, layer = gts[0], layers[gts[0].side]
    est = E.SimulatedEstimator(E.EstimatorProfile("h", hand=E.HandNoise(**HAND)), 0, layers)
    g = _one_frame(gt, 0)
    kp = E.hand_geometry(layer, g).keypoints[0]
    axis = kp[4] - kp[0]                                  # wrist -> middle MCP (MANO joint 4)
    rest_wrist = kp[0] - g.hand_trans[0]
    ratio = {}
    for name, target in (("across", [1.0, 0, 0]), ("along", [0, 0, 1.0])):
        Ra = Rotation.align_vectors([target], [axis])[0].as_matrix()
        trans = np.array([0.0, 0.0, 0.7]) - rest_wrist     # wrist on the optical axis, 0.7 m away
        C = est.hand_posterior(_one_frame(gt, 0, Ra @ g.hand_rotmats[0, 0], trans), np.zeros(1))[1].C[0, :3, :3]
        ratio[name] = np.sqrt((C[0, 0] + C[1, 1]) / 2 / C[2, 2])   # ray = z
    assert ratio["across"] > 1.5 and ratio["along"] < 1.0, ratio


def test_hand_size_error_moves_the_wrist_along_the_ray(fixture):
    """The unknown hand size: the scaled hand sits rho times farther along the ray and projects where the true one
    does; the error is relative (the same at twice the distance). The lateral wrist error is root_px at depth."""
    gts, layers = fixture
    prof = E.EstimatorProfile("s", hand=E.HandNoise(size_std=1.0))
    for gt in gts:
        est = E.SimulatedEstimator(prof, 3, layers)
        y = est.estimate(gt, *_zeros(gt))
        rho = E.hand_size(est._rest(y.betas, gt.side)) / E.hand_size(est._rest(gt.betas, gt.side))
        assert abs(rho - 1) > 0.005
        kg, ky = (E.hand_geometry(layers[gt.side], x).keypoints for x in (gt, y))
        np.testing.assert_allclose(ky[:, 0], rho * kg[:, 0], atol=1e-9)            # wrist scaled along its ray
        assert np.abs(_proj(ky) - _proj(kg)).max() < 1.0                          # image (almost) unchanged
        far = gt.replace(hand_trans=gt.hand_trans + kg[:, 0])                      # wrist twice as far
        np.testing.assert_allclose(E.hand_geometry(layers[gt.side], est.estimate(far, *_zeros(gt))).keypoints[:, 0],
                                   rho * 2 * kg[:, 0], atol=1e-9)
    prof = E.EstimatorProfile("r", hand=E.HandNoise(root_px_slow=2.0, root_px_jitter=0.5))
    px = []
    for seed in range(6):
        est = E.SimulatedEstimator(prof, seed, layers)
        for gt in gts:
            y = est.estimate(gt, *_zeros(gt))
            kg, ky = (E.hand_geometry(layers[gt.side], x).keypoints[:, 0] for x in (gt, y))
            assert np.abs(np.linalg.norm(ky, axis=-1) - np.linalg.norm(kg, axis=-1)).max() < 1e-4  # no depth
            px.append(_proj(ky) - _proj(kg))
    assert np.sqrt((np.concatenate(px) ** 2).mean()) == pytest.approx(np.hypot(2.0, 0.5), rel=0.2)


def test_mean_shrink_is_the_posterior_shrinkage(fixture):
    """bias = -mean_shrink C diag(prior^-2) d exactly (same draws), and it moves the fingers toward the mean pose."""
    gts, layers = fixture
    gt = gts[1]
    est0 = E.SimulatedEstimator(E.EstimatorProfile("a", hand=E.HandNoise(**HAND)), 0, layers)
    est1 = E.SimulatedEstimator(E.EstimatorProfile("b", hand=E.HandNoise(**HAND, mean_shrink=0.5)), 0, layers)
    y0, y1 = est0.estimate(gt, *_zeros(gt)), est1.estimate(gt, *_zeros(gt))
    d0, d1 = (_rotvec(y.hand_rotmats @ np.swapaxes(gt.hand_rotmats, -1, -2)).reshape(-1, 48) for y in (y0, y1))
    mean = EP.exp_so3(layers[gt.side].hands_mean.double().numpy().reshape(15, 3))
    d = np.concatenate([np.zeros((gt.num_frames, 3)),
                        _rotvec(gt.hand_rotmats[:, 1:] @ np.swapaxes(mean, -1, -2)).reshape(-1, 45)], axis=1)
    prior = np.r_[np.full(3, HAND["orient_prior"]), np.full(45, HAND["pose_prior"])]
    C = est0.hand_posterior(gt, np.zeros(gt.num_frames))[1].C
    np.testing.assert_allclose(d1 - d0, -0.5 * np.einsum("tpq,tq->tp", C, d / prior**2), atol=1e-9)
    # articulation closer to the mean pose (axis-angle distance), on average over frames
    dist = [np.linalg.norm(_rotvec(y.hand_rotmats[:, 1:] @ np.swapaxes(mean, -1, -2)), axis=-1).mean()
            for y in (y0, y1)]
    assert dist[1] < dist[0]


# ------------------------------------------------------------------------------------------------ object
def test_object_depth_follows_the_template_size(fixture):
    """log(z_est / z) = e z / (f D): the recovered apparent-size error e has RMS size_px; the error lies on the ray;
    at twice the distance the log-depth error doubles (dz ~ z^2), unlike the hand's relative error."""
    gts, layers = fixture
    prof = E.EstimatorProfile("z", obj=E.ObjectNoise(size_px_slow=10.0, size_px_jitter=2.0))
    e = []
    for seed in range(6):
        est = E.SimulatedEstimator(prof, seed, layers)
        for gt in gts:
            y = est.estimate(gt, *_zeros(gt))
            z, z_est = np.linalg.norm(gt.obj_trans, axis=-1), np.linalg.norm(y.obj_trans, axis=-1)
            cross = np.cross(gt.obj_trans, y.obj_trans) / z[:, None]
            assert np.abs(cross).max() < 1e-9                                       # only along the ray
            np.testing.assert_array_equal(y.obj_rotmat, gt.obj_rotmat)
            D = E.object_surface(gt.object_name)[2]
            e.append(np.log(z_est / z) * F * D / z)
            if seed == 0:
                y2 = est.estimate(gt.replace(obj_trans=2 * gt.obj_trans), *_zeros(gt))
                np.testing.assert_allclose(np.log(np.linalg.norm(y2.obj_trans, axis=-1) / (2 * z)),
                                           2 * np.log(z_est / z), atol=1e-9)
    assert np.sqrt((np.concatenate(e) ** 2).mean()) == pytest.approx(np.hypot(10.0, 2.0), rel=0.25)


def _object_delta(y, gt, lat):
    rot = _rotvec(y.obj_rotmat @ np.swapaxes(gt.obj_rotmat, -1, -2))
    return np.concatenate([rot, np.einsum("tkc,tc->tk", lat, y.obj_trans - gt.obj_trans)], axis=1)


def test_object_error_whitens_reprojects_and_splits(fixture):
    """Object rotation + lateral error: whitened variance 1 + jitter^2 and second difference 6 jitter^2; 2D
    projection error and in-plane / out-of-plane split as the posterior predicts; a flat box seen face-on is surer
    of its in-plane rotation."""
    gts, layers = fixture
    j = OBJ["jitter"]
    z, d2, emp, ana, e_in, e_out, a_in, a_out = ([] for _ in range(8))
    for seed in range(12):
        est = E.SimulatedEstimator(E.EstimatorProfile("o", obj=E.ObjectNoise(**OBJ)), seed, layers)
        for gt in gts:
            y = est.estimate(gt, *_zeros(gt))
            post, lat, vis = est.object_posterior(gt, np.zeros(gt.num_frames))
            w = np.linalg.solve(post.S, _object_delta(y, gt, lat)[..., None])[..., 0]
            z.append(w)
            d2.append(np.diff(w, 2, axis=0))
            pts = E.object_surface(gt.object_name)[0]
            pg, py = (x.obj_rotmat @ pts.T + x.obj_trans[..., None] for x in (gt, y))
            r2 = ((_proj(np.swapaxes(py, 1, 2)) - _proj(np.swapaxes(pg, 1, 2))) ** 2).sum(-1)
            emp.append((r2 * vis).sum(1) / vis.sum(1))
            J, _ = E.object_image_jacobian(gt.obj_rotmat, gt.obj_trans, pts, E.object_surface(gt.object_name)[1],
                                           np.eye(3), np.zeros(3))
            J5 = np.concatenate([J[..., :3], J[..., 3:] @ np.swapaxes(lat, -1, -2)], axis=-1)
            if gt.object_name != "002_master_chef_can":      # the can's J about its axis is scaled (symmetry)
                M = np.einsum("tmp,tpq,tmq->tm", J5, post.C, J5).reshape(len(J5), -1, 2).sum(-1)
                ana.append((M * vis).sum(1) / vis.sum(1) * (1 + j**2))
            else:
                emp.pop()
            ray = gt.obj_trans / np.linalg.norm(gt.obj_trans, axis=-1, keepdims=True)
            a, c = _split(_rotvec(y.obj_rotmat @ np.swapaxes(gt.obj_rotmat, -1, -2)), ray)
            e_in.append(a)
            e_out.append(c)
            Cr = post.C[:, :3, :3] * (1 + j**2)
            cin = np.einsum("ti,tij,tj->t", ray, Cr, ray)
            a_in.append(cin.mean())
            a_out.append(((np.trace(Cr, axis1=1, axis2=2) - cin) / 2).mean())
    z, d2 = np.concatenate(z), np.concatenate(d2)
    assert z.var() == pytest.approx(1 + j**2, rel=0.15)
    assert d2.var() == pytest.approx(6 * j**2, rel=0.1)
    assert np.sqrt(np.concatenate(emp).mean()) == pytest.approx(np.sqrt(np.concatenate(ana).mean()), rel=0.2)
    assert np.mean(e_in) == pytest.approx(np.mean(a_in), rel=0.3)
    assert np.mean(e_out) == pytest.approx(np.mean(a_out), rel=0.3)
    # a thin box (pudding box, 35 mm thick) face-on at 0.7 m: out-of-plane error > 2x in-plane
    g = gts[1].slice(0, 1).replace(object_name="008_pudding_box", obj_rotmat=np.eye(3)[None],
                                   obj_trans=np.array([[0.0, 0.0, 0.7]]))
    C = est.object_posterior(g, np.zeros(1))[0].C[0, :3, :3]
    assert np.sqrt((C[0, 0] + C[1, 1]) / 2 / C[2, 2]) > 2.0


def test_flips_only_by_symmetry(fixture):
    """A flip turns the object by a non-identity element of its discrete symmetry group; objects without one (the
    mug, a revolution object) never flip."""
    gts, layers = fixture
    prof = E.EstimatorProfile("f", obj=E.ObjectNoise(flips=E.Episodes(1.0, 1.0, 1)))
    est = E.SimulatedEstimator(prof, 0, layers)
    for name, n_group in (("003_cracker_box", 3), ("036_wood_block", 7), ("052_extra_large_clamp", 1),
                          ("025_mug", 0), ("005_tomato_soup_can", 0)):
        gt = gts[1].replace(object_name=name)
        group = IE.symmetry_rotations(name)
        assert len(group) == n_group
        y = est.estimate(gt, *_zeros(gt))
        rel = np.swapaxes(gt.obj_rotmat, -1, -2) @ y.obj_rotmat                     # object-frame flip F
        if n_group == 0:
            np.testing.assert_allclose(rel, np.eye(3)[None].repeat(gt.num_frames, 0), atol=1e-12)
            continue
        dist = np.abs(rel[:, None] - group[None]).max(axis=(-1, -2)).min(1)
        assert dist.max() < 1e-9                                                  # every frame a group element
        assert np.abs(rel - np.eye(3)).max(axis=(-1, -2)).min() > 0.5            # never the identity


def test_hand_and_object_errors_are_independent(fixture):
    """Disjoint random streams: changing one block's parameters leaves the other's estimate bit-identical."""
    gts, layers = fixture
    gt = gts[2]
    base = E.PROFILES["dexycb"]
    other_obj = E.EstimatorProfile("x", hand=base.hand, obj=E.ObjectNoise(**OBJ), time_constant_s=0.7)
    other_hand = E.EstimatorProfile("y", hand=E.HandNoise(**HAND), obj=base.obj, time_constant_s=0.7)
    occ = (np.full(gt.num_frames, 0.2), np.full(gt.num_frames, 0.3))
    y, yo, yh = (E.SimulatedEstimator(p, 1, layers).estimate(gt, *occ) for p in (base, other_obj, other_hand))
    for k in ("hand_rotmats", "hand_trans", "betas"):
        np.testing.assert_array_equal(getattr(y, k), getattr(yo, k))
    for k in ("obj_rotmat", "obj_trans"):
        np.testing.assert_array_equal(getattr(y, k), getattr(yh, k))


def test_dexycb_profile_structure_and_speed(fixture):
    """The shipped profile on the fixture: keypoints a few px off, depth errors far above lateral ones for hand and
    object, deterministic, and fast (it runs for every training clip x 4 draws)."""
    from dhoi_bench.core.eval.calibration import calibration_metrics
    gts, layers = fixture
    est = E.SimulatedEstimator("dexycb", 0, layers)
    occ = [(np.full(g.num_frames, 0.1), np.full(g.num_frames, 0.3)) for g in gts]
    est.estimate(gts[0], *occ[0])
    t0 = time.perf_counter()
    ys = [est.estimate(g, *o) for g, o in zip(gts, occ)]
    per_clip = (time.perf_counter() - t0) / len(gts)
    assert per_clip < 1.0, f"{per_clip:.2f} s per clip"
    again = E.SimulatedEstimator("dexycb", 0, layers).estimate(gts[1], *occ[1])
    for k in ("hand_rotmats", "hand_trans", "betas", "obj_rotmat", "obj_trans", "valid"):
        np.testing.assert_array_equal(getattr(again, k), getattr(ys[1], k))
    m = calibration_metrics(list(zip(ys, gts)), layers)
    assert 2.0 < m["hand_reproj_px"] < 10.0
    assert m["hand_depth_mm"] > 5 * m["hand_lateral_mm"]
    assert m["obj_depth_mm"] > 2 * m["obj_lateral_mm"]
    assert 0 < m["penetration_pct"] < 100 and 0 < m["floating_pct"] < 100
