"""Contract tests of the relocate tasks (dhoi_bench.envs), parametrised over every registered task."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import dhoi_bench.envs as E  # noqa: E402
from dhoi_bench.core.errors import DhoiError, FormatError, MissingFileError, ValidationError  # noqa: E402
from dhoi_bench.envs.reference_plan import transform_arm, yaw_matrix  # noqa: E402
from dhoi_bench.envs.relocate import OBS_DIM, REWARD_TERMS, RelocateConfig  # noqa: E402
from dhoi_bench.retarget import constants as C  # noqa: E402
from dhoi_bench.retarget.adroit import forward_sites  # noqa: E402

TASKS = list(E.TASK_NAMES)


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    """A fresh cache, or `$DHOI_BENCH_TEST_CACHE` (benchmarks/bench_mutation.py: references built once by the
    unmutated code, reused by every mutant)."""
    shared = os.environ.get("DHOI_BENCH_TEST_CACHE")
    return Path(shared) if shared else tmp_path_factory.mktemp("dhoi-cache")


@pytest.fixture(scope="session")
def references(cache_dir):
    return {t: E.load_reference(t, cache_dir=cache_dir) for t in TASKS}


def make(task, references, cache_dir, **cfg):
    return E.RelocateEnv(references[task], E.TASKS[task], RelocateConfig(**cfg), cache_dir=cache_dir)


def test_eight_tasks_registered():
    assert len(TASKS) == 8
    for t in TASKS:
        assert E.gym_id(t) in gym.registry
    assert E.gym_id("relocate_mug") == "dhoi/Relocate-mug-v0"


@pytest.mark.parametrize("task", TASKS)
def test_check_env(task, references, cache_dir):
    env = make(task, references, cache_dir, training=True)
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (OBS_DIM,) and env.observation_space.dtype == np.float32
    assert env.action_space.dtype == np.float32


@pytest.mark.parametrize("task", TASKS)
def test_reward_is_sum_of_terms_and_no_nan(task, references, cache_dir):
    env = make(task, references, cache_dir, action_mode="absolute")
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=1)
    n_episodes, seen = 0, set()
    for _ in range(250):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 30))
        assert np.isfinite(obs).all() and np.isfinite(r)
        assert r == pytest.approx(sum(info[k] for k in REWARD_TERMS), abs=1e-9)
        assert info["action_mode"] == "absolute"
        seen.add(info["phase"])
        if term or trunc:
            assert {"success@10", "success@5", "success@3"} <= set(info)
            obs, _ = env.reset()
            n_episodes += 1
    assert n_episodes >= 2 and "approach" in seen


@pytest.mark.parametrize("task", TASKS)
def test_identical_rollouts_under_seed(task, references, cache_dir):
    outs = []
    for _ in range(2):
        env = make(task, references, cache_dir)
        env.action_space.seed(3)
        obs, info = env.reset(seed=7)
        traj = [obs]
        for _ in range(20):
            obs, r, *_ = env.step(env.action_space.sample())
            traj.append(obs)
            traj.append(np.array([r], np.float32))
        outs.append((np.concatenate(traj), info["goal"]))
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])
    env = make(task, references, cache_dir)
    _, other = env.reset(seed=8)
    assert not np.array_equal(other["goal"], outs[0][1])


def test_evaluation_runs_full_episode_and_training_can_terminate(references, cache_dir):
    task = "relocate_mug"
    env = make(task, references, cache_dir, episode_steps=60)
    env.reset(seed=0)
    n, done = 0, False
    while not done:
        _, _, term, trunc, info = env.step(-np.ones(30))
        n += 1
        assert not term
        done = trunc
    assert n == 60
    env = make(task, references, cache_dir, training=True, action_mode="absolute")
    env.reset(seed=0)
    for n in range(200):
        _, _, term, trunc, _ = env.step(-np.ones(30))  # hand driven to its limits: fails the pre-grasp
        if term or trunc:
            break
    assert term and n < 60


def test_arm_transform_matches_forward_kinematics(references):
    from dhoi_bench.retarget.adroit import hand_model, site_ids
    import mujoco

    model, _ = hand_model()
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    from dhoi_bench.envs.reference_plan import ForearmRest

    fid = model.body("forearm").id
    rest = ForearmRest(d.xpos[fid].copy(), d.xmat[fid].reshape(3, 3).copy())
    ref = references["relocate_mug"]
    R_g, t_g = yaw_matrix(np.radians(12.0)), np.array([0.01, -0.03, 0.0])
    q = transform_arm(ref.robot_qpos[::10], R_g, t_g, rest)
    kp = forward_sites(model, q, site_ids(model, C.ROBOT_KEYPOINT_SITES))
    np.testing.assert_allclose(kp, ref.robot_keypoints[::10] @ R_g.T + t_g, atol=1e-6)


def test_open_loop_replay_lifts(references, cache_dir, capsys):
    lifted = []
    for task in TASKS:
        env = make(task, references, cache_dir)
        env.reset(seed=0)
        rise, done = 0.0, False
        while not done:
            _, _, term, trunc, info = env.step(np.zeros(30))
            rise = max(rise, info["object_rise"])
            done = term or trunc
        if rise > 0.03:
            lifted.append(task)
    with capsys.disabled():
        print(f"\nopen-loop replay lifts the object > 3 cm in {len(lifted)}/8 tasks: {lifted}")
    assert len(lifted) >= 1


def test_bad_sources_give_clear_errors(tmp_path, cache_dir):
    with pytest.raises(MissingFileError, match="does not exist"):
        E.load_reference("relocate_mug", tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    with pytest.raises(FormatError, match="not a RobotReference"):
        E.load_reference("relocate_mug", bad)
    txt = tmp_path / "ref.txt"
    txt.write_text("hello")
    with pytest.raises(FormatError):
        E.load_reference("relocate_mug", txt)
    empty = tmp_path / "src"
    empty.mkdir()
    with pytest.raises(MissingFileError, match="source.json"):
        E.make_task("relocate_mug", source=empty, cache_dir=cache_dir)
    from dhoi_bench.core.trajectory import write_source_meta

    write_source_meta(empty, "empty", "none")
    with pytest.raises(ValidationError, match="no clip of 025_mug"):
        E.make_task("relocate_mug", source=empty, cache_dir=cache_dir)
    with pytest.raises(ValidationError, match="unknown task"):
        E.make_task("relocate_banana")
    with pytest.raises(DhoiError):
        RelocateConfig(action_mode="delta")


def test_reference_npz_and_gym_make(references, cache_dir, tmp_path):
    path = tmp_path / "ref.npz"
    references["relocate_cracker_box"].save(path)
    env = gym.make(E.gym_id("relocate_cracker_box"), source=path, cache_dir=cache_dir)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (OBS_DIM,)
    env.close()


_RENDER_SCRIPT = """
import sys
import mujoco
import numpy as np
import dhoi_bench.envs as E
from dhoi_bench.core.errors import NotAvailableError

cache, out, W, H = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
env = E.RelocateEnv(E.load_reference("relocate_mug", cache_dir=cache), "025_mug", cache_dir=cache,
                    render_mode="rgb_array", width=W, height=H)
env.reset(seed=0)
try:
    img = env.render()
except NotAvailableError as exc:
    print("NotAvailableError:", exc)
    sys.exit(3)
m, d = env.model, env.data
m.light_castshadow[:] = 0  # no shadows, no reflections: the pixels that change are the object's own
m.mat_reflectance[:] = 0.0
img = env.render()
obj, cam = m.body("object").id, m.camera("view").id
com = d.xipos[obj].copy()
verts = []  # world vertices of the object's visible meshes
for g in range(m.ngeom):
    if m.geom_bodyid[g] == obj and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH and m.geom_rgba[g, 3] > 0 and m.geom_group[g] < 3:
        k = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[k]: m.mesh_vertadr[k] + m.mesh_vertnum[k]]
        verts.append(d.geom_xpos[g] + v @ d.geom_xmat[g].reshape(3, 3).T)
a = m.jnt_qposadr[m.body_jntadr[obj]]
d.qpos[a: a + 3] += [100.0, 100.0, 0.0]  # the object far out of view, nothing else changed
mujoco.mj_forward(m, d)
img_without = env.render()
np.savez(out, img=img, img_without=img_without, com=com, verts=np.concatenate(verts), cam_pos=d.cam_xpos[cam], cam_mat=d.cam_xmat[cam].reshape(3, 3),
         fovy=m.cam_fovy[cam])
env.close()
"""


def _run_render(tmp_path, cache_dir, backend: str | None, W: int, H: int):
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY")}
    if backend is not None:
        env["MUJOCO_GL"] = backend  # read by mujoco at import: only a fresh process can choose it
    out = tmp_path / f"render-{backend}.npz"
    proc = subprocess.run([sys.executable, "-c", _RENDER_SCRIPT, str(cache_dir), str(out), str(W), str(H)],
                          env=env, capture_output=True, text=True, timeout=300)
    return proc, out


def test_render_headless_shows_the_object_where_the_camera_projects_it(cache_dir, tmp_path):
    """Offscreen rendering of the "view" camera under MUJOCO_GL=egl (osmesa as the fallback): a real image, and
    the pixels that change when the object is moved out of view (shadows and reflections off) cover the
    projection of its centre of mass and span the projection of its mesh vertices (pinhole of that camera)."""
    W, H = 256, 192
    for backend in ("egl", "osmesa"):
        proc, out = _run_render(tmp_path, cache_dir, backend, W, H)
        if proc.returncode == 0:
            break
        assert proc.returncode == 3, proc.stderr[-3000:]  # only "no GL" may stop it
        assert "MUJOCO_GL" in proc.stdout
    else:
        pytest.skip(f"no offscreen GL backend (egl, osmesa) on this machine: {proc.stdout.strip()[-300:]}")
    r = np.load(out)
    img, img_without = r["img"], r["img_without"]
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50  # not blank, not one flat colour
    # pinhole of the MuJoCo camera: it looks along -z of cam_mat, y up, fovy vertical
    p = r["cam_mat"].T @ (r["com"] - r["cam_pos"])
    assert p[2] < 0, "the object is behind the camera"
    f = 0.5 * H / np.tan(np.radians(float(r["fovy"])) / 2)

    def project(x):  # (N, 3) world -> (N, 2) continuous pixel coordinates (u right, v down; pixel c spans [c, c+1))
        pc = (x - r["cam_pos"]) @ r["cam_mat"]
        return np.stack([W / 2 + f * pc[:, 0] / -pc[:, 2], H / 2 - f * pc[:, 1] / -pc[:, 2]], axis=1)

    (u, v), = project(r["com"][None])
    assert 0 <= u < W and 0 <= v < H
    obj = np.abs(img.astype(int) - img_without.astype(int)).max(axis=2) > 8  # (H, W) the object's pixels
    assert 0.002 < obj.mean() < 0.5
    col, row = int(u), int(v)
    assert obj[row - 1: row + 2, col - 1: col + 2].all(), "the object's centre of mass does not project onto it"
    uv = project(r["verts"])
    rows, cols = np.nonzero(obj)
    box_img = np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1])
    box_mesh = np.concatenate([uv.min(axis=0), uv.max(axis=0)])
    np.testing.assert_allclose(box_img, box_mesh, atol=1.5)  # the silhouette's extent, to a pixel


def test_render_without_gl_backend_names_mujoco_gl(cache_dir, tmp_path):
    proc, _ = _run_render(tmp_path, cache_dir, None, 32, 24)
    if proc.returncode == 0:
        pytest.skip("a default GL context could be created without MUJOCO_GL (a display is available)")
    assert proc.returncode == 3, proc.stderr[-3000:]
    assert "MUJOCO_GL=egl" in proc.stdout


@pytest.mark.parametrize("task", list(E.TASKS))
def test_zero_action_ground_truth_training_episodes_run_to_the_end(task):
    """In training mode the ground-truth reference followed with a zero residual is never terminated: an
    early-contact rule that fires on the reference's own staged closure (it touched 5-7 frames before the
    pre-grasp frame) ended every training episode in the approach phase, so PPO never saw the grasp or the lift."""
    import warnings

    from dhoi_bench.rl import make_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = make_env(task, None, "residual", training=True)
    env.reset(seed=5_000_000)
    for _ in range(1000):
        _, _, terminated, truncated, info = env.step(np.zeros(env.action_space.shape))
        assert not terminated, f"{task}: terminated at phase {info['phase']}"
        if truncated:
            break
    assert truncated and info["phase"] == "hold"
