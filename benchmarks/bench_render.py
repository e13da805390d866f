"""Frames per second of the renderers on a hand + object frame; writes ``leaderboards/perf_render.md``.

Usage: ``python benchmarks/bench_render.py [--frames N] [--out leaderboards/perf_render.md]``

Scene: the posed hand (MANO if `dhoi_bench.core.hand.mano` is importable, else a 778-vertex stand-in of the same size)
holding the procedural mug (`dhoi_bench.core.world.objects`, else an icosphere) 0.45 m in front of a DexYCB-like
camera (fx = fy = 616 px scaled to the image size). Renderers:
- numpy: `dhoi_bench.core.world.render.render_frame` (rgb + seg + depth in one call);
- mujoco: MuJoCo offscreen (`MUJOCO_GL`, default egl) with per-frame mesh upload (`mjr_uploadMesh`) and three
  passes (rgb, depth, segmentation), the same intrinsics via camera `sensor_size`/`focal_pixel`/`principal_pixel`.
The MuJoCo candidate runs in a child process so that a missing GL library cannot take the benchmark down.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SIZES = ((640, 480), (320, 240))


def scene() -> tuple[list[tuple[np.ndarray, np.ndarray, np.ndarray, int]], str]:
    """(verts world, faces, colour, label) per mesh and a description. World = camera frame shifted 0.45 m."""
    import trimesh

    try:
        import torch
        from dhoi_bench.core.hand.mano import ManoLayer, load_mano

        model = load_mano()
        layer = ManoLayer(model)
        with torch.no_grad():
            out = layer(torch.tensor([[0.0, 0.0, 0.0]]), torch.zeros(1, 45), torch.zeros(1, 10), torch.zeros(1, 3))
        hand_v = out.verts[0].double().numpy()
        hand_f = np.asarray(model.faces)
        hand_desc = f"MANO hand ({len(hand_v)} v / {len(hand_f)} f)"
    except Exception:  # noqa: BLE001 - MANO module not there yet: a same-size stand-in
        sphere = trimesh.creation.uv_sphere(radius=1.0, count=[20, 21])  # 794 v / 1584 f, MANO: 778 / 1538
        hand_v = np.asarray(sphere.vertices) * [0.045, 0.095, 0.025]
        hand_f = np.asarray(sphere.faces)
        hand_desc = f"hand stand-in ellipsoid ({len(hand_v)} v / {len(hand_f)} f)"
    hand_v = hand_v - hand_v.mean(axis=0) + [-0.04, 0.0, 0.45]
    try:
        from dhoi_bench.core.world.objects import procedural_mesh

        mug = procedural_mesh("025_mug")
        obj_desc = "procedural 025_mug"
    except Exception:  # noqa: BLE001
        mug = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
        obj_desc = "icosphere object"
    obj_v = np.asarray(mug.vertices)[:, [0, 2, 1]] * [1.0, -1.0, 1.0] + [0.05, 0.0, 0.47]  # upright in the image
    obj_f = np.asarray(mug.faces)
    desc = f"{hand_desc} + {obj_desc} ({len(obj_v)} v / {len(obj_f)} f) at ~0.45 m"
    return [(hand_v, hand_f, np.array([0.85, 0.65, 0.55]), 1), (obj_v, obj_f, np.array([0.2, 0.4, 0.8]), 2)], desc


def camera(width: int, height: int) -> np.ndarray:
    s = width / 640.0
    return np.array([[616.0 * s, 0.0, 311.0 * s], [0.0, 616.0 * s, 243.0 * s], [0.0, 0.0, 1.0]])


def bench_numpy(frames: int) -> dict[str, float]:
    from dhoi_bench.core.world.render import RenderMesh, render_frame

    meshes, _ = scene()
    result = {}
    for w, h in SIZES:
        K = camera(w, h)
        times = []
        for i in range(frames + 1):
            shift = np.array([0.0005 * i, 0.0, 0.0])  # a moving hand: new vertices every frame
            ms = [RenderMesh(v + (shift if lab == 1 else 0.0), f, c, lab) for v, f, c, lab in meshes]
            t0 = time.perf_counter()
            render_frame(ms, K, np.eye(4), w, h)
            times.append(time.perf_counter() - t0)
        result[f"{w}x{h}"] = 1.0 / float(np.median(times[1:]))
    return result


def bench_mujoco(frames: int) -> dict[str, float]:
    """Runs inside the child process."""
    import mujoco

    meshes, _ = scene()
    result = {}
    for w, h in SIZES:
        K = camera(w, h)
        spec = mujoco.MjSpec()
        spec.visual.global_.offwidth, spec.visual.global_.offheight = w, h
        for i, (v, f, c, _lab) in enumerate(meshes):
            spec.add_mesh(name=f"m{i}", uservert=v.ravel().tolist(), userface=f.ravel().tolist())
            spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"m{i}", rgba=[*c, 1.0],
                                    contype=0, conaffinity=0)
        # MuJoCo cameras look along -z with y up: rotate OpenCV's frame by pi about x
        spec.worldbody.add_camera(name="cam", pos=[0, 0, 0], quat=[0, 1, 0, 0],
                                  sensor_size=[w * 1e-5, h * 1e-5], resolution=[float(w), float(h)],
                                  focal_pixel=[float(K[0, 0]), float(K[1, 1])],
                                  principal_pixel=[float(K[0, 2] - w / 2), float(K[1, 2] - h / 2)])
        model = spec.compile()
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        renderer = mujoco.Renderer(model, height=h, width=w)
        ctx = renderer._mjr_context  # noqa: SLF001 - needed for mjr_uploadMesh
        times = []
        hand_adr, hand_n = model.mesh_vertadr[0], model.mesh_vertnum[0]
        base = model.mesh_vert[hand_adr:hand_adr + hand_n].copy()
        for i in range(frames + 1):
            t0 = time.perf_counter()
            model.mesh_vert[hand_adr:hand_adr + hand_n] = base + [0.0005 * i, 0.0, 0.0]
            renderer._gl_context.make_current()  # noqa: SLF001
            mujoco.mjr_uploadMesh(model, ctx, 0)
            renderer.update_scene(data, camera="cam")
            renderer.disable_depth_rendering()
            renderer.disable_segmentation_rendering()
            renderer.render()
            renderer.enable_depth_rendering()
            renderer.render()
            renderer.disable_depth_rendering()
            renderer.enable_segmentation_rendering()
            renderer.render()
            times.append(time.perf_counter() - t0)
        renderer.close()
        result[f"{w}x{h}"] = 1.0 / float(np.median(times[1:]))
    return result


def run_mujoco_child(frames: int, gl: str) -> tuple[dict[str, float] | None, str]:
    env = dict(os.environ, MUJOCO_GL=gl, PYOPENGL_PLATFORM=gl)
    cmd = [sys.executable, __file__, "--child-mujoco", "--frames", str(frames)]
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    except subprocess.TimeoutExpired:
        return None, "timed out"
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["?"])[-1]
        return None, f"failed: {last[:160]}"
    return json.loads(proc.stdout.strip().splitlines()[-1]), "ok"


def gl_renderer_name(gl: str) -> str:
    code = ("import mujoco; from OpenGL import GL; c = mujoco.GLContext(8, 8); c.make_current(); "
            "print(GL.glGetString(GL.GL_RENDERER).decode())")
    env = dict(os.environ, MUJOCO_GL=gl, PYOPENGL_PLATFORM=gl)
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    return proc.stdout.strip() if proc.returncode == 0 else "unavailable"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "leaderboards" / "perf_render.md"))
    parser.add_argument("--child-mujoco", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child_mujoco:
        print(json.dumps(bench_mujoco(args.frames)))
        return

    _, desc = scene()
    fps_np = bench_numpy(args.frames)
    rows = [("numpy z-buffer (`core/world/render.py`)", fps_np, "ok")]
    for gl in ("egl", "osmesa"):
        fps_mj, status = run_mujoco_child(args.frames, gl)
        rows.append((f"MuJoCo offscreen, MUJOCO_GL={gl} ({gl_renderer_name(gl)})", fps_mj, status))

    lines = [
        "# Renderer speed (generated by `benchmarks/bench_render.py`, do not edit)",
        "",
        f"Scene: {desc}; rgb + seg + depth per frame, new hand vertices every frame; median of {args.frames} frames.",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores visible, OMP_NUM_THREADS="
        f"{os.environ.get('OMP_NUM_THREADS', 'unset')}, Python {platform.python_version()}, numpy {np.__version__}.",
        "",
        "| renderer | status | " + " | ".join(f"{w}x{h} fps" for w, h in SIZES) + " | "
        + " | ".join(f"{w}x{h} ratio to numpy" for w, h in SIZES) + " |",
        "|---|---|" + "---:|" * (2 * len(SIZES)),
    ]
    for name, fps, status in rows:
        if fps is None:
            lines.append(f"| {name} | {status} | " + " | ".join("-" for _ in range(2 * len(SIZES))) + " |")
            continue
        cells = [f"{fps[f'{w}x{h}']:.1f}" for w, h in SIZES]
        ratios = [f"{fps[f'{w}x{h}'] / fps_np[f'{w}x{h}']:.2f}" for w, h in SIZES]
        lines.append(f"| {name} | {status} | " + " | ".join(cells + ratios) + " |")
    lines += [
        "",
        "The CPU cores may be shared with other jobs: compare the ratio column (same run), not absolute fps.",
        "",
        "Chosen: the numpy z-buffer, even where MuJoCo/EGL (software llvmpipe) is faster. It needs no GL library",
        "(MuJoCo's EGL/OSMesa back-ends need system libEGL + Mesa or libOSMesa that a fresh machine may lack), it",
        "renders per-vertex colours and arbitrary intrinsics (skew included), its depth is the exact surface z",
        "instead of a read-back of a non-linear depth buffer, and its bytes do not depend on the Mesa version.",
    ]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
