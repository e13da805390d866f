"""Articulated rigid-body inverse dynamics of the hand (16 links, 51 generalized coordinates), in torch.

Glossary: `...` leading batch dims (e.g. B, T); N = all leading dims flattened; L links at one tree depth;
K points; V vertices; F faces.

Model (the paper's Eq. `id`, `tau = M(q) qdd + C(q, qd) qd + g(q)`):
- 16 links in MANO order and tree (`MANO_PARENTS`). Link j's frame sits at joint j; rest frames are
  world-aligned, so `J_rest (16, 3)` [m] fixes the whole kinematic tree.
- Generalized coordinates `q (..., 51)` = [t (3): slides along world x, y, z; then for each joint j,
  `q[3+3j : 6+3j]` = Euler ZXY (a, b, c) [rad], R_j = Rz(a) Rx(b) Ry(c)]. Joint 0's rotation is the global
  orientation about J0. World transform of link j = T_parent * translate(J_j - J_parent) * R_j; the root is at
  t + J0 with rotation R_0 (the manopth/smplx translation convention: wrist = J0 + trans).
- Equivalent MuJoCo model (`HandDynamics.to_mjcf`): root body with slides x, y, z and hinges z, x, y at J0; every
  other link a body at J_j - J_parent with hinges z, x, y. MuJoCo applies hinges of one body in declaration
  order, so its qpos of the three hinges equals (a, b, c) above. Its `qfrc_inverse` is our `tau`.
- `tau (..., 51)`: [force on the root [N] in world axes, then torques [N m] about each hinge axis].

Fast path: the recursive Newton-Euler algorithm (RNEA) walks the tree by depth with all links of one depth
batched (for MANO: root, then 5 fingers x 3 levels), and every rotation is an elementary rotation about a
coordinate axis written out component-wise on (L, N) tensors -- no batched 3x3 matmul, no cross-product kernel.
`HandDynamics.enable_compile()` wraps that kernel with `torch.compile` (inductor fuses it into a few loops);
when compilation fails (no C++ compiler, unsupported platform) it falls back to the eager kernel with a warning.
Measured (benchmarks/bench_dynamics.py, leaderboards/perf_dynamics.md): on 2 loaded cores prefer
`torch.set_num_threads(1)`; 2 intra-op threads on a busy machine made the eager backward several times slower.
"""
from __future__ import annotations

import warnings
from typing import Callable, Sequence

import numpy as np
import torch

from dhoi_bench.core.errors import NotAvailableError, ShapeError, ValidationError, check_shape
from dhoi_bench.core.physics.kinematics import forward_kinematics, point_jacobian, point_positions

__all__ = ["HandDynamics", "MANO_PARENTS", "NQ", "DEFAULT_GRAVITY", "DEFAULT_DENSITY", "rnea_kernel",
           "mesh_part_mass_properties", "part_surfaces"]

MANO_PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
NQ = 51
DEFAULT_GRAVITY: tuple[float, float, float] = (0.0, 0.0, -9.81)
DEFAULT_DENSITY = 1100.0  # kg/m^3, soft tissue + bone (the related work uses 1000-1100)
# leaf link of each finger in anchor order T, I, M, R, L (MANO order: 1-3 index, 4-6 middle, 7-9 little,
# 10-12 ring, 13-15 thumb)
_TIP_LINKS = (15, 3, 6, 12, 9)
_MCP_LINKS = (1, 4, 7, 10)

# ---------------------------------------------------------------- component-wise 3-vector algebra
def _rz_t(c, s, v):  # Rz(a)^T v
    return (c * v[0] + s * v[1], c * v[1] - s * v[0], v[2])


def _rx_t(c, s, v):  # Rx(b)^T v
    return (v[0], c * v[1] + s * v[2], c * v[2] - s * v[1])


def _ry_t(c, s, v):  # Ry(c)^T v
    return (c * v[0] - s * v[2], v[1], s * v[0] + c * v[2])


def _rz(c, s, v):
    return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])


def _rx(c, s, v):
    return (v[0], c * v[1] - s * v[2], s * v[1] + c * v[2])


def _ry(c, s, v):
    return (c * v[0] + s * v[2], v[1], c * v[2] - s * v[0])


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def _gather(v, spec):
    """Parent values (Lp, N) -> one row per child, by a static gather spec."""
    kind, idx = spec
    if kind == "same":
        return v
    if kind == "bcast":  # one parent for all children
        return tuple(x[idx:idx + 1] for x in v)
    return tuple(x.index_select(0, idx) for x in v)


def _scatter(v, spec, n_parent):
    kind, idx = spec
    if kind == "same":
        return v
    if kind == "bcast":
        s = tuple(x.sum(0, keepdim=True) for x in v)
        if n_parent == 1:
            return s
        z = torch.zeros_like(v[0][:1]).expand(n_parent, -1)
        return tuple(torch.cat([z[:idx], si, z[idx + 1:]], 0) for si in s)
    z = torch.zeros((n_parent, v[0].shape[1]), dtype=v[0].dtype, device=v[0].device)
    return tuple(z.index_add(0, idx, x) for x in v)


# ---------------------------------------------------------------- the RNEA kernel
def rnea_kernel(levels: Sequence[tuple[int, int]], gather: Sequence, q: torch.Tensor, qd: torch.Tensor,
                qdd: torch.Tensor, grav: torch.Tensor, order: torch.Tensor, inv_order: torch.Tensor,
                params: Sequence[torch.Tensor]) -> torch.Tensor:
    """Recursive Newton-Euler pass over N frames; pure function of its tensors.

    Args:
        levels: static (start, stop) rows of each tree depth in the depth-sorted link order.
        gather: static per-depth parent specs ("same"|"bcast"|"index", index) into the previous depth (None at 0).
        q, qd, qdd: (N, 51) generalized coordinates, velocities, accelerations.
        grav: (3,) gravity [m/s^2] in world axes.
        order: (16,) link ids sorted by depth; inv_order its inverse permutation.
        params: 13 tensors (16, 1) in depth order: mass, com (3) and inertia about com (xx, yy, zz, xy, xz, yz)
            in the link frame, offset J_j - J_parent (3).
    Returns:
        tau (N, 51).
    """
    n = q.shape[0]
    m, cx, cy, cz, ixx, iyy, izz, ixy, ixz, iyz, rx, ry, rz = params

    def angles(x):  # (N, 51) -> (3, 16, N) in depth order
        return x[:, 3:].reshape(n, 16, 3).index_select(1, order).permute(2, 1, 0).contiguous()

    e, ed, edd = angles(q), angles(qd), angles(qdd)
    sizes = [s1 - s0 for s0, s1 in levels]
    # per level, per hinge (z, x, y): (L, N) views made by split/unbind, whose backward is one cat/stack
    # (indexing the (3, 16, N) tensors per level would cost a full-size zero tensor per slice in backward)
    def per_level(x):
        return [lv.unbind(0) for lv in x.split(sizes, 1)]
    ce, se, ed, edd = per_level(torch.cos(e)), per_level(torch.sin(e)), per_level(ed), per_level(edd)
    trans_acc = qdd[:, :3].t().unbind(0)
    own_f, own_n, saved = [], [], []
    w = al = a = None
    for d, (s0, s1) in enumerate(levels):
        sl = slice(s0, s1)
        if d == 0:
            zero = torch.zeros_like(trans_acc[0]).unsqueeze(0)
            w = (zero, zero, zero)
            al = (zero, zero, zero)
            a = tuple((trans_acc[k] - grav[k]).unsqueeze(0) for k in range(3))
        else:
            wp, alp, ap = _gather(w, gather[d]), _gather(al, gather[d]), _gather(a, gather[d])
            r = (rx[sl], ry[sl], rz[sl])
            a = _add(ap, _add(_cross(alp, r), _cross(wp, _cross(wp, r))))
            w, al = wp, alp
        # hinge z (a)
        c, s, qdi, qddi = ce[d][0], se[d][0], ed[d][0], edd[d][0]
        w, al, a = _rz_t(c, s, w), _rz_t(c, s, al), _rz_t(c, s, a)
        w = (w[0], w[1], w[2] + qdi)
        al = (al[0] + w[1] * qdi, al[1] - w[0] * qdi, al[2] + qddi)
        # hinge x (b)
        c, s, qdi, qddi = ce[d][1], se[d][1], ed[d][1], edd[d][1]
        w, al, a = _rx_t(c, s, w), _rx_t(c, s, al), _rx_t(c, s, a)
        w = (w[0] + qdi, w[1], w[2])
        al = (al[0] + qddi, al[1] + w[2] * qdi, al[2] - w[1] * qdi)
        # hinge y (c)
        c, s, qdi, qddi = ce[d][2], se[d][2], ed[d][2], edd[d][2]
        w, al, a = _ry_t(c, s, w), _ry_t(c, s, al), _ry_t(c, s, a)
        w = (w[0], w[1] + qdi, w[2])
        al = (al[0] - w[2] * qdi, al[1] + qddi, al[2] + w[0] * qdi)
        # own wrench about the link origin, link frame
        com = (cx[sl], cy[sl], cz[sl])
        acom = _add(a, _add(_cross(al, com), _cross(w, _cross(w, com))))
        mm = m[sl]
        f = (mm * acom[0], mm * acom[1], mm * acom[2])
        i0, i1, i2, i3, i4, i5 = ixx[sl], iyy[sl], izz[sl], ixy[sl], ixz[sl], iyz[sl]
        ia = (i0 * al[0] + i3 * al[1] + i4 * al[2], i3 * al[0] + i1 * al[1] + i5 * al[2],
              i4 * al[0] + i5 * al[1] + i2 * al[2])
        iw = (i0 * w[0] + i3 * w[1] + i4 * w[2], i3 * w[0] + i1 * w[1] + i5 * w[2],
              i4 * w[0] + i5 * w[1] + i2 * w[2])
        own_f.append(f)
        own_n.append(_add(_add(ia, _cross(w, iw)), _cross(com, f)))
    # backward pass, deepest level first
    child_f = child_n = None
    taus = [None] * len(levels)
    root_force = None
    for d in range(len(levels) - 1, -1, -1):
        s0, s1 = levels[d]
        sl = slice(s0, s1)
        fo, no = own_f[d], own_n[d]
        if child_f is not None:
            fo, no = _add(fo, child_f), _add(no, child_n)
        t_c = no[1]
        c, s = ce[d][2], se[d][2]
        fo, no = _ry(c, s, fo), _ry(c, s, no)
        t_b = no[0]
        c, s = ce[d][1], se[d][1]
        fo, no = _rx(c, s, fo), _rx(c, s, no)
        t_a = no[2]
        c, s = ce[d][0], se[d][0]
        fo, no = _rz(c, s, fo), _rz(c, s, no)
        taus[d] = torch.stack([t_a, t_b, t_c], 0)  # (3, L, N)
        if d == 0:
            root_force = torch.stack(fo, 0)[:, 0]  # (3, N)
        else:
            r = (rx[sl], ry[sl], rz[sl])
            np_ = _add(no, _cross(r, fo))
            n_par = levels[d - 1][1] - levels[d - 1][0]
            child_f = _scatter(fo, gather[d], n_par)
            child_n = _scatter(np_, gather[d], n_par)
    tau_links = torch.cat(taus, 1).index_select(1, inv_order).permute(2, 1, 0).reshape(n, 48)
    return torch.cat([root_force.t(), tau_links], 1)


# ---------------------------------------------------------------- mesh mass properties
def part_surfaces(verts: np.ndarray, faces: np.ndarray, part_of_face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of each part's surface patch plus caps that close it along the borders with other parts.

    For every directed edge (u, v) of a face of part k whose neighbouring face belongs to part l != k, part k gets
    the cap triangle (c_kl, v, u), c_kl = the mean of the vertices on the k-l border. Part l gets the same
    triangle with the opposite orientation, so all caps cancel in the sum over parts.

    Returns:
        tris (F + C, 3, 3) [m] triangle corners, part (F + C,) part of each triangle.
    """
    v, f = np.asarray(verts, np.float64), np.asarray(faces, np.int64)
    nv = len(v)
    u_, w_ = f.reshape(-1), np.roll(f, -1, 1).reshape(-1)  # directed edges (u -> w), 3 per face
    fid = np.repeat(np.arange(len(f)), 3)
    key = u_ * nv + w_
    srt = np.argsort(key)
    rev = w_ * nv + u_
    pos = np.clip(np.searchsorted(key[srt], rev), 0, len(key) - 1)
    found = key[srt][pos] == rev
    if not found.all():
        raise ValidationError(f"mesh is not closed: {int((~found).sum())} edges have no opposite edge")
    other = part_of_face[fid[srt[pos]]]
    mine = part_of_face[fid]
    border = other != mine
    bu, bw, bk, bl = u_[border], w_[border], mine[border], other[border]
    pair = np.minimum(bk, bl) * 100000 + np.maximum(bk, bl)
    centres = {}
    for p in np.unique(pair):
        sel = pair == p
        centres[p] = v[np.unique(np.concatenate([bu[sel], bw[sel]]))].mean(0)
    c = np.stack([centres[p] for p in pair]) if len(pair) else np.zeros((0, 3))
    caps = np.stack([c, v[bw], v[bu]], 1) if len(pair) else np.zeros((0, 3, 3))
    return np.concatenate([v[f], caps], 0), np.concatenate([part_of_face, bk])


def mesh_part_mass_properties(tris: np.ndarray, part: np.ndarray, n_parts: int, density: float,
                              reference: np.ndarray | None = None
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Volume, mass, centre of mass and inertia of parts bounded by oriented triangles, from signed tetrahedra.

    Every triangle spans a signed tetrahedron with one common reference point o (default: the corner mean).
    Because o is common, the parts add up exactly to the whole closed surface; each part is exact (independent of
    o) where its own triangles close up. Tetra moments: ∫ x x^T dV = V/20 (Σ v_i v_i^T + (Σ v_i)(Σ v_i)^T).

    Args:
        tris: (F, 3, 3) [m] triangle corners, outward (counter-clockwise) orientation; part: (F,) int in
            [0, n_parts); density [kg/m^3].
    Returns:
        volume (P,) [m^3], mass (P,) [kg], com (P, 3) [m], inertia about the com (P, 3, 3) [kg m^2].
    """
    t = np.asarray(tris, np.float64)
    o = t.reshape(-1, 3).mean(0) if reference is None else np.asarray(reference, np.float64)
    a, b, c = t[:, 0] - o, t[:, 1] - o, t[:, 2] - o
    vol = np.einsum("fi,fi->f", a, np.cross(b, c)) / 6.0
    s = a + b + c  # the 4th vertex (o) is at 0 in these coordinates
    first = vol[:, None] * s / 4.0
    cov = (vol / 20.0)[:, None, None] * (np.einsum("fi,fj->fij", a, a) + np.einsum("fi,fj->fij", b, b)
                                        + np.einsum("fi,fj->fij", c, c) + np.einsum("fi,fj->fij", s, s))
    pvol = np.bincount(part, vol, minlength=n_parts)
    pfirst = np.stack([np.bincount(part, first[:, k], minlength=n_parts) for k in range(3)], 1)
    pcov = np.zeros((n_parts, 3, 3))
    np.add.at(pcov, part, cov)
    if np.any(pvol <= 0):
        bad = np.nonzero(pvol <= 0)[0].tolist()
        raise ValidationError(f"mesh parts {bad} have non-positive signed volume {pvol[bad].tolist()}; is the mesh "
                              f"closed and outward-oriented, and does every part own faces?")
    com_rel = pfirst / pvol[:, None]
    mass = density * pvol
    eye = np.eye(3)
    i_o = density * (np.trace(pcov, axis1=1, axis2=2)[:, None, None] * eye - pcov)  # about o
    shift = mass[:, None, None] * (np.einsum("pi,pi->p", com_rel, com_rel)[:, None, None] * eye
                                   - np.einsum("pi,pj->pij", com_rel, com_rel))
    return pvol, mass, com_rel + o, i_o - shift


class HandDynamics:
    """Rigid-body model of the hand: holds the tree and the inertial tensors; the maths is in `rnea_kernel`.

    Attributes (float64 tensors): parents (16,) int, joints_rest (16, 3) [m], link_mass (16,) [kg],
    link_com (16, 3) [m] in the rest world frame, link_inertia (16, 3, 3) [kg m^2] about the com, gravity (3,).
    Treat them as read-only: the kernel parameters are cached per dtype/device on first use (build a new model
    to change them). Only the anchors are settable.
    """

    def __init__(self, parents: Sequence[int], joints_rest, link_mass, link_com, link_inertia,
                 gravity=DEFAULT_GRAVITY) -> None:
        par = [int(p) for p in parents]
        if len(par) != 16 or par[0] != -1 or any(not 0 <= par[j] < j for j in range(1, 16)):
            raise ValidationError(f"parents must have 16 entries, parents[0] = -1 and 0 <= parents[j] < j; got {par}")
        t = lambda x: torch.as_tensor(np.asarray(x, np.float64))  # noqa: E731
        self.parents = torch.tensor(par, dtype=torch.int64)
        self.joints_rest, self.link_mass, self.link_com = t(joints_rest), t(link_mass), t(link_com)
        self.link_inertia, self.gravity = t(link_inertia), t(gravity)
        check_shape("joints_rest", tuple(self.joints_rest.shape), (16, 3))
        check_shape("link_com", tuple(self.link_com.shape), (16, 3))
        check_shape("link_inertia", tuple(self.link_inertia.shape), (16, 3, 3))
        check_shape("gravity", tuple(self.gravity.shape), (3,))
        if self.joints_rest.ndim != 2 or self.link_mass.shape != (16,):
            raise ShapeError(f"joints_rest {tuple(self.joints_rest.shape)} / link_mass {tuple(self.link_mass.shape)}:"
                             f" expected (16, 3) and (16,)")
        if not torch.all(self.link_mass > 0):
            raise ValidationError(f"link_mass must be > 0, got {self.link_mass.tolist()}")
        if not torch.allclose(self.link_inertia, self.link_inertia.transpose(-1, -2), atol=1e-12):
            raise ValidationError("link_inertia must be symmetric")
        if not torch.all(torch.linalg.eigvalsh(self.link_inertia) > 0):
            raise ValidationError("link_inertia must be positive definite")
        self._build_levels()
        self._param_cache: dict = {}
        self._kernel: Callable = rnea_kernel
        self.compiled = False
        self._anchor_ids: torch.Tensor | None = None
        self._anchor_off: torch.Tensor | None = None
        if tuple(par) == MANO_PARENTS:
            J = self.joints_rest
            tips = [J[j] - J[par[j]] for j in _TIP_LINKS]  # one more bone length beyond the leaf joint
            palm = J[list(_MCP_LINKS)].mean(0) * 0.5 + J[0] * 0.5 - J[0]
            self._anchor_ids = torch.tensor(list(_TIP_LINKS) + [0])
            self._anchor_off = torch.stack(tips + [palm])

    # ------------------------------------------------------------ constructors
    @classmethod
    def from_arrays(cls, parents, joints_rest, link_mass, link_com, link_inertia,
                    gravity=DEFAULT_GRAVITY) -> "HandDynamics":
        """Model from explicit inertial arrays (shapes in the class docstring)."""
        return cls(parents, joints_rest, link_mass, link_com, link_inertia, gravity)

    @classmethod
    def from_mesh(cls, verts, faces, weights, joints_rest, density: float = DEFAULT_DENSITY,
                  gravity=DEFAULT_GRAVITY, parents: Sequence[int] = MANO_PARENTS) -> "HandDynamics":
        """Model from a closed rest-pose hand mesh segmented by skinning weights.

        Each vertex belongs to its dominant joint (argmax of its weights); a face belongs to the joint that owns
        the majority of its 3 vertices, or to its first vertex's joint when all three differ. The parts are open
        surface patches; `part_surfaces` closes each one with cap fans along its borders (opposite caps cancel)
        and `mesh_part_mass_properties` integrates signed tetrahedra to one common reference point with uniform
        `density` [kg/m^3]. Hence the parts add up exactly to the whole mesh's mass, com and inertia, and each
        part is a physical solid (exact where its caps close; approximate only at triple junctions). Fingertip anchors = the leaf part's vertex farthest along
        its bone; palm anchor = midway between J0 and the mean of the four MCP joints.

        Args: verts (V, 3) [m], faces (F, 3), weights (V, 16), joints_rest (16, 3) [m].
        """
        v = np.asarray(verts, np.float64)
        f = np.asarray(faces, np.int64)
        wts = np.asarray(weights, np.float64)
        check_shape("verts", v.shape, (None, 3))
        check_shape("faces", f.shape, (None, 3))
        check_shape("weights", wts.shape, (v.shape[0], 16))
        dom = wts.argmax(1)[f]  # (F, 3)
        part = np.where(dom[:, 1] == dom[:, 2], dom[:, 1], dom[:, 0])
        part = np.where(dom[:, 0] == dom[:, 1], dom[:, 0], part)
        tris, tri_part = part_surfaces(v, f, part)
        _, mass, com, inertia = mesh_part_mass_properties(tris, tri_part, 16, density)
        model = cls(parents, joints_rest, mass, com, inertia, gravity)
        if tuple(int(p) for p in parents) == MANO_PARENTS:
            J = np.asarray(joints_rest, np.float64)
            vdom = wts.argmax(1)
            offs = []
            for j in _TIP_LINKS:
                bone = J[j] - J[MANO_PARENTS[j]]
                ids = np.nonzero(vdom == j)[0]
                k = ids[np.argmax((v[ids] - J[j]) @ bone)] if len(ids) else None
                offs.append(v[k] - J[j] if k is not None else bone)
            offs.append(model._anchor_off[-1].numpy())
            model.anchor_offsets = np.stack(offs)
        return model

    @classmethod
    def from_mano(cls, layer, betas, density: float = DEFAULT_DENSITY, gravity=DEFAULT_GRAVITY) -> "HandDynamics":
        """Model of a MANO hand of shape `betas (10,)` from a `dhoi_bench.core.hand.mano.ManoLayer`.

        The contact anchors are the mesh vertices of `dhoi_bench.core.hand.anchors.anchor_vertex_ids` (the layer's tip
        convention plus the palm-centre vertex), each fixed to its dominant skinning joint's link.
        """
        from dhoi_bench.core.hand.anchors import anchor_links, anchor_vertex_ids

        with torch.no_grad():
            b = torch.as_tensor(betas, dtype=torch.float64).reshape(10)
            verts = layer.shaped_verts(b).double().cpu().numpy()
            joints = layer.rest_joints(b).double().cpu().numpy()
        mdl = layer.model
        model = cls.from_mesh(verts, mdl.faces, mdl.weights, joints, density, gravity, parents=mdl.parents)
        ids = anchor_vertex_ids(mdl, layer.tip_convention)
        links = anchor_links(mdl, ids)
        model.anchor_link_ids = links
        model.anchor_offsets = verts[ids] - joints[links]
        return model

    # ------------------------------------------------------------ structure
    def _build_levels(self) -> None:
        par = self.parents.tolist()
        depth = [0] * 16
        for j in range(1, 16):
            depth[j] = depth[par[j]] + 1
        order = sorted(range(16), key=lambda j: (depth[j], j))
        levels, gather, pos = [], [], {}
        for d in range(max(depth) + 1):
            ids = [j for j in order if depth[j] == d]
            levels.append((order.index(ids[0]), order.index(ids[-1]) + 1))
            for i, j in enumerate(ids):
                pos[j] = i
            if d == 0:
                gather.append(None)
                continue
            pidx = [pos[par[j]] for j in ids]
            n_prev = levels[d - 1][1] - levels[d - 1][0]
            if pidx == list(range(n_prev)) and len(ids) == n_prev:
                gather.append(("same", None))
            elif len(set(pidx)) == 1:
                gather.append(("bcast", pidx[0]))
            else:
                gather.append(("index", torch.tensor(pidx)))
        self._levels, self._gather = tuple(levels), tuple(gather)
        self._order = torch.tensor(order)
        self._inv_order = torch.argsort(self._order)

    def _params(self, dtype: torch.dtype, device) -> tuple:
        key = (dtype, str(device))
        if key not in self._param_cache:
            o = self._order
            J, par = self.joints_rest, self.parents
            r = J - torch.where(par[:, None] >= 0, J[par.clamp(min=0)], J)  # root offset unused
            com = self.link_com - J
            I = self.link_inertia
            cols = [self.link_mass, com[:, 0], com[:, 1], com[:, 2], I[:, 0, 0], I[:, 1, 1], I[:, 2, 2],
                    I[:, 0, 1], I[:, 0, 2], I[:, 1, 2], r[:, 0], r[:, 1], r[:, 2]]
            params = tuple(x[o].reshape(16, 1).to(dtype=dtype, device=device) for x in cols)
            gather = tuple(g if g is None or g[0] != "index" else (g[0], g[1].to(device)) for g in self._gather)
            self._param_cache[key] = (params, gather, self._order.to(device), self._inv_order.to(device))
        return self._param_cache[key]

    @property
    def total_mass(self) -> float:
        """Sum of link masses [kg]."""
        return float(self.link_mass.sum())

    def enable_compile(self, **compile_kwargs) -> bool:
        """Use a `torch.compile`d kernel; returns False (and keeps eager) when compilation fails."""
        try:
            compiled = torch.compile(rnea_kernel, dynamic=True, **compile_kwargs)
            q = torch.zeros(4, NQ)
            p, g, o, io = self._params(q.dtype, q.device)
            compiled(self._levels, g, q, q, q, self.gravity.to(q.dtype), o, io, p)
        except Exception as exc:  # noqa: BLE001 - any backend failure means: stay eager
            warnings.warn(f"torch.compile of the RNEA kernel failed ({type(exc).__name__}: {exc}); using eager")
            self._kernel, self.compiled = rnea_kernel, False
            return False
        self._kernel, self.compiled = compiled, True
        return True

    # ------------------------------------------------------------ dynamics
    def _run(self, q, qd, qdd, grav) -> torch.Tensor:
        for name, x in (("q", q), ("qd", qd), ("qdd", qdd)):
            check_shape(name, tuple(x.shape), (NQ,))
        lead = torch.broadcast_shapes(q.shape, qd.shape, qdd.shape)[:-1]
        q, qd, qdd = (x.expand(*lead, NQ).reshape(-1, NQ) for x in (q, qd, qdd))
        p, g, o, io = self._params(q.dtype, q.device)
        kernel = self._kernel
        try:
            tau = kernel(self._levels, g, q, qd, qdd, grav.to(q.dtype).to(q.device), o, io, p)
        except Exception as exc:  # noqa: BLE001
            if kernel is rnea_kernel:
                raise
            warnings.warn(f"compiled RNEA kernel failed ({type(exc).__name__}: {exc}); falling back to eager")
            self._kernel, self.compiled = rnea_kernel, False
            tau = rnea_kernel(self._levels, g, q, qd, qdd, grav.to(q.dtype).to(q.device), o, io, p)
        return tau.reshape(*lead, NQ)

    def inverse_dynamics(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor) -> torch.Tensor:
        """tau = M(q) qdd + C(q, qd) qd + g(q); q, qd, qdd (..., 51) (broadcast) -> tau (..., 51).

        Units: q [m | rad], qd per s, qdd per s^2; tau [N] on the translation slides, [N m] on the hinges.
        """
        return self._run(q, qd, qdd, self.gravity)

    def gravity_torque(self, q: torch.Tensor) -> torch.Tensor:
        """g(q) (..., 51): the generalized force that holds the hand still at q."""
        z = torch.zeros_like(q)
        return self._run(q, z, z, self.gravity)

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """M(q) (..., 51, 51), by RNEA columns with zero velocity and gravity (M[:, i] = ID(q, 0, e_i))."""
        check_shape("q", tuple(q.shape), (NQ,))
        eye = torch.eye(NQ, dtype=q.dtype, device=q.device)
        qq = q.unsqueeze(-2).expand(*q.shape[:-1], NQ, NQ)
        m = self._run(qq, torch.zeros_like(qq), eye.expand_as(qq), torch.zeros(3, dtype=q.dtype))
        return m.transpose(-1, -2)  # row i of m is column i of M (M is symmetric anyway)

    # ------------------------------------------------------------ kinematics
    def forward_kinematics(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Link frames at q (..., 51): see `dhoi_bench.core.physics.kinematics.forward_kinematics`."""
        return forward_kinematics(q, self.parents, self.joints_rest)

    def point_positions(self, q: torch.Tensor, link_ids, offsets) -> torch.Tensor:
        """World positions (..., K, 3) [m] of points fixed in link frames; `offsets (K, 3)` [m] are in the rest
        frame relative to joint `link_ids[k]`."""
        return point_positions(q, self.parents, self.joints_rest, link_ids, offsets)

    def point_jacobian(self, q: torch.Tensor, link_ids, offsets) -> torch.Tensor:
        """Positional Jacobian d p / d q (..., 3K, 51) of the points of `point_positions`; rows 3k..3k+2 are
        point k's x, y, z."""
        return point_jacobian(q, self.parents, self.joints_rest, link_ids, offsets)

    @property
    def anchor_link_ids(self) -> torch.Tensor:
        """(6,) link of each contact anchor: fingertips T, I, M, R, L then the palm centre."""
        if self._anchor_ids is None:
            raise NotAvailableError("no default anchors for a non-MANO tree; set anchor_link_ids/anchor_offsets")
        return self._anchor_ids

    @anchor_link_ids.setter
    def anchor_link_ids(self, ids) -> None:
        t = torch.as_tensor(ids, dtype=torch.int64)
        if t.shape != (6,) or not bool(((t >= 0) & (t < 16)).all()):
            raise ValidationError(f"anchor_link_ids must be (6,) in [0, 16), got {t.tolist()}")
        self._anchor_ids = t

    @property
    def anchor_offsets(self) -> torch.Tensor:
        """(6, 3) [m] anchor offsets in the rest frame relative to their link's joint."""
        if self._anchor_off is None:
            raise NotAvailableError("no default anchors for a non-MANO tree; set anchor_link_ids/anchor_offsets")
        return self._anchor_off

    @anchor_offsets.setter
    def anchor_offsets(self, off) -> None:
        t = torch.as_tensor(np.asarray(off, np.float64))
        if t.shape != (6, 3):
            raise ShapeError(f"anchor_offsets: got shape {tuple(t.shape)}, expected (6, 3)")
        self._anchor_off = t

    # ------------------------------------------------------------ MuJoCo export
    def to_mjcf(self, with_anchor_sites: bool = True) -> str:
        """MJCF of the same model: bodies `link{j}`, slides `trans_x|y|z`, hinges `link{j}_z|x|y` (declared z, x, y
        so MuJoCo's qpos equals our Euler ZXY angles), explicit inertials, sites `anchor{k}`. DoF order follows the
        body tree depth-first; look joints up by name (`model.joint(name).dofadr`)."""
        f = lambda x: " ".join(repr(float(v)) for v in np.atleast_1d(np.asarray(x)))  # noqa: E731
        J = self.joints_rest.numpy()
        par = self.parents.tolist()
        sites: dict[int, list[str]] = {}
        if with_anchor_sites and self._anchor_ids is not None:
            for k, (j, o) in enumerate(zip(self._anchor_ids.tolist(), self._anchor_off.numpy())):
                sites.setdefault(j, []).append(f'<site name="anchor{k}" pos="{f(o)}" size="0.002"/>')

        def body(j: int, ind: str) -> list[str]:
            pos = J[j] if par[j] < 0 else J[j] - J[par[j]]
            I = self.link_inertia[j].numpy()
            out = [f'{ind}<body name="link{j}" pos="{f(pos)}">']
            if par[j] < 0:
                out += [f'{ind}  <joint name="trans_{a}" type="slide" axis="{ax}"/>'
                        for a, ax in (("x", "1 0 0"), ("y", "0 1 0"), ("z", "0 0 1"))]
            out += [f'{ind}  <joint name="link{j}_{a}" type="hinge" axis="{ax}"/>'
                    for a, ax in (("z", "0 0 1"), ("x", "1 0 0"), ("y", "0 1 0"))]
            out.append(f'{ind}  <inertial pos="{f(self.link_com[j].numpy() - J[j])}" mass="{f(self.link_mass[j])}" '
                       f'fullinertia="{f([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])}"/>')
            out += [ind + "  " + s for s in sites.get(j, [])]
            for c in range(16):
                if par[c] == j:
                    out += body(c, ind + "  ")
            return out + [f"{ind}</body>"]

        lines = ['<mujoco model="dhoi_hand_dynamics">', '  <compiler angle="radian" autolimits="true"/>',
                 f'  <option gravity="{f(self.gravity.numpy())}"/>', "  <worldbody>"]
        lines += body(0, "    ") + ["  </worldbody>", "</mujoco>"]
        return "\n".join(lines) + "\n"

    def mjcf_dof_ids(self, mj_model) -> np.ndarray:
        """(51,) MuJoCo dof address of each of our coordinates, looked up by joint name."""
        names = ["trans_x", "trans_y", "trans_z"] + [f"link{j}_{a}" for j in range(16) for a in "zxy"]
        return np.array([mj_model.joint(n).dofadr[0] for n in names])
