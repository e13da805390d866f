"""The eight relocate tasks (one per DexYCB object) and where their references come from.

| task | object |
|---|---|
| relocate_mug | 025_mug |
| relocate_sugar_box | 004_sugar_box |
| relocate_mustard_bottle | 006_mustard_bottle |
| relocate_tomato_soup_can | 005_tomato_soup_can |
| relocate_extra_large_clamp | 052_extra_large_clamp |
| relocate_potted_meat_can | 010_potted_meat_can |
| relocate_cracker_box | 003_cracker_box |
| relocate_master_chef_can | 002_master_chef_can |

Gymnasium ids: `dhoi/Relocate-<object>-v0` with <object> the short name (e.g. `dhoi/Relocate-mug-v0`).

Reference sources (`make_task(name, source=...)`):
- None (default): a held-out clip of the task's object from the synthetic DexYCB-like generator
  (`dhoi_bench.core.world.synth.make_sequence`, default `SynthConfig`, the first s0 *test*-split sequence -
  subject >= 2, index % 5 == 4 - that the split assignment gives this object; if none does, the first test-split
  slot with the object forced), world frame -> `HOITrajectory` -> `retarget_hoi_trajectory` (contacts labelled on
  the object's convex decomposition, the scene's collision geometry). Cached on disk at
  `<cache_dir>/references/<task>-<hash>.npz` (hash of the synth config, the slot and the retarget config).
- a directory: a trajectory source (`<clip_id>.npz` HOITrajectory files + `source.json`); one clip of the task's
  object is retargeted (cached by file content hash): `clip_id=` if given, else the held-out clip's own
  sequence when the source has it (DexYCB clip ids `<subject_dir>_<sequence>_<camera>`, first camera), so that
  the estimate sources of the built-in data are scored on the motion the ground-truth reference is built from;
  otherwise (a dataset without that sequence) the first clip of the object (`source_clip`).
- a `.npz` file: a saved `RobotReference`, used as it is.

The references the suite builds (the default clip and trajectory sources) then pass the physics-aware
refinement (`envs.refine.refine_reference`, `refine=RefineConfig()`; None skips it), which searches a rigid
shift of the hand of at most 5 mm that makes the reference execute in MuJoCo; its settings are part of the cache
key, and the reference's `source` records the shift.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from dhoi_bench.core.errors import DhoiError, FormatError, MissingFileError, ValidationError
from dhoi_bench.envs.refine import RefineConfig
from dhoi_bench.retarget.reference import RetargetConfig, RobotReference

TASKS: dict[str, str] = {
    "relocate_mug": "025_mug",
    "relocate_sugar_box": "004_sugar_box",
    "relocate_mustard_bottle": "006_mustard_bottle",
    "relocate_tomato_soup_can": "005_tomato_soup_can",
    "relocate_extra_large_clamp": "052_extra_large_clamp",
    "relocate_potted_meat_can": "010_potted_meat_can",
    "relocate_cracker_box": "003_cracker_box",
    "relocate_master_chef_can": "002_master_chef_can",
}
TASK_NAMES: tuple[str, ...] = tuple(TASKS)
#: Bumped when the synthetic grasp generator changes, so cached default references are rebuilt (2: opposed thumb).
SYNTH_REFERENCE_VERSION = 2


def gym_id(task: str) -> str:
    """`dhoi/Relocate-<short object name>-v0` of a task name."""
    return f"dhoi/Relocate-{task.removeprefix('relocate_')}-v0"


def _check_task(task: str) -> str:
    if task not in TASKS:
        raise ValidationError(f"unknown task {task!r}; expected one of {', '.join(TASK_NAMES)}")
    return TASKS[task]


def _cache_root(cache_dir: str | Path | None) -> Path:
    from dhoi_bench.envs.scene import default_cache_dir

    return Path(cache_dir) if cache_dir is not None else default_cache_dir()


def synth_test_slot(object_name: str) -> tuple[int, int]:
    """(subject, index) of the held-out synthetic clip of `object_name` (see the module docstring)."""
    from dhoi_bench.core.world.synth import SynthConfig, object_assignment, s0_split

    cfg = SynthConfig()
    slots = [k for k, v in object_assignment(cfg).items() if s0_split(*k) == "test"]
    for k in slots:
        if object_assignment(cfg)[k] == object_name:
            return k
    return slots[0]


def _to_hoi(seq):
    import torch

    from dhoi_bench.core.rotations import axis_angle_to_matrix
    from dhoi_bench.core.trajectory import HOITrajectory

    F = seq.mano_pose.shape[0]
    R = axis_angle_to_matrix(torch.as_tensor(seq.mano_pose.reshape(F, 16, 3), dtype=torch.float64)).numpy()
    return HOITrajectory(
        hand_rotmats=R, hand_trans=seq.mano_trans, betas=seq.betas, side=seq.side,
        obj_rotmat=seq.object_pose[:, :3, :3], obj_trans=seq.object_pose[:, :3, 3], object_name=seq.object_name,
        fps=seq.fps, frame="world", contact=seq.contact, clip_id=f"{seq.subject_dir}/{seq.name}",
    )


def _save_atomic(ref: RobotReference, path: Path) -> None:
    import os

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    ref.save(tmp)
    os.replace(tmp, path)


def _collision_parts(mesh, object_name: str, cache_dir: str | Path | None) -> list:
    """The object's convex decomposition as the default scene builds it (`scene.convex_decomposition`, cached):
    the retargeting labels contacts on the geometry the simulator collides with."""
    from dhoi_bench.envs.scene import CoacdConfig, convex_decomposition

    return convex_decomposition(mesh, object_name, CoacdConfig(), cache_dir)


def synth_clip(task: str):
    """The held-out synthetic ground-truth clip of `task` (see the module docstring) as a world-frame
    `HOITrajectory`."""
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.world.synth import SynthConfig, make_camera_rig, make_sequence

    object_name = _check_task(task)
    cfg = SynthConfig()
    subject, index = synth_test_slot(object_name)
    layers: dict = {}

    def layer_for(side: str):
        if side not in layers:
            layers[side] = ManoLayer(load_mano(None, side=side)).double()
        return layers[side]

    cams = make_camera_rig(cfg, np.random.default_rng([cfg.seed, 7]))
    return _to_hoi(make_sequence(cfg, layer_for, subject, index, object_name, cams))


def retarget_clip(task: str, traj, cache_dir: str | Path | None = None, config: RetargetConfig = RetargetConfig(),
                  source: str = "synth-test") -> RobotReference:
    """`retarget_hoi_trajectory` of a clip of the task's object, with contacts on the scene's collision geometry."""
    from dhoi_bench.core.world.objects import load_object
    from dhoi_bench.retarget.reference import retarget_hoi_trajectory

    object_name = _check_task(task)
    mesh = load_object(object_name)
    return retarget_hoi_trajectory(traj, mesh, config, source=source,
                                   collision_parts=_collision_parts(mesh, object_name, cache_dir))


def synth_reference(task: str, cache_dir: str | Path | None = None, config: RetargetConfig = RetargetConfig(),
                    refine: RefineConfig | None = RefineConfig()) -> RobotReference:
    """The default (held-out synthetic) reference of `task`, built once (refined unless `refine` is None) and
    cached on disk."""
    from dhoi_bench.core.world.synth import SynthConfig

    object_name = _check_task(task)
    cfg = SynthConfig()
    subject, index = synth_test_slot(object_name)
    key = hashlib.sha256(json.dumps([asdict(cfg), subject, index, object_name, config.hash(), SYNTH_REFERENCE_VERSION,
                                     refine_key(refine)], default=str).encode()).hexdigest()[:16]
    path = _cache_root(cache_dir) / "references" / f"{task}-{key}.npz"
    if path.is_file():
        return RobotReference.load(path)
    ref = _refined(task, retarget_clip(task, synth_clip(task), cache_dir, config), refine, cache_dir)
    _save_atomic(ref, path)
    return ref


def refine_key(refine: RefineConfig | None):
    """What a reference's refinement contributes to cache keys and rl config hashes: None, or the config with
    `envs.refine.REFINE_VERSION`."""
    from dhoi_bench.envs.refine import REFINE_VERSION

    return None if refine is None else {**asdict(refine), "version": REFINE_VERSION}


def _refined(task: str, ref: RobotReference, refine: RefineConfig | None, cache_dir) -> RobotReference:
    return ref if refine is None else refine_task_reference(task, ref, refine, cache_dir)[0]


def refine_task_reference(task: str, ref: RobotReference, refine: RefineConfig = RefineConfig(),
                          cache_dir: str | Path | None = None):
    """`envs.refine.refine_reference` of a reference of `task`, rolled out in the task's evaluation env
    (residual actions) on the object's collision geometry: (refined reference, `Refinement`)."""
    from dhoi_bench.core.world.objects import load_object
    from dhoi_bench.envs.refine import refine_reference
    from dhoi_bench.envs.relocate import RelocateConfig

    object_name = _check_task(task)
    parts = _collision_parts(load_object(object_name), object_name, cache_dir)
    env_config = RelocateConfig(action_mode="residual")
    return refine_reference(ref, lambda r: make_task(task, r, config=env_config, cache_dir=cache_dir), parts, refine)


def _file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def held_out_clip_prefix(task: str) -> str:
    """The clip-id prefix `<subject_dir>_<sequence>_` of the task's held-out clip in a DexYCB-layout source."""
    from dhoi_bench.core.world.synth import sequence_names

    subject_dir, name = sequence_names(*synth_test_slot(_check_task(task)))
    return f"{subject_dir}_{name}_"


def source_clip(task: str, path: str | Path, clip_id: str | None = None) -> str:
    """The clip of trajectory source directory `path` that `load_reference` retargets for `task` (module
    docstring): `clip_id`, else the held-out clip's sequence, else the first clip of the task's object.

    Raises:
        MissingFileError: `clip_id` is not in the source. ValidationError: no clip of the task's object.
        FormatError: a clip is not a valid HOITrajectory.
    """
    from dhoi_bench.core.trajectory import load_source

    object_name = _check_task(task)
    src = load_source(path)
    ids = list(src.clip_ids)
    if clip_id is not None:
        if clip_id not in ids:
            raise MissingFileError(f"trajectory source {path} has no clip {clip_id!r} (it has {len(ids)} clips)")
        ids = [clip_id]
    prefix = held_out_clip_prefix(task)
    for cid in sorted((c for c in ids if c.startswith(prefix))) + [c for c in ids if not c.startswith(prefix)]:
        try:
            traj = src.load(cid)
        except DhoiError as exc:
            raise FormatError(f"trajectory source {path}: clip {cid!r} is not a valid HOITrajectory ({exc})") from exc
        if traj.object_name == object_name:
            return cid
    raise ValidationError(f"trajectory source {path} ({src.name}) has no clip of {object_name} for task {task!r}")


def source_fingerprint(task: str, source: str | Path | None, clip_id: str | None = None) -> str | None:
    """What a run's reference is built from, for its config hash: None for the built-in clip (its hash is the code's
    version), else the content hash of the `.npz` reference file, or of the trajectory source's selected clip with
    its id ("<clip id>:<hash>"), so that a regenerated source never reuses rows trained on the old one."""
    if source is None:
        return None
    path = Path(source)
    if path.is_file():
        return _file_hash(path)
    if path.is_dir():
        cid = source_clip(task, path, clip_id)
        return f"{cid}:{_file_hash(path / f'{cid}.npz')}"
    raise MissingFileError(f"reference source {path} does not exist (give a RobotReference .npz, a trajectory "
                           "source directory, or None for the built-in held-out clip)")


def load_reference(
    task: str, source: str | Path | RobotReference | None = None, clip_id: str | None = None,
    cache_dir: str | Path | None = None, config: RetargetConfig = RetargetConfig(),
    refine: RefineConfig | None = RefineConfig(),
) -> RobotReference:
    """The `RobotReference` a task is bound to (see the module docstring for the kinds of `source`).

    Raises:
        DhoiError (MissingFileError, FormatError, ValidationError): the source does not exist, is not a
            reference or trajectory source, or holds no clip of the task's object.
    """
    object_name = _check_task(task)
    if source is None:
        return synth_reference(task, cache_dir, config, refine)
    if isinstance(source, RobotReference):
        return source
    path = Path(source)
    if path.is_file():
        if path.suffix != ".npz":
            raise FormatError(f"reference source {path}: expected a RobotReference .npz or a trajectory source directory")
        try:
            return RobotReference.load(path)
        except DhoiError:
            raise
        except Exception as exc:  # noqa: BLE001 - a corrupt zip, a pickle, ...
            raise FormatError(f"reference source {path}: not a readable RobotReference .npz ({exc!r})") from exc
    if path.is_dir():
        from dhoi_bench.core.world.objects import load_object
        from dhoi_bench.core.trajectory import load_source
        from dhoi_bench.retarget.reference import retarget_hoi_trajectory

        cid = source_clip(task, path, clip_id)
        src = load_source(path)
        key = hashlib.sha256(f"{_file_hash(path / f'{cid}.npz')}-{config.hash()}-{json.dumps(refine_key(refine))}"
                             .encode()).hexdigest()[:16]
        cpath = _cache_root(cache_dir) / "references" / f"{task}-src-{key}.npz"
        if cpath.is_file():
            return RobotReference.load(cpath)
        mesh = load_object(object_name)
        ref = _refined(task, retarget_hoi_trajectory(src.load(cid), mesh, config, source=f"{src.name}:{src.method}",
                                                     collision_parts=_collision_parts(mesh, object_name, cache_dir)),
                       refine, cache_dir)
        _save_atomic(ref, cpath)
        return ref
    raise MissingFileError(f"reference source {path} does not exist (give a RobotReference .npz, a trajectory "
                           "source directory, or None for the built-in held-out clip)")


def make_task(
    name: str, source: str | Path | RobotReference | None = None, clip_id: str | None = None, *,
    config=None, scene_config=None, render_mode: str | None = None, cache_dir: str | Path | None = None,
    retarget_config: RetargetConfig = RetargetConfig(), refine: RefineConfig | None = RefineConfig(),
):
    """Build the `RelocateEnv` of task `name` (e.g. "relocate_mug") bound to the reference from `source`.

    Args:
        source: None (built-in held-out synthetic clip), a trajectory source directory, a RobotReference .npz,
            or a RobotReference.
        config: `RelocateConfig` (None = defaults: residual actions, evaluation mode).
        scene_config: `SceneConfig` (None = defaults).
        cache_dir: cache root for CoACD parts and references (None = `$DHOI_BENCH_CACHE` or ~/.cache/dhoi-bench).
        refine: the physics-aware refinement of a reference built here (module docstring); None skips it.
    """
    from dhoi_bench.envs.relocate import RelocateConfig, RelocateEnv
    from dhoi_bench.envs.scene import SceneConfig

    object_name = _check_task(name)
    ref = load_reference(name, source, clip_id, cache_dir, retarget_config, refine)
    return RelocateEnv(ref, object_name, config if config is not None else RelocateConfig(),
                       scene_config if scene_config is not None else SceneConfig(), render_mode=render_mode,
                       cache_dir=cache_dir)
