"""Tests of the numpy rasteriser against hand-computed projections, depths and shading."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.core.world.render import RenderMesh, RenderOptions, render_frame, save_jpeg

W, H = 64, 48
K = np.array([[100.0, 0.0, 32.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]])
PLAIN = RenderOptions(background_top=(0.0, 0.0, 0.0), background_bottom=(0.0, 0.0, 0.0))


def square(half: float, z: float, label: int = 1, color=(1.0, 1.0, 1.0), facing_camera: bool = True) -> RenderMesh:
    """Axis-aligned square |x|, |y| <= half at depth z in the camera frame (2 triangles)."""
    verts = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    faces = np.array([[0, 2, 1], [0, 3, 2]]) if facing_camera else np.array([[0, 1, 2], [0, 2, 3]])
    return RenderMesh(verts, faces, np.asarray(color, dtype=float), label)


def rigid(rotvec, trans) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = trans
    return T


def transformed(mesh: RenderMesh, T: np.ndarray) -> RenderMesh:
    return RenderMesh(mesh.verts @ T[:3, :3].T + T[:3, 3], mesh.faces, mesh.color, mesh.label)


def test_square_lands_on_predicted_pixels_and_depth_with_moved_camera():
    # u = 100 x / 2 + 32: x = +-0.19 -> u in [22.5, 41.5] -> columns 23..41; same for rows 15..33
    sq = square(0.19, 2.0, label=3)
    T_world_cam = rigid([0.3, -0.5, 0.2], [0.4, -1.0, 2.5])
    rgb, seg, depth = render_frame([transformed(sq, T_world_cam)], K, T_world_cam, W, H)
    expected = np.zeros((H, W), dtype=bool)
    expected[15:34, 23:42] = True
    np.testing.assert_array_equal(seg == 3, expected)
    np.testing.assert_array_equal(seg[~expected], 0)
    np.testing.assert_allclose(depth[expected], 2.0, rtol=1e-6)
    np.testing.assert_array_equal(depth[~expected], 0.0)


def test_nearer_mesh_wins_seg_and_depth_in_either_order():
    far, near = square(0.3, 3.0, label=1), square(0.1, 2.0, label=2)
    for meshes in ([far, near], [near, far]):
        _, seg, depth = render_frame(meshes, K, np.eye(4), W, H)
        # near square: u in [27, 37] -> columns 27..37 (edges exactly on pixel centres count as inside)
        assert np.all(seg[20:29, 28:37] == 2)
        np.testing.assert_allclose(depth[seg == 2], 2.0, rtol=1e-6)
        np.testing.assert_allclose(depth[seg == 1], 3.0, rtol=1e-6)
        assert (seg == 1).sum() > (seg == 2).sum() > 0


def test_seg_labels_are_the_mesh_labels():
    meshes = [transformed(square(0.05, 2.0, label=lab), rigid([0, 0, 0], [dx, 0.0, 0.0]))
              for lab, dx in ((7, -0.3), (200, 0.0), (42, 0.3))]
    _, seg, _ = render_frame(meshes, K, np.eye(4), W, H)
    assert set(np.unique(seg).tolist()) == {0, 7, 42, 200}


def test_projected_front_vertices_of_convex_meshes_carry_their_label():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.25)
    T_world_cam = rigid([0.1, 0.2, -0.3], [0.0, 0.0, -1.0])
    meshes = []
    for label, centre_cam in ((1, [-0.35, 0.0, 2.0]), (2, [0.35, 0.1, 2.5])):
        verts_cam = np.asarray(sphere.vertices) + centre_cam
        verts_world = verts_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
        meshes.append((RenderMesh(verts_world, sphere.faces, np.array([0.5, 0.5, 0.5]), label), verts_cam))
    _, seg, depth = render_frame([m for m, _ in meshes], K, T_world_cam, W, H)
    for mesh, verts_cam in meshes:
        normals = np.asarray(sphere.vertex_normals)
        front = (normals @ np.array([0.0, 0.0, -1.0])) > 0.7  # > 3 px inside the silhouette
        uv = verts_cam[front] @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        cols, rows = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        assert np.all(seg[rows, cols] == mesh.label)
        # the visible surface is at most the sphere radius in front of the centre and never behind the vertex
        assert np.all(depth[rows, cols] <= verts_cam[front, 2] + 0.02)


def test_floor_crossing_the_camera_plane_is_clipped_and_has_exact_depth():
    # a plane y = 0.5 (below the camera, OpenCV y down) from z = -2 (behind) to z = 20
    verts = np.array([[-5.0, 0.5, -2.0], [5.0, 0.5, -2.0], [5.0, 0.5, 20.0], [-5.0, 0.5, 20.0]])
    floor = RenderMesh(verts, np.array([[0, 1, 2], [0, 2, 3]]), np.array([0.2, 0.8, 0.2]), 5)
    _, seg, depth = render_frame([floor], K, np.eye(4), W, H, options=RenderOptions(near=0.05))
    assert np.all(seg[:24] == 0)  # above the horizon (v <= cy) nothing
    rows = np.arange(27, H)
    # v - cy = fy y / z  ->  z = fy * 0.5 / (v - cy)
    np.testing.assert_allclose(depth[rows, 32], 100.0 * 0.5 / (rows - 24.0), rtol=1e-5)
    assert np.all(seg[30:, :] == 5)  # rows >= 30: z <= 8.4 m, the 10 m wide floor spans the image


def test_mesh_behind_camera_and_empty_scene_give_background():
    opts = RenderOptions(background_top=(1.0, 0.0, 0.0), background_bottom=(0.0, 0.0, 1.0))
    for meshes in ([], [square(0.5, -1.0)]):
        rgb, seg, depth = render_frame(meshes, K, np.eye(4), W, H, options=opts)
        assert not seg.any() and not depth.any()
        np.testing.assert_array_equal(rgb[0, :], [[255, 0, 0]] * W)
        np.testing.assert_array_equal(rgb[-1, :], [[0, 0, 255]] * W)
        assert np.all(rgb == rgb[:, :1])  # vertical gradient: constant along each row


def test_shapes_and_dtypes():
    rgb, seg, depth = render_frame([square(0.2, 2.0)], K * [[0.5], [0.5], [1]], np.eye(4), 32, 24)
    assert rgb.shape == (24, 32, 3) and rgb.dtype == np.uint8
    assert seg.shape == (24, 32) and seg.dtype == np.uint8
    assert depth.shape == (24, 32) and depth.dtype == np.float32


def test_lambert_shading_by_hand():
    sq = square(0.3, 2.0, color=(0.8, 0.4, 0.2))
    opts = RenderOptions(ambient=0.25, diffuse=0.5)
    # headlight, normal towards the camera: 0.75 * albedo
    rgb, seg, _ = render_frame([sq], K, np.eye(4), W, H, options=opts)
    np.testing.assert_array_equal(rgb[seg == 1][0], np.round(np.array([0.8, 0.4, 0.2]) * 0.75 * 255))
    # light travelling at 60 deg to the normal: ambient + diffuse cos(60 deg)
    light = np.array([0.0, np.sin(np.pi / 3), np.cos(np.pi / 3)])
    rgb, seg, _ = render_frame([sq], K, np.eye(4), W, H, light_dir=light, options=opts)
    np.testing.assert_array_equal(rgb[seg == 1][0], np.round(np.array([0.8, 0.4, 0.2]) * 0.5 * 255))


def test_per_vertex_colours_are_interpolated():
    sq = square(0.19, 2.0)
    colors = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # red grows with x
    mesh = RenderMesh(sq.verts, sq.faces, colors, 1)
    rgb, _, _ = render_frame([mesh], K, np.eye(4), W, H, options=RenderOptions(ambient=1.0, diffuse=0.0))
    # column c: x = (c - 32) / 50, fraction (x + 0.19) / 0.38
    for c in (23, 32, 41):
        assert rgb[24, c, 0] == np.round((c - 32) / 50 / 0.38 * 255 + 0.5 * 255)
    assert np.all(rgb[15:34, 23:42, 1:] == 0)


def test_backface_culling_is_optional():
    back = square(0.2, 2.0, facing_camera=False)
    _, seg, _ = render_frame([back], K, np.eye(4), W, H)
    assert seg.any()
    _, seg, _ = render_frame([back], K, np.eye(4), W, H, options=RenderOptions(cull_backfaces=True))
    assert not seg.any()
    _, seg, _ = render_frame([square(0.2, 2.0)], K, np.eye(4), W, H, options=RenderOptions(cull_backfaces=True))
    assert seg.any()


def test_deterministic_frames_and_jpeg_bytes(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    rng = np.random.default_rng(0)
    mesh = RenderMesh(np.asarray(sphere.vertices) + [0.1, 0.0, 2.0], sphere.faces,
                      rng.uniform(0, 1, (len(sphere.vertices), 3)), 4)
    small = RenderOptions(max_pairs=500)  # many chunks must give the same image as one
    a = render_frame([mesh, square(0.5, 2.2)], K, np.eye(4), W, H)
    b = render_frame([mesh, square(0.5, 2.2)], K, np.eye(4), W, H)
    c = render_frame([mesh, square(0.5, 2.2)], K, np.eye(4), W, H, options=small)
    for x, y, z in zip(a, b, c):
        assert x.tobytes() == y.tobytes() == z.tobytes()
    save_jpeg(tmp_path / "a.jpg", a[0])
    save_jpeg(tmp_path / "b.jpg", b[0])
    assert (tmp_path / "a.jpg").read_bytes() == (tmp_path / "b.jpg").read_bytes()


def test_clear_errors():
    with pytest.raises(ShapeError, match=r"K got shape \(3, 4\), expected \(3, 3\)"):
        render_frame([], np.zeros((3, 4)), np.eye(4), W, H)
    with pytest.raises(ShapeError, match="T_world_cam"):
        render_frame([], K, np.eye(3), W, H)
    with pytest.raises(ShapeError, match="verts"):
        RenderMesh(np.zeros((4, 2)), np.zeros((1, 3), dtype=int))
    with pytest.raises(ValidationError, match="label"):
        RenderMesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), label=0)
    with pytest.raises(ValidationError, match="indices"):
        RenderMesh(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(ShapeError, match="rgb"):
        save_jpeg("/tmp/never.jpg", np.zeros((4, 4), dtype=np.uint8))


_MUJOCO_SCRIPT = """
import sys
import mujoco
import numpy as np

scene, out, W, H, fovy = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5])
s = np.load(scene)
spec = mujoco.MjSpec()
spec.visual.global_.offwidth, spec.visual.global_.offheight = W, H
# camera at the origin turned 180 deg about x (axes x, -y, -z): it looks along +z with image y down, so its
# OpenCV frame is the world frame
spec.worldbody.add_camera(name="cam", pos=[0, 0, 0], quat=[0, 1, 0, 0], fovy=fovy)
for k in range(int(s["n"])):
    spec.add_mesh(name=f"m{k}", uservert=s[f"v{k}"].ravel().tolist(), userface=s[f"f{k}"].ravel().tolist())
    spec.worldbody.add_geom(name=f"g{k}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"m{k}")
m = spec.compile()
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
try:
    r = mujoco.Renderer(m, H, W)
except Exception as exc:  # no GL context on this machine with this backend
    print("NO_GL", repr(exc))
    sys.exit(3)
r.update_scene(d, camera="cam")
r.enable_segmentation_rendering()
seg = r.render()[..., 0].copy()  # geom id, -1 = background
r.disable_segmentation_rendering()
r.enable_depth_rendering()
depth = r.render().copy()
np.savez(out, seg=seg, depth=depth, geom_ids=[m.geom(f"g{k}").id for k in range(int(s["n"]))])
"""


def test_silhouettes_and_depth_agree_with_mujoco_offscreen(tmp_path):
    """The rasteriser against an independent renderer: MuJoCo's OpenGL offscreen rendering (MUJOCO_GL=egl, in a
    subprocess since mujoco picks its GL backend at import) of the same meshes from the same pinhole camera.
    Pixel centres at (c + 0.5, r + 0.5) in GL, so cx = W / 2 - 0.5 here; fx = fy = (H / 2) / tan(fovy / 2)."""
    import os
    import subprocess
    import sys

    fovy, Wm, Hm = 50.0, 80, 60
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.25)
    box = trimesh.creation.box((0.9, 0.5, 0.3))
    meshes = [(np.asarray(sphere.vertices) + [0.12, -0.05, 1.6], np.asarray(sphere.faces)),
              (np.asarray(box.vertices) + [-0.15, 0.1, 2.2], np.asarray(box.faces))]  # the box partly behind
    scene = tmp_path / "scene.npz"
    np.savez(scene, n=len(meshes), **{f"v{k}": v for k, (v, _) in enumerate(meshes)},
             **{f"f{k}": f for k, (_, f) in enumerate(meshes)})
    out = tmp_path / "mujoco.npz"
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    for backend in ("egl", "osmesa"):
        proc = subprocess.run([sys.executable, "-c", _MUJOCO_SCRIPT, str(scene), str(out), str(Wm), str(Hm), str(fovy)],
                              env={**env, "MUJOCO_GL": backend}, capture_output=True, text=True, timeout=120)
        if proc.returncode == 0:
            break
        assert proc.returncode == 3 and "NO_GL" in proc.stdout, proc.stderr[-3000:]  # only a missing GL may stop it
    else:
        pytest.skip(f"no MuJoCo offscreen GL backend (egl, osmesa): {proc.stdout.strip()[-300:]}")
    ref = np.load(out)
    f = 0.5 * Hm / np.tan(np.radians(fovy) / 2)
    K_gl = np.array([[f, 0.0, Wm / 2 - 0.5], [0.0, f, Hm / 2 - 0.5], [0.0, 0.0, 1.0]])
    _, seg, depth = render_frame([RenderMesh(v, fc, label=k + 1) for k, (v, fc) in enumerate(meshes)], K_gl, np.eye(4), Wm, Hm)
    seg_mj = np.zeros_like(seg)
    for k, gid in enumerate(ref["geom_ids"]):
        seg_mj[ref["seg"] == gid] = k + 1
    # interior = the 3 x 3 neighbourhood has one label in our image: only silhouette edges may disagree
    pad = np.pad(seg, 1, mode="edge")
    nbhd = np.stack([pad[1 + dr: 1 + dr + Hm, 1 + dc: 1 + dc + Wm] for dr in (-1, 0, 1) for dc in (-1, 0, 1)])
    interior = (nbhd == seg).all(axis=0)
    np.testing.assert_array_equal(seg_mj[interior], seg[interior])
    for label in (1, 2):
        a, b = seg == label, seg_mj == label
        assert a.sum() > 200 and (a & b).sum() / (a | b).sum() > 0.97
    hit = interior & (seg > 0)
    # measured: 0 pixels differ and depth within 3 um on this machine (Mesa llvmpipe); MuJoCo reads its depth back
    # from a 24-bit buffer
    np.testing.assert_allclose(depth[hit], ref["depth"][hit], atol=1e-3)
