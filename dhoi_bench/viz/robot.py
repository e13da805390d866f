"""`dhoi-bench viz retarget`: a human clip beside its retargeted Adroit reference replayed in MuJoCo (and a policy).

Glossary: T frames of the clip and of its reference, E control steps of the policy's episode, H x W panel [px].

Panels, left to right; video frame k shows frame min(k, n - 1) of each panel's n frames (the env follows one
reference frame per control step, so the indices line up until the reference is cut for the goal line), at the
clip's frame rate:
1. human: the clip's MANO hand (orange) and object (blue) by the numpy renderer, from a look-at camera (up =
   -gravity) that frames the wrist and the object over the whole clip: from the clip's camera direction for a
   camera-frame clip, from the front and above for a world-frame one. Where the clip marks contact
   (`HOITrajectory.contact`, when it has it) the hand vertices within `CONTACT_RADIUS` of the object's surface
   are drawn as yellow dots.
2. reference: `RobotReference.robot_qpos` and `object_pose` written into MuJoCo's qpos frame by frame
   (`mj_forward`, no dynamics; the goal marker hidden), rendered offscreen (`--camera side`: from the side of the
   object's start; `view`: the scene's camera, behind the forearm); at the
   frames where the reference marks contact (`RobotReference.contact`) MuJoCo's hand-object contact points are
   drawn on the object as yellow spheres (the object half transparent).
3. policy (`--policy RUN_DIR`): RUN_DIR/checkpoint.zip acting deterministically in one evaluation-mode episode
   (reset seed `--episode-seed`, default the first episode `rl` scores), with the env's actual hand-object
   contacts drawn the same way.

Sources are those of `dhoi-bench rl --source` (`dhoi_bench.rl.resolve_source`): `gt` = the task's built-in
held-out clip (regenerated as `envs.tasks.synth_reference` makes it), a trajectory source directory (its first
clip of the task's object, or `--clip-id`).

Offscreen OpenGL (`gl_backend`): the context is opened directly, not through `mujoco.Renderer`, so it does not
depend on the MUJOCO_GL seen when mujoco was first imported: the backend MUJOCO_GL names (egl, osmesa or glfw),
else EGL, then OSMesa, the first that opens a MuJoCo rendering context in a probe process; when none does,
`NotAvailableError` in one line (`viz recon` needs no OpenGL). Shadows and multisampling are off (`Offscreen`).
MuJoCo aborts a process that opens a rendering context after one failed there, so run the robot panels in a
process of their own (the CLI does) where a `mujoco.Renderer` may have failed before.

Checkpoint: stable-baselines3's `PPO.load` with every cloudpickled entry of the zip's `data` replaced
(`custom_objects`: the env's spaces, `ActorCriticPolicy` with the network sizes read from the weights and tanh
activations as `rl` trains, constant schedules), and the weights read with torch's `weights_only`: nothing in
the file is run. A checkpoint with other pickled entries is refused (`FormatError`).
"""
from __future__ import annotations

import functools
import importlib
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dhoi_bench.configs import VizRetargetConfig
from dhoi_bench.core.errors import FormatError, MissingFileError, NotAvailableError, ValidationError
from dhoi_bench.core.trajectory import HOITrajectory
from dhoi_bench.viz.output import check_out, draw_caption, panel_row, write_mp4
from dhoi_bench.viz.recon import HAND_COLOR, OBJECT_COLOR

CONTACT_RADIUS = 0.005  # [m] human contact dots: hand vertices this close to the object's surface
CONTACT_RGBA = (1.0, 0.95, 0.1, 1.0)  # yellow: apart from the hand (orange, ivory) and objects (blue, red)
CONTACT_SPHERE = 0.006  # [m] radius of the robot's contact markers
FOV_Y = np.radians(40.0)  # vertical field of view of the human panel's camera


def human_clip_and_reference(task: str, source: str, path: Path | None, clip_id: str | None):
    """(the clip as `HOITrajectory`, its `RobotReference`) of `source` for `task` (module docstring); `path` is
    `dhoi_bench.rl.resolve_source(source)` (None: the built-in held-out clip)."""
    from dhoi_bench.core.trajectory import load_source
    from dhoi_bench.envs.tasks import TASKS, load_reference, synth_clip

    if path is None:
        if clip_id is not None:
            raise ValidationError("--clip-id: the gt source is the task's one built-in held-out clip; leave it out")
        traj, ref = synth_clip(task), load_reference(task)
    elif not path.is_dir():
        raise ValidationError(f"--source {source}: a RobotReference .npz has no human clip; give a trajectory "
                              "source directory or one of gt, input, smoothing, dynamichoi")
    else:
        src = load_source(path)
        if clip_id is None:
            clip_id = next((c for c in src.clip_ids if src.load(c).object_name == TASKS[task]), None)
            if clip_id is None:
                raise ValidationError(f"--source {source}: no clip of {TASKS[task]} (task {task}) among its "
                                      f"{len(src)} clips")
        elif clip_id not in src.clip_ids:
            raise MissingFileError(f"--clip-id {clip_id!r}: not in {path} ({len(src)} clips, e.g. "
                                   f"{', '.join(src.clip_ids[:3])})")
        traj, ref = src.load(clip_id), load_reference(task, path, clip_id)
    if traj.num_frames != ref.num_frames:
        raise FormatError(f"--source {source}: clip {traj.clip_id} has {traj.num_frames} frames, its reference "
                          f"{ref.num_frames}")
    return traj, ref


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """T_world_cam (4, 4) of an OpenCV camera (x right, y down, z forward) at `eye` looking at `target`."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking along up: any right vector
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x = x / np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


class HumanPanels:
    """The human panel of every frame of a clip (module docstring, panel 1)."""

    def __init__(self, traj: HOITrajectory, width: int, height: int) -> None:
        from scipy.spatial import cKDTree

        from dhoi_bench.core.eval.evaluate import hand_outputs
        from dhoi_bench.core.hand.mano import ManoLayer, load_mano
        from dhoi_bench.core.world.objects import load_object, sample_surface_points

        self.traj, self.width, self.height = traj, int(width), int(height)
        layer = ManoLayer(load_mano(None, side=traj.side)).double()
        joints, self.verts = hand_outputs(layer, traj)                              # (T, 21, 3), (T, V, 3)
        self.faces = layer.faces.numpy()
        mesh = load_object(traj.object_name)
        self.obj_v, self.obj_f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
        self._surface = cKDTree(sample_surface_points(mesh, 4000, seed=0))
        up = -traj.gravity / np.linalg.norm(traj.gravity)
        pts = np.concatenate([joints[:, 0], traj.obj_trans])                        # (2T, 3)
        centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        radius = np.linalg.norm(pts - centre, axis=1).max() + 0.1                   # + hand and object extent
        if traj.frame == "camera":
            view = -centre / np.linalg.norm(centre)                                 # towards the clip's camera
        else:
            ahead = np.array([0.0, -1.0, 0.0])                                      # as the scene's view camera
            front = ahead - up * (up @ ahead)
            view = front / np.linalg.norm(front) + 0.8 * up
            view = view / np.linalg.norm(view)
        self.T_world_cam = look_at(centre + view * radius / np.tan(FOV_Y / 2), centre, up)
        f = 0.5 * self.height / np.tan(FOV_Y / 2)
        self.K = np.array([[f, 0.0, 0.5 * (self.width - 1)], [0.0, f, 0.5 * (self.height - 1)], [0.0, 0.0, 1.0]])

    def __len__(self) -> int:
        return self.traj.num_frames

    def contact_verts(self, t: int) -> np.ndarray:
        """(n, 3) hand vertices within `CONTACT_RADIUS` of the object's surface at frame t (none without contact)."""
        if self.traj.contact is None or not self.traj.contact[t]:
            return np.zeros((0, 3))
        R, p = self.traj.obj_rotmat[t], self.traj.obj_trans[t]
        d, _ = self._surface.query((self.verts[t] - p) @ R)
        return self.verts[t][d < CONTACT_RADIUS]

    def __getitem__(self, t: int) -> np.ndarray:
        from dhoi_bench.core.world.render import RenderMesh, render_frame

        tr = self.traj
        meshes = [RenderMesh(self.verts[t], self.faces, np.array(HAND_COLOR), 1),
                  RenderMesh(self.obj_v @ tr.obj_rotmat[t].T + tr.obj_trans[t], self.obj_f, np.array(OBJECT_COLOR), 2)]
        rgb, seg, _ = render_frame(meshes, self.K, self.T_world_cam, self.width, self.height)
        rgb = rgb.copy()
        dots = self.contact_verts(t)
        if len(dots):
            R, c = self.T_world_cam[:3, :3], self.T_world_cam[:3, 3]
            uvw = ((dots - c) @ R) @ self.K.T
            uv = np.round(uvw[:, :2] / uvw[:, 2:]).astype(int)
            for u, v in uv:
                if 0 <= u < self.width and 0 <= v < self.height and seg[v, u]:
                    rgb[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2] = (np.array(CONTACT_RGBA[:3]) * 255).astype(np.uint8)
        flag = "  contact" if tr.contact is not None and tr.contact[t] else ""
        return draw_caption(rgb, f"human {tr.side}  f{t}{flag}")


# ------------------------------------------------------------------------------------------------ MuJoCo side
_PROBE = ("import importlib, sys, mujoco; ctx = importlib.import_module('mujoco.' + sys.argv[1]).GLContext(16, 16); "
          "ctx.make_current(); mujoco.MjrContext(mujoco.MjModel.from_xml_string('<mujoco/>'), 150)")


@functools.lru_cache(maxsize=1)
def gl_backend() -> str:
    """The OpenGL backend MuJoCo's offscreen rendering uses in this process (module docstring).

    Each candidate is tried in a fresh Python process first: PyOpenGL binds one platform per process, and MuJoCo
    aborts the process that asks for a second rendering context after one failed. A process that has already
    imported PyOpenGL has only the platform it bound.
    """
    if "OpenGL" in sys.modules:
        bound = os.environ.get("PYOPENGL_PLATFORM", "")
        candidates = [bound if bound in ("egl", "osmesa") else "glfw"]
    else:
        wanted = os.environ.get("MUJOCO_GL", "").lower().strip()
        candidates = ([wanted] if wanted in ("egl", "osmesa", "glfw") else []) + [b for b in ("egl", "osmesa")
                                                                                 if b != wanted]
    failures = []
    for backend in candidates:
        env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
        env.update({"MUJOCO_GL": backend, **({"PYOPENGL_PLATFORM": backend} if backend != "glfw" else {})})
        try:
            probe = subprocess.run([sys.executable, "-c", _PROBE, backend], env=env, capture_output=True, text=True,
                                   timeout=120)
        except (OSError, subprocess.SubprocessError) as exc:
            failures.append(f"{backend}: {exc!r}")
            continue
        if probe.returncode == 0:
            return backend
        errors = [ln for ln in probe.stderr.splitlines() if re.match(r"^[\w.]+(Error|Exception)\b", ln)]
        failures.append(f"{backend}: {errors[0] if errors else f'exit status {probe.returncode}'}")  # the first: not
        # the noise of the failed context's __del__ that follows it
    bound = " (PyOpenGL in this process is bound to it: MUJOCO_GL when mujoco was imported)" if len(candidates) == 1 \
        and "OpenGL" in sys.modules else ""
    raise NotAvailableError(f"no OpenGL context for MuJoCo offscreen rendering ({'; '.join(failures)}){bound}; "
                            "install libEGL + Mesa (MUJOCO_GL=egl) or libOSMesa (MUJOCO_GL=osmesa); `viz recon` "
                            "needs no OpenGL")


def _gl_context(width: int, height: int):
    """(an offscreen OpenGL context made current, its backend name)."""
    backend = gl_backend()
    try:
        ctx = importlib.import_module(f"mujoco.{backend}").GLContext(width, height)
        ctx.make_current()
    except Exception as exc:  # noqa: BLE001 - missing libraries and context failures come in many types
        raise NotAvailableError(f"MuJoCo offscreen rendering on {backend} failed in this process ("
                                f"{type(exc).__name__}: {exc}); run `dhoi-bench viz retarget` in a fresh process"
                                ) from exc
    return ctx, backend


SIDE_CAMERA = {"distance": 0.8, "azimuth": 180.0, "elevation": -20.0}  # [m], [deg]: the grasp seen from its side


class Offscreen:
    """MuJoCo offscreen renderer of one model, with extra marker spheres per frame.

    Cameras: "side" (default) a free camera `SIDE_CAMERA` looking at `lookat` (3,) [m] (the object's start, 12 cm
    up: the scene's `view` camera looks along the forearm, which hides the grasp); "view" the scene's camera.

    Software OpenGL (Mesa llvmpipe) is slow at what the scene asks for by default, so this renderer draws a copy
    of the model without multisampling (`samples`; the scene's 8x MSAA costs about 35 ms a 320 x 240 frame here,
    none about 4 ms) and without shadows (4096^2 shadow maps: about 130 ms a frame).
    """

    def __init__(self, model, width: int, height: int, camera: str = "side", lookat=(0.0, 0.0, 0.12),
                 samples: int = 0) -> None:
        import copy

        import mujoco

        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValidationError(f"panel {width} x {height} exceeds MuJoCo's offscreen buffer "
                                  f"{model.vis.global_.offwidth} x {model.vis.global_.offheight}")
        model = copy.deepcopy(model)  # the same structure (it draws the original's MjData); its own visual options
        model.vis.quality.offsamples = int(samples)
        self.model, self.width, self.height = model, int(width), int(height)
        self._ctx, self.backend = _gl_context(self.width, self.height)
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=10_000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        if camera == "view":
            self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            self._cam.fixedcamid = model.camera("view").id
        elif camera == "side":
            self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            self._cam.lookat[:] = np.asarray(lookat, dtype=np.float64)
            for name, value in SIDE_CAMERA.items():
                setattr(self._cam, name, value)
        else:
            raise ValidationError(f"camera: got {camera!r}, expected 'side' or 'view'")
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)

    def render(self, data, markers: np.ndarray = np.zeros((0, 3)), see_through: tuple[int, ...] = ()) -> np.ndarray:
        """(H, W, 3) uint8 of `data` (kinematics already computed), with yellow spheres at `markers` (n, 3) [m];
        while there are markers, the geoms `see_through` are drawn half transparent (the markers lie on or in them)."""
        import mujoco

        self._ctx.make_current()
        mujoco.mjv_updateScene(self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value,
                               self._scene)
        if len(markers) and see_through:
            for g in self._scene.geoms[: self._scene.ngeom]:
                if g.objtype == mujoco.mjtObj.mjOBJ_GEOM.value and g.objid in see_through:
                    g.rgba[3] = 0.45
        for p in markers:
            if self._scene.ngeom >= self._scene.maxgeom:
                break
            mujoco.mjv_initGeom(self._scene.geoms[self._scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE.value,
                                np.array([CONTACT_SPHERE, 0.0, 0.0]), np.asarray(p, dtype=np.float64),
                                np.eye(3).ravel(), np.array(CONTACT_RGBA, dtype=np.float32))
            self._scene.ngeom += 1
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._con)
        return np.flipud(self._rgb).copy()

    def close(self) -> None:
        self._con.free()
        self._ctx.free()


def contact_points(scene, data) -> np.ndarray:
    """(n, 3) world points [m] on the object's surface of the current hand-object contacts of a relocate scene.

    MuJoCo puts a contact at the midpoint between the two surfaces, its normal n pointing from geom1 to geom2 and
    dist their signed distance, so geom1's surface point is pos - n dist / 2 and geom2's pos + n dist / 2.
    """
    obj, hand = set(scene.object_geom_ids.tolist()), set(scene.hand_geom_ids.tolist())
    pts = []
    for c in data.contact[: data.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        if (g1 in obj and g2 in hand) or (g2 in obj and g1 in hand):
            sign = -1.0 if g1 in obj else 1.0
            pts.append(c.pos + sign * 0.5 * c.dist * c.frame[:3])
    return np.array(pts).reshape(-1, 3)


def _robot_panel(renderer: Offscreen, scene, data, text: str, contacts: bool) -> np.ndarray:
    """One robot panel: the scene of `data`, its hand-object contact points when `contacts`, a caption."""
    marks = contact_points(scene, data) if contacts else np.zeros((0, 3))
    return draw_caption(renderer.render(data, marks, (int(scene.model.geom("object_visual").id),)), text)


def reference_panels(env, ref, renderer: Offscreen) -> list[np.ndarray]:
    """The reference panel of every frame (module docstring, panel 2)."""
    import mujoco

    import dhoi_bench.retarget.constants as C

    m, d, sc = env.model, mujoco.MjData(env.model), env.scene
    quat, a, out = np.empty(4), sc.object_qpos_adr, []
    for t in range(ref.num_frames):
        d.qpos[: C.N_JOINTS] = ref.robot_qpos[t]
        d.qpos[a: a + 3] = ref.object_pose[t, :3, 3]
        mujoco.mju_mat2Quat(quat, ref.object_pose[t, :3, :3].ravel())
        d.qpos[a + 3: a + 7] = quat
        d.mocap_pos[sc.goal_mocap_id] = (0.0, 0.0, -1.0)  # the goal marker, out of sight under the table
        mujoco.mj_forward(m, d)
        flag = "  contact" if ref.contact[t] else ""
        out.append(_robot_panel(renderer, sc, d, f"reference  f{t}{flag}", bool(ref.contact[t])))
    return out


def _layer_sizes(state: dict, prefix: str) -> list[int]:
    sizes, i = [], 0
    while f"{prefix}.{i}.weight" in state:
        sizes.append(int(state[f"{prefix}.{i}.weight"].shape[0]))
        i += 2  # Linear, activation, Linear, ...
    return sizes


def load_policy(run_dir: Path, env) -> Callable[[np.ndarray], np.ndarray]:
    """obs -> deterministic action of the PPO checkpoint `run_dir/checkpoint.zip` (module docstring)."""
    import io
    import json
    import zipfile

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.buffers import RolloutBuffer
    from stable_baselines3.common.policies import ActorCriticPolicy

    path = Path(run_dir) / "checkpoint.zip"
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
            state = torch.load(io.BytesIO(z.read("policy.pth")), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - a corrupt zip, missing members, refused pickles
        raise FormatError(f"{path}: not a readable stable-baselines3 checkpoint ({type(exc).__name__}: {exc})") from exc
    arch = {"pi": _layer_sizes(state, "mlp_extractor.policy_net"), "vf": _layer_sizes(state, "mlp_extractor.value_net")}
    const = lambda _progress: 0.0  # noqa: E731 - schedules are not used for acting
    replace = {"policy_class": ActorCriticPolicy, "policy_kwargs": {"net_arch": arch, "activation_fn": torch.nn.Tanh},
               "observation_space": env.observation_space, "action_space": env.action_space,
               "rollout_buffer_class": RolloutBuffer, "clip_range": const, "lr_schedule": const}
    pickled = {k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v}
    if pickled - set(replace):
        raise FormatError(f"{path}: holds pickled entries {sorted(pickled - set(replace))} that are not read "
                          "(nothing in a checkpoint is run); save it with `dhoi-bench rl`")
    try:
        model = PPO.load(path, device="cpu", custom_objects={k: replace[k] for k in pickled})
    except Exception as exc:  # noqa: BLE001 - shape mismatches, other algorithms
        raise FormatError(f"{path}: not a PPO relocate policy ({type(exc).__name__}: {exc})") from exc
    return lambda obs: model.predict(obs, deterministic=True)[0]


def policy_panels(env, predict, seed: int, renderer: Offscreen) -> list[np.ndarray]:
    """The policy panel of every step of one evaluation episode (module docstring, panel 3)."""
    obs, _ = env.reset(seed=seed)
    out = [_robot_panel(renderer, env.scene, env.data, "policy  t0", True)]
    done, t = False, 0
    while not done:
        obs, _, term, trunc, info = env.step(predict(obs))
        done, t = term or trunc, t + 1
        text = f"policy  t{t}  goal {100 * info['object_to_goal']:.1f} cm"
        out.append(_robot_panel(renderer, env.scene, env.data, text, True))
    return out


def check_policy_dir(run_dir: Path, task: str) -> None:
    """Raise unless `run_dir` holds checkpoint.zip and is not a run of another task (`rl`'s OUT/<task>/... path)."""
    from dhoi_bench.envs.tasks import TASK_NAMES

    if not Path(run_dir).is_dir():
        raise MissingFileError(f"--policy {run_dir}: run directory not found (`dhoi-bench rl` prints the one it "
                               "writes)")
    if not (Path(run_dir) / "checkpoint.zip").is_file():
        raise MissingFileError(f"--policy {run_dir}: no checkpoint.zip there; name a `dhoi-bench rl` run directory")
    other = [p for p in Path(run_dir).resolve().parts if p in TASK_NAMES and p != task]
    if other:
        raise ValidationError(f"--policy {run_dir}: a run of task {other[-1]}, not {task}")


def viz_retarget(cfg: VizRetargetConfig) -> dict:
    """Write the side-by-side video of `cfg` (module docstring).

    Returns:
        {"out": path, "frames": N, "panels": S, "width": W, "height": H, "backend": GL backend, "seconds": wall
        time of rendering and writing [s]}.
    """
    from tqdm import tqdm

    from dhoi_bench.envs import RelocateConfig, RelocateEnv
    from dhoi_bench.envs.tasks import TASKS
    from dhoi_bench.rl import resolve_source

    check_out(cfg.out, (".mp4",))
    if cfg.policy is not None:
        check_policy_dir(cfg.policy, cfg.task)
    path = resolve_source(cfg.source)
    gl_backend()  # before the slow parts: no OpenGL, no robot panels
    traj, ref = human_clip_and_reference(cfg.task, cfg.source, path, cfg.clip_id)
    env = RelocateEnv(ref, TASKS[cfg.task], RelocateConfig(action_mode=cfg.action_mode, training=False))
    predict = load_policy(cfg.policy, env) if cfg.policy is not None else None
    t0 = time.perf_counter()
    lookat = ref.object_pose[0, :3, 3] * np.array([1.0, 1.0, 0.0]) + np.array([0.0, 0.0, 0.12])
    renderer = Offscreen(env.model, cfg.width, cfg.height, cfg.camera, lookat)
    try:
        columns: list = [HumanPanels(traj, cfg.width, cfg.height), reference_panels(env, ref, renderer)]
        if predict is not None:
            columns.append(policy_panels(env, predict, cfg.episode_seed, renderer))
    finally:
        renderer.close()
    n = max(len(c) for c in columns)
    rows = (panel_row([c[min(k, len(c) - 1)] for c in columns])
            for k in tqdm(range(n), desc="viz retarget", unit="frame", disable=not cfg.progress))
    try:
        write_mp4(cfg.out, rows, fps=traj.fps)
    finally:
        env.close()
    return {"out": Path(cfg.out), "frames": n, "panels": len(columns), "width": cfg.width, "height": cfg.height,
            "backend": renderer.backend, "seconds": time.perf_counter() - t0}
