"""Training loop, checkpoints/resume, DDP on gloo and windowed inference (core/model/train.py).

Data are tiny synthetic clips built here. The estimate y is a documented stand-in for the simulated estimator:
GT plus temporally correlated noise (a random walk smoothed over ~5 frames) plus per-frame jitter, on the
axis-angle of every rotation and on the translations.
"""
from __future__ import annotations

import csv
import math
import os
import random
import socket
import zipfile

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from scipy.ndimage import uniform_filter1d
from scipy.spatial.transform import Rotation

from dhoi_bench.configs import TrainConfig
from dhoi_bench.core.model.diffusion import Diffusion, DiffusionConfig
from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.core.model.network import ModelConfig, RefinementNet
from dhoi_bench.core.state import state_scale, trajectory_to_state
from dhoi_bench.core.model.checkpoint import load_checkpoint, load_model, restore_rng, save_checkpoint
from dhoi_bench.core.model.train import (CKPT_NAME, LOG_NAME, NONFINITE_NAME, ClipCond, ClipPair, WindowDataset,
                                         batch_cond, collate, diffusion_loss, refine_clip, train, window_starts)
from dhoi_bench.core.trajectory import HOITrajectory

KP = np.array([[x, y, z] for x in (-0.04, 0.04) for y in (-0.04, 0.04) for z in (-0.06, 0.06)] + [[0, 0, 0]])


def _noise(rng, T, D, corr=0.02, jitter=0.01):
    walk = uniform_filter1d(np.cumsum(rng.normal(size=(T, D)) * corr, axis=0), 5, axis=0)
    return walk + rng.normal(size=(T, D)) * jitter


def make_pair(T=40, seed=0, side="right") -> ClipPair:
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] / 30.0
    aa = 0.3 * np.sin(2 * np.pi * 0.5 * t[..., None] + rng.uniform(0, 6, size=(1, 16, 3)))  # (T, 16, 3)
    hand_t = np.array([0.0, 0.0, 0.6]) + 0.05 * np.sin(t + rng.uniform(0, 6, size=3))
    obj_aa = 0.5 * np.sin(t + rng.uniform(0, 6, size=3))
    obj_t = hand_t + np.array([0.05, 0.0, 0.05])
    gt = HOITrajectory(hand_rotmats=Rotation.from_rotvec(aa.reshape(-1, 3)).as_matrix().reshape(T, 16, 3, 3),
                       hand_trans=hand_t, betas=rng.normal(size=10) * 0.5, side=side,
                       obj_rotmat=Rotation.from_rotvec(obj_aa).as_matrix(), obj_trans=obj_t,
                       object_name="025_mug", fps=30.0, frame="camera",
                       K=np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]]), clip_id=f"clip{seed}")
    est = gt.replace(
        hand_rotmats=Rotation.from_rotvec(aa.reshape(-1, 3) + _noise(rng, T, 48).reshape(-1, 3) * 3).as_matrix()
        .reshape(T, 16, 3, 3),
        hand_trans=hand_t + _noise(rng, T, 3), obj_rotmat=Rotation.from_rotvec(obj_aa + _noise(rng, T, 3) * 3)
        .as_matrix(), obj_trans=obj_t + _noise(rng, T, 3))
    return ClipPair(gt, est, KP, (320, 240))


def _cfg(tmp_path, **kw) -> TrainConfig:
    base = dict(out=tmp_path, steps=30, batch_size=4, window=16, stride=8, lr=3e-3, warmup=3, ckpt_every=100,
                log_every=1, width=32, layers=1, heads=2, progress=False, seed=0)
    base.update(kw)
    return TrainConfig(**base)


def _eval_loss(model, ds, diffusion):
    batch = collate([ds[i] for i in range(len(ds))])
    g = torch.Generator().manual_seed(123)
    n = torch.randint(1, diffusion.N + 1, (len(ds),), generator=g)
    z = diffusion.q_sample(batch["x0"], batch["y"], n, generator=g)
    with torch.no_grad():
        x = model(z, batch["y"], n, batch_cond(batch))
    return float(diffusion_loss(x, batch["x0"], state_scale(0.1), batch["valid"])["l_diff"])


def test_window_dataset_and_starts():
    assert window_starts(40, 16, 8) == [0, 8, 16, 24]
    assert window_starts(41, 16, 8) == [0, 8, 16, 24, 25]
    assert window_starts(10, 16, 8) == [0]
    ds = WindowDataset([make_pair(40, 0), make_pair(10, 1, side="left")], window=16, stride=8)
    assert len(ds) == 5
    item = ds[4]  # the short clip, edge-padded
    assert item["x0"].shape == (16, 108) and item["valid"].sum() == 10 and bool(item["is_left"])
    torch.testing.assert_close(item["x0"][15], item["x0"][9])


def test_short_training_decreases_loss_and_logs(tmp_path):
    torch.manual_seed(0)
    pairs = [make_pair(40, s) for s in range(2)]
    ds = WindowDataset(pairs, window=16, stride=8)
    cfg = _cfg(tmp_path, steps=20)
    d = Diffusion(DiffusionConfig())
    init = _eval_loss(RefinementNet(ModelConfig(width=32, layers=1, heads=2)), ds, d)
    res = train(cfg, ds)
    final = _eval_loss(res["model"].eval(), ds, d)
    assert final < 0.7 * init, (init, final)
    assert res["step"] == 20 and (tmp_path / CKPT_NAME).is_file()
    rows = list(csv.DictReader(open(tmp_path / LOG_NAME)))
    assert [int(r["step"]) for r in rows] == list(range(1, 21))
    assert float(rows[0]["lr"]) < float(rows[2]["lr"]) and float(rows[-1]["lr"]) < float(rows[5]["lr"])  # warm-up, cosine
    # the checkpoint gives a model for inference; refine_clip handles long and short clips
    model, diffusion = load_model(tmp_path / CKPT_NAME)
    for T in (40, 10):
        y = make_pair(T, 7).est
        out = refine_clip(model, y, ClipCond(KP, None, (320, 240)), diffusion, window=16, stride=8, seed=0)
        assert out.num_frames == T and out.clip_id == y.clip_id
        again = refine_clip(model, y, ClipCond(KP, None, (320, 240)), diffusion, window=16, stride=8, seed=0)
        np.testing.assert_array_equal(out.hand_trans, again.hand_trans)


def test_cached_features_reach_the_grounding_module(tmp_path):
    rng = np.random.default_rng(0)
    pairs = [make_pair(40, s) for s in range(2)]
    pairs = [ClipPair(p.gt, p.est, p.keypoints, p.image_size,
                      rng.normal(size=(40, 8, 6, 8)).astype(np.float16)) for p in pairs]
    ds = WindowDataset(pairs, window=16, stride=8)
    assert ds.feature_dim == 8 and ds[0]["features"].shape == (16, 8, 6, 8) and ds[0]["features"].dtype == torch.float32
    with pytest.raises(ValidationError, match="features differ"):
        WindowDataset([pairs[0], make_pair(40, 5)], window=16, stride=8)
    with pytest.raises(ShapeError, match="features"):
        ClipPair(pairs[0].gt, pairs[0].est, KP, (320, 240), np.zeros((39, 8, 6, 8), np.float16))
    init = RefinementNet(ModelConfig(width=32, layers=1, heads=2, feature_dim=8)).phi_h.state_dict()
    model = train(_cfg(tmp_path, steps=3), ds)["model"]
    assert model.cfg.feature_dim == 8
    moved = [not torch.equal(v, init[k]) for k, v in model.phi_h.state_dict().items()]
    assert any(moved), "the grounding projection got no gradient: features did not reach the network"
    # inference reads the same features (float16 cache -> float32)
    y = pairs[0].est
    with_f = refine_clip(model, y, ClipCond(KP, torch.from_numpy(pairs[0].features), (320, 240)), Diffusion(), window=16,
                         stride=8)
    other = torch.from_numpy(rng.normal(size=(40, 8, 6, 8)).astype(np.float16))
    changed = refine_clip(model, y, ClipCond(KP, other, (320, 240)), Diffusion(), window=16, stride=8)
    assert not np.allclose(with_f.hand_trans, changed.hand_trans)


def test_hand_keypoints_reach_the_hand_tokens(tmp_path):
    """Cached 2D hand keypoints travel ClipPair -> WindowDataset -> RefineCond in training and ClipCond in
    inference, and a model trained with `hand_keypoints` reads them (all clips carry them or none)."""
    rng = np.random.default_rng(0)
    pairs = [make_pair(40, s) for s in range(2)]
    pairs = [ClipPair(p.gt, p.est, p.keypoints, p.image_size, rng.normal(size=(40, 8, 6, 8)).astype(np.float16),
                      rng.uniform(100, 200, (40, 21, 2)).astype(np.float32)) for p in pairs]
    ds = WindowDataset(pairs, window=16, stride=8)
    item = ds[len(ds) - 1]
    assert item["hand_keypoints"].shape == (16, 21, 2)
    torch.testing.assert_close(item["hand_keypoints"], torch.from_numpy(pairs[1].hand_keypoints[24:40]))
    bare = ClipPair(pairs[0].gt, pairs[0].est, KP, (320, 240), pairs[0].features)
    with pytest.raises(ValidationError, match="hand keypoints"):
        WindowDataset([pairs[0], bare], window=16, stride=8)
    with pytest.raises(ShapeError, match="hand_keypoints"):
        ClipPair(pairs[0].gt, pairs[0].est, KP, (320, 240), pairs[0].features, np.zeros((40, 20, 2), np.float32))
    model = train(_cfg(tmp_path, steps=3, hand_keypoints=True, features=tmp_path), ds)["model"]
    assert model.cfg.hand_keypoint_tokens and model.phi_h.in_features == 21 * (model.cfg.anchor_dim + 3)
    y, f = pairs[0].est, torch.from_numpy(pairs[0].features)
    kp = torch.from_numpy(pairs[0].hand_keypoints)
    a = refine_clip(model, y, ClipCond(KP, f, (320, 240), kp), Diffusion(), window=16, stride=8)
    b = refine_clip(model, y, ClipCond(KP, f, (320, 240), kp + 5.0), Diffusion(), window=16, stride=8)
    assert not np.allclose(trajectory_to_state(a), trajectory_to_state(b))
    with pytest.raises(ValidationError, match="hand_keypoints"):
        refine_clip(model, y, ClipCond(KP, f, (320, 240)), Diffusion(), window=16, stride=8)


def test_refine_clip_with_identity_network_returns_y():
    net = RefinementNet(ModelConfig(width=32, layers=1, heads=2))  # zero heads: x0_hat = y at every step
    y = make_pair(45, 3).est
    for sampler in ("posterior", "renoise"):
        out = refine_clip(net, y, ClipCond(KP), Diffusion(), window=16, stride=8, sampler=sampler)
        np.testing.assert_allclose(trajectory_to_state(out), trajectory_to_state(y), atol=1e-5)


def test_physics_terms_enter_the_loss(tmp_path):
    ds = WindowDataset([make_pair(20, 0)], window=16, stride=8)
    calls = []

    def physics(x_pred, x_gt, batch):
        calls.append(batch["clip"].tolist())
        return {"l_dyn": (x_pred - x_gt).abs().mean(), "l_act": x_pred.square().mean()}

    cfg = _cfg(tmp_path, steps=2, lambda_dyn=0.5, lambda_act=0.25, use_act=False)
    rec = train(cfg, ds, physics=physics)["history"][0]
    assert calls and rec["loss"] == pytest.approx(rec["l_diff"] + 0.5 * rec["l_dyn"], rel=1e-6)


def test_a_non_finite_step_is_skipped_and_its_windows_logged(tmp_path):
    """A physics term that returns NaN at step 2 (as a degenerate contact solve can): that update is skipped, the
    weights stay finite, step 3 trains on, and the step's windows and diffusion steps are written to
    nonfinite_steps.csv, its prediction to nonfinite_step2.pt."""
    ds = WindowDataset([make_pair(40, 0)], window=16, stride=8)
    step = {"k": 0}

    def physics(x_pred, x_gt, batch):
        step["k"] += 1
        bad = torch.tensor(float("nan")) if step["k"] == 2 else torch.zeros(())
        return {"l_dyn": (x_pred - x_gt).abs().mean() + bad, "l_act": torch.zeros(())}

    cfg = _cfg(tmp_path, steps=3, lambda_dyn=0.5, use_act=False)
    with pytest.warns(RuntimeWarning, match="step 2: non-finite"):
        out = train(cfg, ds, physics=physics)
    assert all(torch.isfinite(p).all() for p in out["model"].parameters())
    rows = list(csv.DictReader(open(tmp_path / NONFINITE_NAME)))
    assert [r["step"] for r in rows] == ["2"] and rows[0]["l_dyn"] == "nan"
    assert len(rows[0]["clips"].split()) == len(rows[0]["starts"].split()) == len(rows[0]["diffusion_steps"].split())
    assert math.isfinite(out["history"][-1]["loss"])
    dump = torch.load(tmp_path / "nonfinite_step2.pt", weights_only=True)
    assert dump["x_pred"].shape[0] == len(dump["clip"]) == len(dump["start"])


def test_resume_gives_identical_next_step_losses(tmp_path):
    pairs = [make_pair(40, s) for s in range(2)]
    ds = WindowDataset(pairs, window=16, stride=8)
    full = train(_cfg(tmp_path / "a", steps=6, batch_size=3), ds)["history"]  # 8 windows, 2 steps per epoch: crosses epochs
    first = train(_cfg(tmp_path / "b", steps=6, batch_size=3), ds, stop_after=3)
    assert first["step"] == 3 and (tmp_path / "b" / CKPT_NAME).is_file()
    rest = train(_cfg(tmp_path / "b", steps=6, batch_size=3), ds)["history"]
    assert [r["step"] for r in rest] == [4, 5, 6]
    assert [r["loss"] for r in rest] == [r["loss"] for r in full[3:]]
    assert [r["loss"] for r in first["history"]] == [r["loss"] for r in full[:3]]
    rows = list(csv.DictReader(open(tmp_path / "b" / LOG_NAME)))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]


def _draws() -> tuple:
    """The next numbers of the torch, numpy (normal: uses the cached Gaussian) and python RNGs."""
    return torch.rand(4).tolist(), np.random.normal(size=3).tolist(), [random.random() for _ in range(3)]


def _rename_in_pickle(path, old: bytes, new: bytes) -> None:
    """Rewrite the pickle inside a torch zip checkpoint with a module path renamed (as another numpy wrote it)."""
    with zipfile.ZipFile(path) as z:
        entries = [(info, z.read(info.filename)) for info in z.infolist()]
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        for info, data in entries:
            z.writestr(info, data.replace(old, new) if info.filename.endswith("data.pkl") else data)


def test_checkpoint_is_weights_only_and_restores_rng_exactly(tmp_path):
    model = RefinementNet(ModelConfig(width=32, layers=1, heads=2))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    opt.step()  # AdamW state (exp_avg, step) in the optimizer state dict
    torch.manual_seed(5), np.random.seed(5), random.seed(5)
    np.random.normal()  # numpy now holds a cached Gaussian (has_gauss = 1)
    path = save_checkpoint(tmp_path / CKPT_NAME, model, opt, sched, 7, _cfg(tmp_path), model.cfg, DiffusionConfig())
    assert torch.serialization.get_unsafe_globals_in_checkpoint(path) == []  # plain torch weights_only reads it
    expected = _draws()
    ck = load_checkpoint(path)
    restore_rng(ck["rng"])
    assert _draws() == expected
    assert ck["step"] == 7 and ck["config"]["out"] == str(tmp_path)
    opt2 = torch.optim.AdamW(RefinementNet(model.cfg).parameters(), lr=1e-3)
    opt2.load_state_dict(ck["optimizer"])
    torch.testing.assert_close(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])


@pytest.mark.parametrize("numpy_path", ["numpy._core", "numpy.core"])
def test_checkpoint_with_legacy_numpy_rng_state_still_loads(tmp_path, numpy_path):
    """Checkpoints written before the weights_only-safe format hold np.random.get_state() (a tuple with a uint32
    array), under numpy 2 (numpy._core...) or numpy 1.x (numpy.core...)."""
    torch.manual_seed(3), np.random.seed(3), random.seed(3)
    np.random.normal()
    legacy = {"model": {}, "step": 2, "model_config": {}, "diffusion_config": {}, "config": None,
              "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
                      "cuda": None}}
    path = tmp_path / "old.pt"
    torch.save(legacy, path)
    if numpy_path == "numpy.core":
        _rename_in_pickle(path, b"numpy._core.multiarray", b"numpy.core.multiarray")
    assert f"{numpy_path}.multiarray._reconstruct" in torch.serialization.get_unsafe_globals_in_checkpoint(path)
    expected = _draws()
    ck = load_checkpoint(path)
    restore_rng(ck["rng"])
    assert _draws() == expected


def _ddp_worker(rank, world, port, out, result_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    ds = WindowDataset([make_pair(40, s) for s in range(2)], window=16, stride=8)
    res = train(_cfg(out, steps=2, batch_size=2), ds)
    params = torch.cat([p.detach().flatten() for p in res["model"].parameters()])
    torch.save({"history": res["history"], "params": params, "world": res["world_size"]},
               os.path.join(result_dir, f"rank{rank}.pt"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_cpu_processes_on_gloo(tmp_path, monkeypatch):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    monkeypatch.syspath_prepend(root)  # spawn children get our sys.path and import this module as tests.test_train
    mp.spawn(_ddp_worker, args=(2, _free_port(), str(tmp_path / "run"), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert r0["world"] == r1["world"] == 2 and len(r0["history"]) == len(r1["history"]) == 2
    assert r0["history"][0]["loss"] != r1["history"][0]["loss"]  # different shards / noise per rank
    torch.testing.assert_close(r0["params"], r1["params"])  # gradients were all-reduced
    assert (tmp_path / "run" / CKPT_NAME).is_file()


def test_build_physics_cache_fits_each_statistics_once_and_equals_the_uncached(tmp_path, monkeypatch):
    from dataclasses import replace
    from types import SimpleNamespace

    from dhoi_bench import training
    from dhoi_bench.core.physics import physics_stats
    from dhoi_bench.core.world.objects import load_object

    pairs = [make_pair(40, s) for s in range(2)]
    clips = [SimpleNamespace(clip_id=p.gt.clip_id, object_name="025_mug", object_mesh=lambda: load_object("025_mug"))
             for p in pairs]
    fits = []
    fit = physics_stats.fit_physics_stats
    monkeypatch.setattr(physics_stats, "fit_physics_stats", lambda *a, **k: fits.append(k["act_forces"]) or fit(*a, **k))
    dirs = {name: tmp_path / name for name in ("full", "dyn", "gauss", "plain")}
    for d in dirs.values():
        d.mkdir()
    full = _cfg(dirs["full"])
    cache: dict = {}
    for name, cfg in (("full", full), ("dyn", replace(full, out=dirs["dyn"], use_act=False)),
                      ("gauss", replace(full, out=dirs["gauss"], prior="gaussian"))):
        training.build_physics(cfg, pairs, clips, cache)
    assert len(fits) == 2  # full and dyn share their statistics; the Gaussian prior fits its own
    _, plain_pairs = training.build_physics(replace(full, out=dirs["plain"]), pairs, clips)
    cached, plain = (np.load(dirs[n] / "physics_stats.npz") for n in ("dyn", "plain"))
    assert sorted(cached.files) == sorted(plain.files)
    for k in plain.files:
        np.testing.assert_array_equal(cached[k], plain[k])
    np.testing.assert_array_equal(cache["inputs"][3][0].gt.contact, plain_pairs[0].gt.contact)
    assert training.build_physics(replace(full, use_dyn=False, use_act=False), pairs, clips, cache) == (None, pairs)
