"""The dm_env view of the relocate tasks (`dhoi_bench.envs.dm_env_task`).

dm_env's own contract tests (`dm_env.test_utils.EnvironmentTestMixin`) on two tasks, one ending its episodes by
truncation and one by training-mode termination; step-by-step equality of rewards, observations and the MuJoCo
object pose with the Gymnasium env under the same seed and actions; the discount at termination (0) and
truncation (1); seeding.
"""
from __future__ import annotations

import functools
import tempfile

import numpy as np
import pytest

dm_env = pytest.importorskip("dm_env")
pytest.importorskip("tree")  # dm_env.test_utils needs dm-tree
pytest.importorskip("mujoco")

from absl.testing import absltest  # noqa: E402
from dm_env import specs, test_utils  # noqa: E402

import dhoi_bench.envs as E  # noqa: E402
from dhoi_bench.core.errors import ShapeError, ValidationError  # noqa: E402
from dhoi_bench.envs.dm_env_view import RelocateDmEnv  # noqa: E402
from dhoi_bench.envs.relocate import OBS_DIM, RelocateConfig  # noqa: E402
from dhoi_bench.retarget import constants as C  # noqa: E402

TWO_TASKS = ("relocate_mug", "relocate_sugar_box")
# A private cache (references, CoACD parts), shared by the pytest tests and the absltest classes below.
_CACHE = tempfile.TemporaryDirectory(prefix="dhoi-dm-env-")


@functools.lru_cache(maxsize=None)
def reference(task: str):
    return E.load_reference(task, cache_dir=_CACHE.name)


def view(task: str, seed=0, **cfg) -> RelocateDmEnv:
    return E.dm_env_task(task, source=reference(task), config=RelocateConfig(**cfg), cache_dir=_CACHE.name, seed=seed)


def gym_twin(task: str, **cfg) -> E.RelocateEnv:
    return E.make_task(task, source=reference(task), config=RelocateConfig(**cfg), cache_dir=_CACHE.name)


def random_actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (n, C.N_JOINTS)).astype(np.float32)


def object_pose(env: E.RelocateEnv) -> np.ndarray:
    """(7,) free-joint qpos of the object + (3,) centre of mass + (9,) rotation, straight from the MuJoCo data."""
    a, b = env.scene.object_qpos_adr, env.scene.object_body_id
    return np.concatenate([env.data.qpos[a: a + 7], env.data.xipos[b], env.data.xmat[b]])


# ------------------------------------------------------------------------------ dm_env's own contract tests
class _Contract(test_utils.EnvironmentTestMixin):
    """EnvironmentTestMixin on one task; the action sequence is long enough to end episodes (checked below)."""

    task: str
    config: dict

    def make_object_under_test(self):
        return view(self.task, seed=0, **self.config)

    def make_action_sequence(self):
        yield from random_actions(40)

    def test_action_sequence_reaches_last_then_first(self):
        # The mixin only logs when no episode ends; here an end of episode is required.
        types = [self.reset_environment().step_type]
        for action in self.make_action_sequence():
            types.append(self.step_environment(action).step_type)
        last = [i for i, t in enumerate(types) if t is dm_env.StepType.LAST]
        self.assertGreaterEqual(len(last), 1)
        self.assertIs(types[last[0] + 1], dm_env.StepType.FIRST)


class TestMugTruncationContract(_Contract, absltest.TestCase):
    task, config = "relocate_mug", {"episode_steps": 8}


class TestSugarBoxTerminationContract(_Contract, absltest.TestCase):
    task, config = "relocate_sugar_box", {"training": True, "action_mode": "absolute"}


# ------------------------------------------------------------------------------------------- specs
def test_specs_are_derived_from_the_gym_spaces():
    env = view("relocate_mug")
    a, o = env.action_spec(), env.observation_spec()
    assert isinstance(a, specs.BoundedArray) and a.name == "action"
    assert a.shape == env.gym_env.action_space.shape == (C.N_JOINTS,) and a.dtype == np.float32
    np.testing.assert_array_equal(a.minimum, -1.0)
    np.testing.assert_array_equal(a.maximum, 1.0)
    assert type(o) is specs.Array and o.name == "observation"  # unbounded Box -> plain Array
    assert o.shape == (OBS_DIM,) and o.dtype == np.float32
    assert env.reward_spec().dtype == np.float64 and env.discount_spec().dtype == np.float64
    assert isinstance(env.gym_env, E.RelocateEnv)


def test_wrong_action_shape_and_bad_seed_are_refused():
    env = view("relocate_mug")
    env.reset()
    with pytest.raises(ShapeError, match=r"\(1, 30\).*\(30,\)"):
        env.step(np.zeros((1, C.N_JOINTS)))  # the Gymnasium env would silently reshape it
    with pytest.raises(ValidationError, match="seed"):
        RelocateDmEnv(env.gym_env, seed=-1)
    with pytest.raises(ValidationError, match="seed"):
        RelocateDmEnv(env.gym_env, seed=1.5)


# --------------------------------------------------------------------- same physics and reward as Gymnasium
@pytest.mark.parametrize("task", TWO_TASKS)
def test_same_seed_and_actions_as_gymnasium_step_by_step(task):
    """50 actions through both: episode k of the view is the Gym env reset with seed 5 + k (one reset inside)."""
    seed, cfg = 5, {"episode_steps": 40}
    dm, twin = view(task, seed=seed, **cfg), gym_twin(task, **cfg)
    first = dm.reset()
    obs, _ = twin.reset(seed=seed)
    np.testing.assert_array_equal(first.observation, obs)
    start, moved, episodes = object_pose(twin)[:3], 0.0, 1
    for t, action in enumerate(random_actions(50, seed=3)):
        ts = dm.step(action)
        if ts.first():  # the view resets on the step after LAST; the action is ignored
            obs, _ = twin.reset(seed=seed + episodes)
            episodes += 1
            assert ts.reward is None and ts.discount is None and dm.episode_seed == seed + 1
        else:
            obs, reward, terminated, truncated, info = twin.step(action)
            assert ts.reward == reward, f"step {t}"  # to the float
            assert ts.discount == 1.0 and ts.last() == (terminated or truncated)
            assert dm.last_info["phase"] == info["phase"]
        np.testing.assert_array_equal(ts.observation, obs, err_msg=f"step {t}")
        np.testing.assert_array_equal(object_pose(dm.gym_env), object_pose(twin), err_msg=f"step {t}")
        if episodes == 1:
            moved = max(moved, float(np.linalg.norm(object_pose(twin)[:3] - start)))
    assert episodes == 2
    assert moved > 0.01  # the trajectory compared is not a resting object


def test_same_seed_reproduces_and_another_seed_does_not():
    def rollout(seed):
        env = view("relocate_mug", seed=seed, episode_steps=6)
        steps = [env.reset()] + [env.step(a) for a in random_actions(15, seed=1)]
        return [(s.step_type, s.reward, s.observation.copy()) for s in steps], env.last_info["goal"]

    a, goal_a = rollout(5)
    b, goal_b = rollout(5)
    c, goal_c = rollout(6)
    assert [x[:2] for x in a] == [x[:2] for x in b]
    assert all(np.array_equal(x[2], y[2]) for x, y in zip(a, b))
    np.testing.assert_array_equal(goal_a, goal_b)
    assert not np.allclose(goal_a, goal_c)
    g1 = view("relocate_mug", seed=np.random.default_rng(9))
    g2 = view("relocate_mug", seed=np.random.default_rng(9))
    np.testing.assert_array_equal(g1.reset().observation, g2.reset().observation)
    assert g1.episode_seed == g2.episode_seed is not None


# ------------------------------------------------------------------------------------------- discounts
def test_termination_gives_discount_zero():
    """Training mode, absolute random actions: the failed pre-grasp ends the episode (Gym `terminated`)."""
    cfg = {"training": True, "action_mode": "absolute"}
    dm, twin = view("relocate_sugar_box", seed=2, **cfg), gym_twin("relocate_sugar_box", **cfg)
    dm.reset()
    twin.reset(seed=2)
    for t, action in enumerate(random_actions(60, seed=4)):
        ts = dm.step(action)
        _, _, terminated, truncated, _ = twin.step(action)
        assert not truncated
        if ts.last():
            break
        assert ts.mid() and ts.discount == 1.0 and not terminated
    assert ts.last() and terminated, "no termination within 60 steps"
    assert ts.discount == 0.0 and t + 1 <= twin.plan.pregrasp
    assert dm.step(action).first()


def test_truncation_gives_discount_one():
    dm = view("relocate_mug", episode_steps=5)
    dm.reset()
    steps = [dm.step(a) for a in random_actions(5)]
    assert [s.step_type for s in steps] == [dm_env.StepType.MID] * 4 + [dm_env.StepType.LAST]
    assert [s.discount for s in steps] == [1.0] * 5


def test_close_closes_the_gym_env(monkeypatch):
    env = view("relocate_mug")
    calls = []
    monkeypatch.setattr(env.gym_env, "close", lambda: calls.append(1))
    env.close()
    assert calls == [1]
