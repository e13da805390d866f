"""Grasp synthesis of the built-in HOI world: an approximate signed distance to the object (`SurfaceSDF`), a
posable MANO hand (`HandPoser`), and the grasp search that closes each finger until it touches the object or the
table (`close_fingers`, `fit_grasp`). Used by `dhoi_bench.core.world.synth` to build sequences.

Glossary: V hand vertices, J = 16 MANO joints. World frame: table top at z = 0, z up, metres.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dhoi_bench.core.hand.anchors import FINGER_JOINTS, anchor_vertex_ids, palm_frame

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
# Flexion [rad] of (proximal, middle, distal) joints at flex = 1.
_MAX_FLEX = {"thumb": (0.45, 0.7, 1.1), "index": (1.4, 1.65, 1.15), "middle": (1.4, 1.65, 1.15),
             "ring": (1.4, 1.65, 1.15), "little": (1.4, 1.65, 1.15)}
OPEN_FLEX = 0.12
CONTACT_STOP_M = 0.002   # a finger stops closing when any of its vertices is this close to object or table
CONTACT_GATE_M = 0.005   # an anchor this close to the object surface counts as touching
THUMB_OPPOSITION = 1.2   # [rad] thumb swing of the across-the-thin-side grasp
MAX_OPPOSITION_COS = -0.5   # a side grasp's thumb and fingers press from opposite sides at least this much
FLAT_HEIGHT_M = 0.05   # objects lower than this get the flat pinch (a top grasp with the thumb opposed)
ELONGATED_ASPECT = 1.4   # footprints longer than this over their width get the across-the-thin-side grasp


class SurfaceSDF:
    """Approximate signed distance [m] to a watertight mesh: nearest dense surface sample, sign from its normal."""

    def __init__(self, mesh, n: int = 30000, seed: int = 0) -> None:
        import trimesh

        pts, fid = trimesh.sample.sample_surface_even(mesh, n, seed=seed) if hasattr(trimesh.sample, "sample_surface_even") else (None, None)
        if pts is None or len(pts) < n // 2:
            pts, fid = trimesh.sample.sample_surface(mesh, n, seed=seed)
        self.points = np.asarray(pts)
        self.normals = np.asarray(mesh.face_normals)[fid]
        self.centre_of_mass = np.asarray(mesh.center_mass, dtype=np.float64)
        # The same exact nearest neighbours (hence distances and signs) as scipy's default tree; this layout
        # answers these queries (hand vertices cm away from a densely sampled surface) about 2x faster.
        self.tree = cKDTree(self.points, leafsize=32, balanced_tree=False, compact_nodes=False)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """x (..., 3) in the mesh frame -> signed distance (...,), negative inside."""
        d, i = self.tree.query(x.reshape(-1, 3))
        sign = np.sign(((x.reshape(-1, 3) - self.points[i]) * self.normals[i]).sum(-1))
        sign[sign == 0] = 1.0
        return (d * sign).reshape(x.shape[:-1])


class HandPoser:
    """Poses one subject's hand from (global rotation, palm-centre position, per-finger flexion)."""

    def __init__(self, layer, betas: np.ndarray, side: str) -> None:
        self.layer, self.side = layer, side
        self.betas = torch.as_tensor(betas, dtype=torch.float64)
        model = layer.model
        self.rest_joints = layer.rest_joints(self.betas).detach().numpy()          # (16, 3)
        rest_verts = layer.shaped_verts(self.betas).detach().numpy()              # (V, 3)
        self.anchor_ids = anchor_vertex_ids(model)
        self.palm_rest = rest_verts[self.anchor_ids[-1]]
        _, self.rest_axes = palm_frame(self.rest_joints, side)
        n_rest = self.rest_axes[:, 1]
        tips = rest_verts[self.anchor_ids[:5]]
        self.bones = np.zeros((16, 3))          # rest direction of the bone each finger joint moves
        for f, tip in zip(FINGERS, tips):
            chain = FINGER_JOINTS[f]
            children = [self.rest_joints[c] for c in chain[1:]] + [tip]
            for j, child in zip(chain, children):
                self.bones[j] = child - self.rest_joints[j]
        self.axes = self._flex_axes(list(range(16)), n_rest)
        dominant = np.asarray(model.weights).argmax(axis=1)
        # The thumb's first link is the thenar part of the palm: it touches whenever the palm does, so only the
        # thumb's two distal links decide when the thumb stops closing.
        moving = {f: FINGER_JOINTS[f][1:] if f == "thumb" else FINGER_JOINTS[f] for f in FINGERS}
        self.finger_verts = {f: np.flatnonzero(np.isin(dominant, moving[f])) for f in FINGERS}
        self.thumb_opposition = 0.0

    def _flex_axes(self, joints: list[int], towards: np.ndarray) -> np.ndarray:
        """(16, 3) unit flexion axes: joint j's bone turns towards `towards` (rest frame); zero elsewhere."""
        axes = np.zeros((16, 3)) if not hasattr(self, "axes") else self.axes.copy()
        for j in joints:
            if np.any(self.bones[j]):
                a = np.cross(self.bones[j], towards)
                axes[j] = a / np.linalg.norm(a)
        return axes

    def opposed(self, angle: float) -> "HandPoser":
        """This hand with the thumb opposed: its base swung by `angle` [rad] about the palm's across axis
        (u x n), turning the thumb from the palm plane towards the palm normal, and its joints flexing towards the
        fingertips' side (the palm's u in the swung frame) instead of the palm normal, so the closing thumb
        presses the object from the side opposite the fingers."""
        out = copy.copy(self)
        out.thumb_opposition = float(angle)
        if angle:
            u, n = self.rest_axes[:, 0], self.rest_axes[:, 1]
            out.axes = self._flex_axes(list(FINGER_JOINTS["thumb"]), np.cos(angle) * u - np.sin(angle) * n)
        return out

    def local_rotations(self, flex: np.ndarray) -> np.ndarray:
        """flex (N, 5) or (N, 5, 3) in [0, 1] -> local rotations of joints 1..15 (N, 15, 3) axis-angle.

        flex[:, k] is finger k (T, I, M, R, L); a third axis gives (proximal, middle, distal) joints separately.
        """
        flex = np.broadcast_to(flex[..., None], flex.shape + (3,)) if flex.ndim == 2 else flex
        out = np.zeros((flex.shape[0], 16, 3))
        for k, f in enumerate(FINGERS):
            for m, (j, angle) in enumerate(zip(FINGER_JOINTS[f], _MAX_FLEX[f])):
                out[:, j] = flex[:, k, m:m + 1] * angle * self.axes[j]
        if self.thumb_opposition:
            base = FINGER_JOINTS["thumb"][0]
            swing = Rotation.from_rotvec(self.thumb_opposition * self.rest_axes[:, 2])
            out[:, base] = (swing * Rotation.from_rotvec(out[:, base])).as_rotvec()
        return out[:, 1:]

    def global_rotation(self, axes_world: np.ndarray) -> np.ndarray:
        """Global orientation R_g (3, 3) mapping the rest palm frame (u, n, u x n) onto axes_world columns."""
        return axes_world @ self.rest_axes.T

    def forward(self, R_g: np.ndarray, palm_pos: np.ndarray, flex: np.ndarray):
        """Pose N frames: R_g (N, 3, 3), palm-centre target (N, 3) [m], flex (N, 5) or (N, 5, 3).

        Returns verts (N, V, 3), joints16 (N, 16, 3), mano_pose (N, 48), trans (N, 3).
        """
        n = R_g.shape[0]
        local = self.local_rotations(flex)
        pose = np.concatenate([Rotation.from_matrix(R_g).as_rotvec(), local.reshape(n, 45)], axis=1)
        # The palm vertex lives on the wrist link: x = R_g (x_rest - J0) + J0 + trans.
        j0 = self.rest_joints[0]
        trans = palm_pos - (np.einsum("nij,j->ni", R_g, self.palm_rest - j0) + j0)
        out = self._mano(pose, trans)
        return out.verts.numpy(), out.joints16.numpy(), pose, trans

    def translator(self, R_g: np.ndarray, flex: np.ndarray):
        """palm_pos (3,) -> verts (V, 3) of the hand with a fixed rotation R_g (3, 3) and flexion flex (1, 5),
        equal bit for bit to `forward(R_g[None], palm_pos[None], flex)[0][0]`.

        The layer adds `trans` to the skinned vertices last, so the hand is skinned once (trans = 0) and each call
        only adds its translation; the first call checks this against the layer, and if it does not hold (another
        hand layer), every call runs the layer.
        """
        local = self.local_rotations(flex)
        pose = np.concatenate([Rotation.from_matrix(R_g[None]).as_rotvec(), local.reshape(1, 45)], axis=1)
        skinned = self._mano(pose, np.zeros((1, 3))).verts.numpy()[0]            # (V, 3)
        j0 = self.rest_joints[0]
        exact: list[bool] = []

        def verts_at(palm_pos: np.ndarray) -> np.ndarray:
            if exact and exact[0]:
                trans = palm_pos[None] - (np.einsum("nij,j->ni", R_g[None], self.palm_rest - j0) + j0)  # as forward
                return skinned + trans
            ref = self.forward(R_g[None], palm_pos[None], flex)[0][0]
            if not exact:
                trans = palm_pos[None] - (np.einsum("nij,j->ni", R_g[None], self.palm_rest - j0) + j0)
                exact.append(bool(np.array_equal(ref, skinned + trans)))
            return ref
        return verts_at

    def _mano(self, pose: np.ndarray, trans: np.ndarray):
        n = pose.shape[0]
        with torch.no_grad():
            return self.layer(torch.as_tensor(pose[:, :3]), torch.as_tensor(pose[:, 3:]),
                              self.betas.expand(n, 10), torch.as_tensor(trans))


@dataclass(frozen=True)
class Grasp:
    R_g: np.ndarray        # (3, 3)
    palm_pos: np.ndarray   # (3,) world
    flex: np.ndarray       # (5, 3) joint flex fractions
    approach: np.ndarray   # (3,) unit palm normal in the world (towards the object)
    touching: np.ndarray   # (6,) bool, anchors within CONTACT_GATE_M of the object
    grasp_type: str
    thumb_opposition: float = 0.0   # [rad], see `HandPoser.opposed`


def _to_object(T_world_obj: np.ndarray, x_world: np.ndarray) -> np.ndarray:
    """World points (..., 3) -> the object frame (..., 3)."""
    R, t = T_world_obj[:3, :3], T_world_obj[:3, 3]
    return (x_world - t) @ R


def _signed(sdf: SurfaceSDF, T_world_obj: np.ndarray, x_world: np.ndarray) -> np.ndarray:
    return sdf(_to_object(T_world_obj, x_world))


def _surface_along(sdf, T_world_obj, origin, direction, max_dist=0.6, step=0.001):
    """First point along a ray from `origin` whose signed distance is <= 0 (None if the ray misses)."""
    s = np.arange(0.0, max_dist, step)
    pts = origin + s[:, None] * direction
    local = _to_object(T_world_obj, pts)
    for start in range(0, len(pts), 64):       # near to far, stopping at the first hit (the same point)
        hit = np.flatnonzero(sdf(local[start:start + 64]) <= 0)
        if hit.size:
            return pts[start + hit[0]]
    return None


def _penetrates(sdf, T_world_obj, verts: np.ndarray, limit: float, probe: np.ndarray) -> np.ndarray:
    """Ids of the vertices (V, 3) [m] whose distance to object-or-table is <= limit (empty: none penetrates).

    Decides from the table, then from the `probe` vertices (those that penetrated last time) before querying
    every vertex, so a failing pose usually costs no full query; a non-empty answer may list only some of them.
    """
    below = np.flatnonzero(verts[:, 2] <= limit)
    if below.size:
        return below
    local = _to_object(T_world_obj, verts)
    if probe.size:
        bad = probe[sdf(local[probe]) <= limit]
        if bad.size:
            return bad
    return np.flatnonzero(sdf(local) <= limit)


def _first_stop(poser, sdf, T_world_obj, R_g, palm, fractions, stop_fn, levels, iters):
    """Per finger, the largest level before `stop_fn` first fires, by a sweep then bisection.

    fractions(level (5,)) -> (5, 3) joint flex fractions; stop_fn(k, d (n_k,), tip_d) -> bool for finger k, where
    d is the signed distance of finger k's vertices (`poser.finger_verts`) to object-or-table and tip_d its tip's
    distance to the object. The hand is posed for all levels of a sweep at once, but the distances (nearest-neighbour
    queries, the cost of the grasp search) are only computed where the answer can change the result: a finger's
    sweep levels up to its first stop, and the bisection steps of fingers whose interval is not already empty.
    The result is the same as evaluating every finger at every level.
    """
    finger_ids = [poser.finger_verts[f] for f in FINGERS]
    tip_ids = poser.anchor_ids[:5]

    def pose(lv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:   # lv (L, 5) -> object-frame verts (L, V, 3), z (L, V)
        fl = np.stack([fractions(x) for x in lv])
        n = len(lv)
        verts, *_ = poser.forward(np.repeat(R_g[None], n, 0), np.repeat(palm[None], n, 0), fl)
        return _to_object(T_world_obj, verts), verts[..., 2]

    def fires(local: np.ndarray, z: np.ndarray, fingers: list[int]) -> dict[int, bool]:  # one level: (V, 3), (V,)
        sel = np.concatenate([finger_ids[k] for k in fingers] + [tip_ids[fingers]])
        d_obj = sdf(local[sel])
        out, at = {}, 0
        for j, k in enumerate(fingers):
            ids = finger_ids[k]
            d = np.minimum(d_obj[at:at + len(ids)], z[ids])
            out[k] = bool(stop_fn(k, d, d_obj[len(sel) - len(fingers) + j]))
            at += len(ids)
        return out

    local, z = pose(np.repeat(levels[:, None], 5, 1))
    first = np.full(5, -1)
    pending = list(range(5))
    for i in range(len(levels)):
        fired = fires(local[i], z[i], pending)
        for k in [k for k in pending if fired[k]]:
            first[k] = i
            pending.remove(k)
        if not pending:
            break
    lo, hi = np.full(5, levels[-1]), np.full(5, levels[-1])
    for k in range(5):
        if first[k] >= 0:
            lo[k] = hi[k] = levels[0]
            if first[k] > 0:
                lo[k], hi[k] = levels[first[k] - 1], levels[first[k]]
    for _ in range(iters):
        mid = (lo + hi) / 2
        open_ = [k for k in range(5) if lo[k] != hi[k]]   # an empty interval stays put whatever fires
        if not open_:
            break
        local, z = pose(mid[None])
        fired = fires(local[0], z[0], open_)
        hit = np.array([fired.get(k, False) for k in range(5)])
        hi, lo = np.where(hit, mid, hi), np.where(hit, lo, mid)
    return lo


def close_fingers(poser: HandPoser, sdf: SurfaceSDF, T_world_obj: np.ndarray, R_g: np.ndarray,
                  palm: np.ndarray) -> np.ndarray:
    """Two-stage closure -> flex fractions (5, 3).

    Stage 1 flexes all joints of a finger together until any of its vertices is within CONTACT_STOP_M of the
    object or the table. Stage 2 keeps the proximal joint and curls the two distal joints further until the
    fingertip touches the object (CONTACT_STOP_M) or the finger would penetrate by more than 1.5 mm.
    """
    def stage1(k, d, tip_d):
        return d.min() <= CONTACT_STOP_M

    f1 = _first_stop(poser, sdf, T_world_obj, R_g, palm, lambda x: np.repeat(x[:, None], 3, 1), stage1,
                     np.linspace(OPEN_FLEX, 1.0, 23), 6)

    def stage2(k, d, tip_d):
        return tip_d <= CONTACT_STOP_M or d.min() < -0.0015

    def curl(g):
        return np.stack([f1, np.minimum(f1 + g, 1.0), np.minimum(f1 + g, 1.0)], axis=1)

    g = _first_stop(poser, sdf, T_world_obj, R_g, palm, curl, stage2, np.linspace(0.0, 0.8, 17), 5)
    return curl(g)


def footprint(sdf: SurfaceSDF, T_world_obj: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The object's footprint on the table: long horizontal axis in the world (2,), aspect ratio (>= 1, std along
    the long axis over std across it, of the surface samples) and width across the long axis [m]."""
    xy = (sdf.points @ T_world_obj[:3, :3].T)[:, :2]
    xy = xy - xy.mean(0)
    evals, evecs = np.linalg.eigh(xy.T @ xy / len(xy))
    return evecs[:, 1], float(np.sqrt(evals[1] / max(evals[0], 1e-12))), float(np.ptp(xy @ evecs[:, 0]))


def opposition(sdf: SurfaceSDF, T_world_obj: np.ndarray, tips_world: np.ndarray, touching: np.ndarray) -> float:
    """Cosine between the surface normal at the thumb tip and the mean normal at the touching finger tips.

    tips_world (5, 3) [m] (T, I, M, R, L), touching (5,) bool; -1 = thumb and fingers press from opposite sides,
    +1 = all on one face; +1 when the thumb or every finger is off the surface.
    """
    if not touching[0] or not touching[1:].any():
        return 1.0
    _, idx = sdf.tree.query(_to_object(T_world_obj, tips_world))
    normals = sdf.normals[idx]
    fingers = normals[1:][touching[1:]].mean(0)
    return float(normals[0] @ fingers / max(np.linalg.norm(fingers), 1e-12))


def fit_grasp(poser: HandPoser, sdf: SurfaceSDF, T_world_obj: np.ndarray, extent: np.ndarray,
              rng: np.random.Generator, grasp_type: str) -> Grasp | None:
    """Place the palm against the object and close each finger until it touches; None if the grasp is poor."""
    centre = T_world_obj[:3, 3] + T_world_obj[:3, :3] @ np.zeros(3)
    height = extent[2]
    yaw = rng.uniform(-np.pi, np.pi)
    if grasp_type == "top":
        # Palm down, fingers pitched down by up to ~45 degrees so that low objects are reached before the table.
        pitch = rng.uniform(0.5, 1.3) if height < 0.03 else (rng.uniform(0.0, 0.8) if height < 0.06 else rng.uniform(0.0, 0.3))
        aim_xy = centre[:2]
        if height < FLAT_HEIGHT_M:
            # A flat object is pinched across its long axis over its centre of mass: fingers curl round the far
            # side, the opposed thumb presses the near side.
            axis, _, _ = footprint(sdf, T_world_obj)
            yaw = np.arctan2(axis[1], axis[0]) + np.pi / 2 + rng.choice([0.0, np.pi]) + rng.uniform(-0.15, 0.15)
            poser = poser.opposed(THUMB_OPPOSITION)
            aim_xy = (T_world_obj[:3, :3] @ sdf.centre_of_mass + T_world_obj[:3, 3])[:2]
        fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        u_w = np.cos(pitch) * fwd + np.sin(pitch) * np.array([0.0, 0.0, -1.0])
        n_w = -np.sin(pitch) * fwd + np.cos(pitch) * np.array([0.0, 0.0, -1.0])
        aim = np.array([aim_xy[0], aim_xy[1], 0.6 * height]) + rng.uniform(-0.01, 0.01, 3) * [1, 1, 0]
        origin = aim - 0.3 * n_w
    else:
        # The fingers wrap round the object one way, the opposed thumb the other way; an elongated footprint is
        # held across its thin side (palm on a narrow face, fingers on one broad face, thumb on the other: a palm
        # on a broad face puts them all on the same face). Tall objects are held at or below their centre.
        axis, aspect, width = footprint(sdf, T_world_obj)
        if aspect > ELONGATED_ASPECT:
            yaw = np.arctan2(axis[1], axis[0]) + rng.choice([0.0, np.pi]) + rng.uniform(-0.15, 0.15)
        else:
            width = 2.0 * float(np.max(np.linalg.norm((sdf.points @ T_world_obj[:3, :3].T)[:, :2], axis=1)))
        # the object's centre this far ahead of the palm centre (towards the fingertips) lets the thumb clear the
        # near side of a thick object
        ahead = rng.uniform(max(0.0, width / 2 - 0.02), max(0.0, width / 2 - 0.005))
        poser = poser.opposed(THUMB_OPPOSITION)
        n_w = -np.array([np.cos(yaw), np.sin(yaw), 0.0])
        across = np.array([0.0, 0.0, 1.0])
        r_w = across if poser.side == "right" else -across
        u_w = np.cross(n_w, r_w)
        tilt = Rotation.from_rotvec(n_w * rng.uniform(-0.35, 0.35)).as_matrix()
        u_w = tilt @ u_w
        z = float(np.clip(rng.uniform(0.3, 0.5) * height, 0.055, max(0.055, height - 0.02)))
        origin = np.array([centre[0], centre[1], z]) - ahead * u_w - 0.3 * n_w
    axes = np.stack([u_w, n_w, np.cross(u_w, n_w)], axis=1)
    R_g = poser.global_rotation(axes)
    hit = _surface_along(sdf, T_world_obj, origin, n_w)
    if hit is None:
        return None
    palm = hit - 0.004 * n_w
    # Slide the palm back out until the open hand does not penetrate object or table.
    open_hand_at = poser.translator(R_g, np.full((1, 5), OPEN_FLEX))
    probe = np.zeros(0, dtype=np.int64)
    for _ in range(40):
        probe = _penetrates(sdf, T_world_obj, open_hand_at(palm), -0.001, probe)
        if probe.size == 0:
            break
        palm = palm - 0.002 * n_w
    else:
        return None
    flex = close_fingers(poser, sdf, T_world_obj, R_g, palm)
    verts, *_ = poser.forward(R_g[None], palm[None], flex[None])
    if verts[0, :, 2].min() < -0.004:
        return None
    d_obj = _signed(sdf, T_world_obj, verts[0])
    touching = d_obj[poser.anchor_ids] <= CONTACT_GATE_M
    if d_obj.min() < -0.004:
        return None
    if touching.sum() < 2 or not touching[:5].any():
        return None
    if poser.thumb_opposition and (touching[1:5].sum() < 2
                                 or opposition(sdf, T_world_obj, verts[0, poser.anchor_ids[:5]], touching[:5]) > MAX_OPPOSITION_COS):
        return None
    return Grasp(R_g, palm, flex, n_w, touching, grasp_type, poser.thumb_opposition)
