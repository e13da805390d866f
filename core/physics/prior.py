"""Per-DoF probabilistic prior on the active hand actuation (paper Sec. coupled dynamics, Eq. lact).

Glossary: N samples (ground-truth training frames); D coordinates (51 actuation DoFs).

Each coordinate d gets an independent location-scale density p(a_d | mu_d, sigma_d [, nu_d]). Families:
- "student_t": Student-t with per-DoF nu_d fitted by maximum likelihood (the paper's choice);
- "student_t_fixed_nu": Student-t with one given nu for every DoF (mu, sigma fitted);
- "gaussian": mu = mean, sigma = standard deviation (ddof = 0; the MLE);
- "laplace": mu = median, sigma = mean absolute deviation from the median (the MLE of the scale b);
- "cauchy": Student-t with nu = 1.
Student-t fits use EM (iteratively reweighted mean/scale, weights (nu+1)/(nu+z^2)) with, for "student_t", an
exact 1-D maximisation of the log-likelihood over log(nu) per DoF (vectorised golden-section search) after each
EM step (an ECME scheme; each iteration increases the likelihood). Cost per iteration ~ 30 passes over (N, D).
The NLL is evaluated in torch (differentiable in the actuation) and equals -scipy.stats.<family>.logpdf.

Fixed location (`PriorConfig.location`): mu_d is held at the given value and only the scale (and nu) are fitted,
the maximum-likelihood fit with scipy's `floc`. The residual actuation prior of `physics_loss` uses location 0:
a density of actuation errors a_pred - a_gt whose mode is the ground truth.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from scipy.special import gammaln

from dhoi_bench.core.files import read_npz
from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError, ValidationError, check_shape

__all__ = ["FAMILIES", "PriorConfig", "ActuationPrior", "fit_prior"]

Family = Literal["student_t", "student_t_fixed_nu", "gaussian", "laplace", "cauchy"]
FAMILIES: tuple[str, ...] = ("student_t", "student_t_fixed_nu", "gaussian", "laplace", "cauchy")
_FORMAT = "dhoi-bench/actuation-prior/v1"


@dataclass(frozen=True)
class PriorConfig:
    """How to fit the actuation prior.

    family: one of `FAMILIES`. nu: the fixed nu of "student_t_fixed_nu" and the starting value of "student_t".
    nu_bounds: search interval of the fitted nu (the upper bound stands for "Gaussian enough").
    max_iter, tol: EM iterations and the relative parameter change that stops them.
    min_sigma: floor on every fitted scale, so constant DoFs do not give an infinite NLL.
    location: None = fit mu_d; a number = hold every mu_d at it (the MLE with a fixed location, scipy `floc`).
    """

    family: Family = "student_t"
    nu: float = 4.0
    nu_bounds: tuple[float, float] = (0.2, 1000.0)
    max_iter: int = 1000
    tol: float = 1e-7
    min_sigma: float = 1e-8
    location: float | None = None

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValidationError(f"PriorConfig.family: got {self.family!r}, expected one of {FAMILIES}")
        lo, hi = self.nu_bounds
        if not 0 < lo < hi:
            raise ValidationError(f"PriorConfig.nu_bounds: got {self.nu_bounds}, expected 0 < low < high")
        if not self.nu > 0:
            raise ValidationError(f"PriorConfig.nu must be > 0, got {self.nu}")
        if self.max_iter < 1 or not self.tol > 0 or not self.min_sigma > 0:
            raise ValidationError(f"PriorConfig: max_iter >= 1, tol > 0, min_sigma > 0 required, got {self}")
        if self.location is not None and not math.isfinite(self.location):
            raise ValidationError(f"PriorConfig.location must be finite or None, got {self.location}")


@dataclass(frozen=True)
class ActuationPrior:
    """A fitted per-DoF prior. mu, sigma (D,); nu (D,) for Student-t families (1 for Cauchy), NaN otherwise."""

    family: Family
    mu: np.ndarray
    sigma: np.ndarray
    nu: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValidationError(f"ActuationPrior.family: got {self.family!r}, expected one of {FAMILIES}")
        mu = np.asarray(self.mu, dtype=np.float64)
        sigma = np.asarray(self.sigma, dtype=np.float64)
        nu = np.full_like(mu, np.nan) if self.nu is None else np.asarray(self.nu, dtype=np.float64)
        if self.family == "cauchy":
            nu = np.ones_like(mu)
        if mu.ndim != 1 or sigma.shape != mu.shape or nu.shape != mu.shape:
            raise ShapeError(f"ActuationPrior: mu {mu.shape}, sigma {sigma.shape}, nu {nu.shape}; expected (D,) each")
        if not (np.isfinite(mu).all() and np.isfinite(sigma).all() and (sigma > 0).all()):
            raise ValidationError("ActuationPrior: mu must be finite and sigma finite and > 0")
        if self.family.startswith("student_t") and not (np.isfinite(nu).all() and (nu > 0).all()):
            raise ValidationError(f"ActuationPrior ({self.family}): nu must be finite and > 0, got {nu}")
        for name, v in (("mu", mu), ("sigma", sigma), ("nu", nu)):
            v.setflags(write=False)
            object.__setattr__(self, name, v)

    @property
    def dim(self) -> int:
        return int(self.mu.shape[0])

    def nll(self, a: torch.Tensor, full: bool = True) -> torch.Tensor:
        """Per-coordinate negative log-likelihood, a (..., D) -> (..., D), differentiable in `a`.

        full=True: the exact -log p (equal to -scipy.stats logpdf). full=False: drop the additive constants that
        depend on neither a nor sigma, as in paper Eq. lact; for Student-t that is
        log sigma_d + (nu_d + 1)/2 log(1 + (a - mu_d)^2 / (nu_d sigma_d^2)).
        """
        check_shape("actuation", a.shape, (self.dim,))
        mu = torch.tensor(self.mu, dtype=a.dtype, device=a.device)  # copies: the arrays are read-only
        sigma = torch.tensor(self.sigma, dtype=a.dtype, device=a.device)
        z = (a - mu) / sigma
        if self.family in ("student_t", "student_t_fixed_nu", "cauchy"):
            nu_np = self.nu
            nu = torch.tensor(nu_np, dtype=a.dtype, device=a.device)
            out = torch.log(sigma) + 0.5 * (nu + 1.0) * torch.log1p(z * z / nu)
            const = -(gammaln(0.5 * (nu_np + 1.0)) - gammaln(0.5 * nu_np) - 0.5 * np.log(nu_np * np.pi))
        elif self.family == "gaussian":
            out = torch.log(sigma) + 0.5 * z * z
            const = np.full(self.dim, 0.5 * math.log(2.0 * math.pi))
        else:  # laplace
            out = torch.log(sigma) + torch.abs(z)
            const = np.full(self.dim, math.log(2.0))
        if full:
            out = out + torch.as_tensor(const, dtype=a.dtype, device=a.device)
        return out

    def save(self, path: str | Path) -> None:
        """Write a .npz with keys format, family, mu, sigma, nu."""
        np.savez(Path(path), format=np.array(_FORMAT), family=np.array(self.family), mu=self.mu,
                 sigma=self.sigma, nu=self.nu)

    @classmethod
    def load(cls, path: str | Path) -> "ActuationPrior":
        path = Path(path)
        if not path.is_file():
            raise MissingFileError(f"actuation prior not found: {path} (fit one with fit_prior(...).save(path))")
        with read_npz(path, "actuation prior") as z:
            missing = {"format", "family", "mu", "sigma", "nu"} - set(z.files)
            if missing:
                raise FormatError(f"{path}: missing keys {sorted(missing)}")
            if str(z["format"]) != _FORMAT:
                raise FormatError(f"{path}: format {str(z['format'])!r}, expected {_FORMAT!r}")
            return cls(family=str(z["family"]), mu=z["mu"].copy(), sigma=z["sigma"].copy(), nu=z["nu"].copy())

    def to_json(self) -> str:
        return json.dumps({"format": _FORMAT, "family": self.family, "mu": self.mu.tolist(),
                           "sigma": self.sigma.tolist(), "nu": [None if np.isnan(v) else v for v in self.nu]})


NU_SEARCH_ROWS = 8192
NU_TOL = 1e-4  # relative change of nu that counts as converged (nu matters to ~1e-3 at most)


def _t_loglik(x: np.ndarray, mu: np.ndarray, sigma: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """Mean Student-t log-likelihood per column of x (N, D); mu, sigma, nu (D,)."""
    z2 = ((x - mu) / sigma) ** 2
    return (gammaln(0.5 * (nu + 1)) - gammaln(0.5 * nu) - 0.5 * np.log(nu * np.pi) - np.log(sigma)
            - 0.5 * (nu + 1) * np.log1p(z2 / nu).mean(0))


def _best_nu(x: np.ndarray, mu: np.ndarray, sigma: np.ndarray, bounds: tuple[float, float],
             iters: int = 50) -> np.ndarray:
    """Per-column argmax over log(nu) in bounds of the likelihood (golden section, vectorised over D)."""
    lo = np.full(mu.shape, math.log(bounds[0]))
    hi = np.full(mu.shape, math.log(bounds[1]))
    g = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = hi - g * (hi - lo), lo + g * (hi - lo)
    fc, fd = _t_loglik(x, mu, sigma, np.exp(c)), _t_loglik(x, mu, sigma, np.exp(d))
    for _ in range(iters):
        left = fc > fd  # maximum in [lo, d]
        hi = np.where(left, d, hi)
        lo = np.where(left, lo, c)
        c_new, d_new = hi - g * (hi - lo), lo + g * (hi - lo)
        # reuse the surviving interior point, evaluate the new one
        fc_new = np.where(left, np.nan, fd)
        fd_new = np.where(left, fc, np.nan)
        x_eval = np.where(left, c_new, d_new)
        f_eval = _t_loglik(x, mu, sigma, np.exp(x_eval))
        fc = np.where(left, f_eval, fc_new)
        fd = np.where(left, fd_new, f_eval)
        c, d = c_new, d_new
    return np.exp(0.5 * (lo + hi))


def _fit_t(x: np.ndarray, nu0: float, fit_nu: bool, cfg: PriorConfig) -> tuple[np.ndarray, ...]:
    fixed_mu = cfg.location is not None
    mu = np.full(x.shape[1], float(cfg.location)) if fixed_mu else np.median(x, axis=0)
    sigma = 1.4826 * np.median(np.abs(x - mu), axis=0)
    sigma = np.where(sigma > cfg.min_sigma, sigma, np.maximum(x.std(0), cfg.min_sigma))
    nu = np.full(mu.shape, float(nu0))
    # The nu search evaluates the likelihood ~50 times per EM iteration: on large sample sets it runs on an evenly
    # strided subset of at most NU_SEARCH_ROWS rows (nu is a shape parameter; mu and sigma use every row).
    x_nu = x[::max(1, math.ceil(len(x) / NU_SEARCH_ROWS))]
    for _ in range(cfg.max_iter):
        r = x - mu
        u = (nu + 1.0) / (nu + (r / sigma) ** 2)  # E-step weights (N, D)
        mu_new = mu if fixed_mu else (u * x).sum(0) / u.sum(0)
        sigma_new = np.sqrt(np.maximum((u * (x - mu_new) ** 2).mean(0), cfg.min_sigma ** 2))
        nu_new = _best_nu(x_nu, mu_new, sigma_new, cfg.nu_bounds) if fit_nu else nu
        change = max(np.max(np.abs(mu_new - mu) / sigma_new), np.max(np.abs(np.log(sigma_new / sigma))))
        # the likelihood is flat in nu to float precision below |d log nu| ~ 1e-7, so nu gets a looser test
        nu_change = np.max(np.abs(np.log(nu_new / nu)))
        mu, sigma, nu = mu_new, sigma_new, nu_new
        if change < cfg.tol and nu_change < max(cfg.tol, NU_TOL):
            break
    return mu, sigma, nu


def fit_prior(samples, config: PriorConfig = PriorConfig()) -> ActuationPrior:
    """Maximum-likelihood fit of the per-DoF prior on actuation samples (N, D) (numpy or torch; float64 inside)."""
    x = samples.detach().cpu().double().numpy() if isinstance(samples, torch.Tensor) else np.asarray(
        samples, dtype=np.float64)
    if x.ndim != 2:
        raise ShapeError(f"actuation samples: got shape {x.shape}, expected (N, D)")
    if x.shape[0] < 3:
        raise ValidationError(f"actuation samples: need at least 3 samples, got N={x.shape[0]}")
    if not np.isfinite(x).all():
        bad = np.argwhere(~np.isfinite(x))[0]
        raise ValidationError(f"actuation samples: non-finite value at (n, d) = {tuple(bad)}; drop those frames")
    fam = config.family
    loc = None if config.location is None else np.full(x.shape[1], float(config.location))
    if fam == "gaussian":
        if loc is None:
            mu, sigma, nu = x.mean(0), x.std(0), None
        else:
            mu, sigma, nu = loc, np.sqrt(((x - loc) ** 2).mean(0)), None
    elif fam == "laplace":
        mu = np.median(x, axis=0) if loc is None else loc
        mu, sigma, nu = mu, np.abs(x - mu).mean(0), None
    else:
        nu0 = 1.0 if fam == "cauchy" else config.nu
        mu, sigma, nu = _fit_t(x, nu0, fit_nu=fam == "student_t", cfg=config)
    return ActuationPrior(family=fam, mu=mu, sigma=np.maximum(sigma, config.min_sigma), nu=nu)
