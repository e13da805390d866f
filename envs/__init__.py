"""Gymnasium ViViDex-style DexYCB relocate tasks on MuJoCo.

Modules: `scene` (MjSpec composition: table, servo-driven Adroit, CoACD object, goal marker), `reference_plan`
(per-episode placement, cut and goal line of a reference), `relocate` (`RelocateEnv`), `tasks` (the eight tasks,
reference sources, `make_task`), `dm_env_view` (`dm_env_task(name, ...)`: the `dm_env.Environment` view of a task,
class `RelocateDmEnv`). Importing this package registers `dhoi/Relocate-<object>-v0` for every task
(`gymnasium.make("dhoi/Relocate-mug-v0", source=..., config=...)`).
"""
import gymnasium as gym

from dhoi_bench.envs.relocate import RelocateConfig, RelocateEnv
from dhoi_bench.envs.scene import SceneConfig, ServoGains, build_scene
from dhoi_bench.envs.tasks import TASK_NAMES, TASKS, gym_id, load_reference, make_task
from dhoi_bench.envs.dm_env_view import dm_env_task

for _task in TASK_NAMES:
    if gym_id(_task) not in gym.registry:
        gym.register(id=gym_id(_task), entry_point="dhoi_bench.envs.tasks:make_task", kwargs={"name": _task})

__all__ = ["RelocateConfig", "RelocateEnv", "SceneConfig", "ServoGains", "TASKS", "TASK_NAMES", "build_scene",
           "dm_env_task", "gym_id", "load_reference", "make_task"]
