"""Hand-object contact coupling: anchor gating, the grasp map, contact-force inference and active actuation.

Glossary: `...` any leading batch dims (e.g. B, T); K contact anchors (6: five fingertips T, I, M, R, L then the
palm centre); P object surface points; D generalized coordinates (51).

Sign conventions:
- `f (..., 3K)` is the force the *hand applies on the object* at each anchor, world frame, anchor-major
  (f[3k:3k+3] is anchor k), the same row order as the anchor Jacobian `J_c (..., 3K, D)`.
- The grasp map gives the resulting object wrench about the centre of mass: `G f = w`, with
  G[:, 3k:3k+3] = [I; [r_k]x], r_k = p_k - com. `w` is the object wrench of `object_dynamics.object_wrench`
  (the non-gravitational external wrench on the object, all of it attributed to the hand in in-air manipulation).
- The object pushes back on the hand with -f. With the hand's equation of motion
  M qdd + C qd + g = a + J_c^T (-f), the actuation the hand must produce is a = tau_h + J_c^T f (paper Eq.
  actuation), where J_c = d p / d q is the anchors' positional Jacobian and tau_h the free-hand inverse dynamics.
- Normals `n (..., K, 3)` are the object's *outward* unit surface normals at the anchors. Pushing means the force
  on the object points into it: f_k . n_k <= 0. A pulling component (f_k . n_k > 0) is not allowed.
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from dhoi_bench.core.errors import ShapeError, ValidationError, check_shape
from dhoi_bench.core.rotations import skew

__all__ = [
    "SurfaceQuery", "pose_points", "anchor_surface_query", "contact_gate", "grasp_map",
    "infer_contact_forces", "active_actuation",
]


class SurfaceQuery(NamedTuple):
    """Nearest object surface point for each anchor.

    distance (..., K) [m]: unsigned, or signed (negative inside) when normals were given;
    closest (..., K, 3) [m] the nearest surface point; normal (..., K, 3) | None its outward normal.
    """

    distance: torch.Tensor
    closest: torch.Tensor
    normal: torch.Tensor | None


def pose_points(points_body: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Pose a mesh-frame point cloud: points_body (P, 3) or (..., P, 3), R (..., 3, 3), t (..., 3) -> (..., P, 3).

    Also poses normals when t is zero.
    """
    check_shape("points_body", points_body.shape, (None, 3))
    check_shape("R", R.shape, (3, 3))
    check_shape("t", t.shape, (3,))
    return torch.einsum("...ij,...pj->...pi", R, points_body) + t[..., None, :]


def anchor_surface_query(anchor_pos: torch.Tensor, surface_points: torch.Tensor,
                         surface_normals: torch.Tensor | None = None) -> SurfaceQuery:
    """Nearest posed surface sample for every anchor (brute force `torch.cdist`, O(K P) per frame).

    Args:
        anchor_pos: (..., K, 3) [m] anchor positions, world frame.
        surface_points: (..., P, 3) [m] posed object surface samples, same leading dims (or broadcastable).
        surface_normals: (..., P, 3) outward unit normals of those samples, optional. When given, the distance is
            signed: d_k = (p_k - s) . n_s for the nearest sample s (negative = anchor inside the object).
    Returns:
        `SurfaceQuery`; the distance is differentiable w.r.t. the anchors and the points (the argmin is not).
    """
    check_shape("anchor_pos", anchor_pos.shape, (None, 3))
    check_shape("surface_points", surface_points.shape, (None, 3))
    lead = torch.broadcast_shapes(anchor_pos.shape[:-2], surface_points.shape[:-2])
    a = anchor_pos.expand(lead + anchor_pos.shape[-2:])
    s = surface_points.expand(lead + surface_points.shape[-2:])
    idx = torch.cdist(a.detach(), s.detach()).argmin(dim=-1)  # (..., K)
    closest = torch.gather(s, -2, idx[..., None].expand(idx.shape + (3,)))
    diff = a - closest
    if surface_normals is None:
        dist = torch.sqrt((diff * diff).sum(-1) + torch.finfo(a.dtype).tiny)
        return SurfaceQuery(dist, closest, None)
    check_shape("surface_normals", surface_normals.shape, tuple(surface_points.shape[-2:]))
    n = torch.gather(surface_normals.expand(lead + surface_normals.shape[-2:]), -2,
                     idx[..., None].expand(idx.shape + (3,)))
    return SurfaceQuery((diff * n).sum(-1), closest, n)


def contact_gate(distance: torch.Tensor, threshold: float) -> torch.Tensor:
    """Hard contact gate: 1.0 where the anchor-to-surface distance is at most `threshold` [m], else 0.0.

    Args:
        distance: (..., K) [m] anchor-to-surface distance (unsigned or signed; inside counts as contact).
        threshold: [m] >= 0, e.g. 0.01.
    Returns:
        (..., K) gate in {0, 1}, same dtype as `distance`, no gradient.
    """
    threshold = float(threshold)
    if not threshold >= 0:
        raise ValidationError(f"contact threshold must be >= 0 [m], got {threshold}")
    return (distance.detach() <= threshold).to(distance.dtype)


def grasp_map(anchor_pos: torch.Tensor, com: torch.Tensor) -> torch.Tensor:
    """Grasp map G (..., 6, 3K) with block k = [I; [p_k - com]x], so that G f = [sum f_k; sum r_k x f_k].

    Args:
        anchor_pos: (..., K, 3) [m] world; com: (..., 3) [m] world centre of mass.
    """
    check_shape("anchor_pos", anchor_pos.shape, (None, 3))
    check_shape("com", com.shape, (3,))
    r = anchor_pos - com[..., None, :]  # (..., K, 3)
    K = r.shape[-2]
    eye = torch.eye(3, dtype=r.dtype, device=r.device).expand(r.shape[:-1] + (3, 3))
    blocks = torch.cat([eye, skew(r)], dim=-2)  # (..., K, 6, 3)
    return blocks.transpose(-3, -2).reshape(r.shape[:-2] + (6, 3 * K))


def _solve_dls(G: torch.Tensor, P: torch.Tensor, w: torch.Tensor, scale: torch.Tensor,
               damping: float) -> torch.Tensor:
    """f = P G~^T (G~ P G~^T + lambda I)^-1 w~ with row-scaled G~ = S G, w~ = S w.

    P (..., K, 3, 3) are the symmetric diagonal blocks of the column weighting. Always computed in float64 (the
    systems are tiny; float32 normal equations lose the rank-deficient cases), returned in the input dtype.
    """
    out_dtype = G.dtype
    G, P, w, scale = G.double(), P.double(), w.double(), scale.double()
    Gs = (G * scale[..., :, None]).unflatten(-1, (P.shape[-3], 3))  # (..., 6, K, 3)
    ws = w * scale
    GP = torch.einsum("...rki,...kij->...rkj", Gs, P)  # (..., 6, K, 3)
    A = torch.einsum("...rki,...ski->...rs", GP, Gs)
    A = A + damping * torch.eye(6, dtype=A.dtype, device=A.device)
    y = torch.linalg.solve(A, ws[..., None])[..., 0]  # (..., 6)
    return torch.einsum("...rkj,...r->...kj", GP, y).flatten(-2).to(out_dtype)


def infer_contact_forces(G: torch.Tensor, wrench: torch.Tensor, gate: torch.Tensor,
                         normals: torch.Tensor | None = None, damping: float = 1e-9,
                         n_active_set_iters: int = 3) -> torch.Tensor:
    """Contact forces on the object that explain its wrench with gated, pushing anchors only.

    Method (differentiable, fixed number of steps, batched):
    1. Row scaling: torque rows of G and w are divided by L = RMS distance of the gated anchors from the com
       (so force and torque residuals are commensurate; L is detached).
    2. Damped least squares on gated columns: f = W G^T (G W G^T + lambda I)^-1 w with W = diag(gate) (each gate
       repeated for x, y, z). For lambda -> 0 this is the minimum-norm force that reproduces w, or the
       least-squares fit when the gated anchors cannot (fewer than 3 non-collinear anchors); lambda = `damping`
       regularises rank-deficient cases. Ungated anchors get exactly zero.
    3. With normals, an active set of pulling anchors (f_k . n_k > 0) is grown `n_active_set_iters` times; for
       those anchors the column block is restricted to the tangent plane (P_k = I - n_k n_k^T) and step 2 is
       re-solved, so the remaining anchors take over the normal load. A final projection
       f_k <- f_k - max(f_k . n_k, 0) n_k guarantees no pulling even when the set was not converged. Tangential
       components are kept (no friction cone is enforced).

    Args:
        G: (..., 6, 3K) grasp map; wrench: (..., 6) [N, N m]; gate: (..., K) in {0, 1} (or [0, 1] weights).
        normals: (..., K, 3) outward unit object normals at the anchors, optional.
        damping: lambda > 0, relative to the scaled normal matrix (whose eigenvalues are ~ the number of gated
            anchors). The residual on a feasible wrench is ~ lambda |w| / (smallest eigenvalue).
        n_active_set_iters: re-solves for the unilateral constraint (ignored without normals).
    Returns:
        f (..., 3K) [N], anchor-major; zero wherever gate == 0 (and all zero for frames with no gated anchor).
    """
    check_shape("G", G.shape, (6, None))
    K3 = G.shape[-1]
    if K3 % 3:
        raise ShapeError(f"G: got shape {tuple(G.shape)}, expected (..., 6, 3K)")
    K = K3 // 3
    check_shape("wrench", wrench.shape, (6,))
    check_shape("gate", gate.shape, (K,))
    if normals is not None:
        check_shape("normals", normals.shape, (K, 3))
    if not damping > 0:
        raise ValidationError(f"damping must be > 0, got {damping}")
    lead = torch.broadcast_shapes(G.shape[:-2], wrench.shape[:-1], gate.shape[:-1],
                                  *(() if normals is None else (normals.shape[:-2],)))
    G = G.expand(lead + G.shape[-2:])
    wrench = wrench.expand(lead + (6,))
    gate = gate.expand(lead + (K,))
    dtype, device = G.dtype, G.device

    # Torque rows of the k-th block are [r_k]x, whose squared Frobenius norm is 2 |r_k|^2.
    with torch.no_grad():
        r2 = (G[..., 3:, :] ** 2).sum(dim=(-2,)).reshape(lead + (K, 3)).sum(-1) / 2.0  # (..., K) |r_k|^2
        n_gated = gate.sum(-1)
        L = torch.sqrt((gate * r2).sum(-1) / n_gated.clamp(min=1.0)).clamp(min=1e-3)
        scale = torch.cat([torch.ones(lead + (3,), dtype=dtype, device=device),
                           (1.0 / L)[..., None].expand(lead + (3,))], dim=-1)
    eye3 = torch.eye(3, dtype=dtype, device=device)
    gate3 = gate[..., :, None, None] * eye3  # (..., K, 3, 3)

    f = _solve_dls(G, gate3, wrench, scale, damping)
    if normals is None:
        return f * gate.repeat_interleave(3, dim=-1)

    n = normals / normals.norm(dim=-1, keepdim=True).clamp(min=torch.finfo(dtype).tiny)
    n = n.expand(lead + (K, 3))
    tangent = eye3 - n[..., :, None] * n[..., None, :]  # (..., K, 3, 3)
    active = torch.zeros(lead + (K,), dtype=torch.bool, device=device)
    for _ in range(n_active_set_iters):
        pulling = ((f.reshape(lead + (K, 3)) * n).sum(-1) > 0) & (gate > 0)
        if not bool((pulling & ~active).any()):
            break
        active = active | pulling
        proj = torch.where(active[..., None, None], tangent, eye3.expand_as(tangent)) * gate[..., None, None]
        f = _solve_dls(G, proj, wrench, scale, damping)
    fk = f.reshape(lead + (K, 3))
    fn = (fk * n).sum(-1, keepdim=True)
    fk = fk - torch.clamp(fn, min=0.0) * n
    return (fk * gate[..., None]).reshape(lead + (K3,))


def active_actuation(tau_h: torch.Tensor, J_c: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Active hand actuation a = tau_h + J_c^T f (paper Eq. actuation; see the module docstring for the sign).

    Args:
        tau_h: (..., D) free-hand inverse dynamics [N | N m] (D = 51).
        J_c: (..., 3K, D) anchor positional Jacobian d p / d q, anchor-major rows.
        f: (..., 3K) [N] force of the hand on the object at each anchor.
    Returns:
        (..., D) actuation.
    """
    check_shape("J_c", J_c.shape, (None, tau_h.shape[-1]))
    check_shape("f", f.shape, (J_c.shape[-2],))
    return tau_h + torch.einsum("...id,...i->...d", J_c, f)
