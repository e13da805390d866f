"""Recursive Newton-Euler kernels of the hand's link tree and their hand-written adjoint, in torch.

Glossary: N frames; G link groups; L links of one group; Q = 51 coordinates. Model, coordinates and units are
those of `dhoi_bench.core.physics.dynamics` (16 links, each with hinges z, x, y = Euler ZXY; root slides in world
axes). Coordinate-major tensors `x_t (Q, N)` hold one coordinate per row (`q.t()` of the usual (N, Q)).

A *schedule* walks the tree in groups: `(s0, s1, parent_group, spec)` per group, rows s0:s1 of the link order,
the group holding the links' parents (-1 for the root's group) and a parent gather spec ("same" | "bcast" |
"index", index) into that group's rows. Two schedules are used:
- `depth_schedule`: one group per tree depth (MANO: root, then 5 fingers x 3 depths), every operation on (L, N)
  tensors -- few, large operations, the fast layout for eager execution;
- `link_schedule`: one group per link, every operation pointwise on (1, N) tensors, so that inductor
  (`torch.compile`) fuses the whole pass into one vectorised loop over frames (no intermediate tensors).
Every rotation is an elementary rotation about a coordinate axis written out component-wise: no batched 3x3
matmul, no cross-product kernel.

`rnea_forward` is tau = ID(q, qd, qdd). `rnea_vjp` is its vector-Jacobian product, written by hand: it re-runs
both recursions keeping only each link's final motion state and its wrench in the parent frame, then sweeps the
tree in reverse -- first the reverse of the force recursion (root to leaves), then the reverse of the motion
recursion (leaves to root), each walking a link's hinges back by the inverse rotations, states and adjoints
together (rounding-level differences from the forward values). With e the hinge axis, a
motion-recursion rotation v_out = R(theta)^T v_in adds e . (vbar_in x v_in) to theta's adjoint (vbar_in =
R vbar_out), a force-recursion rotation F_out = R(theta) F_in adds e . (F_in x Fbar_in) (Fbar_in = R^T Fbar_out).
`RneaFunction` joins the two as an `autograd.Function`; gradients flow to q, qd and qdd (not to gravity or the
inertial parameters, which are constants of the model). Tested against autograd through `rnea_forward` and by
float64 gradcheck (tests/test_dynamics.py).
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch

__all__ = ["rnea_kernel", "rnea_forward", "rnea_vjp", "depth_schedule", "link_schedule", "RneaFunction",
           "transpose_copy", "Schedule"]

Schedule = tuple  # of (s0, s1, parent_group, spec) per group; 3-vectors are tuples of three (L, N) tensors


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


def _sym(i, v):  # symmetric inertia (xx, yy, zz, xy, xz, yz) times v
    return (i[0] * v[0] + i[3] * v[1] + i[4] * v[2], i[3] * v[0] + i[1] * v[1] + i[5] * v[2],
            i[4] * v[0] + i[5] * v[1] + i[2] * v[2])


def _sum(vs):
    """Sum of a non-empty list of 3-vectors."""
    out = vs[0]
    for v in vs[1:]:
        out = _add(out, v)
    return out


# e . (a x b) for e = e_z, e_x, e_y (the hinge axes in their own frame)
def _dz(a, b):
    return a[0] * b[1] - a[1] * b[0]


def _dx(a, b):
    return a[1] * b[2] - a[2] * b[1]


def _dy(a, b):
    return a[2] * b[0] - a[0] * b[2]


def _gather(v, spec):
    """Parent values (Lp, N) -> one row per child, by a static gather spec."""
    kind, idx = spec
    if kind == "same":
        return v
    if kind == "bcast":  # one parent for all children
        return tuple(x[idx:idx + 1] for x in v)
    return tuple(x.index_select(0, idx) for x in v)


def _scatter(v, spec, n_parent):
    """Child values (L, N) summed into their parents' rows (n_parent, N): the adjoint of `_gather`."""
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


# ---------------------------------------------------------------- schedules
def depth_schedule(levels: Sequence[tuple[int, int]], gather: Sequence) -> Schedule:
    """Schedule of one group per tree depth: `levels` (start, stop) rows of each depth in the depth order,
    `gather` the parent spec of each depth into the previous one (None at depth 0)."""
    return tuple((s0, s1, d - 1, gather[d]) for d, (s0, s1) in enumerate(levels))


def link_schedule(parents: Sequence[int]) -> Schedule:
    """Schedule of one group per link, in link-id order (parents[j] < j): rows j:j+1, parent group parents[j]."""
    return tuple((j, j + 1, int(p), None if p < 0 else ("same", None)) for j, p in enumerate(parents))


# ---------------------------------------------------------------- the forward pass
def _angles(x_t, n, order, schedule):
    """(Q, N) -> per group, per hinge (z, x, y): (L, N) rows of the angle coordinates in schedule order.

    Per link (`link_schedule`): row slices of x_t. Per depth: views made by split/unbind, whose backward is one
    cat/stack (indexing the (3, 16, N) tensor per group would cost a full-size zero tensor per slice in autograd's
    backward)."""
    if _is_link_schedule(schedule, order):
        return [tuple(x_t[3 + 3 * j + k:4 + 3 * j + k] for k in range(3)) for j in range(len(schedule))]
    e = x_t[3:].reshape(16, 3, n).permute(1, 0, 2)  # (3, 16, N), link-id order
    e = e.contiguous() if order is None else e.index_select(1, order)
    return [g.unbind(0) for g in e.split([s1 - s0 for s0, s1, _, _ in schedule], 1)]


def _is_link_schedule(schedule, order) -> bool:
    return order is None and all(s1 - s0 == 1 and s0 == g for g, (s0, s1, _, _) in enumerate(schedule))


def _rows(schedule, order, inv_order, head, per_group, n):
    """(Q, N) from the 3 root-translation rows `head` ((1, N) each) and per-group hinge rows (3 x (L, N)).

    Per link: one cat of the 51 rows (inductor writes each row in place); per depth: stack, cat over depths,
    then back to link-id order."""
    if _is_link_schedule(schedule, order):
        return torch.cat(list(head) + [x for g in per_group for x in g], 0)
    x = torch.cat([torch.stack(g, 0) for g in per_group], 1)  # (3, 16, N) schedule order
    if inv_order is not None:
        x = x.index_select(1, inv_order)
    return torch.cat([torch.cat(head, 0), x.permute(1, 0, 2).reshape(48, n)], 0)


def _trig(schedule, q_t, qd_t, qdd_t, order):
    """Per group and hinge: cos, sin of the angles and their rates and accelerations ((L, N) each)."""
    n = q_t.shape[1]
    e = _angles(q_t, n, order, schedule)
    ce = [tuple(torch.cos(x) for x in g) for g in e]
    se = [tuple(torch.sin(x) for x in g) for g in e]
    return ce, se, _angles(qd_t, n, order, schedule), _angles(qdd_t, n, order, schedule)


def _link_input(g, schedule, W, AL, A, qdd_t, grav, params):
    """(w, al, a) of group g's links at their joint before the hinges: the parent's final state moved to the
    joint (a + al x r + w x (w x r)), or the root's (0, 0, base acceleration - gravity)."""
    s0, s1, pg, spec = schedule[g]
    if pg < 0:
        zero = torch.zeros_like(qdd_t[0]).unsqueeze(0)
        return (zero, zero, zero), (zero, zero, zero), tuple((qdd_t[k] - grav[k]).unsqueeze(0) for k in range(3))
    rx, ry, rz = params[10:]
    wp, alp, ap = _gather(W[pg], spec), _gather(AL[pg], spec), _gather(A[pg], spec)
    r = (rx[s0:s1], ry[s0:s1], rz[s0:s1])
    return wp, alp, _add(ap, _add(_cross(alp, r), _cross(wp, _cross(wp, r))))


def _hinges(c3, s3, d3, dd3, w, al, a):
    """Through hinges z, x, y: rotate into each hinge's frame, add its rate to w and its acceleration terms
    (w x e d + e dd) to al. Returns the final (w, al, a)."""
    c, s, qdi, qddi = c3[0], s3[0], d3[0], dd3[0]
    w, al, a = _rz_t(c, s, w), _rz_t(c, s, al), _rz_t(c, s, a)
    w = (w[0], w[1], w[2] + qdi)
    al = (al[0] + w[1] * qdi, al[1] - w[0] * qdi, al[2] + qddi)
    c, s, qdi, qddi = c3[1], s3[1], d3[1], dd3[1]
    w, al, a = _rx_t(c, s, w), _rx_t(c, s, al), _rx_t(c, s, a)
    w = (w[0] + qdi, w[1], w[2])
    al = (al[0] + qddi, al[1] + w[2] * qdi, al[2] - w[1] * qdi)
    c, s, qdi, qddi = c3[2], s3[2], d3[2], dd3[2]
    w, al, a = _ry_t(c, s, w), _ry_t(c, s, al), _ry_t(c, s, a)
    w = (w[0], w[1] + qdi, w[2])
    al = (al[0] - w[2] * qdi, al[1] + qddi, al[2] + w[0] * qdi)
    return w, al, a


def _own_wrench(params, sl, w, al, a):
    """Wrench (f, n) of the links' own motion about their origin, link frame: f = m acom, n = I al + w x I w
    + c x f, acom = a + al x c + w x (w x c)."""
    m, cx, cy, cz, ixx, iyy, izz, ixy, ixz, iyz = params[:10]
    com = (cx[sl], cy[sl], cz[sl])
    acom = _add(a, _add(_cross(al, com), _cross(w, _cross(w, com))))
    mm = m[sl]
    f = (mm * acom[0], mm * acom[1], mm * acom[2])
    inertia = (ixx[sl], iyy[sl], izz[sl], ixy[sl], ixz[sl], iyz[sl])
    return f, _add(_add(_sym(inertia, al), _cross(w, _sym(inertia, w))), _cross(com, f))


def _force_recursion(schedule, ce, se, own, params):
    """Leaves first: each group's total wrench (own, `own(g)` -> (f, n), plus its children's moved to its
    origin), rotated back through hinges y, x, z. Returns (hinge torques (t_a, t_b, t_c) per group, the total
    wrench in the parent frame (after Rz) per group; the root's force is its first part)."""
    rx, ry, rz = params[10:]
    ng = len(schedule)
    child_f: list[list] = [[] for _ in range(ng)]
    child_n: list[list] = [[] for _ in range(ng)]
    taus, up = [None] * ng, [None] * ng
    for g in range(ng - 1, -1, -1):
        s0, s1, pg, spec = schedule[g]
        f_own, n_own = own(g)
        fo, no = _sum([f_own] + child_f[g]), _sum([n_own] + child_n[g])
        t_c = no[1]
        c, s = ce[g][2], se[g][2]
        fo, no = _ry(c, s, fo), _ry(c, s, no)
        t_b = no[0]
        c, s = ce[g][1], se[g][1]
        fo, no = _rx(c, s, fo), _rx(c, s, no)
        t_a = no[2]
        c, s = ce[g][0], se[g][0]
        fo, no = _rz(c, s, fo), _rz(c, s, no)
        taus[g], up[g] = (t_a, t_b, t_c), (fo, no)
        if pg >= 0:
            r = (rx[s0:s1], ry[s0:s1], rz[s0:s1])
            n_par = schedule[pg][1] - schedule[pg][0]
            child_f[pg].append(_scatter(fo, spec, n_par))
            child_n[pg].append(_scatter(_add(no, _cross(r, fo)), spec, n_par))
    return taus, up


def rnea_forward(schedule: Schedule, q_t: torch.Tensor, qd_t: torch.Tensor, qdd_t: torch.Tensor, grav,
                 params: Sequence[torch.Tensor], order: torch.Tensor | None = None,
                 inv_order: torch.Tensor | None = None) -> torch.Tensor:
    """tau_t (Q, N) = ID(q, qd, qdd) from coordinate-major q_t, qd_t, qdd_t (Q, N).

    Args:
        schedule: `depth_schedule` or `link_schedule` (static).
        grav: (3,) or (3, N) gravity [m/s^2] in world axes.
        params: 13 tensors (16, 1) or (16, N) in schedule row order: mass, com (3) and inertia about the com
            (xx, yy, zz, xy, xz, yz) in the link frame, offset J_j - J_parent (3).
        order: (16,) link id of each schedule row (None: identity); inv_order its inverse permutation.
    """
    ce, se, ed, edd = _trig(schedule, q_t, qd_t, qdd_t, order)
    ng = len(schedule)
    W, AL, A = [None] * ng, [None] * ng, [None] * ng  # final link states (link frame)
    own = [None] * ng
    for g, (s0, s1, _, _) in enumerate(schedule):
        w, al, a = _link_input(g, schedule, W, AL, A, qdd_t, grav, params)
        W[g], AL[g], A[g] = _hinges(ce[g], se[g], ed[g], edd[g], w, al, a)
        own[g] = _own_wrench(params, slice(s0, s1), W[g], AL[g], A[g])  # here: 6 values kept per link, not 9
    taus, up = _force_recursion(schedule, ce, se, lambda g: own[g], params)
    return _rows(schedule, order, inv_order, up[0][0], taus, q_t.shape[1])


def rnea_vjp(schedule: Schedule, q_t: torch.Tensor, qd_t: torch.Tensor, qdd_t: torch.Tensor, grav,
             params: Sequence[torch.Tensor], tau_bar_t: torch.Tensor, order: torch.Tensor | None = None,
             inv_order: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(qbar_t, qdbar_t, qddbar_t) (Q, N) = tau_bar^T d tau / d (q, qd, qdd), by the adjoint sweeps.

    Arguments as `rnea_forward`; tau_bar_t (Q, N) the cotangent of tau_t.
    """
    ce, se, ed, edd = _trig(schedule, q_t, qd_t, qdd_t, order)
    m, cx, cy, cz, ixx, iyy, izz, ixy, ixz, iyz, rx, ry, rz = params
    n = q_t.shape[1]
    ng = len(schedule)
    tb = _angles(tau_bar_t, n, order, schedule)
    th = [[None] * 3 for _ in range(ng)]  # angle adjoints per group and hinge (z, x, y)
    # Kept from the two recursions: each link's final state and its wrench in the parent frame; the reverse sweeps
    # walk each link's hinges back by the inverse rotations (states and adjoints together) instead of keeping the
    # per-hinge states (fewer values live across the compiled loop; measured as fast as keeping them).
    # 1. motion recursion
    W, AL, A = [None] * ng, [None] * ng, [None] * ng
    for g in range(ng):
        w, al, a = _link_input(g, schedule, W, AL, A, qdd_t, grav, params)
        W[g], AL[g], A[g] = _hinges(ce[g], se[g], ed[g], edd[g], w, al, a)
    # 2. force recursion
    _, up = _force_recursion(schedule, ce, se,
                             lambda g: _own_wrench(params, slice(*schedule[g][:2]), W[g], AL[g], A[g]), params)
    # 3. its reverse, root first: adjoints Fb, Nb of each link's total wrench (link frame)
    FB, NB = [None] * ng, [None] * ng
    for g, (s0, s1, pg, spec) in enumerate(schedule):
        if pg < 0:
            fb = tuple(tau_bar_t[k].unsqueeze(0) for k in range(3))
            zero = torch.zeros_like(fb[0])
            nb = (zero, zero, zero)
        else:
            r = (rx[s0:s1], ry[s0:s1], rz[s0:s1])
            fp, npar = _gather(FB[pg], spec), _gather(NB[pg], spec)
            fb, nb = _add(fp, _cross(npar, r)), npar
        f, nn = up[g]
        c, s = ce[g][0], se[g][0]  # F_out = Rz F_in
        f, nn, fb, nb = _rz_t(c, s, f), _rz_t(c, s, nn), _rz_t(c, s, fb), _rz_t(c, s, nb)
        nb = (nb[0], nb[1], nb[2] + tb[g][0])
        th[g][0] = _dz(f, fb) + _dz(nn, nb)
        c, s = ce[g][1], se[g][1]
        f, nn, fb, nb = _rx_t(c, s, f), _rx_t(c, s, nn), _rx_t(c, s, fb), _rx_t(c, s, nb)
        nb = (nb[0] + tb[g][1], nb[1], nb[2])
        th[g][1] = _dx(f, fb) + _dx(nn, nb)
        c, s = ce[g][2], se[g][2]
        f, nn, fb, nb = _ry_t(c, s, f), _ry_t(c, s, nn), _ry_t(c, s, fb), _ry_t(c, s, nb)
        nb = (nb[0], nb[1] + tb[g][2], nb[2])
        th[g][2] = _dy(f, fb) + _dy(nn, nb)
        FB[g], NB[g] = fb, nb
    # 4. reverse of the motion recursion, leaves first
    child_w: list[list] = [[] for _ in range(ng)]
    child_al: list[list] = [[] for _ in range(ng)]
    child_a: list[list] = [[] for _ in range(ng)]
    d_qd, d_qdd = [None] * ng, [None] * ng
    root_acc = None
    for g in range(ng - 1, -1, -1):
        s0, s1, pg, spec = schedule[g]
        sl = slice(s0, s1)
        w, al, a = W[g], AL[g], A[g]
        fb, nb = FB[g], NB[g]
        # own wrench: f = m acom, n = I al + w x I w + c x f, acom = a + al x c + w x (w x c)
        com = (cx[sl], cy[sl], cz[sl])
        inertia = (ixx[sl], iyy[sl], izz[sl], ixy[sl], ixz[sl], iyz[sl])
        mm = m[sl]
        ft = _add(fb, _cross(nb, com))
        acb = (mm * ft[0], mm * ft[1], mm * ft[2])
        alb = _sum([_sym(inertia, nb), _cross(com, acb)] + child_al[g])
        ab = _sum([acb] + child_a[g])
        wb = _sum([_cross(_sym(inertia, w), nb), _sym(inertia, _cross(nb, w)), _cross(_cross(w, com), acb),
                   _cross(com, _cross(acb, w))] + child_w[g])
        dq, ddq = [None] * 3, [None] * 3
        # hinge y: w = Ry^T w2 + e_y d, al = Ry^T al2 + w x e_y d + e_y dd, a = Ry^T a2; back to (w2, al2, a2)
        d, dd = ed[g][2], edd[g][2]
        wb = (wb[0] + d * alb[2], wb[1], wb[2] - d * alb[0])
        dq[2], ddq[2] = wb[1] + alb[2] * w[0] - alb[0] * w[2], alb[1]
        w, al = (w[0], w[1] - d, w[2]), (al[0] + w[2] * d, al[1] - dd, al[2] - w[0] * d)
        c, s = ce[g][2], se[g][2]
        w, al, a, wb, alb, ab = (_ry(c, s, v) for v in (w, al, a, wb, alb, ab))
        th[g][2] = th[g][2] + _dy(wb, w) + _dy(alb, al) + _dy(ab, a)
        # hinge x: back to (w1, al1, a1)
        d, dd = ed[g][1], edd[g][1]
        wb = (wb[0], wb[1] - d * alb[2], wb[2] + d * alb[1])
        dq[1], ddq[1] = wb[0] + alb[1] * w[2] - alb[2] * w[1], alb[0]
        w, al = (w[0] - d, w[1], w[2]), (al[0] - dd, al[1] - w[2] * d, al[2] + w[1] * d)
        c, s = ce[g][1], se[g][1]
        w, al, a, wb, alb, ab = (_rx(c, s, v) for v in (w, al, a, wb, alb, ab))
        th[g][1] = th[g][1] + _dx(wb, w) + _dx(alb, al) + _dx(ab, a)
        # hinge z: back to (w0, al0, a0), the state at the joint
        d, dd = ed[g][0], edd[g][0]
        wb = (wb[0] - d * alb[1], wb[1] + d * alb[0], wb[2])
        dq[0], ddq[0] = wb[2] + alb[0] * w[1] - alb[1] * w[0], alb[2]
        w, al = (w[0], w[1], w[2] - d), (al[0] - w[1] * d, al[1] + w[0] * d, al[2] - dd)
        c, s = ce[g][0], se[g][0]
        w, al, a, wb, alb, ab = (_rz(c, s, v) for v in (w, al, a, wb, alb, ab))
        th[g][0] = th[g][0] + _dz(wb, w) + _dz(alb, al) + _dz(ab, a)
        d_qd[g], d_qdd[g] = tuple(dq), tuple(ddq)
        if pg < 0:
            root_acc = ab
            continue
        # a0 = a_p + al_p x r + w_p x (w_p x r), w0 = w_p, al0 = al_p (parent frame)
        wp = _gather(W[pg], spec)
        r = (rx[sl], ry[sl], rz[sl])
        n_par = schedule[pg][1] - schedule[pg][0]
        child_a[pg].append(_scatter(ab, spec, n_par))
        child_al[pg].append(_scatter(_add(alb, _cross(r, ab)), spec, n_par))
        child_w[pg].append(_scatter(_sum([wb, _cross(_cross(wp, r), ab), _cross(r, _cross(ab, wp))]), spec,
                                    n_par))
    zero = torch.zeros_like(q_t[:1])
    q_bar = _rows(schedule, order, inv_order, (zero, zero, zero), [tuple(t) for t in th], n)
    qd_bar = _rows(schedule, order, inv_order, (zero, zero, zero), d_qd, n)
    qdd_bar = _rows(schedule, order, inv_order, root_acc, d_qdd, n)
    return q_bar, qd_bar, qdd_bar


# ---------------------------------------------------------------- autograd
def transpose_copy(x: torch.Tensor) -> torch.Tensor:
    """x.t() as a new contiguous tensor: the layout change (N, Q) <-> (Q, N) around the kernels (inductor
    compiles it into a tiled, vectorised transpose, about 2-3x faster than eager's copy)."""
    return x.t().contiguous()


class RneaFunction(torch.autograd.Function):
    """tau (N, Q) = ID(q, qd, qdd) of frames-major (N, Q) inputs, with the adjoint kernel as its backward.

    `forward(q_t, qd_t, qdd_t) -> tau_t` and `vjp(q_t, qd_t, qdd_t, tau_bar_t) -> (qbar_t, qdbar_t, qddbar_t)` are
    pure functions of contiguous coordinate-major (Q, N) tensors (`rnea_forward` and `rnea_vjp` with their static
    arguments bound, eager or `torch.compile`d); `transpose` is `transpose_copy` (or a compiled one). The inputs
    are transposed once and kept for the backward; tau is returned as a transposed view of the kernel's result,
    the gradients as contiguous (N, Q) tensors. Once differentiable: the backward itself is not differentiated
    (use `rnea_kernel` for higher derivatives)."""

    @staticmethod
    def forward(ctx, forward: Callable, vjp: Callable, transpose: Callable, q, qd, qdd):  # noqa: D102
        xs = tuple(transpose(x) for x in (q, qd, qdd))
        ctx.vjp, ctx.transpose, ctx.xs = vjp, transpose, xs
        return forward(*xs).t()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, tau_bar):  # noqa: D102
        tb = tau_bar.t()
        grads = ctx.vjp(*ctx.xs, tb if tb.is_contiguous() else ctx.transpose(tau_bar))  # e.g. grad of tau**2
        need = ctx.needs_input_grad[3:]
        return (None, None, None) + tuple(ctx.transpose(gr) if nd else None for gr, nd in zip(grads, need))


# ---------------------------------------------------------------- the reference kernel (plain autograd)
def rnea_kernel(levels: Sequence[tuple[int, int]], gather: Sequence, q: torch.Tensor, qd: torch.Tensor,
                qdd: torch.Tensor, grav: torch.Tensor, order: torch.Tensor, inv_order: torch.Tensor,
                params: Sequence[torch.Tensor]) -> torch.Tensor:
    """Recursive Newton-Euler pass over N frames by depth; pure function of its tensors, differentiated by autograd.

    Args:
        levels: static (start, stop) rows of each tree depth in the depth-sorted link order.
        gather: static per-depth parent specs ("same"|"bcast"|"index", index) into the previous depth (None at 0).
        q, qd, qdd: (N, 51) generalized coordinates, velocities, accelerations.
        grav: (3,) or (3, N) gravity [m/s^2] in world axes.
        order: (16,) link ids sorted by depth; inv_order its inverse permutation.
        params: 13 tensors (16, 1) or (16, N) in depth order (see `rnea_forward`).
    Returns:
        tau (N, 51), contiguous.
    """
    return rnea_forward(depth_schedule(levels, gather), q.t(), qd.t(), qdd.t(), grav, params, order,
                        inv_order).t().contiguous()
