"""Build `core/assets/bundled_hand.npz`: a MANO-format right hand made from anatomical parameters.

This is NOT the MANO model (we have no MANO file and copy nothing from it). It is a synthetic hand with the same
data layout, so every code path of `dhoi_bench.core.hand.mano` runs without the licensed files:

- 16 joints in MANO order (0 wrist; 1-3 index; 4-6 middle; 7-9 little; 10-12 ring; 13-15 thumb) and MANO's tree.
- A closed, watertight, genus-0 triangle mesh with exactly V = 778 vertices (so F = 2V - 4 = 1552 faces): the level
  set of a signed distance function (rounded palm slab, smooth-unioned with tapered phalanx capsules), extracted by
  manifold3d's marching tetrahedra, decimated to 778 vertices by shortest-edge collapses (link condition and
  normal-flip checks keep it a closed 2-manifold of genus 0), then snapped back onto the SDF surface.
- Vertices permuted so the fingertip-most vertices of each finger carry every convention's tip ids (manopth, smplx,
  HO3D; see `TIP_IDS`), skinning weights by primitive ownership smoothed over mesh edges, a J_regressor whose rows
  are convex weights on a ring of vertices around each anatomical joint centre, 10 hand-designed shape directions,
  zero pose correctives and an orthonormal pose PCA basis.

Frame of the right hand at rest (flat hand): x points from the wrist to the fingertips, y is the dorsal (back of
the hand) normal, so the palm faces -y, and the thumb lies on the -z side (a right hand seen palm down with the
fingers pointing away has its thumb on the left). Origin near the palm centre; the wrist joint is at (-0.045, 0, 0).
Units: metres. The left hand is the mirror image x -> -x (done by `dhoi_bench.core.hand.mano`).

Glossary: V vertices (778), F faces (1552), J joints (16), K shape directions (10).

Run: `python scripts/build_bundled_hand.py` (deterministic: the same bytes on every run).
"""
from __future__ import annotations

import heapq
from pathlib import Path

import manifold3d
import numpy as np
import trimesh

OUT_PATH = Path(__file__).resolve().parents[1] / "core" / "assets" / "bundled_hand.npz"
NUM_VERTS = 778
NUM_FACES = 2 * NUM_VERTS - 4

WRIST = np.array([-0.045, 0.0, 0.0])
# Fingers in MANO order of their first joint: index (1), middle (4), little (7), ring (10). Per finger:
# MCP offset from the wrist in (x, z) [m], spread angle from +x toward +z [deg], phalanx lengths
# (proximal, middle, distal incl. the fingertip pad) [m], radii at MCP, PIP, DIP, tip [m].
FINGERS = {
    "index": dict(first=1, mcp=(0.088, -0.026), angle=-8.0, lengths=(0.040, 0.024, 0.022),
                  radii=(0.0099, 0.0090, 0.0082, 0.0074)),
    "middle": dict(first=4, mcp=(0.092, -0.006), angle=-1.0, lengths=(0.044, 0.028, 0.023),
                   radii=(0.0101, 0.0092, 0.0084, 0.0076)),
    "little": dict(first=7, mcp=(0.079, 0.032), angle=14.0, lengths=(0.032, 0.020, 0.020),
                   radii=(0.0085, 0.0078, 0.0071, 0.0064)),
    "ring": dict(first=10, mcp=(0.087, 0.0135), angle=6.0, lengths=(0.041, 0.027, 0.022),
                 radii=(0.0094, 0.0087, 0.0079, 0.0071)),
}
# Thumb: CMC (joint 13) offset from the wrist [m], direction, lengths metacarpal, proximal, distal [m], radii.
THUMB = dict(first=13, cmc=(0.022, -0.006, -0.020), direction=(0.70, -0.12, -0.70),
             lengths=(0.044, 0.031, 0.027), radii=(0.0144, 0.0121, 0.0103, 0.0087))
PALM_RADIUS = 0.0165  # half thickness of the palm slab [m] (adult palm ~3.3 cm thick, ~0.35 kg hand)
# Palm outline in the (x - wrist_x, z) plane [m], counter-clockwise seen from +y.
PALM_OUTLINE = np.array([[0.0, -0.019], [0.084, -0.026], [0.088, -0.006], [0.083, 0.0135],
                         [0.077, 0.031], [0.0, 0.019]])
SMOOTH_FINGER, SMOOTH_THUMB = 0.006, 0.010  # smooth-union radii [m]

# Vertex ids that must sit at the fingertips (thumb, index, middle, ring, little), most distal first; the union
# of manopth (745,317,444,556,673), smplx (744,320,443,554,671) and HO3D (744,333,444,555,672).
TIP_IDS = {"thumb": (744, 745), "index": (320, 317, 333), "middle": (444, 443),
           "ring": (555, 554, 556), "little": (672, 671, 673)}
PARENTS = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14])


# ----------------------------------------------------------------------------------------------- skeleton
def skeleton() -> dict[str, dict]:
    """Joint centres, tip sphere centres, radii and axes of the five rays of the rest (flat) hand."""
    rays = {}
    for name, f in FINGERS.items():
        a = np.radians(f["angle"])
        axis = np.array([np.cos(a), 0.0, np.sin(a)])
        mcp = WRIST + np.array([f["mcp"][0], 0.0, f["mcp"][1]])
        l1, l2, l3 = f["lengths"]
        r = f["radii"]
        pts = [mcp, mcp + l1 * axis, mcp + (l1 + l2) * axis, mcp + (l1 + l2 + l3 - r[3]) * axis]
        rays[name] = dict(first=f["first"], axis=axis, points=np.array(pts), radii=np.array(r))
    axis = np.array(THUMB["direction"], dtype=float)
    axis /= np.linalg.norm(axis)
    cmc = WRIST + np.array(THUMB["cmc"])
    l1, l2, l3 = THUMB["lengths"]
    r = THUMB["radii"]
    pts = [cmc, cmc + l1 * axis, cmc + (l1 + l2) * axis, cmc + (l1 + l2 + l3 - r[3]) * axis]
    rays["thumb"] = dict(first=THUMB["first"], axis=axis, points=np.array(pts), radii=np.array(r))
    return rays


def joint_centres(rays: dict[str, dict]) -> np.ndarray:
    """(16, 3) anatomical joint centres in MANO order."""
    joints = np.zeros((16, 3))
    joints[0] = WRIST
    for ray in rays.values():
        joints[ray["first"]:ray["first"] + 3] = ray["points"][:3]
    return joints


# ----------------------------------------------------------------------------------------------- SDF
def _capsule(p: np.ndarray, a: np.ndarray, b: np.ndarray, ra: float, rb: float) -> np.ndarray:
    """Signed distance (approx.) of points p (N,3) to a tapered capsule from a (radius ra) to b (radius rb)."""
    ab = b - a
    t = np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1) - (ra + t * (rb - ra))


def _palm(p: np.ndarray) -> np.ndarray:
    """Signed distance of p (N,3) to the palm: the planar outline (y = 0) swept by a ball of PALM_RADIUS."""
    q = np.stack([p[:, 0] - WRIST[0], p[:, 2]], axis=1)  # (N, 2)
    poly = PALM_OUTLINE
    d2 = np.full(len(p), np.inf)
    inside = np.zeros(len(p), dtype=bool)
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        ab = b - a
        t = np.clip((q - a) @ ab / (ab @ ab), 0.0, 1.0)
        d2 = np.minimum(d2, np.sum((q - (a + t[:, None] * ab)) ** 2, axis=1))
        crosses = (a[1] > q[:, 1]) != (b[1] > q[:, 1])
        x_at = a[0] + (q[:, 1] - a[1]) * ab[0] / np.where(ab[1] == 0, 1e-30, ab[1])
        inside ^= crosses & (q[:, 0] < x_at)
    d_plane = np.where(inside, 0.0, np.sqrt(d2))
    return np.sqrt(d_plane ** 2 + p[:, 1] ** 2) - PALM_RADIUS


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def part_distances(p: np.ndarray, rays: dict[str, dict]) -> np.ndarray:
    """(N, 16) signed distance of p to each of the 16 parts (palm = part 0, phalanx j = part j)."""
    d = np.empty((len(p), 16))
    d[:, 0] = _palm(p)
    for ray in rays.values():
        pts, r = ray["points"], ray["radii"]
        for s in range(3):
            d[:, ray["first"] + s] = _capsule(p, pts[s], pts[s + 1], r[s], r[s + 1])
    return d


def hand_sdf(p: np.ndarray, rays: dict[str, dict]) -> np.ndarray:
    """(N,) signed distance of p (N,3) to the hand (negative inside)."""
    d = part_distances(p, rays)
    out = np.full(len(p), np.inf)
    for name, ray in rays.items():
        ray_d = d[:, ray["first"]:ray["first"] + 3].min(axis=1)
        k = SMOOTH_THUMB if name == "thumb" else SMOOTH_FINGER
        out = np.minimum(out, _smin(d[:, 0], ray_d, k))
    return out


# ----------------------------------------------------------------------------------------------- meshing
def dense_mesh(rays: dict[str, dict], grid: float = 0.001, edge: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """Marching-tetrahedra mesh of the SDF (SDF tabulated on a grid, trilinear lookups for manifold3d)."""
    lo = np.array([WRIST[0] - 0.025, -0.03, -0.125])
    hi = np.array([WRIST[0] + 0.215, 0.03, 0.065])
    n = np.ceil((hi - lo) / grid).astype(int) + 1
    axes = [lo[i] + grid * np.arange(n[i]) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    vals = np.concatenate([hand_sdf(pts[i:i + 200_000], rays) for i in range(0, len(pts), 200_000)])
    table = (-vals).reshape(n).tolist()  # manifold3d wants positive inside
    nx, ny, nz = (int(v) - 2 for v in n)
    lx, ly, lz = (float(v) for v in lo)

    def inside(x: float, y: float, z: float) -> float:
        fx, fy, fz = (x - lx) / grid, (y - ly) / grid, (z - lz) / grid
        i = min(max(int(fx), 0), nx)
        j = min(max(int(fy), 0), ny)
        k = min(max(int(fz), 0), nz)
        tx, ty, tz = fx - i, fy - j, fz - k
        a0, a1 = table[i], table[i + 1]
        c00 = a0[j][k] * (1 - tx) + a1[j][k] * tx
        c01 = a0[j][k + 1] * (1 - tx) + a1[j][k + 1] * tx
        c10 = a0[j + 1][k] * (1 - tx) + a1[j + 1][k] * tx
        c11 = a0[j + 1][k + 1] * (1 - tx) + a1[j + 1][k + 1] * tx
        return (c00 * (1 - ty) + c10 * ty) * (1 - tz) + (c01 * (1 - ty) + c11 * ty) * tz

    bounds = [float(v) for v in (*(lo + grid), *(hi - grid))]
    mesh = manifold3d.Manifold.level_set(inside, bounds, edge).to_mesh()
    verts = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64)
    # Canonical vertex order (independent of any parallel ordering inside manifold3d).
    order = np.lexsort(np.round(verts, 7).T[::-1])
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    faces = rank[faces]
    faces = faces[np.lexsort(np.sort(faces, axis=1).T[::-1])]
    return verts[order], faces


def decimate(verts: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Shortest-edge-first collapses of a closed 2-manifold until it has `target` vertices.

    Each collapse merges an edge (u, v) into u at the midpoint, removing one vertex and two faces, so the Euler
    characteristic (and the genus) is kept. A collapse is skipped when it breaks the link condition (the two
    endpoints may share only the two opposite vertices) or flips a face normal.
    """
    verts = verts.copy()
    faces = [list(f) for f in faces]
    alive_f = [True] * len(faces)
    vf: list[set[int]] = [set() for _ in range(len(verts))]
    for fi, f in enumerate(faces):
        for v in f:
            vf[v].add(fi)
    alive_v = np.ones(len(verts), dtype=bool)

    def neighbours(v: int) -> set[int]:
        return {w for fi in vf[v] for w in faces[fi]} - {v}

    def normal(f: list[int], pos: dict[int, np.ndarray]) -> np.ndarray:
        a, b, c = (pos.get(i, verts[i]) for i in f)
        return np.cross(b - a, c - a)

    heap = []
    for f in faces:
        for i in range(3):
            u, v = sorted((f[i], f[(i + 1) % 3]))
            heapq.heappush(heap, (float(np.linalg.norm(verts[u] - verts[v])), u, v))
    n_alive = len(verts)
    while n_alive > target:
        length, u, v = heapq.heappop(heap)
        if not (alive_v[u] and alive_v[v]) or abs(np.linalg.norm(verts[u] - verts[v]) - length) > 1e-15:
            continue
        shared = vf[u] & vf[v]
        if len(shared) != 2:
            continue
        opposite = {w for fi in shared for w in faces[fi]} - {u, v}
        if neighbours(u) & neighbours(v) != opposite:
            continue
        mid = 0.5 * (verts[u] + verts[v])
        ok = True
        for fi in (vf[u] | vf[v]) - shared:
            f = faces[fi]
            n0 = normal(f, {})
            n1 = normal([u if w == v else w for w in f], {u: mid, v: mid})
            if np.dot(n0, n1) <= 0.3 * np.linalg.norm(n0) * np.linalg.norm(n1):
                ok = False
                break
        if not ok:
            continue
        for fi in shared:
            alive_f[fi] = False
            for w in faces[fi]:
                vf[w].discard(fi)
        for fi in vf[v]:
            faces[fi] = [u if w == v else w for w in faces[fi]]
            vf[u].add(fi)
        vf[v] = set()
        alive_v[v] = False
        verts[u] = mid
        n_alive -= 1
        for w in neighbours(u):
            a, b = sorted((u, w))
            heapq.heappush(heap, (float(np.linalg.norm(verts[a] - verts[b])), a, b))
    keep = np.flatnonzero(alive_v)
    remap = -np.ones(len(verts), dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    out_faces = remap[np.array([f for f, a in zip(faces, alive_f) if a], dtype=np.int64)]
    return verts[keep], out_faces


def snap_to_surface(verts: np.ndarray, rays: dict[str, dict], iters: int = 4) -> np.ndarray:
    """Newton steps p <- p - sdf(p) grad / |grad|^2 (central differences) onto the zero level set."""
    h = 1e-5
    p = verts.copy()
    for _ in range(iters):
        d = hand_sdf(p, rays)
        g = np.stack([(hand_sdf(p + h * e, rays) - hand_sdf(p - h * e, rays)) / (2 * h) for e in np.eye(3)], 1)
        p -= (d / np.maximum(np.sum(g * g, axis=1), 1e-6))[:, None] * g
    return p


# ----------------------------------------------------------------------------------------------- rigging
def vertex_adjacency(faces: np.ndarray, n: int) -> list[np.ndarray]:
    nbrs: list[set[int]] = [set() for _ in range(n)]
    for a, b, c in faces:
        nbrs[a] |= {b, c}
        nbrs[b] |= {a, c}
        nbrs[c] |= {a, b}
    return [np.array(sorted(s)) for s in nbrs]


def skinning_weights(verts: np.ndarray, faces: np.ndarray, rays: dict[str, dict], iters: int = 3) -> np.ndarray:
    """(V, 16): one-hot ownership by the nearest part primitive, diffused `iters` times over mesh edges."""
    labels = np.argmin(part_distances(verts, rays), axis=1)
    w = np.eye(16)[labels]
    nbrs = vertex_adjacency(faces, len(verts))
    for _ in range(iters):
        w = 0.5 * w + 0.5 * np.stack([w[nb].mean(axis=0) for nb in nbrs])
    w[w < 0.01] = 0.0
    return w / w.sum(axis=1, keepdims=True)


def tip_permutation(verts: np.ndarray, rays: dict[str, dict]) -> np.ndarray:
    """perm (V,) with new_verts = verts[perm]: the fingertip-most vertices of each ray get TIP_IDS."""
    labels = np.argmin(part_distances(verts, rays), axis=1)
    perm = -np.ones(len(verts), dtype=np.int64)
    used = set()
    for name, ids in TIP_IDS.items():
        ray = rays[name]
        cand = np.flatnonzero(labels == ray["first"] + 2)
        cand = cand[np.argsort(-(verts[cand] - ray["points"][0]) @ ray["axis"], kind="stable")]
        for new_id, old in zip(ids, cand):
            perm[new_id] = old
            used.add(int(old))
    rest = [i for i in np.lexsort((verts[:, 0], labels)) if int(i) not in used]
    perm[perm < 0] = rest
    return perm


def joint_regressor(verts: np.ndarray, joints: np.ndarray, rays: dict[str, dict]) -> np.ndarray:
    """(16, V) convex weights on a ring of vertices around each joint that reproduce the joint centre exactly."""
    axes = np.zeros((16, 3))
    radius = np.zeros(16)
    axes[0], radius[0] = np.array([1.0, 0.0, 0.0]), 0.06
    for ray in rays.values():
        for s in range(3):
            axes[ray["first"] + s] = ray["axis"]
            radius[ray["first"] + s] = (2.2 if s == 0 else 1.7) * ray["radii"][s]
    reg = np.zeros((16, len(verts)))
    for j in range(16):
        rel = verts - joints[j]
        along = rel @ axes[j]
        radial = np.linalg.norm(rel - along[:, None] * axes[j], axis=1)
        for half_width in np.arange(0.002, 0.02, 0.001):
            idx = np.flatnonzero((np.abs(along) < half_width) & (radial < radius[j]))
            if len(idx) < 8:
                continue
            # min ||w - w0||^2 subject to [P^T; 1^T] w = [c; 1]  (closed form), accepted if w >= 0
            a = np.vstack([verts[idx].T, np.ones(len(idx))])  # (4, n)
            b = np.append(joints[j], 1.0)
            w0 = np.full(len(idx), 1.0 / len(idx))
            w = w0 + a.T @ np.linalg.solve(a @ a.T, b - a @ w0)
            if w.min() >= 0.0:
                reg[j, idx] = w
                break
        else:
            raise RuntimeError(f"no convex vertex ring found around joint {j}")
    return reg


def shape_directions(verts: np.ndarray, weights: np.ndarray, rays: dict[str, dict]) -> np.ndarray:
    """(V, 3, 10) shape blend directions, one unit of beta = a few percent (see the table in the docstring).

    0 overall size (6 %/unit about the wrist), 1 palm width (6 %, fingers ride along), 2 all finger lengths (4 %),
    3 palm length (5 %, fingers ride along), 4 thumb, 5 index, 6 middle, 7 ring, 8 little finger length (5 % each),
    9 hand thickness dorsal-palmar (8 %).
    """
    v = verts
    dirs = np.zeros((len(v), 3, 10))
    member = {name: weights[:, r["first"]:r["first"] + 3].sum(axis=1) for name, r in rays.items()}
    palm = weights[:, 0]
    centre_z = np.mean([r["points"][0, 2] for r in rays.values() if r["first"] != 13])

    def ray_length(name: str, rate: float) -> np.ndarray:
        r = rays[name]
        s = np.maximum((v - r["points"][0]) @ r["axis"], 0.0)
        return member[name][:, None] * rate * s[:, None] * r["axis"]

    dirs[:, :, 0] = 0.06 * (v - WRIST)
    for name, r in rays.items():
        dirs[:, 2, 1] += member[name] * 0.06 * (r["points"][0, 2] - centre_z)
        dirs[:, 0, 3] += member[name] * 0.05 * (r["points"][0, 0] - WRIST[0])
        dirs[:, :, 2] += ray_length(name, 0.04)
    dirs[:, 2, 1] += palm * 0.06 * (v[:, 2] - centre_z)
    dirs[:, 0, 3] += palm * 0.05 * np.maximum(v[:, 0] - WRIST[0], 0.0)
    for k, name in zip(range(4, 9), ("thumb", "index", "middle", "ring", "little")):
        dirs[:, :, k] = ray_length(name, 0.05)
    dirs[:, 1, 9] = 0.08 * v[:, 1]
    return dirs


def pose_pca(rays: dict[str, dict]) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal pose basis hands_components (45, 45) (rows) and a relaxed, slightly flexed hands_mean (45,)."""
    down = np.array([0.0, -1.0, 0.0])
    flex = np.zeros((15, 3))  # unit flexion axis of joints 1..15 (rotating the ray toward the palm)
    spread = np.zeros((15, 3))
    for r in rays.values():
        k = np.cross(r["axis"], down)
        k /= np.linalg.norm(k)
        flex[r["first"] - 1:r["first"] + 2] = k
        spread[r["first"] - 1:r["first"] + 2] = np.array([0.0, 1.0, 0.0])
    order = ("index", "middle", "ring", "little")

    def pattern(per_ray: dict[str, tuple[float, float, float]], axes: np.ndarray) -> np.ndarray:
        out = np.zeros((15, 3))
        for name, gains in per_ray.items():
            f = rays[name]["first"] - 1
            for s in range(3):
                out[f + s] = gains[s] * axes[f + s]
        return out.reshape(45)

    syn = [
        pattern({**{n: (1.0, 1.0, 0.7) for n in order}, "thumb": (0.3, 0.6, 0.6)}, flex),  # grasp
        pattern({"index": (-1, 0, 0), "middle": (-0.2, 0, 0), "ring": (0.4, 0, 0), "little": (1, 0, 0)}, spread),
        pattern({"thumb": (1.0, 0.5, 0.3)}, flex) + pattern({"thumb": (0.6, 0, 0)}, spread),  # opposition
        pattern({n: (1.0, -0.5, -0.5) for n in order}, flex),  # MCP vs PIP/DIP
        pattern({"index": (1, 1, 1), "middle": (0.3, 0.3, 0.3), "ring": (-0.5, -0.5, -0.5),
                 "little": (-0.8, -0.8, -0.8)}, flex),
    ]
    rng = np.random.default_rng(0)
    basis = np.concatenate([np.stack(syn), rng.standard_normal((45 - len(syn), 45))]).T  # (45, 45) columns
    q, r = np.linalg.qr(basis)
    q = q * np.sign(np.diag(r))[None, :]
    mean = pattern({**{n: (0.25, 0.35, 0.2) for n in order}, "thumb": (0.15, 0.2, 0.2)}, flex)
    return q.T, mean


# ----------------------------------------------------------------------------------------------- main
def build() -> dict[str, np.ndarray]:
    rays = skeleton()
    joints = joint_centres(rays)
    verts, faces = dense_mesh(rays)
    verts, faces = decimate(verts, faces, NUM_VERTS)
    verts = snap_to_surface(verts, rays)
    perm = tip_permutation(verts, rays)
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    verts, faces = verts[perm], inv[faces]
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if not (mesh.is_watertight and mesh.euler_number == 2 and len(faces) == NUM_FACES and mesh.volume > 0):
        raise RuntimeError(f"bad mesh: watertight={mesh.is_watertight} euler={mesh.euler_number} F={len(faces)}")
    # Store float32-exact values so readers that cast to float32 (smplx) see identical numbers.
    verts = verts.astype(np.float32).astype(np.float64)
    weights = skinning_weights(verts, faces, rays).astype(np.float32)
    weights = weights / weights.sum(axis=1, keepdims=True, dtype=np.float32)
    regressor = joint_regressor(verts, joints, rays).astype(np.float32)
    shapedirs = shape_directions(verts, weights.astype(np.float64), rays).astype(np.float32)
    components, mean = pose_pca(rays)
    return dict(v_template=verts.astype(np.float32), faces=faces.astype(np.int32), weights=weights,
                J_regressor=regressor, shapedirs=shapedirs, parents=PARENTS.astype(np.int32),
                hands_components=components.astype(np.float32), hands_mean=mean.astype(np.float32),
                joints_anatomical=joints.astype(np.float32))


def main() -> None:
    data = build()
    OUT_PATH.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(OUT_PATH, **data)
    print(f"wrote {OUT_PATH} ({OUT_PATH.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
