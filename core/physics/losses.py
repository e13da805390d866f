"""Physics losses of DynamicHOI: the dynamics objective (paper Eq. ldyn) and the actuation prior (Eq. lact).

Glossary: `...` leading batch dims (B); T frames; D = 51 hand generalized coordinates; 6 = object wrench;
G = 4 loss groups of L_dyn: hand translation (tau[0:3], N), hand rotations (tau[3:51], N m), object force
(w[0:3], N), object torque (w[3:6], N m).

L_dyn, as trained (`penalty="charbonnier", balance="groups"`):
    e_d = (tau_pred - tau_gt)_d / s_d,  e_j = (w_pred - w_gt)_j / s_j
    L_dyn = mean_t 1/4 sum_g mean_{d in g} rho(e_{t,d}),   rho(x) = sqrt(1 + x^2) - 1   (Charbonnier)
with the scales s from `robust_scale` on the *input's* errors (tau(y) - tau(gt), w(y) - w(gt)) over the training
clips: s_d is the scale at which the input's mean penalty of coordinate d is rho(1) = sqrt(2) - 1. So on the
training inputs every coordinate contributes the same and each group exactly a quarter of the loss; the penalty is
quadratic below one scale and linear above (gross errors such as object-rotation flips do not swamp it), and its
only minimum is at the ground truth. `penalty="squared", balance="sum"` is the paper's Eq. ldyn with
per-coordinate scales (divided by the number of frames); with unit scales it is exactly paper Eq. ldyn / T.

Reductions: both losses are means over (valid) frames of per-frame terms, i.e. the paper's sums over t divided by
the number of frames, so they do not grow with the batch size or the clip length.

Activity weight (`activity_weight`): alpha_t = 1 + gain * min(r_t / mean_c(r), max_ratio), then renormalised to
mean 1 over each clip's contact frames, where r_t = |S^-1 (w_t - w_static)| is the size of the *dynamic* part of the
ground-truth object wrench (w_static = [-m g; 0] is what holding the object still needs; S = the wrench spreads) and
mean_c is the mean over contact frames. Quasi-static holding gets weight ~ 1 / (1 + gain), lifting, releasing and
fast rotations up to (1 + gain * max_ratio) / (1 + gain) times that. Frames without contact get 0 from c_t anyway.

L_act (`l_act`): without `reference` it is paper Eq. lact, mean_t alpha_t c_t sum_d nll_d(a_{t,d}) (a marginal
prior on the actuation itself). With `reference` a_ref = the ground-truth actuation and a prior fitted with location
0 on training residuals it is mean_t alpha_t c_t sum_d [nll_d(a_{t,d} - a_ref_{t,d}) - nll_d(0)], the density of
actuation *errors*: for Student-t each term is (nu_d + 1)/2 log(1 + r^2 / (nu_d sigma_d^2)) >= 0, zero only at
the ground truth (see
`dhoi_bench.core.physics.physics_loss` for why the marginal prior cannot have it).
"""
from __future__ import annotations

import math
from typing import Literal

import torch

from dhoi_bench.core.errors import ShapeError, ValidationError, check_shape
from dhoi_bench.core.physics.prior import ActuationPrior

__all__ = ["DYN_GROUPS", "coordinate_scale", "charbonnier", "robust_scale", "dyn_group_terms", "l_dyn",
           "activity_weight", "l_act"]

# L_dyn groups: (name, "tau" | "wrench", slice of that vector)
DYN_GROUPS: tuple[tuple[str, str, slice], ...] = (
    ("hand_trans", "tau", slice(0, 3)), ("hand_rot", "tau", slice(3, None)),
    ("obj_force", "wrench", slice(0, 3)), ("obj_torque", "wrench", slice(3, 6)),
)
ROBUST_TARGET = 2.0 ** 0.5 - 1.0  # rho(1): the input's mean penalty per coordinate after `robust_scale`
Penalty = Literal["charbonnier", "squared"]
Balance = Literal["groups", "sum"]


def coordinate_scale(samples: torch.Tensor, rel_floor: float = 1e-3, abs_floor: float = 1e-8) -> torch.Tensor:
    """Per-coordinate standard deviation of training samples (..., D) -> (D,), floored at
    max(rel_floor * max_d std_d, abs_floor). Use on GT tau_h (scale for 51 DoFs) and GT wrenches (6)."""
    x = samples.reshape(-1, samples.shape[-1])
    if x.shape[0] < 2:
        raise ValidationError(f"coordinate_scale needs at least 2 samples, got shape {tuple(samples.shape)}")
    std = x.std(dim=0, unbiased=False)
    return torch.clamp(std, min=max(float(std.max()) * rel_floor, abs_floor))


def charbonnier(x: torch.Tensor) -> torch.Tensor:
    """rho(x) = sqrt(1 + x^2) - 1: ~ x^2 / 2 for |x| << 1, ~ |x| - 1 for |x| >> 1; smooth, convex, rho(0) = 0."""
    return torch.sqrt(1.0 + x * x) - 1.0


def robust_scale(errors: torch.Tensor, target: float = ROBUST_TARGET, rel_floor: float = 1e-6,
                 abs_floor: float = 1e-12, iters: int = 100) -> torch.Tensor:
    """Per-coordinate scale s_d (D,) of error samples (..., D) with mean_n rho(e_{n,d} / s_d) = target.

    mean rho(e / s) falls strictly from mean(|e|) / s - 1 (s -> 0) to 0 (s -> inf), so the root is unique; it is
    found by bisection in log s (vectorised over D, `iters` halvings of a bracket around the RMS error). With
    target = rho(1) an error of constant size c gives s = c, and a Gaussian error of deviation sigma gives
    s = 0.906 sigma. Coordinates without error (or below rel_floor * max_d s_d) are floored there.
    """
    x = errors.detach().reshape(-1, errors.shape[-1]).double()
    if x.shape[0] < 2:
        raise ValidationError(f"robust_scale needs at least 2 samples, got shape {tuple(errors.shape)}")
    if not 0 < target:
        raise ValidationError(f"robust_scale: target must be > 0, got {target}")
    rms = x.pow(2).mean(0).sqrt().clamp(min=abs_floor)
    # bracket: rho(x) <= x^2 / 2 puts the root below rms / sqrt(2 target); rho(x) >= |x| - 1 puts it above
    # mean|e| / (target + 1) >= rms / sqrt(N) / (target + 1), far above rms * 1e-8 for any realistic N
    lo = torch.log(rms * 1e-8)
    hi = torch.log(rms / math.sqrt(2.0 * target))
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        above = charbonnier(x / torch.exp(mid)).mean(0) > target  # scale too small
        lo = torch.where(above, mid, lo)
        hi = torch.where(above, hi, mid)
    s = torch.exp(0.5 * (lo + hi))
    s = torch.where(x.abs().max(0).values > 0, s, torch.zeros_like(s))
    return torch.clamp(s, min=max(float(s.max()) * rel_floor, abs_floor)).to(errors.dtype)


def dyn_group_terms(tau_pred: torch.Tensor, tau_gt: torch.Tensor, w_pred: torch.Tensor, w_gt: torch.Tensor,
                    tau_scale: torch.Tensor, w_scale: torch.Tensor, penalty: Penalty = "charbonnier",
                    balance: Balance = "groups") -> torch.Tensor:
    """Per-frame L_dyn terms of the 4 `DYN_GROUPS` (..., T, 4): the group mean (balance="groups") or sum
    (balance="sum") of the penalty of the scaled errors. Their sum over groups (/ 4 for "groups") is L_dyn's frame
    term; their means over frames give each group's share of the loss."""
    D = tau_scale.shape[-1]
    check_shape("tau_pred", tau_pred.shape, (None, D))
    check_shape("w_pred", w_pred.shape, (None, 6))
    check_shape("w_scale", w_scale.shape, (6,))
    if tau_gt.shape != tau_pred.shape or w_gt.shape != w_pred.shape or tau_pred.shape[:-1] != w_pred.shape[:-1]:
        raise ShapeError(f"l_dyn: tau_pred {tuple(tau_pred.shape)}, tau_gt {tuple(tau_gt.shape)}, "
                         f"w_pred {tuple(w_pred.shape)}, w_gt {tuple(w_gt.shape)} must share (..., T)")
    if penalty not in ("charbonnier", "squared") or balance not in ("groups", "sum"):
        raise ValidationError(f"l_dyn: penalty {penalty!r} (charbonnier|squared), balance {balance!r} (groups|sum)")
    rho = charbonnier if penalty == "charbonnier" else torch.square
    err = {"tau": rho((tau_pred - tau_gt) / tau_scale), "wrench": rho((w_pred - w_gt) / w_scale)}
    red = (lambda v: v.mean(-1)) if balance == "groups" else (lambda v: v.sum(-1))
    return torch.stack([red(err[which][..., sl]) for _, which, sl in DYN_GROUPS], -1)


def _frame_mean(per_frame: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return per_frame.mean()
    if mask.shape != per_frame.shape:
        raise ShapeError(f"mask: got shape {tuple(mask.shape)}, expected {tuple(per_frame.shape)} (..., T)")
    m = mask.to(per_frame.dtype)
    return (per_frame * m).sum() / m.sum().clamp(min=1.0)


def l_dyn(tau_pred: torch.Tensor, tau_gt: torch.Tensor, w_pred: torch.Tensor, w_gt: torch.Tensor,
          tau_scale: torch.Tensor, w_scale: torch.Tensor, mask: torch.Tensor | None = None,
          penalty: Penalty = "squared", balance: Balance = "sum") -> torch.Tensor:
    """Dynamics objective (paper Eq. ldyn) with per-coordinate normalisation, mean over frames.

    Defaults (paper form): L = mean_t [ sum_d ((tau_pred - tau_gt) / tau_scale)_d^2 + sum_j ((w_pred - w_gt) /
    w_scale)_j^2 ]. Trained form (`penalty="charbonnier", balance="groups"`, see the module docstring):
    L = mean_t 1/4 sum_g mean_{d in g} rho(e_{t,d}).

    Args:
        tau_pred, tau_gt: (..., T, D) hand generalized forces; w_pred, w_gt: (..., T, 6) object wrenches.
        tau_scale: (D,), w_scale: (6,) positive scales (`robust_scale` of input errors, or `coordinate_scale`).
        mask: (..., T) valid frames (bool or 0/1), optional; the mean runs over valid frames only.
        penalty: "squared" | "charbonnier"; balance: "sum" over coordinates | mean per group, mean of the groups.
    Returns:
        scalar.
    """
    terms = dyn_group_terms(tau_pred, tau_gt, w_pred, w_gt, tau_scale, w_scale, penalty, balance)
    per_frame = terms.mean(-1) if balance == "groups" else terms.sum(-1)
    return _frame_mean(per_frame, mask)


def activity_weight(wrench_gt: torch.Tensor, contact: torch.Tensor, mass, gravity, w_scale: torch.Tensor,
                    gain: float = 1.0, max_ratio: float = 5.0) -> torch.Tensor:
    """Activity weight alpha_t (..., T) from the ground-truth object wrench (see the module docstring).

    Args:
        wrench_gt: (..., T, 6) GT object wrench [f; tau]; contact: (..., T) GT contact (bool or 0/1).
        mass: [kg] scalar or (...,) per clip; gravity: (3,) [m/s^2], or (..., 1, 3) per clip; w_scale: (6,) wrench
            spreads (the GT wrench's `coordinate_scale`).
        gain, max_ratio: how much dynamic frames are emphasised and the cap on r_t / mean(r).
    Returns:
        alpha (..., T) >= 0, mean 1 over each clip's contact frames (all ones for clips without contact); no grad.
    """
    check_shape("wrench_gt", wrench_gt.shape, (None, 6))
    if contact.shape != wrench_gt.shape[:-1]:
        raise ShapeError(f"contact: got shape {tuple(contact.shape)}, expected {tuple(wrench_gt.shape[:-1])}")
    if gain < 0 or max_ratio <= 0:
        raise ValidationError(f"activity_weight: gain >= 0 and max_ratio > 0 required, got {gain}, {max_ratio}")
    with torch.no_grad():
        w = wrench_gt.detach()
        g = torch.as_tensor(gravity, dtype=w.dtype, device=w.device)
        m = torch.as_tensor(mass, dtype=w.dtype, device=w.device)
        m = m.reshape(m.shape + (1, 1)) if m.ndim else m
        static = torch.cat([-m * g.expand(w.shape[:-1] + (3,)), torch.zeros_like(w[..., 3:])], dim=-1)
        r = ((w - static) / w_scale).norm(dim=-1)  # (..., T)
        c = contact.to(w.dtype)
        n_c = c.sum(-1, keepdim=True)
        mean_r = (r * c).sum(-1, keepdim=True) / n_c.clamp(min=1.0)
        ratio = torch.clamp(r / mean_r.clamp(min=torch.finfo(w.dtype).tiny), max=max_ratio)
        alpha = 1.0 + gain * ratio
        mean_a = (alpha * c).sum(-1, keepdim=True) / n_c.clamp(min=1.0)
        alpha = alpha / mean_a
        return torch.where(n_c > 0, alpha, torch.ones_like(alpha))


def l_act(a: torch.Tensor, prior: ActuationPrior, contact: torch.Tensor, alpha: torch.Tensor,
          mask: torch.Tensor | None = None, full: bool = False, reference: torch.Tensor | None = None,
          loaded: torch.Tensor | None = None, prior_loaded: ActuationPrior | None = None) -> torch.Tensor:
    """Actuation-prior objective (paper Eq. lact), mean over frames.

    L = mean_t alpha_t c_t sum_d nll_d(a_{t,d}); with full=False (default) nll_d is exactly the bracket of
    Eq. lact (log sigma_d + (nu_d + 1)/2 log(1 + (a - mu_d)^2 / (nu_d sigma_d^2)) for Student-t); full=True adds
    the normalising constants (a constant shift, same gradients).

    Args:
        a: (..., T, D) active actuation; prior: a fitted `ActuationPrior` with D coordinates.
        contact: (..., T) GT contact c_t (bool or 0/1); alpha: (..., T) activity weights (`activity_weight`).
        mask: (..., T) valid frames, optional (padding is excluded from the mean).
        reference: (..., T, D) optional; when given the prior scores the residual a - reference, minus its score at
            zero residual (the residual prior: `reference` = ground-truth actuation, prior fitted with location 0
            on training residuals; then L >= 0 with equality at the reference).
        loaded, prior_loaded: (..., T, D) bool and a second prior, both or neither: entries where `loaded` holds
            (a gated contact force acts through the DoF) are scored by `prior_loaded`, the others by `prior`.
    Returns:
        scalar.
    """
    check_shape("a", a.shape, (None, prior.dim))
    if reference is not None:
        if reference.shape != a.shape:
            raise ShapeError(f"l_act: reference {tuple(reference.shape)} must match a {tuple(a.shape)}")
    if contact.shape != a.shape[:-1] or alpha.shape != a.shape[:-1]:
        raise ShapeError(f"l_act: contact {tuple(contact.shape)} and alpha {tuple(alpha.shape)} must be "
                         f"{tuple(a.shape[:-1])} (..., T)")
    if (loaded is None) != (prior_loaded is None):
        raise ValidationError("l_act: pass both `loaded` and `prior_loaded`, or neither")
    if loaded is not None and loaded.shape != a.shape:
        raise ShapeError(f"l_act: loaded {tuple(loaded.shape)} must match a {tuple(a.shape)}")

    def per_dof(p: ActuationPrior) -> torch.Tensor:
        if reference is None:
            return p.nll(a, full=full)
        # the residual's density, shifted so that a == reference scores 0
        return p.nll(a - reference, full=full) - p.nll(a.new_zeros(p.dim), full=full)

    nll = per_dof(prior) if loaded is None else torch.where(loaded, per_dof(prior_loaded), per_dof(prior))
    nll = nll.sum(-1)
    per_frame = alpha.to(a.dtype) * contact.to(a.dtype) * nll
    return _frame_mean(per_frame, mask)
