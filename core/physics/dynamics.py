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

Kernels (`dhoi_bench.core.physics.rnea`): the recursive Newton-Euler algorithm (RNEA) with every rotation an
elementary rotation about a coordinate axis written out component-wise, and its hand-written adjoint (the
backward pass), joined by an `autograd.Function`. Eager, the tree is walked by depth with all links of one depth
batched (for MANO: root, then 5 fingers x 3 depths). `HandDynamics.enable_compile()` switches to one group per
link, every operation pointwise over frames, and compiles the forward and the adjoint kernel with `torch.compile`
(inductor fuses each into a single vectorised loop); when compilation fails (no C++ compiler, unsupported
platform) it falls back to the eager kernels with a warning. Throughput and compile times:
benchmarks/bench_dynamics.py, leaderboards/perf_dynamics.md (1e4 frames, float32, one thread, against a per-frame
mj_inverse loop in the same run: eager fwd 5-6x, fwd+bwd 2x; compiled fwd 20-29x, fwd+bwd 9-13x depending on
the load of the shared 2-core machine; the previous compiled path, AOTAutograd through the per-depth kernel,
3-4x). On 2 loaded cores prefer `torch.set_num_threads(1)`; 2 intra-op threads on a busy machine made the eager
backward several times slower.
"""
from __future__ import annotations

import time
import warnings
from typing import Callable, Sequence

import numpy as np
import torch

from dhoi_bench.core.errors import NotAvailableError, ShapeError, ValidationError, check_shape
from dhoi_bench.core.physics.kinematics import forward_kinematics, point_jacobian, point_positions
from dhoi_bench.core.physics.rnea import (RneaFunction, depth_schedule, link_schedule, rnea_forward, rnea_kernel,
                                          rnea_vjp, transpose_copy)
from dhoi_bench.core.physics.mass_properties import mesh_part_mass_properties, part_surfaces

__all__ = ["HandDynamics", "MANO_PARENTS", "NQ", "DEFAULT_GRAVITY", "DEFAULT_DENSITY", "rnea_kernel"]

MANO_PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
NQ = 51
DEFAULT_GRAVITY: tuple[float, float, float] = (0.0, 0.0, -9.81)
DEFAULT_DENSITY = 1100.0  # kg/m^3, soft tissue + bone (the related work uses 1000-1100)
# leaf link of each finger in anchor order T, I, M, R, L (MANO order: 1-3 index, 4-6 middle, 7-9 little,
# 10-12 ring, 13-15 thumb)
_TIP_LINKS = (15, 3, 6, 12, 9)
_MCP_LINKS = (1, 4, 7, 10)


class HandDynamics:
    """Rigid-body model of the hand: holds the tree and the inertial tensors; the maths is in
    `dhoi_bench.core.physics.rnea`.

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
        self._link_schedule = link_schedule(par)
        self._compiled: tuple[Callable, Callable, Callable] | None = None
        self.compiled = False
        self.compile_seconds: float | None = None
        self._compiled_dtypes: tuple[torch.dtype, ...] = ()
        self._compiled_walk = "link"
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

    def _link_params(self, dtype: torch.dtype, device) -> tuple:
        """The 13 kernel parameters (16, 1) in link-id order (the rows of `link_schedule`)."""
        key = ("link", dtype, str(device))
        if key not in self._param_cache:
            p, _, _, io = self._params(dtype, device)
            self._param_cache[key] = tuple(x.index_select(0, io).contiguous() for x in p)
        return self._param_cache[key]

    def enable_compile(self, dtypes: Sequence[torch.dtype] = (torch.float32,), walk: str = "link",
                       **compile_kwargs) -> bool:
        """Use `torch.compile`d kernels for CPU tensors of `dtypes`: forward and adjoint, and the layout transposes
        around them. `walk` "link" (one group per link: inductor fuses each kernel into one vectorised loop over
        frames, dynamic frame count) or "depth" (the eager walk: smaller graphs, several loops with intermediate
        buffers; for quick tests). Compiles and warms them up now, so that no call compiles later; other dtypes and
        devices stay eager. Cold compile time, float32: 390-470 s measured on 2 loaded cores (the adjoint kernel is
        most of it; 20-50 s with inductor's on-disk cache warm); `compile_seconds` holds the time taken
        here. Returns False (and keeps eager) when compilation fails. `compile_kwargs` go to `torch.compile`
        (with inductor, `options` defaults to an unbounded `max_fusion_size`, so that no kernel is split into
        loops with intermediate buffers)."""
        if walk not in ("link", "depth"):
            raise ValidationError(f"walk: got {walk!r}, expected 'link' or 'depth'")
        kw = dict(compile_kwargs)
        if kw.get("backend", "inductor") == "inductor" and "mode" not in kw:
            kw.setdefault("options", {"max_fusion_size": 1_000_000})
        t0 = time.perf_counter()
        try:
            fwd = torch.compile(rnea_forward, dynamic=True, **kw)
            vjp = torch.compile(rnea_vjp, dynamic=True, **kw)
            transpose_c = torch.compile(transpose_copy, dynamic=False, **kw)
            gen = torch.Generator().manual_seed(0)
            # warm-up as the calls will be: grad mode off (the graphs are guarded on it), distinct inputs (no
            # aliasing guard), frame count dynamic
            with torch.no_grad():
                for dtype in dtypes:
                    q, qd, qdd, tb = (torch.randn(NQ, 32, generator=gen, dtype=dtype) for _ in range(4))
                    sch, p, o, io = self._walk(walk, dtype, q.device)
                    grav = self.gravity.to(dtype)
                    fwd(sch, q, qd, qdd, grav, p, o, io)
                    vjp(sch, q, qd, qdd, grav, p, tb, o, io)
                    for x, dim in ((q.t().contiguous(), 0), (q, 1)):  # (N, Q) -> (Q, N) and back, Q static
                        torch._dynamo.mark_dynamic(x, dim)
                        transpose_c(x)

            def transpose(x: torch.Tensor) -> torch.Tensor:
                # the two warmed-up graphs only (no retrace for other strides, requires_grad or broadcast inputs,
                # where eager is as fast)
                return transpose_c(x.detach()) if x.is_contiguous() and 0 not in x.stride() else transpose_copy(x)
        except Exception as exc:  # noqa: BLE001 - any backend failure means: stay eager
            warnings.warn(f"torch.compile of the RNEA kernel failed ({type(exc).__name__}: {exc}); using eager")
            self._compiled, self.compiled = None, False
            return False
        self._compiled, self.compiled = (fwd, vjp, transpose), True
        self._compiled_dtypes, self._compiled_walk = tuple(dtypes), walk
        self.compile_seconds = time.perf_counter() - t0
        return True

    def _walk(self, walk: str, dtype: torch.dtype, device) -> tuple:
        """(schedule, params, order, inv_order) of the kernels for the per-link or per-depth walk."""
        if walk == "link":
            return self._link_schedule, self._link_params(dtype, device), None, None
        p, g, o, io = self._params(dtype, device)
        return depth_schedule(self._levels, g), p, o, io

    def _fallback(self, exc: Exception) -> None:
        warnings.warn(f"compiled RNEA kernel failed ({type(exc).__name__}: {exc}); falling back to eager")
        self._compiled, self.compiled = None, False

    def _kernels(self, dtype: torch.dtype, device, grav: torch.Tensor) -> tuple[Callable, Callable | None, Callable]:
        """(forward, vjp, transpose): kernels over coordinate-major (Q, N) tensors and the layout change. The
        compiled per-link kernels when enabled (each falling back to its eager twin on failure); else the eager
        per-depth forward and vjp None: autograd differentiates the eager forward (on (L, N) tensors that beats
        the eager hand-written adjoint, which re-runs the forward pass: fwd+bwd 1.9x against 1.7x an mj_inverse
        loop, 1e4 frames, one run)."""
        sch, p, o, io = self._walk("depth", dtype, device)

        def fwd_eager(q, qd, qdd):
            return rnea_forward(sch, q, qd, qdd, grav, p, o, io)

        def vjp_eager(q, qd, qdd, tb):
            return rnea_vjp(sch, q, qd, qdd, grav, p, tb, o, io)

        if not self.compiled or dtype not in self._compiled_dtypes or torch.device(device).type != "cpu":
            return fwd_eager, None, transpose_copy
        fwd_c, vjp_c, transpose_c = self._compiled
        csch, cp, co, cio = self._walk(self._compiled_walk, dtype, device)

        def guarded(compiled: Callable, eager: Callable) -> Callable:
            def run(*args):
                if self.compiled:
                    try:
                        with torch.no_grad():  # pure kernels, never differentiated by autograd: as warmed up
                            return compiled(*args)
                    except Exception as exc:  # noqa: BLE001
                        self._fallback(exc)
                return eager(*args)
            return run

        fwd = guarded(lambda q, qd, qdd: fwd_c(csch, q.contiguous(), qd.contiguous(), qdd.contiguous(), grav, cp,
                                               co, cio), fwd_eager)
        vjp = guarded(lambda q, qd, qdd, tb: vjp_c(csch, q, qd, qdd, grav, cp, tb, co, cio), vjp_eager)
        transpose = guarded(transpose_c, transpose_copy)
        return fwd, vjp, transpose

    # ------------------------------------------------------------ dynamics
    def _run(self, q, qd, qdd, grav) -> torch.Tensor:
        for name, x in (("q", q), ("qd", qd), ("qdd", qdd)):
            check_shape(name, tuple(x.shape), (NQ,))
        lead = torch.broadcast_shapes(q.shape, qd.shape, qdd.shape)[:-1]
        xs = tuple(x.expand(*lead, NQ).reshape(-1, NQ) for x in (q, qd, qdd))
        fwd, vjp, transpose = self._kernels(q.dtype, q.device, grav.to(dtype=q.dtype, device=q.device))
        if vjp is not None and torch.is_grad_enabled() and any(x.requires_grad for x in xs):
            tau = RneaFunction.apply(fwd, vjp, transpose, *xs)
        elif vjp is not None:
            tau = fwd(*(transpose(x) for x in xs)).t()
        else:
            tau = fwd(*(x.t() for x in xs)).t()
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
