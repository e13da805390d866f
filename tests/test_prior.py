"""Actuation prior: fits against scipy.stats, NLL against scipy logpdf, save/load."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.stats as st
import torch

from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError, ValidationError
from dhoi_bench.core.physics.prior import ActuationPrior, PriorConfig, fit_prior

N = 3000


@pytest.fixture(scope="module")
def t_samples() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    params = np.array([[2.5, 1.0, 2.0], [6.0, -3.0, 0.1], [15.0, 0.0, 5.0]])  # (nu, loc, scale) per DoF
    x = np.stack([st.t.rvs(nu, loc=m, scale=s, size=N, random_state=rng) for nu, m, s in params], 1)
    return x, params


def test_student_t_fit_matches_scipy_fit(t_samples):
    x, true = t_samples
    prior = fit_prior(x)
    assert prior.family == "student_t" and prior.dim == 3
    for d in range(3):
        nu_s, loc_s, scale_s = st.t.fit(x[:, d], true[d, 0], loc=true[d, 1], scale=true[d, 2])
        ours = -st.t.logpdf(x[:, d], prior.nu[d], prior.mu[d], prior.sigma[d]).sum()
        theirs = -st.t.logpdf(x[:, d], nu_s, loc_s, scale_s).sum()
        assert ours <= theirs + 1e-6  # at least as good a maximum of the same likelihood
        np.testing.assert_allclose([prior.mu[d], prior.sigma[d]], [loc_s, scale_s], rtol=1e-3,
                                   atol=1e-3 * scale_s)
        np.testing.assert_allclose(prior.nu[d], nu_s, rtol=1e-2)
        # and close to the generating parameters
        assert abs(np.log(prior.nu[d] / true[d, 0])) < 0.5
        assert abs(prior.mu[d] - true[d, 1]) < 0.1 * true[d, 2]


def test_fixed_nu_and_cauchy_fits_match_scipy_with_fixed_df(t_samples):
    x, _ = t_samples
    for cfg, df in ((PriorConfig(family="student_t_fixed_nu", nu=3.0), 3.0), (PriorConfig(family="cauchy"), 1.0)):
        prior = fit_prior(torch.tensor(x), cfg)
        np.testing.assert_array_equal(prior.nu, np.full(3, df))
        for d in range(3):
            _, loc_s, scale_s = st.t.fit(x[:, d], fdf=df, loc=np.median(x[:, d]), scale=np.std(x[:, d]) / 3)
            ours = -st.t.logpdf(x[:, d], df, prior.mu[d], prior.sigma[d]).sum()
            theirs = -st.t.logpdf(x[:, d], df, loc_s, scale_s).sum()
            assert ours <= theirs + 1e-6
            np.testing.assert_allclose([prior.mu[d], prior.sigma[d]], [loc_s, scale_s], rtol=2e-3,
                                       atol=2e-3 * scale_s)


def test_gaussian_and_laplace_fits_are_the_closed_form_mles(t_samples):
    x, _ = t_samples
    g = fit_prior(x, PriorConfig(family="gaussian"))
    lp = fit_prior(x, PriorConfig(family="laplace"))
    for d in range(3):
        np.testing.assert_allclose([g.mu[d], g.sigma[d]], st.norm.fit(x[:, d]), rtol=1e-10)
        np.testing.assert_allclose([lp.mu[d], lp.sigma[d]], st.laplace.fit(x[:, d]), rtol=1e-6)


def test_fixed_location_fits_match_scipy_floc(t_samples):
    x, _ = t_samples
    x = x - np.median(x, axis=0)  # residual-like samples around 0
    for fam in ("student_t", "gaussian", "laplace", "cauchy"):
        prior = fit_prior(x, PriorConfig(family=fam, location=0.0))
        np.testing.assert_array_equal(prior.mu, np.zeros(3))
        for d in range(3):
            if fam == "student_t":
                nu_s, _, scale_s = st.t.fit(x[:, d], 3.0, floc=0.0, scale=np.std(x[:, d]) / 3)
                ours = -st.t.logpdf(x[:, d], prior.nu[d], 0.0, prior.sigma[d]).sum()
                assert ours <= -st.t.logpdf(x[:, d], nu_s, 0.0, scale_s).sum() + 1e-6
                np.testing.assert_allclose([prior.nu[d], prior.sigma[d]], [nu_s, scale_s], rtol=1e-2)
            elif fam == "cauchy":
                _, scale_s = st.cauchy.fit(x[:, d], floc=0.0)
                np.testing.assert_allclose(prior.sigma[d], scale_s, rtol=2e-3)
            else:
                dist = st.norm if fam == "gaussian" else st.laplace
                np.testing.assert_allclose(prior.sigma[d], dist.fit(x[:, d], floc=0.0)[1], rtol=1e-6)
    with pytest.raises(ValidationError, match="location"):
        PriorConfig(location=float("nan"))


def test_near_gaussian_data_gets_a_large_nu():
    x = np.random.default_rng(1).normal(2.0, 0.5, size=(N, 2))
    prior = fit_prior(x)
    assert (prior.nu > 30).all()
    np.testing.assert_allclose(prior.sigma, x.std(0), rtol=0.02)


@pytest.mark.parametrize("family", ["student_t", "student_t_fixed_nu", "gaussian", "laplace", "cauchy"])
def test_nll_matches_scipy_logpdf(family):
    rng = np.random.default_rng(2)
    mu, sigma, nu = rng.normal(size=4), rng.uniform(0.1, 3, 4), rng.uniform(0.5, 30, 4)
    prior = ActuationPrior(family=family, mu=mu, sigma=sigma, nu=nu)
    a = rng.normal(size=(7, 4)) * 4
    ref = {
        "student_t": lambda: st.t.logpdf(a, nu, mu, sigma),
        "student_t_fixed_nu": lambda: st.t.logpdf(a, nu, mu, sigma),
        "gaussian": lambda: st.norm.logpdf(a, mu, sigma),
        "laplace": lambda: st.laplace.logpdf(a, mu, sigma),
        "cauchy": lambda: st.cauchy.logpdf(a, mu, sigma),
    }[family]()
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        out = prior.nll(torch.tensor(a, dtype=dtype))
        assert out.dtype == dtype and out.shape == (7, 4)
        np.testing.assert_allclose(out.double().numpy(), -ref, rtol=tol, atol=tol)
    # the constant-free form differs from the full NLL by a constant per DoF
    diff = (prior.nll(torch.tensor(a)) - prior.nll(torch.tensor(a), full=False)).numpy()
    np.testing.assert_allclose(diff, np.broadcast_to(diff[:1], diff.shape), atol=1e-12)


def test_student_t_constant_free_form_is_paper_eq_lact():
    prior = ActuationPrior(family="student_t", mu=np.array([0.5]), sigma=np.array([2.0]), nu=np.array([3.0]))
    a = torch.tensor([[1.7]], dtype=torch.float64, requires_grad=True)
    expected = np.log(2.0) + 2.0 * np.log1p((1.2 ** 2) / (3.0 * 4.0))
    val = prior.nll(a, full=False)
    np.testing.assert_allclose(val.item(), expected, rtol=1e-14)
    assert torch.autograd.gradcheck(lambda x: prior.nll(x), (a,))


def test_save_load_roundtrip(tmp_path, t_samples):
    prior = fit_prior(t_samples[0])
    path = tmp_path / "prior.npz"
    prior.save(path)
    back = ActuationPrior.load(path)
    assert back.family == prior.family
    for k in ("mu", "sigma", "nu"):
        np.testing.assert_array_equal(getattr(back, k), getattr(prior, k))
    g = fit_prior(t_samples[0], PriorConfig(family="gaussian"))
    g.save(tmp_path / "g.npz")
    assert ActuationPrior.load(tmp_path / "g.npz").family == "gaussian"
    np.savez(tmp_path / "bad.npz", mu=np.zeros(3))
    with pytest.raises(FormatError, match="missing keys"):
        ActuationPrior.load(tmp_path / "bad.npz")
    with pytest.raises(MissingFileError):
        ActuationPrior.load(tmp_path / "nope.npz")


def test_validation_errors():
    with pytest.raises(ValidationError, match="family"):
        PriorConfig(family="gamma")  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="nu_bounds"):
        PriorConfig(nu_bounds=(5.0, 1.0))
    with pytest.raises(ShapeError):
        fit_prior(np.zeros(10))
    with pytest.raises(ValidationError, match="non-finite"):
        fit_prior(np.array([[0.0], [np.nan], [1.0], [2.0]]))
    prior = ActuationPrior(family="gaussian", mu=np.zeros(3), sigma=np.ones(3))
    with pytest.raises(ShapeError):
        prior.nll(torch.zeros(5, 4))
    with pytest.raises(ValidationError):
        ActuationPrior(family="gaussian", mu=np.zeros(3), sigma=np.zeros(3))
