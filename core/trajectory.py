"""One hand-object clip as a typed trajectory, its .npz format, and trajectory sources.

Glossary: T frames; 16 MANO joints (index 0 = global orientation, 1..15 local joint rotations, MANO order).

A *trajectory source* is a directory of `<clip_id>.npz` files (one `HOITrajectory` each) plus `source.json`
describing it: `{"name": ..., "method": ..., "config": {...}}`. Ground truth, framewise estimates and
reconstructions are all sources, so every downstream comparison reads the same format.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from dhoi_bench.core.files import atomic_write_bytes, read_npz  # noqa: F401 (re-exported)
from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError, ValidationError

SCHEMA_VERSION = 1
_ORTHO_TOL = 1e-4  # max |R^T R - I| entry and |det R - 1| accepted on load


def _check_rotations(name: str, R: np.ndarray) -> None:
    if R.size == 0:
        return
    eye = np.eye(3)
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - eye).max()
    det = np.abs(np.linalg.det(R) - 1.0).max()
    if ortho > _ORTHO_TOL or det > _ORTHO_TOL:
        raise ValidationError(
            f"{name}: not rotation matrices (max |R^T R - I| = {ortho:.2e}, max |det R - 1| = {det:.2e}, "
            f"tolerance {_ORTHO_TOL:g}); orthonormalise them (e.g. via 6D/quaternion) before building the trajectory"
        )


@dataclass(frozen=True)
class HOITrajectory:
    """One clip of a hand manipulating one object.

    Attributes:
        hand_rotmats: (T, 16, 3, 3) MANO joint rotations; [:, 0] global orientation, [:, 1:] local, MANO order.
        hand_trans: (T, 3) [m] MANO translation (manopth/smplx convention: wrist = J0(betas) + trans).
        betas: (10,) MANO shape.
        side: "right" or "left".
        obj_rotmat: (T, 3, 3) rotation of the object mesh frame in the trajectory frame.
        obj_trans: (T, 3) [m] position of the object mesh origin in the trajectory frame.
        object_name: YCB name, e.g. "025_mug".
        fps: frames per second [Hz].
        frame: "camera" (then `K` is required) or "world".
        gravity: (3,) [m/s^2] gravity in the trajectory frame.
        K: (3, 3) camera intrinsics [px] or None.
        T_world_cam: (4, 4) camera-to-world transform or None.
        contact: (T,) bool hand-object contact flags or None.
        valid: (T,) bool frames with a valid estimate or None (all valid).
        clip_id: identifier, also the file stem inside a trajectory source.
    """

    hand_rotmats: np.ndarray
    hand_trans: np.ndarray
    betas: np.ndarray
    side: str
    obj_rotmat: np.ndarray
    obj_trans: np.ndarray
    object_name: str
    fps: float
    frame: str = "world"
    gravity: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -9.81]))
    K: np.ndarray | None = None
    T_world_cam: np.ndarray | None = None
    contact: np.ndarray | None = None
    valid: np.ndarray | None = None
    clip_id: str = "clip"

    def __post_init__(self) -> None:
        arrays = {
            "hand_rotmats": (None, 16, 3, 3), "hand_trans": (None, 3), "betas": (10,),
            "obj_rotmat": (None, 3, 3), "obj_trans": (None, 3), "gravity": (3,),
        }
        for name, shape in arrays.items():
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))
            self._check(name, shape)
        T = self.hand_rotmats.shape[0]
        for name, shape in {"K": (3, 3), "T_world_cam": (4, 4)}.items():
            if getattr(self, name) is not None:
                object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float64))
                self._check(name, shape)
        for name in ("contact", "valid"):
            if getattr(self, name) is not None:
                value = np.asarray(getattr(self, name))
                if value.shape != (T,):
                    raise ShapeError(f"HOITrajectory.{name}: got shape {value.shape}, expected ({T},)")
                object.__setattr__(self, name, value.astype(bool))
        for name in ("hand_trans", "obj_rotmat", "obj_trans"):
            if getattr(self, name).shape[0] != T:
                raise ShapeError(
                    f"HOITrajectory.{name}: has {getattr(self, name).shape[0]} frames, hand_rotmats has {T}")
        if T < 1:
            raise ShapeError("HOITrajectory: a trajectory needs at least one frame")
        if self.side not in ("right", "left"):
            raise ValidationError(f"HOITrajectory.side: got {self.side!r}, expected 'right' or 'left'")
        if self.frame not in ("camera", "world"):
            raise ValidationError(f"HOITrajectory.frame: got {self.frame!r}, expected 'camera' or 'world'")
        if self.frame == "camera" and self.K is None:
            raise ValidationError("HOITrajectory.K: a camera-frame trajectory needs its intrinsics K")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValidationError(f"HOITrajectory.fps: got {self.fps!r}, expected a positive number")
        object.__setattr__(self, "fps", float(self.fps))
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray) and value.dtype.kind == "f" and not np.all(np.isfinite(value)):
                bad = np.argwhere(~np.isfinite(value))[0]
                raise ValidationError(
                    f"HOITrajectory.{f.name}: non-finite value at index {tuple(int(i) for i in bad)}; "
                    "fill missing frames (e.g. interpolate) and mark them with `valid`")
        _check_rotations("HOITrajectory.hand_rotmats", self.hand_rotmats)
        _check_rotations("HOITrajectory.obj_rotmat", self.obj_rotmat)

    def _check(self, name: str, expected: tuple[int | None, ...]) -> None:
        shape = getattr(self, name).shape
        if len(shape) != len(expected) or any(e is not None and s != e for s, e in zip(shape, expected)):
            want = "(" + ", ".join("T" if e is None else str(e) for e in expected) + ")"
            raise ShapeError(f"HOITrajectory.{name}: got shape {shape}, expected {want}")

    @property
    def num_frames(self) -> int:
        return int(self.hand_rotmats.shape[0])

    @property
    def T_frame_obj(self) -> np.ndarray:
        """(T, 4, 4) object poses in the trajectory frame."""
        out = np.tile(np.eye(4), (self.num_frames, 1, 1))
        out[:, :3, :3] = self.obj_rotmat
        out[:, :3, 3] = self.obj_trans
        return out

    def replace(self, **changes: Any) -> "HOITrajectory":
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    def slice(self, start: int, stop: int) -> "HOITrajectory":
        """Frames [start, stop) as a new trajectory."""
        per_frame = ("hand_rotmats", "hand_trans", "obj_rotmat", "obj_trans", "contact", "valid")
        return replace(self, **{
            k: None if getattr(self, k) is None else getattr(self, k)[start:stop] for k in per_frame})

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The .npz payload: every field as an array (None fields omitted)."""
        out: dict[str, np.ndarray] = {"schema_version": np.array(SCHEMA_VERSION)}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                out[f.name] = np.asarray(value)
        return out

    def save(self, path: str | Path) -> Path:
        """Write the clip as .npz atomically (a crash never leaves a half-written file)."""
        path = Path(path)
        arrays = self.to_arrays()
        atomic_write_bytes(path, lambda f: np.savez_compressed(f, **arrays))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "HOITrajectory":
        """Read a clip written by `save`; raises a `DhoiError` naming the file and the field on bad data."""
        path = Path(path)
        if not path.is_file():
            raise MissingFileError(f"trajectory file not found: {path}")
        data = dict(read_npz(path, "trajectory .npz"))
        version = int(data.pop("schema_version", -1))
        if version != SCHEMA_VERSION:
            raise FormatError(f"{path}: schema_version {version}, this dhoi-bench reads version {SCHEMA_VERSION}")
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise FormatError(f"{path}: unknown fields {sorted(unknown)}")
        required = {"hand_rotmats", "hand_trans", "betas", "side", "obj_rotmat", "obj_trans", "object_name", "fps"}
        missing = required - set(data)
        if missing:
            raise FormatError(f"{path}: missing fields {sorted(missing)}")
        kwargs: dict[str, Any] = dict(data)
        for key in ("side", "object_name", "frame", "clip_id"):
            if key in kwargs:
                kwargs[key] = str(kwargs[key])
        kwargs["fps"] = float(kwargs["fps"])
        try:
            return cls(**kwargs)
        except (ShapeError, ValidationError) as exc:
            raise type(exc)(f"{path}: {exc}") from exc


@dataclass(frozen=True)
class TrajectorySource:
    """A directory of clips plus its description (`source.json`)."""

    root: Path
    name: str
    method: str
    config: dict

    @property
    def clip_ids(self) -> list[str]:
        return sorted(p.stem for p in self.root.glob("*.npz"))

    def load(self, clip_id: str) -> HOITrajectory:
        return HOITrajectory.load(self.root / f"{clip_id}.npz")

    def __iter__(self) -> Iterator[HOITrajectory]:
        for cid in self.clip_ids:
            yield self.load(cid)

    def __len__(self) -> int:
        return len(self.clip_ids)


def write_source_meta(root: str | Path, name: str, method: str, config: dict | None = None) -> Path:
    """Write `source.json` of a trajectory source directory (atomically)."""
    root = Path(root)
    text = json.dumps({"name": name, "method": method, "config": config or {}}, indent=2, sort_keys=True)
    atomic_write_bytes(root / "source.json", lambda f: f.write(text.encode()))
    return root


def load_source(root: str | Path) -> TrajectorySource:
    """Open a trajectory source directory (`<clip_id>.npz` files plus `source.json`)."""
    root = Path(root)
    if not root.is_dir():
        raise MissingFileError(f"trajectory source directory not found: {root}")
    meta_path = root / "source.json"
    if not meta_path.is_file():
        raise MissingFileError(
            f"{meta_path} missing: a trajectory source needs source.json ({{'name', 'method', 'config'}}); "
            "write it with dhoi_bench.core.trajectory.write_source_meta")
    try:
        meta = json.loads(meta_path.read_text())
        return TrajectorySource(root=root, name=str(meta["name"]), method=str(meta["method"]),
                                config=dict(meta.get("config", {})))
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise FormatError(f"{meta_path}: malformed source.json ({exc!r}); needs keys 'name' and 'method'") from exc
