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
The numpy path is the renderer although MuJoCo/EGL is about 2x faster here: MuJoCo needs system GL libraries
(libEGL + Mesa, or libOSMesa, not pip-installable; OSMesa already fails on this machine), it has no per-vertex
colours (only textures), its intrinsics are limited to fx, fy, principal point (no skew), its depth is a
read-back of a 24-bit non-linear buffer, and llvmpipe output is not guaranteed byte-identical across Mesa
versions; ~10-30 fps is ample for writing synthetic DexYCB sequences offline.
"""
from __future__ import annotations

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
    tri = verts[faces]  # (F, 3, 3)
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (F, 3), length = 2 * area
    vert_n = np.zeros_like(verts)
    for k in range(3):  # np.add.at is deterministic (sequential), unlike a threaded scatter
        np.add.at(vert_n, faces[:, k], face_n)
    face_n = _normalize(face_n)
    return face_n, _normalize(vert_n)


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
    face_n, vert_n = vertex_normals(mesh.verts, mesh.faces)
    albedo = np.broadcast_to(mesh.color, mesh.verts.shape)[mesh.faces]  # (F, 3, 3)
    if opts.smooth:
        lambert = np.abs(vert_n @ light_to)[mesh.faces]  # (F, 3)
    else:
        lambert = np.repeat(np.abs(face_n @ light_to)[:, None], 3, axis=1)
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
    rows = np.linspace(0.0, 1.0, H)[:, None]
    bg = (1.0 - rows) * np.asarray(opts.background_top) + rows * np.asarray(opts.background_bottom)  # (H, 3)
    rgb = np.broadcast_to(np.round(bg * 255.0).astype(np.uint8)[:, None, :], (H, W, 3)).copy()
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

    zbuf = np.full(H * W, np.inf)
    winner = np.full(H * W, -1, dtype=np.int64)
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
        t = np.repeat(ids, cnt)  # (P,)
        local = np.arange(t.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        col = c0[t] + local % bw[t]
        row = r0[t] + local // bw[t]
        w = _barycentric(u[t], v[t], area[t], col.astype(np.float64), row.astype(np.float64))  # (P, 3)
        inside = (w >= 0.0).all(axis=1)
        t, col, row, w = t[inside], col[inside], row[inside], w[inside]
        z = 1.0 / np.einsum("pk,pk->p", w, inv_z[t])  # 1/z is affine in screen space
        pix = row * W + col
        # nearest per pixel in this chunk, ties -> lowest triangle index: sort by (pix, z, t), keep the first
        order = np.lexsort((t, z, pix))
        pix_s = pix[order]
        first = np.ones(pix_s.size, dtype=bool)
        first[1:] = pix_s[1:] != pix_s[:-1]
        best = order[first]
        pb, zb = pix[best], z[best]
        better = zb < zbuf[pb]  # strictly nearer: earlier chunks (lower triangle indices) win ties
        zbuf[pb[better]] = zb[better]
        winner[pb[better]] = t[best[better]]

    covered = np.flatnonzero(winner >= 0)
    if covered.size == 0:
        return rgb, seg, depth
    t = winner[covered]
    row, col = covered // W, covered % W
    w = _barycentric(u[t], v[t], area[t], col.astype(np.float64), row.astype(np.float64))
    w = np.clip(w, 0.0, 1.0)
    w_persp = w * inv_z[t]
    w_persp /= w_persp.sum(axis=1, keepdims=True)  # perspective-correct barycentrics
    colour = np.einsum("pk,pkc->pc", w_persp, tri_col[t])
    rgb.reshape(-1, 3)[covered] = np.round(np.clip(colour, 0.0, 1.0) * 255.0).astype(np.uint8)
    seg.reshape(-1)[covered] = tri_label[t]
    depth.reshape(-1)[covered] = zbuf[covered].astype(np.float32)
    return rgb, seg, depth


def _barycentric(u: np.ndarray, v: np.ndarray, area: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Screen-space barycentrics (P, 3) of points (px, py) in triangles with corners (u, v) (P, 3), signed area (P,)."""
    w0 = (u[:, 1] - px) * (v[:, 2] - py) - (u[:, 2] - px) * (v[:, 1] - py)
    w1 = (u[:, 2] - px) * (v[:, 0] - py) - (u[:, 0] - px) * (v[:, 2] - py)
    w2 = (u[:, 0] - px) * (v[:, 1] - py) - (u[:, 1] - px) * (v[:, 0] - py)
    return np.stack([w0, w1, w2], axis=1) / area[:, None]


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
