"""A `dm_env.Environment` view of the relocate tasks, over the same `RelocateEnv` physics and reward.

`dm_env_task("relocate_mug")` builds the Gymnasium `RelocateEnv` with `make_task` and wraps it in
`RelocateDmEnv`; nothing of the scene, the physics or the reward is re-implemented here.

How a Gymnasium step maps onto a `dm_env.TimeStep`:
| Gymnasium | dm_env | discount |
|---|---|---|
| `reset(seed=...)` | `restart(obs)`, `StepType.FIRST` | None |
| `step` -> not terminated, not truncated | `transition`, `StepType.MID` | 1.0 |
| `step` -> `terminated` (training-mode early termination) | `termination`, `StepType.LAST` | 0.0 |
| `step` -> `truncated` (the episode's H steps are up) | `truncation`, `StepType.LAST` | 1.0 |
`step()` on a fresh view or after a LAST step resets instead (the action is ignored), as dm_env requires.
The discount is the environment's continuation factor, not the agent's gamma (0.95 in ViViDex). The Gymnasium
`info` dict has no place in a `TimeStep`; the last one is kept in `RelocateDmEnv.last_info`.

Seeding: with `seed=s` (int) the k-th episode (k = 0, 1, ...) is reset with the Gymnasium seed s + k, so an
episode of the view equals `gym_env.reset(seed=s + k)` followed by the same actions; with a
`numpy.random.Generator` each episode's seed is drawn from it; with None the Gymnasium env's own generator
continues (not reproducible).

Glossary: J = 30 hand joints (the action), O = 146 observation entries (`RelocateEnv`'s table).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import dm_env
import gymnasium as gym
import numpy as np
from dm_env import specs

from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.retarget.reference import RetargetConfig, RobotReference

__all__ = ["RelocateDmEnv", "box_spec", "dm_env_task"]


def box_spec(space: gym.spaces.Space, name: str) -> specs.Array:
    """The dm_env spec of a Gymnasium `Box`: `BoundedArray` if any bound is finite, else `Array`.

    Raises:
        ValidationError: `space` is not a `gymnasium.spaces.Box`.
    """
    if not isinstance(space, gym.spaces.Box):
        raise ValidationError(f"{name} space: got {type(space).__name__}, expected a gymnasium.spaces.Box")
    if np.isfinite(space.low).any() or np.isfinite(space.high).any():
        return specs.BoundedArray(space.shape, space.dtype, space.low.copy(), space.high.copy(), name=name)
    return specs.Array(space.shape, space.dtype, name=name)


class RelocateDmEnv(dm_env.Environment):
    """dm_env view of a Gymnasium relocate env (see the module docstring for the step and seeding rules).

    Specs: `action_spec()` BoundedArray (J,) float32 in [-1, 1] named "action"; `observation_spec()` Array (O,)
    float32 named "observation" (the layout is `RelocateEnv`'s observation table); reward float64 scalar,
    discount float64 in [0, 1] (dm_env's defaults).

    Args:
        gym_env: the env to wrap (a `RelocateEnv`, or any Gymnasium env with Box action and observation spaces).
        seed: int >= 0 (episode k uses seed + k), a `numpy.random.Generator` (one seed drawn per episode), or
            None (unseeded).
    """

    def __init__(self, gym_env: gym.Env, seed: int | np.random.Generator | None = None) -> None:
        if not isinstance(gym_env, gym.Env):
            raise ValidationError(f"gym_env: got {type(gym_env).__name__}, expected a gymnasium.Env")
        if isinstance(seed, (bool, np.bool_)) or not (
                seed is None or isinstance(seed, (int, np.integer, np.random.Generator))):
            raise ValidationError(f"seed: got {seed!r}, expected an int >= 0, a numpy Generator or None")
        if isinstance(seed, (int, np.integer)) and seed < 0:
            raise ValidationError(f"seed: got {seed}, expected an int >= 0")
        self._env = gym_env
        self._seed = seed
        self._action_spec = box_spec(gym_env.action_space, "action")
        self._observation_spec = box_spec(gym_env.observation_space, "observation")
        self._episode = 0
        self._episode_seed: int | None = None
        self._reset_next_step = True
        self._last_info: dict[str, Any] = {}

    # --------------------------------------------------------------------------------------- dm_env API
    def reset(self) -> dm_env.TimeStep:
        """Start the next episode (seeded by the rule in the module docstring); StepType.FIRST."""
        if isinstance(self._seed, np.random.Generator):
            self._episode_seed = int(self._seed.integers(2**63))
        elif self._seed is not None:
            self._episode_seed = int(self._seed) + self._episode
        obs, info = self._env.reset(seed=self._episode_seed)
        self._episode += 1
        self._last_info = info
        self._reset_next_step = False
        return dm_env.restart(obs)

    def step(self, action: np.ndarray) -> dm_env.TimeStep:
        """Apply `action` (J,) for one control step; on a fresh view or after LAST, reset (action ignored).

        Raises:
            ShapeError: `action` is not of the action spec's shape.
        """
        action = np.asarray(action)
        if action.shape != self._action_spec.shape:
            raise ShapeError(f"action: got shape {action.shape}, expected {self._action_spec.shape}")
        if self._reset_next_step:
            return self.reset()
        obs, reward, terminated, truncated, info = self._env.step(action)
        self._last_info = info
        reward = float(reward)
        if terminated:
            self._reset_next_step = True
            return dm_env.termination(reward, obs)
        if truncated:
            self._reset_next_step = True
            return dm_env.truncation(reward, obs, discount=1.0)
        return dm_env.transition(reward, obs, discount=1.0)

    def action_spec(self) -> specs.BoundedArray:
        return self._action_spec

    def observation_spec(self) -> specs.Array:
        return self._observation_spec

    def close(self) -> None:
        """Close the wrapped Gymnasium env."""
        self._env.close()

    # ------------------------------------------------------------------------------------------- access
    @property
    def gym_env(self) -> gym.Env:
        """The wrapped Gymnasium env (its `model` and `data` are the MuJoCo physics the view steps)."""
        return self._env

    @property
    def last_info(self) -> dict[str, Any]:
        """The Gymnasium `info` of the last reset or step (reward terms, phase, success@10/5/3, ...)."""
        return self._last_info

    @property
    def episode_seed(self) -> int | None:
        """The Gymnasium seed the current episode was reset with (None when unseeded or before a reset)."""
        return self._episode_seed


def dm_env_task(
    name: str, source: str | Path | RobotReference | None = None, clip_id: str | None = None, *,
    config=None, scene_config=None, render_mode: str | None = None, cache_dir: str | Path | None = None,
    retarget_config: RetargetConfig = RetargetConfig(), seed: int | np.random.Generator | None = None,
) -> RelocateDmEnv:
    """The dm_env view of task `name` (e.g. "relocate_mug"): `RelocateDmEnv(make_task(...), seed)`.

    Args: as `dhoi_bench.envs.make_task` (`source`, `clip_id`, `config` a `RelocateConfig`, `scene_config`,
        `render_mode` for `view.gym_env.render()`, `cache_dir`, `retarget_config`), plus `seed` (see
        `RelocateDmEnv`).
    """
    from dhoi_bench.envs.tasks import make_task

    env = make_task(name, source, clip_id, config=config, scene_config=scene_config, render_mode=render_mode,
                    cache_dir=cache_dir, retarget_config=retarget_config)
    return RelocateDmEnv(env, seed=seed)
