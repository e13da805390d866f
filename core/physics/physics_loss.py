"""The physics terms of the training loss: L_dyn and L_act of DynamicHOI (paper Eq. ldyn, lact) on state tensors.

Glossary: B clips in a batch, T frames, D = 108 state dims (see `dhoi_bench.core.state`), K = 6 anchors,
P object surface samples.

Per clip, a `PhysicsContext` holds everything that does not change during training: the articulated hand of
the clip's betas with gravity in the clip's frame, the object's mass, centre of mass, inertia and surface
samples, and the frame rate. `clip_dynamics` turns a state trajectory into hand generalized forces
tau (T, 51), object wrench w (T, 6) and active actuation a (T, 51) = tau + J_c^T f, where f are the contact
forces that explain w through the gated anchors (`dhoi_bench.core.physics.contact`). `PhysicsStats` holds the
per-coordinate scales of tau and w (their GT standard deviation over the training set) and the actuation prior
fitted on GT training actuation; `physics_terms` evaluates both losses for a batch. The loop over clips is
over B only; everything inside is vectorised over frames.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dhoi_bench.core.physics.contact import (active_actuation, anchor_surface_query, contact_gate, grasp_map,
                                     infer_contact_forces, pose_points)
from dhoi_bench.core.physics.dynamics import HandDynamics
from dhoi_bench.core.files import read_npz
from dhoi_bench.core.errors import FormatError, MissingFileError
from dhoi_bench.core.physics.kinematics import finite_differences, generalized_coordinates
from dhoi_bench.core.physics.losses import activity_weight, coordinate_scale, l_act, l_dyn
from dhoi_bench.core.physics.object_dynamics import mass_properties, object_wrench
from dhoi_bench.core.physics.prior import ActuationPrior, PriorConfig, fit_prior
from dhoi_bench.core.state import state_to_rotations
from dhoi_bench.core.trajectory import atomic_write_bytes

CONTACT_THRESHOLD_M = 0.01  # an anchor closer than this to the object surface may push on it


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


def clip_dynamics(x: torch.Tensor, ctx: PhysicsContext) -> dict[str, torch.Tensor]:
    """tau (T, 51) [N, N m], wrench (T, 6), actuation (T, 51), gate (T, K) of one clip's state x (T, D)."""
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
    gate = contact_gate(query.distance, CONTACT_THRESHOLD_M)
    com = pose_points(ctx.com_body[None], obj_R, obj_t)[..., 0, :]
    f = infer_contact_forces(grasp_map(anchors, com), w, gate, query.normal)
    return {"tau": tau, "wrench": w, "actuation": active_actuation(tau, J_c, f), "gate": gate}


def geometric_contact(x: torch.Tensor, ctx: PhysicsContext, min_anchors: int = 2) -> torch.Tensor:
    """(T,) bool ground-truth contact from geometry, for datasets without contact labels (DexYCB, HO3D):
    at least `min_anchors` anchors within CONTACT_THRESHOLD_M of the object surface."""
    with torch.no_grad():
        return clip_dynamics(x, ctx)["gate"].sum(-1) >= min_anchors


@dataclass(frozen=True)
class PhysicsStats:
    """Training-set statistics: scales of tau (51,) and wrench (6,), and the fitted actuation prior."""

    tau_scale: torch.Tensor
    w_scale: torch.Tensor
    prior: ActuationPrior

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        prior_path = path.with_suffix(".prior.npz")
        self.prior.save(prior_path)
        arrays = {"tau_scale": self.tau_scale.numpy(), "w_scale": self.w_scale.numpy()}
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
        except (KeyError, ValueError, OSError) as exc:
            raise FormatError(f"{path}: malformed physics statistics ({exc})") from exc
        return cls(tau, w, ActuationPrior.load(path.with_suffix(".prior.npz")))


def fit_physics_stats(states: list[torch.Tensor], contexts: list[PhysicsContext], contacts: list[torch.Tensor],
                      prior_config: PriorConfig = PriorConfig()) -> PhysicsStats:
    """Scales and actuation prior from GT training clips (actuation samples from contact frames only)."""
    taus, ws, acts = [], [], []
    with torch.no_grad():
        for x, ctx, c in zip(states, contexts, contacts):
            out = clip_dynamics(x, ctx)
            taus.append(out["tau"])
            ws.append(out["wrench"])
            acts.append(out["actuation"][c.bool()])
    tau_scale = coordinate_scale(torch.cat(taus))
    w_scale = coordinate_scale(torch.cat(ws))
    samples = torch.cat(acts) if sum(len(a) for a in acts) > 10 else torch.cat(taus)
    return PhysicsStats(tau_scale, w_scale, fit_prior(samples.numpy(), prior_config))


def physics_terms(x_pred: torch.Tensor, x_gt: torch.Tensor, contexts: list[PhysicsContext], contact_gt: torch.Tensor,
                  stats: PhysicsStats, use_dyn: bool = True, use_act: bool = True,
                  gt_dynamics: list[dict[str, torch.Tensor]] | None = None) -> dict[str, torch.Tensor]:
    """L_dyn and L_act averaged over the batch. x_pred, x_gt (B, T, D); contact_gt (B, T) bool.
    `gt_dynamics`: `clip_dynamics` of each x_gt[b] computed before (a training window's GT never changes, see
    `dhoi_bench.core.model.train.make_physics_fn`); None = computed here."""
    l_d, l_a = [], []
    for b, ctx in enumerate(contexts):
        pred = clip_dynamics(x_pred[b], ctx)
        if gt_dynamics is not None:
            gt = gt_dynamics[b]
        else:
            with torch.no_grad():
                gt = clip_dynamics(x_gt[b], ctx)
        if use_dyn:
            l_d.append(l_dyn(pred["tau"], gt["tau"], pred["wrench"], gt["wrench"], stats.tau_scale, stats.w_scale))
        if use_act:
            c = contact_gt[b].to(torch.float64)
            alpha = activity_weight(gt["wrench"], c, ctx.mass, ctx.gravity, stats.w_scale)
            l_a.append(l_act(pred["actuation"], stats.prior, c, alpha))
    zero = x_pred.new_zeros((), dtype=torch.float64)
    return {"l_dyn": torch.stack(l_d).mean() if l_d else zero, "l_act": torch.stack(l_a).mean() if l_a else zero}
