"""CPU rendering of posed meshes (hand, object) into RGB, segmentation and depth: a vectorised numpy z-buffer.

Glossary: V vertices of a mesh, F faces, T triangles after near-plane clipping, P candidate (triangle, pixel)
pairs, H x W image height x width [px]. Units: metres; pixel coordinates (u, v) with u along columns, v along
rows and the *centre* of pixel (row r, column c) at (u, v) = (c, r), as in OpenCV.

Camera: pinhole K (3,3) (fx, fy, cx, cy; skew allowed), OpenCV axes (x right, y down, z forward), and
`T_world_cam` (4,4) mapping camera coordinates to world coordinates (x_world = T_world_cam @ x_cam).

Pipeline (all numpy, deterministic, no GPU or GL needed):
1. vertices to the camera frame; per-vertex (smooth) or per-face (flat) Lambert shading in the world frame:
   ``c = albedo * (ambient + diffuse * |n . l|)`` (two-sided, so inconsistently wound meshes still shade);
   ``l`` is the headlight (towards the camera centre along its optical axis) unless `light_dir` is given
   (the direction the light *travels*, world frame);
2. triangles are clipped against the near plane z = `near` (a triangle with one vertex behind becomes two,
   with two behind becomes one; fully behind ones are dropped), optional back-face culling;
3. each triangle's pixel bounding box is enumerated (chunks of at most `RenderOptions.max_pairs` pairs),
   edge functions give barycentrics, depth comes from interpolating 1/z (exact for planes), and a z-buffer
   keeps the nearest; ties go to the lower triangle index (meshes in input order, faces in order), so the
   output is a pure function of the inputs;
4. the winner's perspective-correct barycentrics interpolate the shaded colour; uncovered pixels show the
   vertical-gradient background, seg 0 and depth 0.

A pixel is covered when its centre lies inside or on the edge of the projected triangle.

Measured speed (``benchmarks/bench_render.py``; 2 CPU cores shared with other jobs, so numbers are noisy; MANO
hand 778 v / 1552 f + procedural mug 1192 v / 2384 f at ~0.45 m; rgb + seg + depth; frames per second):

    | renderer                         | 640x480 | 320x240 |
    |----------------------------------|--------:|--------:|
    | numpy z-buffer (this module)     |     9.0 |    34.9 |
    | MuJoCo offscreen, EGL (llvmpipe) |    20.5 |    70.6 |  (same run: 2.3x / 2.0x the numpy path)
    | MuJoCo offscreen, OSMesa         |  fails: libOSMesa missing |

(Unloaded, single runs: numpy ~25-36 fps at 640x480, ~100 fps at 320x240; MuJoCo EGL ~72 / ~217 fps.)
Since then the z-buffer resolve (scatter-min instead of a sort), the inside test (signs of the edge functions,
dividing only the pixels inside) and the shading (bincount instead of np.add.at) were made faster with the same
output bit for bit: 6.3 -> 9.6 fps at 640x480 and 39.4 -> 65.1 fps at 320x240 on the scene above, old and new
interleaved in one run on a loaded 2-core machine.
The numpy path is the renderer although MuJoCo/EGL is about 2x faster here: MuJoCo needs system GL libraries
(libEGL + Mesa, or libOSMesa, not pip-installable; OSMesa already fails on this machine), it has no per-vertex
colours (only textures), its intrinsics are limited to fx, fy, principal point (no skew), its depth is a
read-back of a 24-bit non-linear buffer, and llvmpipe output is not guaranteed byte-identical across Mesa
versions; ~10-30 fps is ample for writing synthetic DexYCB sequences offline.
"""
from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dhoi_bench.core.errors import ShapeError, ValidationError

__all__ = ["RenderMesh", "RenderOptions", "render_frame", "save_jpeg", "vertex_normals"]


@dataclass(frozen=True)
class RenderMesh:
    """One mesh to render.

    Attributes:
        verts: (V, 3) world coordinates [m].
        faces: (F, 3) vertex indices (any integer dtype).
        color: (3,) one colour for the mesh, or (V, 3) per-vertex colours, in [0, 1].
        label: segmentation label written for this mesh's pixels, 1..255 (0 is background).
    """

    verts: np.ndarray
    faces: np.ndarray
    color: np.ndarray = field(default_factory=lambda: np.array([0.7, 0.7, 0.7]))
    label: int = 1

    def __post_init__(self) -> None:
        verts = np.asarray(self.verts, dtype=np.float64)
        faces = np.asarray(self.faces)
        color = np.asarray(self.color, dtype=np.float64)
        if verts.ndim != 2 or verts.shape[1] != 3:
            raise ShapeError(f"RenderMesh.verts: got shape {verts.shape}, expected (V, 3)")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ShapeError(f"RenderMesh.faces: got shape {faces.shape}, expected (F, 3)")
        if faces.size and not np.issubdtype(faces.dtype, np.integer):
            raise ValidationError(f"RenderMesh.faces: got dtype {faces.dtype}, expected an integer dtype")
        faces = faces.astype(np.int64)
        if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
            raise ValidationError(
                f"RenderMesh.faces: indices must lie in [0, {len(verts) - 1}], got [{faces.min()}, {faces.max()}]"
            )
        if color.shape not in ((3,), (len(verts), 3)):
            raise ShapeError(f"RenderMesh.color: got shape {color.shape}, expected (3,) or (V, 3) = ({len(verts)}, 3)")
        if not (np.all(np.isfinite(verts)) and np.all(np.isfinite(color))):
            raise ValidationError("RenderMesh: verts and color must be finite")
        if color.min(initial=0.0) < 0.0 or color.max(initial=0.0) > 1.0:
            raise ValidationError(f"RenderMesh.color: values must lie in [0, 1], got [{color.min()}, {color.max()}]")
        if not (isinstance(self.label, (int, np.integer)) and 1 <= int(self.label) <= 255):
            raise ValidationError(f"RenderMesh.label: got {self.label!r}, expected an int in 1..255 (0 = background)")
        object.__setattr__(self, "verts", verts)
        object.__setattr__(self, "faces", faces)
        object.__setattr__(self, "color", color)
        object.__setattr__(self, "label", int(self.label))


@dataclass(frozen=True)
class RenderOptions:
    """Renderer settings.

    Attributes:
        near: near-plane depth [m]; geometry at z <= near is clipped away.
        ambient, diffuse: Lambert weights, colour = albedo * (ambient + diffuse * |n . l|), clipped to [0, 1].
        smooth: True = per-vertex normals interpolated over faces (Gouraud), False = flat face shading.
        cull_backfaces: drop triangles whose normal (right-hand rule on the face's vertex order) points away
            from the camera; keeps the outside of outward (counter-clockwise) wound closed meshes.
        background_top, background_bottom: RGB in [0, 1] of the first and last image row; rows in between are
            linearly interpolated (equal colours = plain background).
        max_pairs: largest number of (triangle, pixel) candidates processed at once (memory bound).
    """

    near: float = 0.01
    ambient: float = 0.3
    diffuse: float = 0.7
    smooth: bool = True
    cull_backfaces: bool = False
    background_top: tuple[float, float, float] = (0.80, 0.82, 0.86)
    background_bottom: tuple[float, float, float] = (0.45, 0.45, 0.48)
    max_pairs: int = 2_000_000

    def __post_init__(self) -> None:
        if not (np.isfinite(self.near) and self.near > 0):
            raise ValidationError(f"RenderOptions.near: got {self.near}, expected a finite value > 0 [m]")
        if self.ambient < 0 or self.diffuse < 0:
            raise ValidationError(f"RenderOptions: ambient {self.ambient} and diffuse {self.diffuse} must be >= 0")
        for name in ("background_top", "background_bottom"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,) or value.min() < 0 or value.max() > 1:
                raise ValidationError(f"RenderOptions.{name}: got {getattr(self, name)!r}, expected 3 values in [0, 1]")
        if self.max_pairs < 1:
            raise ValidationError(f"RenderOptions.max_pairs: got {self.max_pairs}, expected >= 1")


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (F, 3) and area-weighted unit vertex normals (V, 3) (zero where undefined)."""
    face_n, vert_n = _normal_sums(verts, faces)
    return _normalize(face_n), _normalize(vert_n)


def _normal_sums(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Face normals of length 2 x area (F, 3), and their sum at each vertex (V, 3)."""
    p0, p1, p2 = (verts[faces[:, k]] for k in range(3))  # (F, 3) each
    a, b = p1 - p0, p2 - p0
    # a x b, the same products and differences as np.cross
    face_n = np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                       a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)
    # Accumulated sequentially in the order (corner 0 of every face, then corner 1, then corner 2) from 0.0:
    # bincount adds its weights in input order, so this is the same sum, bit for bit, as np.add.at over the three
    # corners in turn, and deterministic (no threaded scatter).
    idx = faces.T.reshape(-1)  # (3F,) corner-major
    vert_n = np.stack([np.bincount(idx, np.tile(face_n[:, c], 3), minlength=len(verts)) for c in range(3)], axis=1)
    return face_n, vert_n


def _normalize(x: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, norm, out=np.zeros_like(x), where=norm > 1e-20)


def _check_camera(K: np.ndarray, T_world_cam: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_world_cam, dtype=np.float64)
    if K.shape != (3, 3):
        raise ShapeError(f"render_frame: K got shape {K.shape}, expected (3, 3) pinhole intrinsics")
    if T.shape != (4, 4):
        raise ShapeError(f"render_frame: T_world_cam got shape {T.shape}, expected (4, 4) camera-to-world")
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(T))):
        raise ValidationError("render_frame: K and T_world_cam must be finite")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise ValidationError(f"render_frame: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
    R = T[:3, :3]
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.linalg.det(R) > 0 and np.allclose(T[3], [0, 0, 0, 1])):
        raise ValidationError("render_frame: T_world_cam must be a rigid transform (orthonormal R, det +1, last row 0 0 0 1)")
    for name, value in (("width", width), ("height", height)):
        if not isinstance(value, (int, np.integer)) or not 1 <= value <= 16384:
            raise ValidationError(f"render_frame: {name} got {value!r}, expected an int in 1..16384 [px]")
    return K, T


def _clip_near(cam: np.ndarray, col: np.ndarray, near: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Clip triangles against z = near.

    Args:
        cam: (T, 3, 3) camera-frame corners [m]; col: (T, 3, 3) corner colours.
    Returns:
        cam', col' (T', 3, 3) and src (T',) index of the input triangle each output triangle came from,
        in input order (kept triangles and the pieces of clipped ones keep their triangle's rank).
    """
    inside = cam[..., 2] > near  # (T, 3)
    if inside.all():  # nothing to clip (the usual case): the input, unchanged
        return cam, col, np.arange(len(cam))
    n_in = inside.sum(axis=1)
    full = np.flatnonzero(n_in == 3)
    one = np.flatnonzero(n_in == 1)
    two = np.flatnonzero(n_in == 2)
    out_cam, out_col, out_src = [cam[full]], [col[full]], [full]

    def rolled(idx: np.ndarray, lead: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # rotate corners (orientation-preserving) so that corner `lead` comes first
        order = (lead[:, None] + np.arange(3)[None, :]) % 3  # (n, 3)
        return (np.take_along_axis(cam[idx], order[..., None], axis=1),
                np.take_along_axis(col[idx], order[..., None], axis=1))

    def cut(pa, pb, ca, cb):
        # point where edge a->b crosses z = near (a, b on different sides)
        t = ((near - pa[:, 2]) / (pb[:, 2] - pa[:, 2]))[:, None]
        return pa + t * (pb - pa), ca + t * (cb - ca)

    if one.size:  # the single inside corner leads; the other two are replaced by the cut points
        p, c = rolled(one, np.argmax(inside[one], axis=1))
        a, ca = cut(p[:, 0], p[:, 1], c[:, 0], c[:, 1])
        b, cb = cut(p[:, 0], p[:, 2], c[:, 0], c[:, 2])
        out_cam.append(np.stack([p[:, 0], a, b], axis=1))
        out_col.append(np.stack([c[:, 0], ca, cb], axis=1))
        out_src.append(one)
    if two.size:  # the single outside corner leads; the quad (a, p1, p2, b) becomes two triangles
        p, c = rolled(two, np.argmin(inside[two], axis=1))
        a, ca = cut(p[:, 0], p[:, 1], c[:, 0], c[:, 1])
        b, cb = cut(p[:, 0], p[:, 2], c[:, 0], c[:, 2])
        out_cam += [np.stack([a, p[:, 1], p[:, 2]], axis=1), np.stack([a, p[:, 2], b], axis=1)]
        out_col += [np.stack([ca, c[:, 1], c[:, 2]], axis=1), np.stack([ca, c[:, 2], cb], axis=1)]
        out_src += [two, two]
    src = np.concatenate(out_src)
    order = np.argsort(src, kind="stable")
    return np.concatenate(out_cam)[order], np.concatenate(out_col)[order], src[order]


def _shade(mesh: RenderMesh, light_to: np.ndarray, opts: RenderOptions) -> np.ndarray:
    """Lit corner colours (F, 3, 3) in [0, 1] for one mesh; light_to (3,) unit vector towards the light."""
    face_n, vert_n = _normal_sums(mesh.verts, mesh.faces)
    # one colour: broadcast, the same products as gathering it per corner
    albedo = mesh.color if mesh.color.ndim == 1 else mesh.color[mesh.faces]  # (3,) or (F, 3, 3)
    if opts.smooth:
        lambert = np.abs(_normalize(vert_n) @ light_to)[mesh.faces]  # (F, 3)
    else:
        lambert = np.repeat(np.abs(_normalize(face_n) @ light_to)[:, None], 3, axis=1)
    return np.clip(albedo * (opts.ambient + opts.diffuse * lambert)[..., None], 0.0, 1.0)


def render_frame(
    meshes: Sequence[RenderMesh],
    K: np.ndarray,
    T_world_cam: np.ndarray,
    width: int,
    height: int,
    light_dir: np.ndarray | None = None,
    options: RenderOptions | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render meshes seen from a pinhole camera.

    Args:
        meshes: the meshes; their labels need not be unique.
        K: (3, 3) intrinsics [px]. T_world_cam: (4, 4) camera-to-world, OpenCV camera axes.
        width, height: image size [px] (e.g. DexYCB 640 x 480).
        light_dir: (3,) direction the light travels, world frame (normalised here); None = headlight.
        options: `RenderOptions` (None = defaults).
    Returns:
        rgb (H, W, 3) uint8; seg (H, W) uint8 label per pixel, 0 = background;
        depth (H, W) float32 camera z of the visible surface [m], 0 = no surface.
    """
    opts = RenderOptions() if options is None else options
    K, T = _check_camera(K, T_world_cam, width, height)
    for i, m in enumerate(meshes):
        if not isinstance(m, RenderMesh):
            raise ValidationError(f"render_frame: meshes[{i}] is {type(m).__name__}, expected RenderMesh")
    R_world_cam, t_world_cam = T[:3, :3], T[:3, 3]
    if light_dir is None:
        light_to = -R_world_cam[:, 2]  # towards the camera along its optical axis
    else:
        light = np.asarray(light_dir, dtype=np.float64)
        if light.shape != (3,):
            raise ShapeError(f"render_frame: light_dir got shape {light.shape}, expected (3,)")
        if not np.all(np.isfinite(light)) or np.linalg.norm(light) < 1e-12:
            raise ValidationError(f"render_frame: light_dir must be a finite non-zero (3,) vector, got {light!r}")
        light_to = -light / np.linalg.norm(light)

    H, W = int(height), int(width)
    rgb = _background(H, W, tuple(opts.background_top), tuple(opts.background_bottom)).copy()
    seg = np.zeros((H, W), dtype=np.uint8)
    depth = np.zeros((H, W), dtype=np.float32)

    # --- gather all triangles in the camera frame (meshes in order, faces in order)
    cams, cols, labels = [], [], []
    for m in meshes:
        if len(m.faces) == 0:
            continue
        v_cam = (m.verts - t_world_cam) @ R_world_cam  # (V, 3) = R^T (x - t)
        cams.append(v_cam[m.faces])
        cols.append(_shade(m, light_to, opts))
        labels.append(np.full(len(m.faces), m.label, dtype=np.uint8))
    if not cams:
        return rgb, seg, depth
    tri_cam, tri_col, src = _clip_near(np.concatenate(cams), np.concatenate(cols), opts.near)
    tri_label = np.concatenate(labels)[src]
    if len(tri_cam) == 0:
        return rgb, seg, depth

    # --- project: u = fx x/z + s y/z + cx, v = fy y/z + cy
    inv_z = 1.0 / tri_cam[..., 2]  # (T, 3)
    xn, yn = tri_cam[..., 0] * inv_z, tri_cam[..., 1] * inv_z
    u = K[0, 0] * xn + K[0, 1] * yn + K[0, 2]
    v = K[1, 1] * yn + K[1, 2]
    area = (u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0]) - (u[:, 2] - u[:, 0]) * (v[:, 1] - v[:, 0])  # (T,)
    keep = np.abs(area) > 1e-12
    if opts.cull_backfaces:
        # image axes are x right / y down, so a triangle counter-clockwise on screen has area < 0
        keep &= area < 0
    c0 = np.clip(np.ceil(u.min(axis=1)), 0, W).astype(np.int64)
    c1 = np.clip(np.floor(u.max(axis=1)), -1, W - 1).astype(np.int64)
    r0 = np.clip(np.ceil(v.min(axis=1)), 0, H).astype(np.int64)
    r1 = np.clip(np.floor(v.max(axis=1)), -1, H - 1).astype(np.int64)
    bw, bh = c1 - c0 + 1, r1 - r0 + 1
    keep &= (bw > 0) & (bh > 0)
    tri_ids = np.flatnonzero(keep)
    counts = (bw * bh)[tri_ids]

    u_cols = [np.ascontiguousarray(u[:, k]) for k in range(3)]
    v_cols = [np.ascontiguousarray(v[:, k]) for k in range(3)]
    zbuf = np.full(H * W, np.inf)
    winner = np.full(H * W, -1, dtype=np.int64)
    w_win = np.zeros((H * W, 3))  # the winner's screen-space barycentrics
    # --- chunks of triangles with at most max_pairs candidates (a single huge triangle forms its own chunk)
    starts = [0]
    csum = np.cumsum(counts)
    while starts[-1] < len(tri_ids):
        base = csum[starts[-1] - 1] if starts[-1] > 0 else 0
        stop = int(np.searchsorted(csum, base + opts.max_pairs, side="right"))
        starts.append(max(stop, starts[-1] + 1))
    for s0, s1 in zip(starts[:-1], starts[1:]):
        ids = tri_ids[s0:s1]
        cnt = counts[s0:s1]
        t = np.repeat(ids, cnt)  # (P,) non-decreasing
        local = np.arange(t.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        dr, dc = np.divmod(local, bw[t])
        col, row = c0[t] + dc, r0[t] + dr
        # Screen-space barycentrics w_k = e_k / area. The inside test (all w_k >= 0) is done on the edge functions:
        # w_k >= 0 exactly when e_k and area do not have opposite signs (no underflow at these magnitudes), so
        # only the pixels inside are divided.
        e = _edge_functions(u_cols, v_cols, t, col.astype(np.float64), row.astype(np.float64))  # 3 x (P,)
        flip = area[t] < 0
        inside = np.where(flip, (e[0] <= 0) & (e[1] <= 0) & (e[2] <= 0), (e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0))
        t, col, row = t[inside], col[inside], row[inside]
        w = np.stack([x[inside] for x in e], axis=1) / area[t][:, None]  # (P', 3)
        z = 1.0 / np.einsum("pk,pk->p", w, inv_z[t])  # 1/z is affine in screen space
        pix = row * W + col
        # nearest per pixel in this chunk, ties -> lowest triangle index (scatter-min of z, then of t among the
        # candidates at that z: exactly one candidate per pixel is left)
        z_min = np.full(H * W, np.inf)
        np.minimum.at(z_min, pix, z)
        at_min = np.flatnonzero(z == z_min[pix])
        t_min = np.full(H * W, np.iinfo(np.int64).max)
        np.minimum.at(t_min, pix[at_min], t[at_min])
        best = at_min[t[at_min] == t_min[pix[at_min]]]
        pb, zb = pix[best], z[best]
        better = zb < zbuf[pb]  # strictly nearer: earlier chunks (lower triangle indices) win ties
        zbuf[pb[better]] = zb[better]
        winner[pb[better]] = t[best[better]]
        w_win[pb[better]] = w[best[better]]

    covered = np.flatnonzero(winner >= 0)
    if covered.size == 0:
        return rgb, seg, depth
    t = winner[covered]
    w = np.clip(w_win[covered], 0.0, 1.0)
    w_persp = w * inv_z[t]
    w_persp /= w_persp.sum(axis=1, keepdims=True)  # perspective-correct barycentrics
    colour = np.einsum("pk,pkc->pc", w_persp, tri_col[t])
    rgb.reshape(-1, 3)[covered] = np.round(np.clip(colour, 0.0, 1.0) * 255.0).astype(np.uint8)
    seg.reshape(-1)[covered] = tri_label[t]
    depth.reshape(-1)[covered] = zbuf[covered].astype(np.float32)
    return rgb, seg, depth


@functools.lru_cache(maxsize=8)
def _background(H: int, W: int, top: tuple[float, float, float], bottom: tuple[float, float, float]) -> np.ndarray:
    """(H, W, 3) uint8 vertical gradient from `top` (first row) to `bottom` (last row); cached, read-only."""
    rows = np.linspace(0.0, 1.0, H)[:, None]
    bg = (1.0 - rows) * np.asarray(top) + rows * np.asarray(bottom)  # (H, 3)
    rgb = np.broadcast_to(np.round(bg * 255.0).astype(np.uint8)[:, None, :], (H, W, 3)).copy()
    rgb.flags.writeable = False
    return rgb


def _edge_functions(u_cols, v_cols, t: np.ndarray, px: np.ndarray, py: np.ndarray) -> list[np.ndarray]:
    """Edge functions (e0, e1, e2), each (P,), of triangles t at points (px, py): e_k is twice the signed area of
    the sub-triangle opposite corner k, so e_k / area are the screen-space barycentrics.

    u_cols, v_cols: the corners' pixel coordinates as three (T,) arrays each.
    """
    u0, u1, u2 = (c[t] - px for c in u_cols)
    v0, v1, v2 = (c[t] - py for c in v_cols)
    return [u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0]


def save_jpeg(path: str | Path, rgb: np.ndarray, quality: int = 90) -> None:
    """Write an (H, W, 3) uint8 image as a baseline JPEG (fixed settings: same image -> same bytes)."""
    from PIL import Image

    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ShapeError(f"save_jpeg: rgb got shape {rgb.shape}, expected (H, W, 3)")
    if rgb.dtype != np.uint8:
        raise ValidationError(f"save_jpeg: rgb got dtype {rgb.dtype}, expected uint8")
    if not (isinstance(quality, int) and 1 <= quality <= 95):
        raise ValidationError(f"save_jpeg: quality got {quality!r}, expected an int in 1..95")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(rgb)).save(
        path, format="JPEG", quality=quality, subsampling=0, optimize=False, progressive=False
    )
