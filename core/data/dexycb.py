"""DexYCB loader (real data or the built-in world written by `dexycb_writer`): splits, clips, frames.

Glossary: F frames of a sequence, O objects in a sequence, H x W image [px], 16 MANO joints, 45 PCA coefficients.

Sequences are listed as the dex-ycb-toolkit does: subjects = the `*-subject-<NN>` directories of ROOT sorted by
(NN, name) (for the real data this is the toolkit's `_SUBJECTS` order), sequences = the sorted directory names of
each subject, serials = the sorted `serials` of each `meta.yml` (for the real data the toolkit's `_SERIALS`
order). Below, s = NN - 1 is the subject index (its index in `_SUBJECTS`, also for a root holding only some
subjects), i the position of a sequence among its subject's sorted sequences, c the position of a camera among
the sequence's sorted serials.

Splits (toolkit `dex_ycb.py`, applied to whatever subjects / serials / objects exist):
- s0 (default, "seen"): train = i % 5 != 4 (all subjects, all cameras); val = s in {0, 1} and i % 5 == 4;
  test = s in {2..9} and i % 5 == 4.
- s1 (unseen subjects): train s in {0,1,2,3,4,5,9}; val s = 6; test s in {7, 8}; all sequences and cameras.
- s2 (unseen views): train c in {0..5}; val c = 6; test c = 7; all subjects and sequences.
- s3 (unseen grasped objects): the toolkit keeps i // 5 not in {3,7,11,15,19} for train, i // 5 in {3,19} for
  val and {7,11,15} for test; in DexYCB every subject grasps the 20 objects in catalog order, 5 sequences each,
  so i // 5 is the index of the grasped object in the 20-object list (`objects.OBJECT_NAMES`). We apply the rule
  to that object index, read from `meta.yml` (`ycb_ids[ycb_grasp_ind]`), so it also holds for directories with
  another number or order of sequences: val = objects 3, 19 (005_tomato_soup_can, 061_foam_brick), test =
  7, 11, 15 (009_gelatin_box, 021_bleach_cleanser, 036_wood_block), train = the rest.
- subset "all": every sequence and camera.

Each (sequence, camera) is one `HOIClip`; its ground-truth `HOITrajectory` is in the CAMERA frame, read from the
per-camera labels: object = `pose_y[ycb_grasp_ind]`; hand = `pose_m` decoded with all 45 PCA components and the
hand model's `hands_mean` (flat_hand_mean=False) into local joint rotations, betas from the subject's `mano.yml`.
Frames whose `pose_m` is all zeros (no hand) or whose object rotation is all zeros are `valid = False` and are
filled with the nearest valid frame (the earlier one on a tie).

Gravity: DexYCB's `extrinsics.yml` maps every camera and the `apriltag` (the tag lying on the table, z axis out of
the table towards the scene: the toolkit crops the scene at tag z in [-0.1, 0.7] m) into the world frame, so
gravity_world = -9.81 m/s^2 x (z axis of the apriltag rotation) and gravity_cam = R_cw gravity_world. The built-in
world writes the identity apriltag (world z up), which gives gravity_world = (0, 0, -9.81).

Intrinsics: `calibration/intrinsics/<serial>_640x480.yml` `color` {fx, fy, ppx, ppy}; optional `width`/`height`
(written by the built-in world when it renders another size; 640 x 480 otherwise).
"""
from __future__ import annotations

import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from dhoi_bench.core.files import read_npz
from dhoi_bench.core.errors import FormatError, MissingFileError, ValidationError
from dhoi_bench.core.rotations import axis_angle_to_matrix
from dhoi_bench.core.trajectory import HOITrajectory

__all__ = ["DexYCB", "HOIClip", "SPLITS", "SUBSETS", "split_filter", "decode_pose_m", "read_labels",
           "GRAVITY", "DEXYCB_FPS"]

SPLITS = ("s0", "s1", "s2", "s3")
SUBSETS = ("train", "val", "test", "all")
GRAVITY = 9.81  # [m/s^2]
DEXYCB_FPS = 30.0
_SUBJECT_RE = re.compile(r"^\d{8}-subject-(\d+)$")
_S3_VAL_OBJECTS = (3, 19)
_S3_TEST_OBJECTS = (7, 11, 15)
_LABEL_SHAPES = {"pose_y": (None, 3, 4), "pose_m": (None, 51), "joint_3d": (None, 21, 3), "joint_2d": (None, 21, 2)}


# ------------------------------------------------------------------------------------------------ splits
def split_filter(split: str, subset: str, subject_index: int, sequence_index: int, object_index: int | None,
                 camera_index: int) -> bool:
    """Whether (subject s, sequence i, grasped object k, camera c) belongs to `split`/`subset` (module docstring)."""
    if split not in SPLITS:
        raise ValidationError(f"DexYCB split: got {split!r}, expected one of {SPLITS}")
    if subset not in SUBSETS:
        raise ValidationError(f"DexYCB subset: got {subset!r}, expected one of {SUBSETS}")
    s, i, c = subject_index, sequence_index, camera_index
    if subset == "all":
        return True
    if split == "s0":
        return {"train": i % 5 != 4, "val": s in (0, 1) and i % 5 == 4, "test": 2 <= s <= 9 and i % 5 == 4}[subset]
    if split == "s1":
        return s in {"train": (0, 1, 2, 3, 4, 5, 9), "val": (6,), "test": (7, 8)}[subset]
    if split == "s2":
        return c in {"train": (0, 1, 2, 3, 4, 5), "val": (6,), "test": (7,)}[subset]
    k = i // 5 if object_index is None else object_index
    if subset == "val":
        return k in _S3_VAL_OBJECTS
    if subset == "test":
        return k in _S3_TEST_OBJECTS
    return k not in _S3_VAL_OBJECTS + _S3_TEST_OBJECTS


# ------------------------------------------------------------------------------------------------ file readers
def _read_yaml(path: Path, what: str) -> Any:
    if not path.is_file():
        raise MissingFileError(f"{what} not found: {path}")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise FormatError(f"{path}: not valid YAML ({exc})") from exc


def _require(data: Any, keys: Sequence[str], path: Path) -> None:
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected a mapping with keys {list(keys)}, got {type(data).__name__}")
    missing = [k for k in keys if k not in data]
    if missing:
        raise FormatError(f"{path}: missing keys {missing}")


def _mat34(values: Any, path: Path, key: str) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    if a.size != 12:
        raise FormatError(f"{path}: extrinsics[{key!r}] has {a.size} values, expected 12 (3x4 row-major)")
    T = np.eye(4)
    T[:3] = a.reshape(3, 4)
    return T


def read_labels(path: Path, keys: Sequence[str] = ("seg", "pose_y", "pose_m", "joint_3d", "joint_2d")
                ) -> dict[str, np.ndarray]:
    """Read (some keys of) one `labels_XXXXXX.npz`, checking shapes; `FormatError` naming the file otherwise.

    Shapes: seg (H, W) uint8; pose_y (O, 3, 4); pose_m (1, 51); joint_3d (1, 21, 3); joint_2d (1, 21, 2).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"DexYCB label file not found: {path}")
    out = dict(read_npz(path, "DexYCB label file", keys))
    missing = [k for k in keys if k not in out]
    if missing:
        raise FormatError(f"{path}: label file lacks keys {missing} (has {sorted(out)})")
    for k, v in out.items():
        expected = _LABEL_SHAPES.get(k)
        if k == "seg":
            ok = v.ndim == 2
            want = "(H, W)"
        else:
            ok = v.ndim == len(expected) and all(e is None or s == e for s, e in zip(v.shape, expected))
            want = "(" + ", ".join("n" if e is None else str(e) for e in expected) + ")"
        if not ok:
            raise FormatError(f"{path}: {k} has shape {v.shape}, expected {want}")
    return out


# ------------------------------------------------------------------------------------------------ hand decoding
def pca_basis(hand_model) -> tuple[np.ndarray, np.ndarray]:
    """(hands_components (45, 45), hands_mean (45,)) of a MANO model: a `ManoModel`'s own, or a `ManoLayer`'s read
    back through `pca_to_full`."""
    if hasattr(hand_model, "hands_components"):
        return (np.asarray(hand_model.hands_components, dtype=np.float64),
                np.asarray(hand_model.hands_mean, dtype=np.float64))
    eye = torch.cat([torch.zeros(1, 45, dtype=torch.float64), torch.eye(45, dtype=torch.float64)])
    with torch.no_grad():
        full = hand_model.pca_to_full(eye, flat_hand_mean=False).double().numpy()
    return full[1:] - full[:1], full[0]


def decode_pose_m(pose_m: np.ndarray, components: np.ndarray, mean: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """DexYCB pose_m (F, 51) -> (hand_rotmats (F, 16, 3, 3), trans (F, 3)); PCA 45 + hands_mean (not flat)."""
    pose_m = np.asarray(pose_m, dtype=np.float64)
    full45 = pose_m[:, 3:48] @ components + mean                                   # (F, 45)
    aa = np.concatenate([pose_m[:, :3], full45], axis=1).reshape(-1, 16, 3)       # (F, 16, 3)
    rotmats = axis_angle_to_matrix(torch.as_tensor(aa)).numpy()
    return rotmats, pose_m[:, 48:51].copy()


def _fill_nearest(valid: np.ndarray) -> np.ndarray:
    """Index of the nearest valid frame for every frame (earlier on ties); requires at least one valid frame."""
    idx = np.flatnonzero(valid)
    t = np.arange(len(valid))
    pos = np.clip(np.searchsorted(idx, t), 0, len(idx) - 1)
    prev = idx[np.clip(pos - 1, 0, len(idx) - 1)]
    nxt = idx[pos]
    return np.where(np.abs(t - prev) <= np.abs(nxt - t), prev, nxt)


# ------------------------------------------------------------------------------------------------ clips
@dataclass(frozen=True)
class HOIClip:
    """One camera view of one DexYCB sequence.

    Attributes:
        trajectory: ground-truth `HOITrajectory`, camera frame (K, T_world_cam, gravity in the camera frame).
        subject: subject directory name, e.g. "20200709-subject-01".
        sequence: sequence directory name, e.g. "20200709_141754".
        serial: camera serial.
        seq_dir: the sequence directory; frames live in seq_dir / serial.
        object_name: grasped object (YCB name); ycb_id its DexYCB id (seg label).
        num_frames: F. width, height: image size [px].
        root: dataset root (for the object meshes).
        joints_3d: (F, 21, 3) [m] camera-frame keypoints from the labels (-1 rows in real data where missing).
        joints_2d: (F, 21, 2) [px] from the labels.
    """

    trajectory: HOITrajectory
    subject: str
    sequence: str
    serial: str
    seq_dir: Path
    object_name: str
    ycb_id: int
    num_frames: int
    width: int
    height: int
    root: Path
    joints_3d: np.ndarray
    joints_2d: np.ndarray

    @property
    def clip_id(self) -> str:
        return self.trajectory.clip_id

    @property
    def sequence_id(self) -> str:
        """"<subject>/<sequence>", the toolkit's sequence name."""
        return f"{self.subject}/{self.sequence}"

    def _frame_path(self, kind: str, i: int) -> Path:
        if not 0 <= i < self.num_frames:
            raise ValidationError(f"{self.clip_id}: frame {i} out of range [0, {self.num_frames})")
        ext = {"labels": "npz", "color": "jpg"}.get(kind, "png")
        return self.seq_dir / self.serial / f"{kind}_{i:06d}.{ext}"

    def frame(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame i (color_%06d.jpg)."""
        from PIL import Image
        path = self._frame_path("color", i)
        if not path.is_file():
            raise MissingFileError(f"DexYCB color image not found: {path}")
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 depth [m] of frame i (aligned_depth_to_color_%06d.png, uint16 mm), 0 = none."""
        from PIL import Image
        path = self._frame_path("aligned_depth_to_color", i)
        if not path.is_file():
            raise MissingFileError(f"DexYCB depth image not found: {path}")
        with Image.open(path) as im:
            return np.asarray(im, dtype=np.float32) / 1000.0

    def labels(self, i: int) -> dict[str, np.ndarray]:
        """All arrays of labels_%06d.npz of frame i (shape-checked)."""
        return read_labels(self._frame_path("labels", i))

    def seg(self, i: int) -> np.ndarray:
        """(H, W) uint8 segmentation of frame i: 0 background, ycb id per object, 255 hand."""
        return read_labels(self._frame_path("labels", i), keys=("seg",))["seg"]

    def object_mesh(self):
        """trimesh of the grasped object (ROOT/models/<name>/textured_simple.obj; procedural when absent)."""
        from dhoi_bench.core.world.objects import load_object
        return load_object(self.object_name, self.root)


@dataclass(frozen=True)
class _SeqInfo:
    subject: str
    subject_index: int
    sequence: str
    sequence_index: int
    meta: Mapping[str, Any]


class DexYCB:
    """DexYCB dataset: one `HOIClip` per (sequence, camera) of a split.

    Args:
        root: DexYCB root (the directory holding the subject folders, `calibration/` and `models/`).
        split: "s0".."s3" (module docstring). subset: "train", "val", "test" or "all".
        mano_dir: directory holding the real `MANO_RIGHT.pkl` / `MANO_LEFT.pkl`; None = the bundled hand.
        hand_models: optional {"right": model, "left": model} overriding the MANO files (a `ManoModel` or
            `ManoLayer`; only its PCA basis is used).
    """

    def __init__(self, root: str | os.PathLike, split: str = "s0", subset: str = "test",
                 mano_dir: str | os.PathLike | None = None, hand_models: Mapping[str, Any] | None = None) -> None:
        self.root = Path(root)
        self.split, self.subset = split, subset
        split_filter(split, subset, 0, 0, 0, 0)  # validates the names
        self.mano_dir = None if mano_dir is None else Path(mano_dir)
        self._hand_models = dict(hand_models or {})
        if not self.root.is_dir():
            raise MissingFileError(f"DexYCB root not found: {self.root} (expected <root>/<date>-subject-<NN>/...)")
        subjects = [p for p in self.root.iterdir() if p.is_dir() and _SUBJECT_RE.match(p.name)]
        if not subjects:
            raise MissingFileError(f"{self.root}: no '<YYYYMMDD>-subject-<NN>' directories; not a DexYCB root")
        subjects.sort(key=lambda p: (int(_SUBJECT_RE.match(p.name).group(1)), p.name))
        self._clips: list[tuple[_SeqInfo, str]] = []
        for subj in subjects:
            s = int(_SUBJECT_RE.match(subj.name).group(1)) - 1
            seqs = sorted(p.name for p in subj.iterdir() if p.is_dir())
            for i, name in enumerate(seqs):
                if split in ("s0", "s1") and not split_filter(split, subset, s, i, None, 0):
                    continue
                meta = self._read_meta(subj / name)
                info = _SeqInfo(subj.name, s, name, i, meta)
                k = self._object_index(meta, subj / name) if split == "s3" else None
                for c, serial in enumerate(sorted(str(x) for x in meta["serials"])):
                    if split_filter(split, subset, s, i, k, c):
                        self._clips.append((info, serial))

    # ---------------------------------------------------------------------------------------- listing
    def _read_meta(self, seq_dir: Path) -> dict:
        path = seq_dir / "meta.yml"
        meta = _read_yaml(path, "DexYCB meta.yml")
        _require(meta, ("serials", "num_frames", "ycb_ids", "ycb_grasp_ind", "mano_sides", "mano_calib",
                        "extrinsics"), path)
        return meta

    @staticmethod
    def _object_index(meta: Mapping[str, Any], seq_dir: Path) -> int:
        from dhoi_bench.core.world.objects import DEXYCB_YCB_IDS, OBJECT_NAMES
        name = DEXYCB_YCB_IDS.get(int(meta["ycb_ids"][int(meta["ycb_grasp_ind"])]))
        if name not in OBJECT_NAMES:
            raise FormatError(f"{seq_dir / 'meta.yml'}: grasped object {name!r} is not one of the 20 DexYCB objects")
        return OBJECT_NAMES.index(name)

    def __len__(self) -> int:
        return len(self._clips)

    @property
    def clip_keys(self) -> list[tuple[str, str, str]]:
        """(subject, sequence, serial) of every clip, in order."""
        return [(info.subject, info.sequence, serial) for info, serial in self._clips]

    def __iter__(self) -> Iterator[HOIClip]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, index: int) -> HOIClip:
        if not -len(self) <= index < len(self):
            raise IndexError(f"DexYCB {self.split}/{self.subset}: clip {index} out of range ({len(self)} clips)")
        info, serial = self._clips[index]
        return self._load_clip(info, serial)

    # ---------------------------------------------------------------------------------------- calibration
    def _intrinsics(self, serial: str) -> tuple[np.ndarray, int, int]:
        path = self.root / "calibration" / "intrinsics" / f"{serial}_640x480.yml"
        data = _read_yaml(path, f"DexYCB intrinsics of camera {serial}")
        _require(data, ("color",), path)
        color = data["color"]
        _require(color, ("fx", "fy", "ppx", "ppy"), path)
        K = np.array([[color["fx"], 0.0, color["ppx"]], [0.0, color["fy"], color["ppy"]], [0.0, 0.0, 1.0]],
                     dtype=np.float64)
        return K, int(color.get("width", 640)), int(color.get("height", 480))

    def _extrinsics(self, extr_id: str, serial: str) -> tuple[np.ndarray, np.ndarray]:
        """(T_world_cam (4,4), gravity_world (3,))."""
        path = self.root / "calibration" / f"extrinsics_{extr_id}" / "extrinsics.yml"
        data = _read_yaml(path, "DexYCB extrinsics")
        _require(data, ("extrinsics",), path)
        _require(data["extrinsics"], (serial, "apriltag"), path)
        T_wc = _mat34(data["extrinsics"][serial], path, serial)
        tag = _mat34(data["extrinsics"]["apriltag"], path, "apriltag")
        z = tag[:3, 2] / np.linalg.norm(tag[:3, 2])
        return T_wc, -GRAVITY * z

    def _betas(self, mano_id: str) -> np.ndarray:
        path = self.root / "calibration" / f"mano_{mano_id}" / "mano.yml"
        data = _read_yaml(path, "DexYCB MANO calibration (mano.yml)")
        _require(data, ("betas",), path)
        betas = np.asarray(data["betas"], dtype=np.float64)
        if betas.shape != (10,):
            raise FormatError(f"{path}: betas has shape {betas.shape}, expected (10,)")
        return betas

    def _pca(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        if side in self._hand_models:
            return pca_basis(self._hand_models[side])
        return _mano_pca(None if self.mano_dir is None else str(self.mano_dir), side)

    # ---------------------------------------------------------------------------------------- one clip
    def _load_clip(self, info: _SeqInfo, serial: str) -> HOIClip:
        from dhoi_bench.core.world.objects import DEXYCB_YCB_IDS
        meta, seq_dir = info.meta, self.root / info.subject / info.sequence
        meta_path = seq_dir / "meta.yml"
        F = int(meta["num_frames"])
        grasp = int(meta["ycb_grasp_ind"])
        ycb_id = int(meta["ycb_ids"][grasp])
        if ycb_id not in DEXYCB_YCB_IDS:
            raise FormatError(f"{meta_path}: ycb id {ycb_id} is not a DexYCB id (1..21)")
        side = str(meta["mano_sides"][0])
        if side not in ("right", "left"):
            raise FormatError(f"{meta_path}: mano_sides[0] = {side!r}, expected 'right' or 'left'")
        K, width, height = self._intrinsics(serial)
        T_wc, g_world = self._extrinsics(str(meta["extrinsics"]), serial)
        betas = self._betas(str(meta["mano_calib"][0]))
        components, mean = self._pca(side)

        pose_y = np.empty((F, 3, 4))
        pose_m = np.empty((F, 51))
        j3d = np.empty((F, 21, 3))
        j2d = np.empty((F, 21, 2))
        for f in range(F):
            path = seq_dir / serial / f"labels_{f:06d}.npz"
            lab = read_labels(path, keys=("pose_y", "pose_m", "joint_3d", "joint_2d"))
            if lab["pose_y"].shape[0] <= grasp:
                raise FormatError(f"{path}: pose_y has {lab['pose_y'].shape[0]} objects, ycb_grasp_ind is {grasp}")
            pose_y[f] = lab["pose_y"][grasp]
            pose_m[f] = lab["pose_m"][0]
            j3d[f], j2d[f] = lab["joint_3d"][0], lab["joint_2d"][0]
        hand_ok = np.any(pose_m != 0, axis=1)
        obj_ok = np.any(pose_y[:, :, :3] != 0, axis=(1, 2))
        valid = hand_ok & obj_ok
        hand_rotmats, hand_trans = decode_pose_m(pose_m, components, mean)
        obj_R, obj_t = pose_y[:, :, :3].copy(), pose_y[:, :, 3].copy()
        if hand_ok.any():
            src = _fill_nearest(hand_ok)
            hand_rotmats, hand_trans = hand_rotmats[src], hand_trans[src]
        else:
            hand_rotmats, hand_trans = np.tile(np.eye(3), (F, 16, 1, 1)), np.zeros((F, 3))
        if obj_ok.any():
            src = _fill_nearest(obj_ok)
            obj_R, obj_t = obj_R[src], obj_t[src]
        else:
            obj_R, obj_t = np.tile(np.eye(3), (F, 1, 1)), np.zeros((F, 3))
        obj_R = _project_so3(obj_R)  # float32 files: nearest rotation, so the trajectory's check passes
        R_cw = T_wc[:3, :3].T
        traj = HOITrajectory(
            hand_rotmats=hand_rotmats, hand_trans=hand_trans, betas=betas, side=side, obj_rotmat=obj_R,
            obj_trans=obj_t, object_name=DEXYCB_YCB_IDS[ycb_id], fps=DEXYCB_FPS, frame="camera",
            gravity=R_cw @ g_world, K=K, T_world_cam=T_wc, contact=None, valid=valid,
            clip_id=f"{info.subject}_{info.sequence}_{serial}")
        return HOIClip(trajectory=traj, subject=info.subject, sequence=info.sequence, serial=serial,
                       seq_dir=seq_dir, object_name=DEXYCB_YCB_IDS[ycb_id], ycb_id=ycb_id, num_frames=F,
                       width=width, height=height, root=self.root, joints_3d=j3d, joints_2d=j2d)


def _project_so3(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrices (..., 3, 3) (SVD, det = +1)."""
    u, _, vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


@lru_cache(maxsize=8)
def _mano_pca(mano_dir: str | None, side: str) -> tuple[np.ndarray, np.ndarray]:
    """PCA basis of the MANO model of `side` from `mano_dir/MANO_<SIDE>.pkl` or the bundled hand."""
    try:
        from dhoi_bench.core.hand.mano import load_mano
    except ImportError as exc:
        raise MissingFileError(f"dhoi_bench.core.hand.mano is not available ({exc}); cannot decode DexYCB pose_m") from exc
    if mano_dir is None:
        model = load_mano(None, side=side)
    else:
        path = Path(mano_dir) / f"MANO_{side.upper()}.pkl"
        if not path.is_file():
            raise MissingFileError(f"MANO model not found: {path} (pass --mano-dir with MANO_RIGHT.pkl / "
                                   "MANO_LEFT.pkl from mano.is.tue.mpg.de, or leave it out for the bundled hand)")
        model = load_mano(path, side=side)
    return pca_basis(model)
