"""Residual-shift schedule, forward noising and samplers (core/model/diffusion.py) and the state layout (core/state.py)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dhoi_bench.core.model.diffusion import Diffusion, DiffusionConfig
from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.core.state import (STATE_DIM, TRANS_DIMS, project_state, state_scale, state_to_rotations,
                                   state_to_trajectory, trajectory_to_state)
from dhoi_bench.core.trajectory import HOITrajectory


def _traj(T=7, seed=0):
    rng = np.random.default_rng(seed)
    return HOITrajectory(
        hand_rotmats=Rotation.random(T * 16, random_state=seed).as_matrix().reshape(T, 16, 3, 3),
        hand_trans=rng.normal(size=(T, 3)) * 0.1, betas=rng.normal(size=10), side="left",
        obj_rotmat=Rotation.random(T, random_state=seed + 1).as_matrix(), obj_trans=rng.normal(size=(T, 3)),
        object_name="025_mug", fps=30.0, frame="camera", K=np.diag([600.0, 600.0, 1.0]), clip_id="c")


def test_state_round_trip_numpy_and_torch():
    traj = _traj()
    x = trajectory_to_state(traj)
    assert x.shape == (7, STATE_DIM) and x.dtype == np.float64
    # layout: hand joint j's rot6d at [6j, 6j + 6) = first two columns of R; translations; object
    np.testing.assert_allclose(x[:, 6:12], np.concatenate([traj.hand_rotmats[:, 1, :, 0],
                                                            traj.hand_rotmats[:, 1, :, 1]], -1))
    np.testing.assert_allclose(x[:, 96:99], traj.hand_trans)
    np.testing.assert_allclose(x[:, 105:108], traj.obj_trans)
    back = state_to_trajectory(x, traj)
    for name in ("hand_rotmats", "hand_trans", "obj_rotmat", "obj_trans", "betas", "K"):
        np.testing.assert_allclose(getattr(back, name), getattr(traj, name), atol=1e-12)
    assert back.side == "left" and back.clip_id == "c"
    xt = trajectory_to_state(traj, as_tensor=True, dtype=torch.float64)
    R, t, oR, ot = state_to_rotations(xt[None])
    assert R.shape == (1, 7, 16, 3, 3) and oR.shape == (1, 7, 3, 3) and isinstance(R, torch.Tensor)
    np.testing.assert_allclose(R[0].numpy(), traj.hand_rotmats, atol=1e-12)
    # a perturbed rot6d projects back onto rotations
    noisy = xt + 0.01 * torch.randn_like(xt)
    Rn = state_to_rotations(project_state(noisy))[0]
    np.testing.assert_allclose((Rn.transpose(-1, -2) @ Rn).numpy(), np.broadcast_to(np.eye(3), Rn.shape), atol=1e-12)
    with pytest.raises(ShapeError):
        state_to_rotations(np.zeros((3, 107)))


def test_schedule_values():
    cfg = DiffusionConfig(steps=4, kappa=0.25, min_noise=0.04, p=0.3)
    d = Diffusion(cfg)
    s = d.sqrt_eta[1:].numpy()
    assert s[0] == pytest.approx(min(0.04 / 0.25, 0.04))
    assert s[-1] == pytest.approx(0.99)
    assert np.all(np.diff(s) > 0) and d.eta[0] == 0
    # hand computation of the exponential schedule, N = 4, p = 0.3
    b = math.exp(math.log(0.99 / 0.04) / 3)
    expect = [0.04 * b ** (((n - 1) / 3) ** 0.3 * 3) for n in range(1, 5)]
    np.testing.assert_allclose(s, expect, rtol=1e-12)
    d2 = Diffusion(DiffusionConfig(steps=15, kappa=2.0, min_noise=0.04))  # ResShift image setting
    assert float(d2.sqrt_eta[1]) == pytest.approx(0.02) and float(d2.sqrt_eta[15]) == pytest.approx(0.99)
    with pytest.raises(ValidationError):
        DiffusionConfig(steps=0)


def test_forward_noising_statistics():
    d = Diffusion(DiffusionConfig())
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(1, 1, STATE_DIM, generator=g, dtype=torch.float64)
    y = x0 + torch.randn(1, 1, STATE_DIM, generator=g, dtype=torch.float64)
    M = 20000
    for n in (1, 3, 4):
        z = d.q_sample(x0.expand(M, 1, -1), y.expand(M, 1, -1), torch.full((M,), n), generator=g)
        eta = float(d.eta[n])
        std = 0.25 * math.sqrt(eta) * state_scale(0.1, torch.float64)
        np.testing.assert_allclose(z.mean(0)[0].numpy(), (x0 + eta * (y - x0))[0, 0].numpy(),
                                   atol=float(5 * std.max() / math.sqrt(M)))
        np.testing.assert_allclose(z.std(0)[0].numpy(), std.numpy(), rtol=0.05)
    assert state_scale(0.1)[TRANS_DIMS].eq(0.1).all()
    # n = 0 is x0 itself, and the draw is reproducible under a seeded generator
    assert torch.equal(d.q_sample(x0, y, torch.tensor([0])), x0)
    a = d.q_sample(x0, y, torch.tensor([2]), generator=torch.Generator().manual_seed(5))
    b = d.q_sample(x0, y, torch.tensor([2]), generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)


@pytest.mark.parametrize("sampler", ["posterior", "renoise", "mean"])
@pytest.mark.parametrize("steps", [1, 4, 6])
def test_samplers_with_perfect_predictor_recover_x0(sampler, steps):
    d = Diffusion(DiffusionConfig(steps=steps))
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(3, 5, STATE_DIM, generator=g)
    y = x0 + 0.3 * torch.randn(3, 5, STATE_DIM, generator=g)
    seen = []

    def oracle(z, yy, n):
        assert z.shape == yy.shape == y.shape and n.shape == (3,)
        seen.append(int(n[0]))
        return x0

    out, preds = d.sample(oracle, y, sampler=sampler, generator=torch.Generator().manual_seed(0), return_all=True)
    assert out.shape == y.shape and torch.allclose(out, x0)
    assert seen == list(range(steps, 0, -1)) and len(preds) == steps
    # a predictor returning y (identity refinement) returns y, and sampling is deterministic under a seed
    ident = lambda z, yy, n: yy  # noqa: E731
    assert torch.allclose(d.sample(ident, y, sampler=sampler), y)
    noisy = lambda z, yy, n: z  # noqa: E731  output depends on the noise path
    a = d.sample(noisy, y, sampler=sampler, generator=torch.Generator().manual_seed(3))
    b = d.sample(noisy, y, sampler=sampler, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)


def test_mean_sampler_is_the_posterior_sampler_without_noise(monkeypatch):
    import dhoi_bench.core.model.diffusion as dm

    d = Diffusion(DiffusionConfig(steps=4))
    g = torch.Generator().manual_seed(2)
    y = torch.randn(2, 6, STATE_DIM, generator=g)
    w = torch.randn(STATE_DIM, STATE_DIM, generator=g, dtype=y.dtype) / STATE_DIM ** 0.5
    den = lambda z, yy, n: yy + 0.3 * (z - yy) @ w + 0.01 * n[:, None, None]  # noqa: E731  depends on z and n
    mean = d.sample(den, y, sampler="mean")
    assert torch.equal(mean, d.sample(den, y, sampler="mean", generator=torch.Generator().manual_seed(9)))
    assert not torch.allclose(mean, d.sample(den, y, generator=torch.Generator().manual_seed(9)))
    monkeypatch.setattr(dm, "_randn", lambda like, generator: torch.zeros_like(like))
    assert torch.allclose(mean, d.sample(den, y, sampler="posterior"), atol=1e-12, rtol=0)


def test_posterior_matches_formula():
    d = Diffusion(DiffusionConfig())
    x_n, x0 = torch.randn(2, 3, STATE_DIM), torch.randn(2, 3, STATE_DIM)
    for n in (2, 3, 4):
        e, ep = float(d.eta[n]), float(d.eta[n - 1])
        mean, std = d.posterior(x_n, x0, n)
        torch.testing.assert_close(mean, ep / e * x_n + (e - ep) / e * x0)
        torch.testing.assert_close(std[0, 0], 0.25 * math.sqrt(ep / e * (e - ep)) * state_scale(0.1))
    mean, std = d.posterior(x_n, x0, 1)
    torch.testing.assert_close(mean, x0)
    assert float(std.abs().max()) == 0.0


def test_training_steps_are_drawn_in_proportion_to_eta():
    """Default schedule (N = 4): eta = 0.0016, 0.16, 0.47, 0.98 (formula of the module docstring), so n = N gets
    61 % of the draws; the empirical frequencies of 200k draws match within 0.005; "uniform" gives 1 / N each."""
    d = Diffusion(DiffusionConfig())
    s1, sN = 0.04, 0.99
    b = (sN / s1) ** (1 / 3)
    eta = torch.tensor([(s1 * b ** (((n - 1) / 3) ** 0.3 * 3)) ** 2 for n in range(1, 5)], dtype=torch.float64)
    torch.testing.assert_close(d.step_probabilities("eta"), eta / eta.sum())
    assert 0.60 < float(d.step_probabilities()[-1]) < 0.62
    for mode, expected in (("eta", eta / eta.sum()), ("uniform", torch.full((4,), 0.25, dtype=torch.float64))):
        n = d.draw_steps(200_000, torch.Generator().manual_seed(0), mode)
        assert int(n.min()) >= 1 and int(n.max()) <= 4
        freq = torch.bincount(n - 1, minlength=4).double() / len(n)
        assert (freq - expected).abs().max() < 5e-3, (mode, freq)
    with pytest.raises(ValidationError, match="step sampling"):
        d.step_probabilities("linear")
