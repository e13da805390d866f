"""Dynamics and actuation losses: hand computations, scipy references and float64 gradchecks."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.stats as st
import torch

from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.core.physics.losses import (DYN_GROUPS, activity_weight, charbonnier, coordinate_scale,
                                          dyn_group_terms, l_act, l_dyn, robust_scale)
from dhoi_bench.core.physics.prior import ActuationPrior

D = 51
GRAVITY = torch.tensor([0.0, 0.0, -9.81], dtype=torch.float64)


def _rand(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_l_dyn_hand_computation_and_mask():
    tp, tg, wp, wg = _rand(2, 4, D, seed=1), _rand(2, 4, D, seed=2), _rand(2, 4, 6, seed=3), _rand(2, 4, 6, seed=4)
    ts, ws = torch.rand(D, dtype=torch.float64) + 0.5, torch.rand(6, dtype=torch.float64) + 0.5
    per_frame = (((tp - tg) / ts) ** 2).sum(-1) + (((wp - wg) / ws) ** 2).sum(-1)
    torch.testing.assert_close(l_dyn(tp, tg, wp, wg, ts, ws), per_frame.mean())
    mask = torch.tensor([[1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.bool)
    torch.testing.assert_close(l_dyn(tp, tg, wp, wg, ts, ws, mask), per_frame[mask].mean())
    # with unit scales it is the paper's sum over frames / T
    one_t, one_w = torch.ones(D, dtype=torch.float64), torch.ones(6, dtype=torch.float64)
    paper = ((tp[0] - tg[0]) ** 2).sum() + ((wp[0] - wg[0]) ** 2).sum()
    torch.testing.assert_close(l_dyn(tp[0], tg[0], wp[0], wg[0], one_t, one_w) * 4, paper)
    with pytest.raises(ShapeError):
        l_dyn(tp, tg[..., :3, :], wp, wg, ts, ws)


def test_l_dyn_gradcheck():
    tp, tg = _rand(1, 3, D, seed=5).requires_grad_(True), _rand(1, 3, D, seed=6)
    wp, wg = _rand(1, 3, 6, seed=7).requires_grad_(True), _rand(1, 3, 6, seed=8)
    ts, ws = torch.full((D,), 2.0, dtype=torch.float64), torch.full((6,), 0.5, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a, b: l_dyn(a, tg, b, wg, ts, ws), (tp, wp))


def test_l_dyn_charbonnier_groups_hand_computation():
    tp, tg, wp, wg = _rand(2, 4, D, seed=1), _rand(2, 4, D, seed=2), _rand(2, 4, 6, seed=3), _rand(2, 4, 6, seed=4)
    ts, ws = torch.rand(D, dtype=torch.float64) + 0.5, torch.rand(6, dtype=torch.float64) + 0.5
    rho = lambda x: np.sqrt(1 + x ** 2) - 1  # noqa: E731
    et, ew = ((tp - tg) / ts).numpy(), ((wp - wg) / ws).numpy()
    groups = [rho(e[..., sl]).mean(-1) for e, sl in ((et, slice(0, 3)), (et, slice(3, None)), (ew, slice(0, 3)),
                                                     (ew, slice(3, 6)))]
    np.testing.assert_allclose(dyn_group_terms(tp, tg, wp, wg, ts, ws).numpy(), np.stack(groups, -1), rtol=1e-12)
    expected = np.mean(sum(groups) / 4)
    got = l_dyn(tp, tg, wp, wg, ts, ws, penalty="charbonnier", balance="groups")
    np.testing.assert_allclose(got.item(), expected, rtol=1e-12)
    assert [g[0] for g in DYN_GROUPS] == ["hand_trans", "hand_rot", "obj_force", "obj_torque"]
    assert l_dyn(tg, tg, wg, wg, ts, ws, penalty="charbonnier", balance="groups").item() == 0.0
    # robust: an error 100 scales off costs ~100, not ~1e4
    big = tg.clone()
    big[0, 0, 0] += 100 * ts[0]
    one = l_dyn(big, tg, wg, wg, ts, ws, penalty="charbonnier", balance="groups") * 8 * 4 * 3
    np.testing.assert_allclose(one.item(), np.sqrt(1 + 100 ** 2) - 1, rtol=1e-12)
    with pytest.raises(ValidationError):
        l_dyn(tp, tg, wp, wg, ts, ws, penalty="huber")  # type: ignore[arg-type]


def test_l_dyn_charbonnier_gradcheck():
    tp, tg = _rand(1, 3, D, seed=5).requires_grad_(True), _rand(1, 3, D, seed=6)
    wp, wg = _rand(1, 3, 6, seed=7).requires_grad_(True), _rand(1, 3, 6, seed=8)
    ts, ws = torch.full((D,), 2.0, dtype=torch.float64), torch.full((6,), 0.5, dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda a, b: l_dyn(a, tg, b, wg, ts, ws, penalty="charbonnier", balance="groups"), (tp, wp))


def test_robust_scale_solves_its_equation():
    # an error of constant size c gives s = c; a Gaussian of deviation sigma gives s = 0.906 sigma (quadrature)
    c = torch.tensor([0.3, 2.0, 1e-4], dtype=torch.float64)
    signs = torch.where(_rand(500, 3, seed=12) > 0, 1.0, -1.0).double()
    np.testing.assert_allclose(robust_scale(signs * c).numpy(), c.numpy(), rtol=1e-9)
    x = _rand(200000, 2, seed=13) * torch.tensor([1.0, 5.0], dtype=torch.float64)
    s = robust_scale(x)
    np.testing.assert_allclose(charbonnier(x / s).mean(0).numpy(), np.sqrt(2) - 1, rtol=1e-9)
    np.testing.assert_allclose((s / torch.tensor([1.0, 5.0], dtype=torch.float64)).numpy(), 0.906, atol=0.005)
    # a coordinate without error is floored, not zero
    s0 = robust_scale(torch.cat([x, torch.zeros(len(x), 1, dtype=torch.float64)], 1))
    assert s0[2] == pytest.approx(1e-6 * float(s0.max()))
    with pytest.raises(ValidationError):
        robust_scale(torch.zeros(1, 3))


def test_coordinate_scale():
    x = _rand(1000, 4, seed=9) * torch.tensor([1.0, 10.0, 0.0, 1e-9], dtype=torch.float64)
    s = coordinate_scale(x)
    np.testing.assert_allclose(s[:2].numpy(), x[:, :2].std(0, unbiased=False).numpy())
    assert (s[2:] == 1e-3 * s.max()).all()  # floored


def _prior():
    rng = np.random.default_rng(0)
    return ActuationPrior(family="student_t", mu=rng.normal(size=D), sigma=rng.uniform(0.5, 2, D),
                          nu=rng.uniform(1, 20, D))


def test_l_act_matches_paper_eq_and_scipy():
    prior = _prior()
    a = _rand(2, 5, D, seed=10) * 3
    contact = torch.tensor([[1, 1, 0, 1, 0], [0, 1, 1, 1, 1]], dtype=torch.float64)
    alpha = torch.rand(2, 5, dtype=torch.float64) + 0.5
    an = a.numpy()
    z2 = (an - prior.mu) ** 2 / (prior.nu * prior.sigma ** 2)
    bracket = np.log(prior.sigma) + 0.5 * (prior.nu + 1) * np.log1p(z2)
    paper_sum = (alpha.numpy() * contact.numpy() * bracket.sum(-1)).sum()
    np.testing.assert_allclose(l_act(a, prior, contact, alpha).item(), paper_sum / 10, rtol=1e-12)
    full = -(st.t.logpdf(an, prior.nu, prior.mu, prior.sigma)).sum(-1)
    np.testing.assert_allclose(l_act(a, prior, contact, alpha, full=True).item(),
                               (alpha.numpy() * contact.numpy() * full).sum() / 10, rtol=1e-12)
    mask = torch.ones(2, 5, dtype=torch.bool)
    mask[1, 3:] = False
    ref = (alpha * contact * torch.tensor(bracket.sum(-1)))[mask].mean()
    torch.testing.assert_close(l_act(a, prior, contact, alpha, mask=mask), ref)


def test_l_act_residual_form_is_zero_at_the_reference():
    prior = ActuationPrior(family="student_t", mu=np.zeros(D), sigma=np.random.default_rng(3).uniform(0.5, 2, D),
                           nu=np.random.default_rng(4).uniform(1, 20, D))
    ref = _rand(2, 5, D, seed=14) * 3
    a = ref + _rand(2, 5, D, seed=15)
    contact = torch.tensor([[1, 1, 0, 1, 0], [0, 1, 1, 1, 1]], dtype=torch.float64)
    alpha = torch.rand(2, 5, dtype=torch.float64) + 0.5
    assert l_act(ref, prior, contact, alpha, reference=ref).item() == 0.0
    r = (a - ref).numpy()
    bracket = 0.5 * (prior.nu + 1) * np.log1p(r ** 2 / (prior.nu * prior.sigma ** 2))  # log sigma cancels
    expected = (alpha.numpy() * contact.numpy() * bracket.sum(-1)).sum() / 10
    np.testing.assert_allclose(l_act(a, prior, contact, alpha, reference=ref).item(), expected, rtol=1e-12)
    a1 = a[:1, :3].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: l_act(x, prior, contact[:1, :3], alpha[:1, :3], reference=ref[:1, :3]),
                                    (a1,))
    with pytest.raises(ShapeError):
        l_act(a, prior, contact, alpha, reference=ref[..., :3, :])


def test_l_act_gradcheck():
    prior = _prior()
    a = _rand(1, 3, D, seed=11).requires_grad_(True)
    contact = torch.tensor([[1.0, 0.0, 1.0]], dtype=torch.float64)
    alpha = torch.tensor([[0.7, 1.0, 1.3]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: l_act(x, prior, contact, alpha), (a,))


def test_activity_weight_emphasises_dynamic_frames():
    mass = 0.4
    T = 8
    static = torch.cat([-mass * GRAVITY, torch.zeros(3, dtype=torch.float64)])
    w = static.repeat(2, T, 1)
    w[0, 3, 2] += 2.0  # a lift
    w[0, 5, 4] += 0.05  # a twist
    contact = torch.ones(2, T, dtype=torch.bool)
    contact[0, 0] = False
    contact[1] = False  # a clip without contact
    w_scale = torch.tensor([1.0, 1.0, 1.0, 0.01, 0.01, 0.01], dtype=torch.float64)
    alpha = activity_weight(w, contact, mass, GRAVITY, w_scale)
    assert alpha.shape == (2, T)
    torch.testing.assert_close(alpha[0][contact[0]].mean(), torch.tensor(1.0, dtype=torch.float64))
    assert alpha[0, 3] > 1.5 * alpha[0, 1] and alpha[0, 5] > 1.5 * alpha[0, 1]
    # static frames share one weight = 1 / mean(1 + ratio) over contact frames
    r = torch.tensor([0, 0, 2.0, 0, 5.0, 0, 0])  # dynamic magnitudes over the 7 contact frames
    ratio = torch.clamp(r / r.mean(), max=5.0)
    torch.testing.assert_close(alpha[0, 1].float(), (1.0 / (1.0 + ratio).mean()).float())
    assert (alpha[1] == 1).all()
    # gravity alone (quasi-static hold everywhere) gives uniform weights
    alpha_flat = activity_weight(static.repeat(1, T, 1), torch.ones(1, T), mass, GRAVITY, w_scale)
    torch.testing.assert_close(alpha_flat, torch.ones(1, T, dtype=torch.float64))
