"""L_dyn / L_act on generated clips: zero dyn loss on GT, gradients, plausible GT actuation statistics."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dhoi_bench.core.hand.mano import ManoLayer, load_mano
from dhoi_bench.core.world.objects import get_spec, load_object
from dhoi_bench.core.physics.physics_loss import clip_dynamics, make_context, physics_terms
from dhoi_bench.core.physics.physics_stats import fit_physics_stats
from dhoi_bench.core.state import trajectory_to_state
from dhoi_bench.core.world.synth import SynthConfig, make_camera_rig, make_sequence, sequence_to_trajectory

LAYERS = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}


@pytest.fixture(scope="module")
def batch():
    cfg = SynthConfig(subjects=3, sequences=5, seed=11)
    cams = make_camera_rig(cfg, np.random.default_rng(0))
    trajs = [sequence_to_trajectory(make_sequence(cfg, LAYERS.__getitem__, 2, i, o, cams))
             for i, o in enumerate(["025_mug", "004_sugar_box"])]
    T = min(t.num_frames for t in trajs)
    trajs = [t.slice(0, T) for t in trajs]
    ctxs = [make_context(LAYERS[t.side], t, load_object(t.object_name), get_spec(t.object_name).mass_kg) for t in trajs]
    x = torch.stack([torch.as_tensor(trajectory_to_state(t), dtype=torch.float64) for t in trajs])
    contact = torch.stack([torch.as_tensor(t.contact) for t in trajs])
    return trajs, ctxs, x, contact


def test_gt_dynamics_are_physical(batch):
    trajs, ctxs, x, contact = batch
    out = clip_dynamics(x[0], ctxs[0])
    c = contact[0]
    # While the object rests (no contact) its wrench is zero: the table carries it and f = m (a - g) with a = 0
    # is -m g, the weight the table supports.
    rest = (~c).nonzero().flatten()
    rest = rest[(rest > 2) & (rest < len(c) - 3)]
    w = out["wrench"][rest]
    m = ctxs[0].mass
    torch.testing.assert_close(w[:, :3], (-m * ctxs[0].gravity).expand_as(w[:, :3]), atol=1e-6, rtol=0)
    # During a steady hold some anchors are gated (touching) and the actuation differs from tau by J^T f.
    assert out["gate"][c].sum(-1).float().mean() >= 1.0
    assert torch.isfinite(out["actuation"]).all()


def test_losses_zero_on_gt_positive_on_noise_and_differentiable(batch):
    trajs, ctxs, x, contact = batch
    stats = fit_physics_stats(list(x), ctxs, list(contact))
    zero = physics_terms(x, x, ctxs, contact, stats)
    assert zero["l_dyn"].item() == pytest.approx(0.0, abs=1e-12)
    noisy = (x + 0.01 * torch.randn_like(x)).requires_grad_(True)
    terms = physics_terms(noisy, x, ctxs, contact, stats)
    assert terms["l_dyn"].item() > 0 and torch.isfinite(terms["l_act"])
    (terms["l_dyn"] + terms["l_act"]).backward()
    assert torch.isfinite(noisy.grad).all() and noisy.grad.abs().sum() > 0


def test_cached_gt_dynamics_give_the_same_losses(batch):
    from dhoi_bench.core.model.train import make_physics_fn

    trajs, ctxs, x, contact = batch
    stats = fit_physics_stats(list(x), ctxs, list(contact))
    noisy = x + 0.01 * torch.randn(x.shape, generator=torch.Generator().manual_seed(0), dtype=x.dtype)
    direct = physics_terms(noisy, x, ctxs, contact, stats)
    fn = make_physics_fn(ctxs, stats)
    b = {"clip": torch.arange(len(ctxs)), "start": torch.zeros(len(ctxs), dtype=torch.long), "contact": contact}
    for _ in range(2):  # the second call reads the GT dynamics from the cache
        out = fn(noisy, x, b)
        for k in ("l_dyn", "l_act"):
            torch.testing.assert_close(out[k], direct[k], rtol=1e-12, atol=0)


def test_residual_stats_from_estimates_and_old_stats_files(batch, tmp_path):
    from dhoi_bench.core.physics.physics_stats import PhysicsStats

    trajs, ctxs, x, contact = batch
    est = x + 0.005 * torch.randn(x.shape, generator=torch.Generator().manual_seed(1), dtype=x.dtype)
    stats = fit_physics_stats(list(x), ctxs, list(contact), estimates=list(est))
    assert stats.act_mode == "residual" and (stats.prior.mu == 0).all() and stats.w_spread is not None
    zero = physics_terms(x, x, ctxs, contact, stats)
    assert zero["l_dyn"].item() == 0.0 and zero["l_act"].item() == pytest.approx(0.0, abs=1e-12)
    on_input = physics_terms(est, x, ctxs, contact, stats)
    assert on_input["l_dyn"].item() > 0 and on_input["l_act"].item() > 0
    # a statistics file from before the residual prior (scales only) loads as the marginal prior
    stats.prior.save(tmp_path / "old.prior.npz")
    np.savez(tmp_path / "old.npz", tau_scale=stats.tau_scale.numpy(), w_scale=stats.w_scale.numpy())
    old = PhysicsStats.load(tmp_path / "old.npz")
    assert old.act_mode == "marginal" and old.w_spread is None
