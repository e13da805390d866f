"""Residual-shift diffusion (ResShift) between the framewise estimate y and the ground truth x0 (paper Eq.
forward_diffusion), with the two samplers of the related work.

Glossary: B batch, T frames, D = 108 state dims (`dhoi_bench.core.state`); n diffusion step, 1..N (n = 0 is x0).

Schedule (`shared/reference/diffusion_and_dynamics.md`, followed exactly):
    sqrt(eta_1) = min(min_noise / kappa, min_noise),  sqrt(eta_N) = 0.99,
    sqrt(eta_n) = sqrt(eta_1) * b^(beta_n),  b = exp(log(sqrt(eta_N) / sqrt(eta_1)) / (N - 1)),
    beta_n = ((n - 1) / (N - 1))^p (N - 1).
Forward:  z_n = x0 + eta_n (y - x0) + kappa sqrt(eta_n) s * eps,   eps ~ N(0, I)
(the paper writes eta_n^2 and eta_n for our eta_n and sqrt(eta_n)). `s` (D,) is a per-dimension noise scale
(`state_scale`): 1 on rot6d entries, `trans_scale` [m] on translations, so one kappa serves both units.

Choice of kappa for our state units: kappa = 0.25. On a rot6d column a perturbation of size d tilts it by about d
rad, so the largest noise (n = N, 0.99 kappa) is ~0.25 rad = 14 degrees per joint, the same as DIP-Hand's 15 degrees
in Euler space, and above the framewise estimators' typical per-joint error; on translations it is 0.25 * 0.1 m =
2.5 cm, above the typical hand/object translation error of a monocular estimator. min_noise = 0.04 gives
sqrt(eta_1) = 0.04, i.e. step 1 is 0.16% of the residual plus ~0.6 degree / 0.4 mm of noise.

Training steps (`Diffusion.draw_steps`): n is drawn with probability proportional to eta_n ("eta", the
default) rather than uniformly ("uniform"). With N = 4 the schedule gives eta = 0.0016, 0.16, 0.47, 0.98: z_1..z_3
are 53-100 % ground truth, so a uniform draw spends three quarters of training on steps where copying z_n is
nearly right (measured before: L_diff 0.08 at n = 1..3 against 0.30 at n = 4). Drawing n ~ eta_n puts 61 % of the
draws at n = N, the step inference starts from, and weights each step by how much of the residual it must undo.

Samplers (both start from x_N = y + kappa sqrt(eta_N) s eps and return the last x0 prediction):
- "posterior" (ResShift): x_{n-1} ~ N((eta_{n-1}/eta_n) x_n + (alpha_n/eta_n) x0_hat, kappa^2 (eta_{n-1}/eta_n)
  alpha_n s^2), alpha_n = eta_n - eta_{n-1}, eta_0 = 0.
- "renoise" (DIP-Hand): x_{n-1} = q_sample(x0_hat, y, n - 1), i.e. the x0 prediction re-noised to level n - 1.
- "mean": "posterior" with every noise draw set to zero (x_N = y, x_{n-1} = the posterior mean): deterministic
  without a generator; a diagnostic of how much of the output's frame-to-frame jitter the injected noise causes.
Randomness only comes from the `torch.Generator` passed in, so a seeded generator gives identical outputs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal

import torch

from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.core.state import STATE_DIM, state_scale

__all__ = ["DiffusionConfig", "Diffusion", "Denoiser", "Sampler", "StepSampling"]

Sampler = Literal["posterior", "renoise", "mean"]
StepSampling = Literal["eta", "uniform"]
# x0 predictor: (z_n (B, T, D), y (B, T, D), n (B,) long in 1..N) -> x0_hat (B, T, D)
Denoiser = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class DiffusionConfig:
    """steps N; kappa (noise magnitude, in units of `state_scale`); min_noise; p (schedule exponent);
    trans_scale [m] (per-dimension noise scale of the translation dims; rot6d dims have scale 1)."""

    steps: int = 4
    kappa: float = 0.25
    min_noise: float = 0.04
    p: float = 0.3
    trans_scale: float = 0.1

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValidationError(f"DiffusionConfig.steps: got {self.steps}, expected >= 1")
        for name in ("kappa", "min_noise", "p", "trans_scale"):
            if not getattr(self, name) > 0:
                raise ValidationError(f"DiffusionConfig.{name}: got {getattr(self, name)}, expected > 0")
        if min(self.min_noise / self.kappa, self.min_noise) >= 0.99:
            raise ValidationError("DiffusionConfig: sqrt(eta_1) = min(min_noise / kappa, min_noise) must be < 0.99")


def sqrt_eta_schedule(steps: int, kappa: float, min_noise: float, p: float) -> torch.Tensor:
    """(N,) float64 sqrt(eta_n) for n = 1..N (ResShift exponential schedule)."""
    s1 = min(min_noise / kappa, min_noise)
    sN = 0.99
    if steps == 1:
        return torch.tensor([sN], dtype=torch.float64)
    n = torch.arange(1, steps + 1, dtype=torch.float64)
    beta = ((n - 1) / (steps - 1)) ** p * (steps - 1)
    b = math.exp(math.log(sN / s1) / (steps - 1))
    return s1 * b ** beta


def _randn(like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """eps ~ N(0, I) shaped like `like`, drawn on the generator's device (so a CPU generator works for CUDA)."""
    dev = generator.device if generator is not None else like.device
    return torch.randn(like.shape, generator=generator, dtype=like.dtype, device=dev).to(like.device)


class Diffusion:
    """The schedule and its operations. `eta` (N + 1,) with eta[0] = 0 so that `eta[n]` is eta_n."""

    def __init__(self, cfg: DiffusionConfig = DiffusionConfig()) -> None:
        self.cfg = cfg
        self.N = cfg.steps
        self.kappa = cfg.kappa
        sqrt_eta = sqrt_eta_schedule(cfg.steps, cfg.kappa, cfg.min_noise, cfg.p)
        self.sqrt_eta = torch.cat([torch.zeros(1, dtype=torch.float64), sqrt_eta])  # (N + 1,)
        self.eta = self.sqrt_eta ** 2
        self.scale = state_scale(cfg.trans_scale, dtype=torch.float64)  # (D,)

    def step_probabilities(self, mode: StepSampling = "eta") -> torch.Tensor:
        """(N,) float64 probabilities of drawing n = 1..N in training (module docstring)."""
        if mode == "uniform":
            return torch.full((self.N,), 1.0 / self.N, dtype=torch.float64)
        if mode == "eta":
            return self.eta[1:] / self.eta[1:].sum()
        raise ValidationError(f"step sampling: got {mode!r}, expected 'eta' or 'uniform'")

    def draw_steps(self, batch: int, generator: torch.Generator | None = None, mode: StepSampling = "eta"
                   ) -> torch.Tensor:
        """(batch,) long training steps in 1..N drawn from `step_probabilities(mode)` on the generator's device."""
        probs = self.step_probabilities(mode)
        if generator is not None:
            probs = probs.to(generator.device)
        return torch.multinomial(probs, batch, replacement=True, generator=generator) + 1

    def _coef(self, table: torch.Tensor, n: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        n = torch.as_tensor(n, device=like.device).long().reshape(-1)
        if n.numel() not in (1, like.shape[0]) or int(n.min()) < 0 or int(n.max()) > self.N:
            raise ValidationError(f"diffusion step n: got {n.tolist()}, expected {like.shape[0]} values in 0..{self.N}")
        return table.to(like.device, like.dtype)[n].reshape((-1,) + (1,) * (like.ndim - 1))

    def _noise_scale(self, like: torch.Tensor) -> torch.Tensor:
        if like.shape[-1] != STATE_DIM:
            raise ShapeError(f"state: got shape {tuple(like.shape)}, expected (..., {STATE_DIM})")
        return self.scale.to(like.device, like.dtype)

    def noise_std(self, n: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """kappa sqrt(eta_n) s, broadcastable to `like` (B, ..., D)."""
        return self.kappa * self._coef(self.sqrt_eta, n, like) * self._noise_scale(like)

    def q_sample(self, x0: torch.Tensor, y: torch.Tensor, n: torch.Tensor, noise: torch.Tensor | None = None,
                 generator: torch.Generator | None = None) -> torch.Tensor:
        """z_n = x0 + eta_n (y - x0) + kappa sqrt(eta_n) s eps. x0, y (B, T, D); n (B,) or scalar in 0..N."""
        if x0.shape != y.shape:
            raise ShapeError(f"q_sample: x0 {tuple(x0.shape)} and y {tuple(y.shape)} differ")
        if noise is None:
            noise = _randn(x0, generator)
        eta = self._coef(self.eta, n, x0)
        return x0 + eta * (y - x0) + self.noise_std(n, x0) * noise

    def prior_sample(self, y: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """x_N = y + kappa sqrt(eta_N) s eps."""
        noise = _randn(y, generator)
        return y + self.noise_std(torch.tensor(self.N), y) * noise

    def posterior(self, x_n: torch.Tensor, x0_hat: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of q(x_{n-1} | x_n, x0_hat), n in 1..N (std 0 at n = 1)."""
        eta_n, eta_p = float(self.eta[n]), float(self.eta[n - 1])
        alpha = eta_n - eta_p
        mean = (eta_p / eta_n) * x_n + (alpha / eta_n) * x0_hat
        std = self.kappa * math.sqrt(eta_p / eta_n * alpha) * self._noise_scale(x_n)
        return mean, std.expand_as(mean)

    def sample(self, denoiser: Denoiser, y: torch.Tensor, sampler: Sampler = "posterior",
               generator: torch.Generator | None = None, return_all: bool = False):
        """Run the reverse process from y (B, T, D); returns the final x0 prediction (B, T, D) (and the list of
        x0 predictions at n = N..1 when `return_all`)."""
        if sampler not in ("posterior", "renoise", "mean"):
            raise ValidationError(f"sampler: got {sampler!r}, expected 'posterior', 'renoise' or 'mean'")
        B = y.shape[0]
        x = y.clone() if sampler == "mean" else self.prior_sample(y, generator)
        preds = []
        for n in range(self.N, 0, -1):
            steps = torch.full((B,), n, dtype=torch.long, device=y.device)
            x0_hat = denoiser(x, y, steps)
            preds.append(x0_hat)
            if n == 1:
                break
            if sampler == "posterior":
                mean, std = self.posterior(x, x0_hat, n)
                x = mean + std * _randn(y, generator)
            elif sampler == "mean":
                x = self.posterior(x, x0_hat, n)[0]
            else:
                x = self.q_sample(x0_hat, y, torch.tensor(n - 1), generator=generator)
        return (preds[-1], preds) if return_all else preds[-1]
