"""HOITrajectory validation, .npz round trip, trajectory sources."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dhoi_bench.core.errors import DhoiError, FormatError, MissingFileError, ShapeError, ValidationError
from dhoi_bench.core.trajectory import HOITrajectory, load_source, write_source_meta


def make_traj(T: int = 12, seed: int = 0, **changes) -> HOITrajectory:
    rng = np.random.default_rng(seed)
    kwargs = dict(
        hand_rotmats=Rotation.random(T * 16, random_state=seed).as_matrix().reshape(T, 16, 3, 3),
        hand_trans=rng.normal(size=(T, 3)) * 0.1,
        betas=rng.normal(size=10),
        side="left",
        obj_rotmat=Rotation.random(T, random_state=seed + 1).as_matrix(),
        obj_trans=rng.normal(size=(T, 3)),
        object_name="025_mug",
        fps=30.0,
        frame="camera",
        K=np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]]),
        T_world_cam=np.eye(4),
        gravity=np.array([0.0, 9.81, 0.0]),
        contact=rng.random(T) > 0.5,
        clip_id="s0_seq1_cam2",
    )
    kwargs.update(changes)
    return HOITrajectory(**kwargs)


def test_round_trip(tmp_path):
    traj = make_traj()
    path = traj.save(tmp_path / "a.npz")
    back = HOITrajectory.load(path)
    for name in ("hand_rotmats", "hand_trans", "betas", "obj_rotmat", "obj_trans", "K", "T_world_cam", "gravity",
                 "contact"):
        np.testing.assert_array_equal(getattr(back, name), getattr(traj, name))
    assert (back.side, back.object_name, back.fps, back.frame, back.clip_id, back.valid) == (
        "left", "025_mug", 30.0, "camera", "s0_seq1_cam2", None)
    assert back.T_frame_obj.shape == (12, 4, 4)
    assert back.slice(2, 5).num_frames == 3


@pytest.mark.parametrize("field,value,err,match", [
    ("hand_rotmats", np.zeros((12, 15, 3, 3)), ShapeError, r"hand_rotmats: got shape \(12, 15, 3, 3\)"),
    ("hand_trans", np.zeros((11, 3)), ShapeError, "hand_trans: has 11 frames"),
    ("betas", np.zeros(9), ShapeError, "betas"),
    ("side", "both", ValidationError, "side"),
    ("obj_rotmat", np.tile(2 * np.eye(3), (12, 1, 1)), ValidationError, "obj_rotmat: not rotation matrices"),
    ("contact", np.ones(3, bool), ShapeError, "contact"),
    ("fps", 0.0, ValidationError, "fps"),
    ("K", None, ValidationError, "intrinsics"),
])
def test_rejects_bad_data(field, value, err, match):
    with pytest.raises(err, match=match):
        make_traj(**{field: value})


def test_rejects_nan_naming_field_and_index():
    trans = np.zeros((12, 3))
    trans[4, 1] = np.nan
    with pytest.raises(ValidationError, match=r"hand_trans: non-finite value at index \(4, 1\)"):
        make_traj(hand_trans=trans)


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(MissingFileError):
        HOITrajectory.load(tmp_path / "none.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(FormatError, match="bad.npz"):
        HOITrajectory.load(bad)
    arrays = make_traj().to_arrays()
    arrays["obj_trans"] = arrays["obj_trans"][:3]
    np.savez(tmp_path / "short.npz", **arrays)
    with pytest.raises(ShapeError, match="short.npz.*obj_trans"):
        HOITrajectory.load(tmp_path / "short.npz")
    arrays = make_traj().to_arrays()
    del arrays["betas"]
    np.savez(tmp_path / "nobetas.npz", **arrays)
    with pytest.raises(FormatError, match="missing fields"):
        HOITrajectory.load(tmp_path / "nobetas.npz")


def test_source_directory(tmp_path):
    for i in range(3):
        make_traj(seed=i, clip_id=f"clip{i}").save(tmp_path / f"clip{i}.npz")
    with pytest.raises(MissingFileError, match="source.json"):
        load_source(tmp_path)
    write_source_meta(tmp_path, name="gt", method="ground_truth", config={"split": "s0"})
    src = load_source(tmp_path)
    assert (src.name, src.method, src.config, len(src)) == ("gt", "ground_truth", {"split": "s0"}, 3)
    assert [t.clip_id for t in src] == ["clip0", "clip1", "clip2"]
    (tmp_path / "source.json").write_text("{")
    with pytest.raises(DhoiError, match="malformed"):
        load_source(tmp_path)
