"""The physics terms of the training loss: L_dyn and L_act of DynamicHOI (paper Eq. ldyn, lact) on state tensors.

Glossary: B clips in a batch, T frames, D = 108 state dims (see `dhoi_bench.core.state`), K = 6 anchors,
P object surface samples, Q = 51 hand generalized coordinates.

Per clip, a `PhysicsContext` holds everything that does not change during training: the articulated hand of
the clip's betas with gravity in the clip's frame, the object's mass, centre of mass, inertia and surface
samples, and the frame rate. A state trajectory gives hand generalized forces tau (T, 51), object wrench w (T, 6)
and active actuation a (T, 51) = tau + J_c^T f, where f are the contact forces that explain w through the gated
anchors (`dhoi_bench.core.physics.contact`). `batch_dynamics` computes them for a whole batch (B, T) at once,
clips with different hands, objects, gravity and frame rate included; `clip_dynamics` is the same for one clip
through `HandDynamics` and `object_dynamics` (the reference the batched path is tested against, to 1e-10).

Contact gating (training): the anchors that may carry force are those within CONTACT_THRESHOLD_M of the object
surface *in the ground truth* (`gate` of the GT dynamics); the prediction's forces are inferred through the same
anchors, at the prediction's own anchor positions and wrench. Thresholds on the predicted geometry are not used:
they let a prediction switch contact forces off by moving the fingers away. Pulling is allowed (PUSH_ONLY = False):
the unilateral active set is discontinuous in the prediction, and on kinematically attached grasps whose gated
anchors cannot push the wrench it produces forces of tens of newtons.

The terms (`physics_terms`; statistics in `physics_stats.PhysicsStats`, fitted by `fit_physics_stats` on training
clips and their input estimates y):
- L_dyn = mean_t 1/4 sum_g mean_{d in g} rho(e_{t,d}), e = [(tau_pred - tau_gt) / s_tau, (w_pred - w_gt) / s_w],
  over the groups hand translation, hand rotations, object force, object torque (`losses.l_dyn`, Charbonnier rho);
  s = `losses.robust_scale` of the input errors tau(y) - tau(gt), w(y) - w(gt), so each coordinate, and each group,
  carries the same part of the loss on the training inputs (without estimates: the GT spreads, a fallback).
- L_act = mean_t alpha_t c_t sum_d [nll_d(a_pred - a_gt) - nll_d(0)] ("residual" prior, the default with estimates):
  a per-DoF family (Student-t with fitted nu_d by default) with location 0, fitted on the input's actuation
  residuals a(y) - a(gt) in GT contact frames; c_t = GT contact, alpha_t = `losses.activity_weight`. Its minimum is
  the ground truth. The paper's marginal prior on a itself ("marginal", fitted on GT actuation in gated GT contact
  frames; used when no estimates are given) cannot be: removing the contact forces (a = tau) moves a towards the
  centre of every DoF whose contact torque J_c^T f is not of one sign across grasps (|mean| < spread), which holds
  for most finger DoFs, so the marginal prior scores the truth without contact forces better than the truth (on 8
  built-in clips, 4 folds of 6 fitting / 2 held-out clips: in every fold); the residual prior ranks the truth first
  by construction.
- Which wrench the contact forces explain (`ActForces`, default "truth"): the prediction's forces f are inferred at
  the prediction's anchors from the *ground-truth* object wrench about the GT centre of mass, so a_pred = tau_pred +
  J_c(pred)^T f(anchors_pred; w_gt, com_gt). L_act then asks for a hand whose motion and grasp can produce the true
  object's motion: it carries information from the object to the hand, and the hand's optimum does not depend on
  the predicted object (which L_diff and L_dyn train). With the prediction's own wrench and centre of mass
  ("prediction", the paper's literal form) an object error is best answered by a hand error that cancels it in
  a_pred - a_gt: 200 Adam steps descending L_act alone from the input on 8 fixture windows (hand and object free)
  lower it 55 -> 18 while the hand's MPJPE rises 24.7 -> 32.5 mm; with "truth" forces the same descent takes the
  MPJPE 24.7 -> 18.8 mm and PA-MPJPE 5.54 -> 4.86 (`tests/test_physics_optimum.py` checks the direction).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol, Sequence

import numpy as np
import torch

from dhoi_bench.core.physics.contact import (active_actuation, anchor_surface_query, contact_gate, grasp_map,
                                             infer_contact_forces, pose_points)
from dhoi_bench.core.physics.dynamics import HandDynamics, rnea_kernel
from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.core.physics.kinematics import finite_differences, generalized_coordinates
from dhoi_bench.core.physics.losses import activity_weight, dyn_group_terms, l_act, l_dyn
from dhoi_bench.core.physics.object_dynamics import mass_properties, object_wrench
from dhoi_bench.core.rotations import so3_log
from dhoi_bench.core.physics.prior import ActuationPrior
from dhoi_bench.core.state import state_to_rotations

CONTACT_THRESHOLD_M = 0.01  # an anchor closer than this to the (GT) object surface may push on it
PUSH_ONLY = False           # unilateral contact forces (see the module docstring)


class StatsLike(Protocol):
    """What the terms read of `dhoi_bench.core.physics.physics_stats.PhysicsStats` (that module builds on this one,
    so the type is restated here rather than imported)."""

    tau_scale: torch.Tensor
    w_scale: torch.Tensor
    prior: ActuationPrior
    prior_loaded: ActuationPrior | None
    act_mode: str
    act_forces: str

    @property
    def activity_scale(self) -> torch.Tensor: ...


@dataclass
class PhysicsContext:
    """Constant physical description of one clip (float64 tensors)."""

    hand: HandDynamics
    mass: float
    com_body: torch.Tensor        # (3,) [m] in the object mesh frame
    inertia_body: torch.Tensor    # (3, 3) [kg m^2] about the com, mesh-frame axes
    surface: torch.Tensor         # (P, 3) [m] surface samples, mesh frame
    normals: torch.Tensor         # (P, 3) outward normals, mesh frame
    gravity: torch.Tensor         # (3,) [m/s^2] in the clip frame
    fps: float


def make_context(layer, traj, mesh, mass: float, n_surface: int = 256, seed: int = 0) -> PhysicsContext:
    """Context of a clip: `layer` a ManoLayer of traj.side, `traj` its HOITrajectory, `mesh` the object mesh."""
    import trimesh

    gravity = torch.as_tensor(traj.gravity, dtype=torch.float64)
    hand = HandDynamics.from_mano(layer, torch.as_tensor(traj.betas), gravity=gravity)
    com, inertia = mass_properties(mesh, mass)
    pts, fid = trimesh.sample.sample_surface(mesh, n_surface, seed=seed)
    return PhysicsContext(hand=hand, mass=float(mass), com_body=torch.as_tensor(com), inertia_body=torch.as_tensor(inertia),
                          surface=torch.as_tensor(np.asarray(pts)), normals=torch.as_tensor(np.asarray(mesh.face_normals)[fid]),
                          gravity=gravity, fps=float(traj.fps))


# ------------------------------------------------------------------------------------------ one clip (reference)
def clip_dynamics(x: torch.Tensor, ctx: PhysicsContext, gate: torch.Tensor | None = None,
                  push_only: bool = PUSH_ONLY, forces_from: dict[str, torch.Tensor] | None = None
                  ) -> dict[str, torch.Tensor]:
    """tau (T, 51) [N, N m], wrench (T, 6), actuation (T, 51), gate (T, K) and object centre of mass com (T, 3)
    [m] of one clip's state x (T, D).

    gate: (T, K) anchors allowed to carry force (the GT's gate when scoring a prediction); None = this state's
    own geometric gate (anchor within CONTACT_THRESHOLD_M of the surface). forces_from: another state's "wrench"
    (T, 6) and "com" (T, 3) (the GT's, `ActForces` "truth"): the contact forces at this state's anchors are those
    that explain that wrench about that centre of mass; None = this state's own."""
    x = x.to(torch.float64)
    hand_R, hand_t, obj_R, obj_t = state_to_rotations(x)
    q = generalized_coordinates(hand_R, hand_t)
    qd, qdd = finite_differences(q, ctx.fps)
    tau = ctx.hand.inverse_dynamics(q, qd, qdd)
    w = object_wrench(obj_R, obj_t, ctx.mass, ctx.inertia_body, ctx.com_body, ctx.fps, ctx.gravity)
    ids, offs = ctx.hand.anchor_link_ids, ctx.hand.anchor_offsets
    anchors = ctx.hand.point_positions(q, ids, offs)                        # (T, K, 3)
    J_c = ctx.hand.point_jacobian(q, ids, offs)                             # (T, 3K, 51)
    surf = pose_points(ctx.surface, obj_R, obj_t)                           # (T, P, 3)
    nrm = pose_points(ctx.normals, obj_R, torch.zeros_like(obj_t))
    query = anchor_surface_query(anchors, surf, nrm)
    if gate is None:
        gate = contact_gate(query.distance, CONTACT_THRESHOLD_M)
    elif gate.shape != query.distance.shape:
        raise ShapeError(f"gate: got shape {tuple(gate.shape)}, expected {tuple(query.distance.shape)} (T, K)")
    gate = gate.to(torch.float64)
    com = pose_points(ctx.com_body[None], obj_R, obj_t)[..., 0, :]
    f_com, f_w = (com, w) if forces_from is None else (forces_from["com"], forces_from["wrench"])
    f = infer_contact_forces(grasp_map(anchors, f_com), f_w, gate, query.normal if push_only else None)
    return {"tau": tau, "wrench": w, "actuation": active_actuation(tau, J_c, f), "gate": gate, "com": com}


def geometric_contact(x: torch.Tensor, ctx: PhysicsContext, min_anchors: int = 2) -> torch.Tensor:
    """(T,) bool ground-truth contact from geometry, for datasets without contact labels (DexYCB, HO3D):
    at least `min_anchors` anchors within CONTACT_THRESHOLD_M of the object surface."""
    with torch.no_grad():
        return clip_dynamics(x, ctx)["gate"].sum(-1) >= min_anchors


def anchor_dof_map(hand: HandDynamics) -> torch.Tensor:
    """(K, 51) bool: the generalized coordinates a force at anchor k acts through, i.e. the root's 6 and the 3
    Euler angles of every link from the anchor's link up to the root (`contact.active_actuation`'s J_c^T f)."""
    parents = hand.parents.tolist()
    out = torch.zeros(len(hand.anchor_link_ids), 51, dtype=torch.bool)
    for k, j in enumerate(hand.anchor_link_ids.tolist()):
        out[k, :6] = True
        while j > 0:
            out[k, 3 + 3 * j:6 + 3 * j] = True
            j = parents[j]
    return out


def loaded_dofs(gate: torch.Tensor, contexts: Sequence[PhysicsContext]) -> torch.Tensor:
    """(B, T, 51) bool: DoFs a gated anchor's force acts through, per frame, from gate (B, T, K) of B contexts."""
    maps = torch.stack([anchor_dof_map(c.hand) for c in contexts]).to(gate.dtype if gate.is_floating_point()
                                                                       else torch.float64)
    return torch.einsum("btk,bkd->btd", gate.to(maps.dtype), maps) > 0


# ------------------------------------------------------------------------------------------ a batch of clips
class _Batch(NamedTuple):
    """Per-clip constants of B contexts, stacked (float64)."""

    rnea: tuple            # (levels, gather, order, inv_order, params: 13 x (16, B)) of the shared MANO tree
    gravity: torch.Tensor  # (B, 3)
    fps: torch.Tensor      # (B,)
    mass: torch.Tensor     # (B,)
    com_body: torch.Tensor  # (B, 3)
    inertia_body: torch.Tensor  # (B, 3, 3)
    surface: torch.Tensor  # (B, P, 3)
    normals: torch.Tensor  # (B, P, 3)
    joints_rest: torch.Tensor  # (B, 16, 3)
    parents: tuple[int, ...]
    anchor_ids: torch.Tensor  # (B, K) long
    anchor_offsets: torch.Tensor  # (B, K, 3)


def _pad_points(x: torch.Tensor, n: int) -> torch.Tensor:
    """Repeat the first row up to n rows (a repeated surface sample changes no nearest-sample query)."""
    return torch.cat([x, x[:1].expand(n - len(x), 3)]) if len(x) < n else x


def _stack(contexts: Sequence[PhysicsContext]) -> _Batch:
    hands = [c.hand for c in contexts]
    h0 = hands[0]
    if any(h.parents.tolist() != h0.parents.tolist() for h in hands):
        raise ValidationError("batch_dynamics: every clip's hand must share one kinematic tree")
    f64 = torch.float64
    per = [h._params(f64, torch.device("cpu")) for h in hands]  # kernel parameters, cached per hand
    params = tuple(torch.cat([p[0][i] for p in per], 1) for i in range(13))
    P = max(len(c.surface) for c in contexts)
    st = lambda xs: torch.stack([torch.as_tensor(v, dtype=f64) for v in xs])  # noqa: E731
    return _Batch(rnea=(h0._levels, per[0][1], per[0][2], per[0][3], params),
                  gravity=st([h.gravity for h in hands]), fps=st([c.fps for c in contexts]),
                  mass=st([c.mass for c in contexts]), com_body=st([c.com_body for c in contexts]),
                  inertia_body=st([c.inertia_body for c in contexts]),
                  surface=st([_pad_points(c.surface, P) for c in contexts]),
                  normals=st([_pad_points(c.normals, P) for c in contexts]),
                  joints_rest=st([h.joints_rest for h in hands]), parents=tuple(h0.parents.tolist()),
                  anchor_ids=torch.stack([h.anchor_link_ids for h in hands]),
                  anchor_offsets=st([h.anchor_offsets for h in hands]))


def _rot_z(R, c, s):  # R Rz(a) for R as its 3 columns, each (..., 3)
    return (c * R[0] + s * R[1], c * R[1] - s * R[0], R[2])


def _rot_x(R, c, s):  # R Rx(b)
    return (R[0], c * R[1] + s * R[2], c * R[2] - s * R[1])


def _rot_y(R, c, s):  # R Ry(c)
    return (c * R[0] - s * R[2], R[1], s * R[0] + c * R[2])


def _anchor_kinematics(q: torch.Tensor, bt: _Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """Anchor positions (B, T, K, 3) and Jacobian (B, T, 3K, 51) with per-clip rest joints and anchors: the maths
    of `kinematics.forward_kinematics` / `point_jacobian` (R_j = R_parent Rz(a) Rx(b) Ry(c), hinge axes z, x, y),
    walked by tree depth with all links of a depth at once and rotations kept as columns (no 3x3 products), and
    Jacobian columns only for (anchor, ancestor link) pairs."""
    B, T = q.shape[:2]
    par = bt.parents
    depth = [0] * 16
    for j in range(1, 16):
        depth[j] = depth[par[j]] + 1
    levels = [[j for j in range(16) if depth[j] == d] for d in range(max(depth) + 1)]
    pos = {j: i for lv in levels for i, j in enumerate(lv)}
    e = q[..., 3:].reshape(B, T, 16, 3)
    cos, sin = torch.cos(e), torch.sin(e)
    J = bt.joints_rest[:, None]  # (B, 1, 16, 3)
    cols_lv, x_lv, ax_lv = [], [], []
    for d, ids in enumerate(levels):
        idx = torch.tensor(ids)
        if d == 0:
            eye = torch.eye(3, dtype=q.dtype)
            Rp = tuple(eye[:, i].expand(B, T, len(ids), 3) for i in range(3))
            x = (q[..., :3] + J[..., 0, :]).unsqueeze(-2).expand(B, T, len(ids), 3)
        else:
            pidx = torch.tensor([pos[par[j]] for j in ids])
            Rp = tuple(c.index_select(2, pidx) for c in cols_lv[-1])
            off = J[..., idx, :] - J[..., [par[j] for j in ids], :]  # (B, 1, L, 3)
            x = x_lv[-1].index_select(2, pidx) + sum(Rp[i] * off[..., i:i + 1] for i in range(3))
        c, s = cos[..., idx, :], sin[..., idx, :]  # (B, T, L, 3)
        R1 = _rot_z(Rp, c[..., 0:1], s[..., 0:1])
        R2 = _rot_x(R1, c[..., 1:2], s[..., 1:2])
        cols_lv.append(_rot_y(R2, c[..., 2:3], s[..., 2:3]))
        ax_lv.append(torch.stack([Rp[2], R1[0], R2[1]], -2))  # (B, T, L, 3 hinges, 3)
        x_lv.append(x)
    order = [j for lv in levels for j in lv]
    inv = torch.tensor([order.index(j) for j in range(16)])
    R_cols = [torch.cat([cl[i] for cl in cols_lv], 2).index_select(2, inv) for i in range(3)]  # 3 x (B, T, 16, 3)
    x = torch.cat(x_lv, 2).index_select(2, inv)      # (B, T, 16, 3)
    ax = torch.cat(ax_lv, 2).index_select(2, inv)    # (B, T, 16, 3, 3)
    ids = bt.anchor_ids  # (B, K)
    K = ids.shape[1]
    g = ids[:, None, :, None].expand(B, T, K, 3)
    off = bt.anchor_offsets[:, None]  # (B, 1, K, 3)
    p = torch.gather(x, 2, g) + sum(torch.gather(R_cols[i], 2, g) * off[..., i:i + 1] for i in range(3))
    # (anchor k, ancestor link j) pairs of any clip, with a per-clip mask when the clips' anchors differ
    chains = {}
    for b in range(B):
        for k, j in enumerate(ids[b].tolist()):
            while j >= 0:
                chains.setdefault((k, j), torch.zeros(B, dtype=q.dtype))[b] = 1.0
                j = par[j]
    pairs = sorted(chains)
    pk, pj = torch.tensor([k for k, _ in pairs]), torch.tensor([j for _, j in pairs])
    lever = (p.index_select(2, pk) - x.index_select(2, pj)).unsqueeze(-2)  # (B, T, n, 1, 3)
    a = ax.index_select(2, pj)  # (B, T, n, 3, 3)
    cols = torch.stack([a[..., 1] * lever[..., 2] - a[..., 2] * lever[..., 1],
                        a[..., 2] * lever[..., 0] - a[..., 0] * lever[..., 2],
                        a[..., 0] * lever[..., 1] - a[..., 1] * lever[..., 0]], -1)  # axis x lever
    mask = torch.stack([chains[pr] for pr in pairs], 1)  # (B, n)
    if not bool((mask == 1).all()):
        cols = cols * mask[:, None, :, None, None]
    hinge = torch.zeros(B, T, K * 16, 3, 3, dtype=q.dtype).index_copy(2, pk * 16 + pj, cols)
    hinge = hinge.reshape(B, T, K, 48, 3).transpose(-1, -2)  # (B, T, K, 3 xyz, 48)
    jac = torch.cat([torch.eye(3, dtype=q.dtype).expand(B, T, K, 3, 3), hinge], -1)
    return p, jac.reshape(B, T, 3 * K, 51)


def _log_step(rel: torch.Tensor) -> torch.Tensor:
    """so3_log of per-frame rotation steps (..., 3, 3) with a finite gradient at the identity (a resting object):
    `rotations.so3_log`'s quaternion route takes sqrt(0) there. Steps under 1e-4 rad use the skew part,
    v (1 + |v|^2 / 6) with v = vee(R - R^T) / 2 = sin(theta) axis (error O(theta^5)); so3_log only sees the others."""
    v = 0.5 * torch.stack([rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0],
                           rel[..., 1, 0] - rel[..., 0, 1]], -1)
    n2 = (v * v).sum(-1, keepdim=True)
    small = (n2 < 1e-8) & ((rel[..., 0, 0] + rel[..., 1, 1] + rel[..., 2, 2]) > 0)[..., None]
    safe = torch.where(small[..., None], _QUARTER_TURN_X.to(rel), rel)
    return torch.where(small, v * (1.0 + n2 / 6.0), so3_log(safe))


_QUARTER_TURN_X = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype=torch.float64)


def _object_wrench(R: torch.Tensor, t: torch.Tensor, bt: _Batch) -> torch.Tensor:
    """(B, T, 6) wrench with per-clip mass, inertia, com, gravity and fps; the scheme of
    `object_dynamics.object_kinematics` / `newton_euler_wrench` (rotation steps by `_log_step`)."""
    dt = (1.0 / bt.fps)[:, None, None]
    com = torch.einsum("btij,bj->bti", R, bt.com_body) + t
    v_mid = (com[:, 1:] - com[:, :-1]) / dt
    rel = R[:, :-1].transpose(-1, -2) @ R[:, 1:]
    w_mid = torch.einsum("...ij,...j->...i", R[:, :-1], _log_step(rel)) / dt
    pad = lambda m: torch.cat([m[:, :1], m, m[:, -1:]], 1)  # noqa: E731
    ang_vel = torch.cat([w_mid[:, :1], 0.5 * (w_mid[:, 1:] + w_mid[:, :-1]), w_mid[:, -1:]], 1)
    com_acc = pad((v_mid[:, 1:] - v_mid[:, :-1]) / dt)
    ang_acc = pad((w_mid[:, 1:] - w_mid[:, :-1]) / dt)
    force = bt.mass[:, None, None] * (com_acc - bt.gravity[:, None])
    inertia = bt.inertia_body

    def inertia_world(v: torch.Tensor) -> torch.Tensor:
        vb = torch.einsum("...ji,...j->...i", R, v)
        return torch.einsum("...ij,...j->...i", R, torch.einsum("bij,btj->bti", inertia, vb))

    torque = inertia_world(ang_acc) + torch.cross(ang_vel, inertia_world(ang_vel), dim=-1)
    return torch.cat([force, torque], -1)


def _surface_query(anchors: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                   bt: _Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance (B, T, K) [m] of each anchor to its nearest surface sample, and that sample's outward normal
    (B, T, K, 3) in the world: `contact.anchor_surface_query`, computed in the object frame (anchors moved by
    R^T (p - t)) so that the P samples are never posed; distances and the argmin are rotation invariant."""
    B, T, K = anchors.shape[:3]
    p_body = torch.einsum("btji,btkj->btki", R, anchors - t[..., None, :]).reshape(B, T * K, 3)
    idx = torch.cdist(p_body.detach(), bt.surface).argmin(-1)  # (B, T K)
    g = idx[..., None].expand(B, T * K, 3)
    s_body, n_body = torch.gather(bt.surface, 1, g), torch.gather(bt.normals, 1, g)
    dist = ((p_body - s_body) * n_body).sum(-1).reshape(B, T, K)
    return dist, torch.einsum("btij,btkj->btki", R, n_body.reshape(B, T, K, 3))


def batch_dynamics(x: torch.Tensor, contexts: Sequence[PhysicsContext], gate: torch.Tensor | None = None,
                   push_only: bool = PUSH_ONLY, actuation: bool = True,
                   forces_from: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """`clip_dynamics` of every clip of a batch at once: x (B, T, D) -> tau (B, T, 51), wrench (B, T, 6),
    actuation (B, T, 51), gate (B, T, K) (the given one, or each state's own geometric gate) and com (B, T, 3);
    forces_from: "wrench" (B, T, 6) and "com" (B, T, 3) the contact forces explain (see `clip_dynamics`).

    Contexts may differ in hand (betas, side), object, gravity and fps; their hands must share MANO's tree.
    actuation=False skips the contact part (the returned dict then has tau and wrench only).
    """
    if x.ndim != 3 or len(contexts) != x.shape[0]:
        raise ShapeError(f"batch_dynamics: x {tuple(x.shape)} must be (B, T, D) with B = {len(contexts)} contexts")
    x = x.to(torch.float64)
    bt = _stack(contexts)
    B, T = x.shape[:2]
    hand_R, hand_t, obj_R, obj_t = state_to_rotations(x)
    q = generalized_coordinates(hand_R, hand_t)  # (B, T, 51)
    fps = bt.fps.tolist()
    if all(f == fps[0] for f in fps):
        qd, qdd = finite_differences(q, fps[0])
    else:
        qd, qdd = finite_differences(q, 1.0)
        qd, qdd = qd * bt.fps[:, None, None], qdd * (bt.fps ** 2)[:, None, None]
    levels, gather, order, inv_order, params = bt.rnea
    params = tuple(p.repeat_interleave(T, 1) for p in params)  # (16, B T): frame n belongs to clip n // T
    grav = bt.gravity.repeat_interleave(T, 0).t()  # (3, B T)
    flat = lambda v: v.reshape(B * T, 51)  # noqa: E731
    tau = rnea_kernel(levels, gather, flat(q), flat(qd), flat(qdd), grav, order, inv_order, params).reshape(B, T, 51)
    w = _object_wrench(obj_R, obj_t, bt)
    out = {"tau": tau, "wrench": w}
    if not actuation:
        return out
    anchors, J_c = _anchor_kinematics(q, bt)
    normals = None
    if gate is None or push_only:
        dist, normals = _surface_query(anchors, obj_R, obj_t, bt)
        if gate is None:
            gate = contact_gate(dist, CONTACT_THRESHOLD_M)
    if gate.shape != anchors.shape[:-1]:
        raise ShapeError(f"gate: got shape {tuple(gate.shape)}, expected {tuple(anchors.shape[:-1])} (B, T, K)")
    gate = gate.to(torch.float64)
    com = torch.einsum("btij,bj->bti", obj_R, bt.com_body) + obj_t
    f_com, f_w = (com, w) if forces_from is None else (forces_from["com"], forces_from["wrench"])
    f = infer_contact_forces(grasp_map(anchors, f_com), f_w, gate, normals if push_only else None)
    out.update(actuation=active_actuation(tau, J_c, f), gate=gate, com=com)
    return out


# ------------------------------------------------------------------------------------------ the terms
def _stack_gt(gt_dynamics: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([g[k] for g in gt_dynamics]) for k in ("tau", "wrench", "actuation", "gate", "com")}


def physics_terms(x_pred: torch.Tensor, x_gt: torch.Tensor, contexts: list[PhysicsContext], contact_gt: torch.Tensor,
                  stats: StatsLike, use_dyn: bool = True, use_act: bool = True,
                  gt_dynamics: list[dict[str, torch.Tensor]] | None = None,
                  dyn_penalty: str = "charbonnier") -> dict[str, torch.Tensor]:
    """L_dyn and L_act of a batch (module docstring), means over frames and clips, in one batched pass.
    x_pred, x_gt (B, T, D); contact_gt (B, T) bool. `gt_dynamics`: `clip_dynamics` of each x_gt[b] computed
    before (a training window's GT never changes, see `dhoi_bench.core.model.train.make_physics_fn`); None =
    computed here. `dyn_penalty`: L_dyn's penalty, "charbonnier" (trained form) or "squared" (ablation).
    Equal to `physics_terms_loop` (the per-clip reference) to rounding."""
    zero = x_pred.new_zeros((), dtype=torch.float64)
    if not (use_dyn or use_act):
        return {"l_dyn": zero, "l_act": zero}
    if gt_dynamics is not None:
        gt = _stack_gt(gt_dynamics)
    else:
        with torch.no_grad():
            gt = batch_dynamics(x_gt, contexts)
    pred = batch_dynamics(x_pred, contexts, gate=gt["gate"], actuation=use_act,
                          forces_from=gt if stats.act_forces == "truth" else None)
    out = {"l_dyn": zero, "l_act": zero}
    if use_dyn:
        out["l_dyn"] = l_dyn(pred["tau"], gt["tau"], pred["wrench"], gt["wrench"], stats.tau_scale, stats.w_scale,
                             penalty=dyn_penalty, balance="groups")  # type: ignore[arg-type]
    if use_act:
        c = contact_gt.to(torch.float64)
        mass = torch.tensor([ctx.mass for ctx in contexts], dtype=torch.float64)
        gravity = torch.stack([ctx.gravity for ctx in contexts])[:, None]  # (B, 1, 3)
        alpha = activity_weight(gt["wrench"], c, mass, gravity, stats.activity_scale)
        ref = gt["actuation"] if stats.act_mode == "residual" else None
        out["l_act"] = l_act(pred["actuation"], stats.prior, c, alpha, reference=ref, **_split(stats, gt, contexts))
    return out


def _split(stats: StatsLike, gt: dict[str, torch.Tensor], contexts: Sequence[PhysicsContext]) -> dict:
    """`l_act`'s loaded / prior_loaded arguments of a batch (B, T, K gates in gt), or none without a split."""
    if stats.prior_loaded is None:
        return {}
    return {"loaded": loaded_dofs(gt["gate"], contexts), "prior_loaded": stats.prior_loaded}


def physics_terms_loop(x_pred: torch.Tensor, x_gt: torch.Tensor, contexts: list[PhysicsContext],
                       contact_gt: torch.Tensor, stats: StatsLike, use_dyn: bool = True,
                       use_act: bool = True, dyn_penalty: str = "charbonnier") -> dict[str, torch.Tensor]:
    """`physics_terms` by a loop over clips through `clip_dynamics` (the reference of the batched path)."""
    l_d, l_a = [], []
    for b, ctx in enumerate(contexts):
        with torch.no_grad():
            gt = clip_dynamics(x_gt[b], ctx)
        pred = clip_dynamics(x_pred[b], ctx, gate=gt["gate"], forces_from=gt if stats.act_forces == "truth" else None)
        if use_dyn:
            l_d.append(l_dyn(pred["tau"], gt["tau"], pred["wrench"], gt["wrench"], stats.tau_scale, stats.w_scale,
                             penalty=dyn_penalty, balance="groups"))  # type: ignore[arg-type]
        if use_act:
            c = contact_gt[b].to(torch.float64)
            alpha = activity_weight(gt["wrench"], c, ctx.mass, ctx.gravity, stats.activity_scale)
            ref = gt["actuation"] if stats.act_mode == "residual" else None
            split = {k: (v[0] if k == "loaded" else v) for k, v in _split(stats, {"gate": gt["gate"][None]},
                                                                          [ctx]).items()}
            l_a.append(l_act(pred["actuation"], stats.prior, c, alpha, reference=ref, **split))
    zero = x_pred.new_zeros((), dtype=torch.float64)
    return {"l_dyn": torch.stack(l_d).mean() if l_d else zero, "l_act": torch.stack(l_a).mean() if l_a else zero}


def dyn_group_shares(x_pred: torch.Tensor, x_gt: torch.Tensor, contexts: list[PhysicsContext],
                     stats: StatsLike, penalty: str = "charbonnier", balance: str = "groups") -> torch.Tensor:
    """(4,) share of each `losses.DYN_GROUPS` group in L_dyn of x_pred (B, T, D) against x_gt; sums to 1.
    penalty="squared", balance="sum" gives the shares of the paper-form loss with the same scales."""
    with torch.no_grad():
        p = batch_dynamics(x_pred, contexts, actuation=False)
        g = batch_dynamics(x_gt, contexts, actuation=False)
        terms = dyn_group_terms(p["tau"], g["tau"], p["wrench"], g["wrench"], stats.tau_scale, stats.w_scale,
                                penalty, balance)  # type: ignore[arg-type]
        per_group = terms.reshape(-1, terms.shape[-1]).mean(0)
        return per_group / per_group.sum()


def act_optimum_scores(x_gt: torch.Tensor, y: torch.Tensor, contexts: list[PhysicsContext], contact_gt: torch.Tensor,
                       stats: StatsLike) -> dict[str, float]:
    """L_act of the truth, of the input y and of the truth with its contact forces removed (a = tau), windows
    x_gt, y (B, T, D) with GT contact (B, T): where the prior puts its optimum (issue: truth < input and truth <
    truth without contact). The input's forces go through the GT gates, explaining the wrench `stats.act_forces`
    names, as `physics_terms` scores a prediction."""
    with torch.no_grad():
        gt = batch_dynamics(x_gt, contexts)
        inp = batch_dynamics(y, contexts, gate=gt["gate"], forces_from=gt if stats.act_forces == "truth" else None)
        c = contact_gt.to(torch.float64)
        mass = torch.tensor([ctx.mass for ctx in contexts], dtype=torch.float64)
        gravity = torch.stack([ctx.gravity for ctx in contexts])[:, None]
        alpha = activity_weight(gt["wrench"], c, mass, gravity, stats.activity_scale)
        ref = gt["actuation"] if stats.act_mode == "residual" else None
        split = _split(stats, gt, contexts)
        score = lambda a: float(l_act(a, stats.prior, c, alpha, reference=ref, **split))  # noqa: E731
        return {"truth": score(gt["actuation"]), "input": score(inp["actuation"]),
                "truth_without_contact": score(gt["tau"])}
