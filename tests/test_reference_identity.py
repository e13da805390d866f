"""What a run's reference is: which clip of a trajectory source a task is built from (`envs.tasks.source_clip`),
the content fingerprint that puts it into a run's config hash (`envs.tasks.source_fingerprint`,
`rl.config_hash`), and the refinement version in cache keys and config hashes (`envs.tasks.refine_key`).

The estimate sources of the built-in data must be scored on the same motion as the ground-truth reference (the
task's held-out clip); a source regenerated with other content must not reuse the rows of the old one.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from dhoi_bench.configs import RlConfig
from dhoi_bench.core.errors import MissingFileError, ValidationError
from dhoi_bench.core.trajectory import write_source_meta
from dhoi_bench.envs.tasks import held_out_clip_prefix, source_clip, source_fingerprint
from dhoi_bench.rl import config_hash

_spec = importlib.util.spec_from_file_location("_test_trajectory", Path(__file__).with_name("test_trajectory.py"))
_tt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_tt)
make_traj = _tt.make_traj

TASK = "relocate_mug"


def _source(root: Path, clips: dict[str, str], seed: int = 0) -> Path:
    for k, (cid, obj) in enumerate(clips.items()):
        make_traj(seed=seed + k, clip_id=cid, object_name=obj).save(root / f"{cid}.npz")
    write_source_meta(root, "est", "test")
    return root


def test_the_held_out_sequence_is_chosen_over_earlier_clips_of_the_object(tmp_path):
    prefix = held_out_clip_prefix(TASK)
    assert prefix == "20200103-subject-03_20200103_090400_"  # the slot the built-in GT reference uses
    other = "20200101-subject-01_20200101_090400_836212060125"  # sorts first, same object, another motion
    src = _source(tmp_path, {other: "025_mug", prefix + "836212060142": "025_mug", prefix + "836212060125": "025_mug",
                             "20200100-subject-00_20200100_090400_836212060125": "004_sugar_box"})
    assert source_clip(TASK, src) == prefix + "836212060125"  # the held-out sequence, its first camera
    assert source_clip(TASK, src, clip_id=other) == other
    with pytest.raises(MissingFileError, match="no clip"):
        source_clip(TASK, src, clip_id="nope")


def test_without_the_held_out_sequence_the_first_clip_of_the_object_is_chosen(tmp_path):
    src = _source(tmp_path, {"a": "004_sugar_box", "b": "025_mug", "c": "025_mug"})
    assert source_clip(TASK, src) == "b"
    with pytest.raises(ValidationError, match="no clip of 002_master_chef_can"):
        source_clip("relocate_master_chef_can", src)


def test_the_fingerprint_follows_the_selected_clip_only(tmp_path):
    src = _source(tmp_path, {"a": "004_sugar_box", "b": "025_mug", "c": "025_mug"})
    before = source_fingerprint(TASK, src)
    assert before.startswith("b:")
    make_traj(seed=99, clip_id="c", object_name="025_mug").save(src / "c.npz")  # not the selected clip
    assert source_fingerprint(TASK, src) == before
    make_traj(seed=98, clip_id="b", object_name="025_mug").save(src / "b.npz")  # the selected clip regenerated
    assert source_fingerprint(TASK, src) != before
    assert source_fingerprint(TASK, None) is None
    ref = tmp_path / "ref.npz"
    ref.write_bytes(b"x")
    assert source_fingerprint(TASK, ref) == source_fingerprint(TASK, ref) != source_fingerprint(TASK, src)


def test_a_regenerated_source_gets_a_new_config_hash(tmp_path):
    src = _source(tmp_path, {"b": "025_mug"})
    cfg = RlConfig(task=TASK, source=str(src), progress=False)
    h = config_hash(cfg)
    assert config_hash(cfg) == h
    make_traj(seed=7, clip_id="b", object_name="025_mug").save(src / "b.npz")
    assert config_hash(cfg) != h
    with pytest.raises(MissingFileError):
        config_hash(RlConfig(task=TASK, source=str(tmp_path / "missing"), progress=False))


def test_the_refinement_version_enters_cache_keys_and_config_hashes(monkeypatch):
    import dhoi_bench.envs.refine as refine
    from dhoi_bench.envs.refine import RefineConfig
    from dhoi_bench.envs.tasks import refine_key

    cfg = RlConfig(task=TASK, source="gt", progress=False)
    h, key = config_hash(cfg), refine_key(RefineConfig())
    assert key["version"] == refine.REFINE_VERSION and refine_key(None) is None
    monkeypatch.setattr(refine, "REFINE_VERSION", refine.REFINE_VERSION + 1)
    assert refine_key(RefineConfig()) != key and config_hash(cfg) != h
