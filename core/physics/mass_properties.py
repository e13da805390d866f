"""Mass properties of a mesh split into parts (the hand's 16 links): closed part surfaces and their volume, mass,
centre of mass and inertia from signed tetrahedra, in numpy.

Glossary: V vertices; F faces; C cap triangles; P parts. Units: [m], [kg], [kg/m^3].
"""
from __future__ import annotations

import numpy as np

from dhoi_bench.core.errors import ValidationError

__all__ = ["part_surfaces", "mesh_part_mass_properties"]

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
