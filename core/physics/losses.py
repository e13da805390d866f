"""Physics losses of DynamicHOI: the dynamics objective (paper Eq. ldyn) and the actuation prior (Eq. lact).

Glossary: `...` leading batch dims (B); T frames; D = 51 hand generalized coordinates; 6 = object wrench.

Normalisation (`l_dyn`): each coordinate of the hand generalized force and of the object wrench is divided by a
fixed scale before squaring, so Newtons on the hand translation, N m on finger joints and the object's N / N m do
not swamp each other. The scales are the per-coordinate ground-truth standard deviations over the training set
(`coordinate_scale`), floored so near-constant coordinates do not explode. With unit scales `l_dyn` is paper
Eq. ldyn divided by the number of frames.

Reductions: both losses are means over (valid) frames of per-frame sums over coordinates, i.e. the paper's sums over
t divided by the number of frames, so they do not grow with the batch size or the clip length.

Activity weight (`activity_weight`): alpha_t = 1 + gain * min(r_t / mean_c(r), max_ratio), then renormalised to
mean 1 over each clip's contact frames, where r_t = |S^-1 (w_t - w_static)| is the size of the *dynamic* part of the
ground-truth object wrench (w_static = [-m g; 0] is what holding the object still needs; S = the wrench scales) and
mean_c is the mean over contact frames. Quasi-static holding gets weight ~ 1 / (1 + gain), lifting, releasing and
fast rotations up to (1 + gain * max_ratio) / (1 + gain) times that. Frames without contact get 0 from c_t anyway.
"""
from __future__ import annotations

import torch

from dhoi_bench.core.errors import ShapeError, ValidationError, check_shape
from dhoi_bench.core.physics.prior import ActuationPrior

__all__ = ["coordinate_scale", "l_dyn", "activity_weight", "l_act"]


def coordinate_scale(samples: torch.Tensor, rel_floor: float = 1e-3, abs_floor: float = 1e-8) -> torch.Tensor:
    """Per-coordinate standard deviation of training samples (..., D) -> (D,), floored at
    max(rel_floor * max_d std_d, abs_floor). Use on GT tau_h (scale for 51 DoFs) and GT wrenches (6)."""
    x = samples.reshape(-1, samples.shape[-1])
    if x.shape[0] < 2:
        raise ValidationError(f"coordinate_scale needs at least 2 samples, got shape {tuple(samples.shape)}")
    std = x.std(dim=0, unbiased=False)
    return torch.clamp(std, min=max(float(std.max()) * rel_floor, abs_floor))


def _frame_mean(per_frame: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return per_frame.mean()
    if mask.shape != per_frame.shape:
        raise ShapeError(f"mask: got shape {tuple(mask.shape)}, expected {tuple(per_frame.shape)} (..., T)")
    m = mask.to(per_frame.dtype)
    return (per_frame * m).sum() / m.sum().clamp(min=1.0)


def l_dyn(tau_pred: torch.Tensor, tau_gt: torch.Tensor, w_pred: torch.Tensor, w_gt: torch.Tensor,
          tau_scale: torch.Tensor, w_scale: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Dynamics objective (paper Eq. ldyn) with per-coordinate normalisation, mean over frames.

    L = mean_t [ sum_d ((tau_pred - tau_gt) / tau_scale)_d^2 + sum_j ((w_pred - w_gt) / w_scale)_j^2 ]

    Args:
        tau_pred, tau_gt: (..., T, D) hand generalized forces; w_pred, w_gt: (..., T, 6) object wrenches.
        tau_scale: (D,), w_scale: (6,) positive scales (see `coordinate_scale`).
        mask: (..., T) valid frames (bool or 0/1), optional; the mean runs over valid frames only.
    Returns:
        scalar.
    """
    D = tau_scale.shape[-1]
    check_shape("tau_pred", tau_pred.shape, (None, D))
    check_shape("w_pred", w_pred.shape, (None, 6))
    check_shape("w_scale", w_scale.shape, (6,))
    if tau_gt.shape != tau_pred.shape or w_gt.shape != w_pred.shape or tau_pred.shape[:-1] != w_pred.shape[:-1]:
        raise ShapeError(f"l_dyn: tau_pred {tuple(tau_pred.shape)}, tau_gt {tuple(tau_gt.shape)}, "
                         f"w_pred {tuple(w_pred.shape)}, w_gt {tuple(w_gt.shape)} must share (..., T)")
    e_tau = (((tau_pred - tau_gt) / tau_scale) ** 2).sum(-1)
    e_w = (((w_pred - w_gt) / w_scale) ** 2).sum(-1)
    return _frame_mean(e_tau + e_w, mask)


def activity_weight(wrench_gt: torch.Tensor, contact: torch.Tensor, mass, gravity, w_scale: torch.Tensor,
                    gain: float = 1.0, max_ratio: float = 5.0) -> torch.Tensor:
    """Activity weight alpha_t (..., T) from the ground-truth object wrench (see the module docstring).

    Args:
        wrench_gt: (..., T, 6) GT object wrench [f; tau]; contact: (..., T) GT contact (bool or 0/1).
        mass: [kg] scalar or (...,) per clip; gravity: (3,) [m/s^2]; w_scale: (6,) wrench scales.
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
          mask: torch.Tensor | None = None, full: bool = False) -> torch.Tensor:
    """Actuation-prior objective (paper Eq. lact), mean over frames.

    L = mean_t alpha_t c_t sum_d nll_d(a_{t,d}); with full=False (default) nll_d is exactly the bracket of
    Eq. lact (log sigma_d + (nu_d + 1)/2 log(1 + (a - mu_d)^2 / (nu_d sigma_d^2)) for Student-t); full=True adds
    the normalising constants (a constant shift, same gradients).

    Args:
        a: (..., T, D) active actuation; prior: a fitted `ActuationPrior` with D coordinates.
        contact: (..., T) GT contact c_t (bool or 0/1); alpha: (..., T) activity weights (`activity_weight`).
        mask: (..., T) valid frames, optional (padding is excluded from the mean).
    Returns:
        scalar.
    """
    check_shape("a", a.shape, (None, prior.dim))
    if contact.shape != a.shape[:-1] or alpha.shape != a.shape[:-1]:
        raise ShapeError(f"l_act: contact {tuple(contact.shape)} and alpha {tuple(alpha.shape)} must be "
                         f"{tuple(a.shape[:-1])} (..., T)")
    per_frame = alpha.to(a.dtype) * contact.to(a.dtype) * prior.nll(a, full=full).sum(-1)
    return _frame_mean(per_frame, mask)
