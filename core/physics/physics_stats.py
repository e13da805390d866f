"""Training-set statistics of the physics terms: the L_dyn scales and the actuation prior (`PhysicsStats`), fitted
on training clips and their input estimates by `fit_physics_stats`; see `dhoi_bench.core.physics.physics_loss`
for the terms they scale."""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from dhoi_bench.core.errors import FormatError, MissingFileError, ValidationError
from dhoi_bench.core.files import read_npz
from dhoi_bench.core.physics.losses import coordinate_scale, robust_scale
from dhoi_bench.core.physics.physics_loss import PhysicsContext, clip_dynamics, loaded_dofs
from dhoi_bench.core.physics.prior import ActuationPrior, PriorConfig, fit_prior
from dhoi_bench.core.trajectory import atomic_write_bytes

ActMode = Literal["residual", "marginal"]
ACT_MODES: tuple[str, ...] = ("residual", "marginal")
ActForces = Literal["truth", "prediction"]
ACT_FORCES: tuple[str, ...] = ("truth", "prediction")


@dataclass(frozen=True)
class PhysicsStats:
    """Training-set statistics: L_dyn scales of tau (51,) and wrench (6,), the actuation prior, the GT wrench
    spread (6,) of the activity weight (None: w_scale), which actuation prior it is (`ACT_MODES`), and which
    wrench the contact forces of L_act explain (`ACT_FORCES`; the prior was fitted on actuations made so)."""

    tau_scale: torch.Tensor
    w_scale: torch.Tensor
    prior: ActuationPrior
    w_spread: torch.Tensor | None = None
    act_mode: ActMode = "marginal"
    act_forces: ActForces = "prediction"
    prior_loaded: ActuationPrior | None = None  # residual prior of loaded DoFs (`loaded_dofs`); `prior` the rest

    def __post_init__(self) -> None:
        if self.act_mode not in ACT_MODES:
            raise ValidationError(f"PhysicsStats.act_mode: got {self.act_mode!r}, expected one of {ACT_MODES}")
        if self.act_forces not in ACT_FORCES:
            raise ValidationError(f"PhysicsStats.act_forces: got {self.act_forces!r}, expected one of {ACT_FORCES}")

    @property
    def activity_scale(self) -> torch.Tensor:
        return self.w_scale if self.w_spread is None else self.w_spread

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        prior_path = path.with_suffix(".prior.npz")
        self.prior.save(prior_path)
        arrays = {"tau_scale": self.tau_scale.numpy(), "w_scale": self.w_scale.numpy(),
                  "act_mode": np.array(self.act_mode), "act_forces": np.array(self.act_forces)}
        if self.w_spread is not None:
            arrays["w_spread"] = self.w_spread.numpy()
        if self.prior_loaded is not None:
            self.prior_loaded.save(path.with_suffix(".prior_loaded.npz"))
        atomic_write_bytes(path, lambda f: np.savez(f, **arrays))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "PhysicsStats":
        path = Path(path)
        if not path.is_file():
            raise MissingFileError(f"physics statistics not found: {path} (fit them with fit_physics_stats)")
        try:
            with read_npz(path, "physics statistics") as z:
                tau, w = torch.as_tensor(z["tau_scale"]), torch.as_tensor(z["w_scale"])
                spread = torch.as_tensor(z["w_spread"]) if "w_spread" in z.files else None
                mode = str(z["act_mode"]) if "act_mode" in z.files else "marginal"
                forces = str(z["act_forces"]) if "act_forces" in z.files else "prediction"  # older statistics
        except (KeyError, ValueError, OSError) as exc:
            raise FormatError(f"{path}: malformed physics statistics ({exc})") from exc
        loaded = path.with_suffix(".prior_loaded.npz")
        return cls(tau, w, ActuationPrior.load(path.with_suffix(".prior.npz")), spread, mode,  # type: ignore[arg-type]
                   forces, ActuationPrior.load(loaded) if loaded.is_file() else None)  # type: ignore[arg-type]


def fit_physics_stats(states: list[torch.Tensor], contexts: list[PhysicsContext], contacts: list[torch.Tensor],
                      prior_config: PriorConfig = PriorConfig(),
                      estimates: list[torch.Tensor] | None = None, act_forces: ActForces = "truth",
                      split_loaded: bool = True) -> PhysicsStats:
    """Statistics from GT training clips `states[i]` (T_i, D) with contexts and GT contact (T_i,), and optionally
    an input estimate `estimates[i]` of each (the lists may repeat a clip, once per estimate draw).

    With estimates ("residual"): tau_scale, w_scale = `robust_scale` of the input errors over all frames; the prior
    (location 0) is fitted on the actuation residuals a(y) - a(gt) of GT contact frames, both with the GT gates.
    Without ("marginal"): the scales are the GT spreads (`coordinate_scale`) and the prior is the paper's, fitted
    on GT actuation in GT contact frames with at least one gated anchor (all frames when fewer than 10).
    act_forces: the contact forces of the input's actuation explain the GT wrench about the GT centre of mass
    ("truth", the default) or the input's own ("prediction"); `physics_terms` then scores predictions the same way.
    The marginal prior scores GT actuation only, where both are the same.
    split_loaded (residual prior): fit one prior on the residuals of DoFs a gated anchor's force acts through
    (`loaded_dofs`) and one on the others. Their residuals differ by two orders of magnitude (median |r| 7.6e-3
    against 7.2e-5 N m at the middle finger's distal joint, input estimates of the built-in test clips), so one
    prior fitted on both is a very heavy-tailed mixture (nu 0.25-0.4 there) whose loaded entries carry 99 % of
    L_act, in its log regime."""
    if act_forces not in ACT_FORCES:
        raise ValidationError(f"fit_physics_stats: act_forces {act_forces!r}, expected one of {ACT_FORCES}")
    if not (len(states) == len(contexts) == len(contacts)) or (estimates is not None and len(estimates) != len(states)):
        raise ValidationError(f"fit_physics_stats: {len(states)} states, {len(contexts)} contexts, {len(contacts)} "
                              f"contacts, {None if estimates is None else len(estimates)} estimates must match")
    with torch.no_grad():
        memo: dict[tuple[int, int], dict[str, torch.Tensor]] = {}  # a clip repeated per estimate draw: once
        gts = []
        for x, ctx in zip(states, contexts):
            if (id(x), id(ctx)) not in memo:
                memo[(id(x), id(ctx))] = clip_dynamics(x, ctx)
            gts.append(memo[(id(x), id(ctx))])
        w_spread = coordinate_scale(torch.cat([g["wrench"] for g in gts]))
        if estimates is None:
            keep = [c.bool() & (g["gate"].sum(-1) > 0) for g, c in zip(gts, contacts)]
            samples = torch.cat([g["actuation"][k] for g, k in zip(gts, keep)])
            if len(samples) <= 10:
                samples = torch.cat([g["actuation"] for g in gts])
            tau_scale = coordinate_scale(torch.cat([g["tau"] for g in gts]))
            return PhysicsStats(tau_scale, w_spread, fit_prior(samples, prior_config), w_spread, "marginal",
                                act_forces)
        ests = [clip_dynamics(y, ctx, gate=g["gate"], forces_from=g if act_forces == "truth" else None)
                for y, ctx, g in zip(estimates, contexts, gts)]
        tau_scale = robust_scale(torch.cat([e["tau"] - g["tau"] for e, g in zip(ests, gts)]))
        w_scale = robust_scale(torch.cat([e["wrench"] - g["wrench"] for e, g in zip(ests, gts)]))
        keep = [c.bool() for c in contacts]
        if sum(int(k.sum()) for k in keep) <= 10:  # too few contact frames: every frame
            keep = [torch.ones_like(k) for k in keep]
        samples = torch.cat([(e["actuation"] - g["actuation"])[k] for e, g, k in zip(ests, gts, keep)])
        config = replace(prior_config, location=0.0)
        if not split_loaded:
            return PhysicsStats(tau_scale, w_scale, fit_prior(samples, config), w_spread, "residual", act_forces)
        loaded = torch.cat([loaded_dofs(g["gate"][None], [ctx])[0][k] for g, ctx, k in zip(gts, contexts, keep)])
        free, load = _fit_masked(samples, ~loaded, config), _fit_masked(samples, loaded, config)
    return PhysicsStats(tau_scale, w_scale, free, w_spread, "residual", act_forces, load)


def _fit_masked(samples: torch.Tensor, mask: torch.Tensor, config: PriorConfig, min_samples: int = 20
                ) -> ActuationPrior:
    """Per-DoF fit of samples (N, D) where mask (N, D) holds (all N samples of a DoF with fewer than
    `min_samples` there)."""
    parts = []
    for d in range(samples.shape[1]):
        x = samples[mask[:, d], d] if int(mask[:, d].sum()) >= min_samples else samples[:, d]
        parts.append(fit_prior(x[:, None], config))
    nu = None if parts[0].family in ("gaussian", "laplace") else np.concatenate([p.nu for p in parts])
    return ActuationPrior(parts[0].family, np.concatenate([p.mu for p in parts]),
                          np.concatenate([p.sigma for p in parts]), nu)
