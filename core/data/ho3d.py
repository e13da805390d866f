"""HO3D-v2 loader: official train / evaluation splits, one clip per sequence, camera-frame trajectories.

Glossary: F frames of a sequence; 16 MANO joints (MANO order); 21 keypoints (common order, `mano.KEYPOINT21_NAMES`).

Layout (HO3D-v2 as released)::

    ROOT/train.txt, ROOT/evaluation.txt          lines "SEQ/FRAME", e.g. "ABF10/0000"
    ROOT/{train,evaluation}/<SEQ>/rgb/<FRAME>.png      640 x 480 RGB
                                 /depth/<FRAME>.png    RGB-encoded depth (see `read_depth`)
                                 /seg/<FRAME>.{png,jpg}  returned as stored (no relabelling)
                                 /meta/<FRAME>.pkl     latin1 pickle of a dict (below)

meta keys used: handPose (48) full axis-angle, flat_hand_mean=True (NOT PCA; 3 global + 45 joints, MANO order);
handTrans (3); handBeta (10); handJoints3D (21, 3) [16 MANO-order joints then tips T, I, M, R, L] or only the
root (3,) in the evaluation split; objRot (3, 1) Rodrigues; objTrans (3); objName (YCB name);
objCorners3DRest (8, 3); camMat (3, 3). A value of None (or a missing key) means "not annotated".

Frames: a sequence's clip holds the frames listed for it in `<split>.txt`, sorted by frame name.

Coordinates: HO3D stores everything in an OpenGL camera frame (y up, camera looks along -z). The OpenCV camera
frame (x right, y down, z forward) is x_cv = F x_gl with F = diag(1, -1, -1). F is a rotation (det +1), so
- objects: R' = F R, t' = F t;
- MANO: the posed hand is R0 (v - J0) + J0 + trans (+ the articulated part, which rotates with R0), hence
  global_orient' = F R0 and trans' = F (J0 + trans) - J0 with J0 = J0(betas) of the hand model used downstream
  (`rigid_transform_mano`). Flipping only `trans` would be wrong whenever J0 != 0.
K = camMat (HO3D projects x_cv with camMat, i.e. after the flip).

Validity: a frame is `valid` when it has a full hand annotation (handPose, handTrans, handBeta) and an object
pose. Invalid frames are filled with the nearest valid frame (the earlier one on a tie). In the evaluation split
no frame has hand parameters, so every frame is invalid; the hand is then the flat hand at identity orientation
whose wrist sits on the annotated root joint (trans = root - J0(0), betas 0) - a placeholder, never ground truth.
`HO3DClip.joints_3d` keeps the raw keypoints (NaN where not annotated).

Gravity: HO3D has no gravity calibration. We use the image "down" direction, gravity = (0, +9.81, 0) in the
OpenCV camera frame: an approximation (right only for a level camera); clips carry `gravity_is_approximate`.

Betas: HO3D stores betas per frame; a trajectory has one shape, so the first valid frame's betas are used.
"""
from __future__ import annotations

import io
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dhoi_bench.core.files import DataUnpickler
from dhoi_bench.core.errors import FormatError, MissingFileError, ValidationError
from dhoi_bench.core.rotations import axis_angle_to_matrix
from dhoi_bench.core.trajectory import HOITrajectory

__all__ = ["HO3D", "HO3DClip", "HO3D_SPLITS", "HO3D_FPS", "OPENGL_TO_OPENCV", "HO3D_DEPTH_SCALE",
           "HO3D_GRAVITY_CAM", "rigid_transform_mano", "read_meta", "read_split_file", "read_depth",
           "ho3d_object_name", "fill_nearest"]

HO3D_SPLITS = ("train", "evaluation")
HO3D_FPS = 30.0
HO3D_IMAGE_SIZE = (640, 480)  # (width, height)
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
OPENGL_TO_OPENCV.flags.writeable = False
HO3D_DEPTH_SCALE = 0.00012498664727900177  # [m] per unit of R + 256 G (HO3D's read_depth_img)
HO3D_GRAVITY_CAM = np.array([0.0, 9.81, 0.0])  # image "down" in the OpenCV camera frame (approximation)
HO3D_GRAVITY_CAM.flags.writeable = False
_META_SHAPES = {"handPose": (48,), "handTrans": (3,), "handBeta": (10,), "objRot": (3,), "objTrans": (3,),
                "camMat": (3, 3), "objCorners3DRest": (8, 3)}


# ----------------------------------------------------------------------------------------------- maths
def rigid_transform_mano(global_rotmat: np.ndarray, trans: np.ndarray, J0: np.ndarray, R: np.ndarray,
                         t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MANO root parameters after moving the posed hand by x' = R x + t.

    With the manopth/smplx convention (the root rotates about J0(betas), then trans is added), the moved hand is
    again a MANO hand with global rotation R @ R0 and translation R (J0 + trans) + t - J0.

    Args:
        global_rotmat: (..., 3, 3) R0; trans: (..., 3) [m]; J0: (..., 3) or (3,) rest wrist J0(betas) [m];
        R: (3, 3) rotation (det +1); t: (3,) [m].
    Returns:
        (global_rotmat' (..., 3, 3), trans' (..., 3)).
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or abs(np.linalg.det(R) - 1.0) > 1e-6:
        raise ValidationError(f"rigid_transform_mano: R must be a (3, 3) rotation, got shape {R.shape}")
    J0 = np.asarray(J0, dtype=np.float64)
    return R @ np.asarray(global_rotmat, dtype=np.float64), \
        (J0 + np.asarray(trans, dtype=np.float64)) @ R.T + np.asarray(t, dtype=np.float64) - J0


def fill_nearest(valid: np.ndarray) -> np.ndarray:
    """Index of the nearest valid frame for every frame (earlier on ties); needs at least one valid frame."""
    idx = np.flatnonzero(valid)
    t = np.arange(len(valid))
    pos = np.clip(np.searchsorted(idx, t), 0, len(idx) - 1)
    prev, nxt = idx[np.clip(pos - 1, 0, len(idx) - 1)], idx[pos]
    return np.where(np.abs(t - prev) <= np.abs(nxt - t), prev, nxt)


def _rodrigues(aa: np.ndarray) -> np.ndarray:
    return axis_angle_to_matrix(torch.as_tensor(np.asarray(aa, dtype=np.float64))).numpy()


# ----------------------------------------------------------------------------------------------- files
def read_meta(path: str | os.PathLike) -> dict[str, Any]:
    """One HO3D meta pickle (latin1) as a dict; `MissingFileError` / `FormatError` naming the path."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"HO3D meta file not found: {path}")
    try:
        data = DataUnpickler(io.BytesIO(path.read_bytes()), path, what="an HO3D meta file holds only numpy arrays "
                             "and plain containers, so this is not an HO3D meta file",
                             fix="pass the HO3D-v2 meta/*.pkl files as released").load()
    except FormatError:
        raise
    except Exception as exc:  # truncated, not a pickle
        raise FormatError(f"{path}: not a readable HO3D meta pickle ({type(exc).__name__}: {exc})") from exc
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected a dict, got {type(data).__name__}")
    return data


def _meta_array(meta: dict, key: str, path: Path) -> np.ndarray | None:
    """meta[key] as float64 of the documented shape; None when absent or None."""
    value = meta.get(key)
    if value is None:
        return None
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FormatError(f"{path}: key {key!r} is not numeric ({type(value).__name__})") from exc
    want = _META_SHAPES[key]
    if arr.size == int(np.prod(want)):
        arr = arr.reshape(want)
    else:
        raise FormatError(f"{path}: key {key!r} has shape {arr.shape}, expected {want}")
    if not np.all(np.isfinite(arr)):
        raise FormatError(f"{path}: key {key!r} contains NaN or inf")
    return arr


def read_split_file(root: str | os.PathLike, split: str) -> dict[str, list[str]]:
    """`ROOT/<split>.txt` as {sequence: sorted frame names} (sequences in order of first appearance)."""
    if split not in HO3D_SPLITS:
        raise ValidationError(f"HO3D split: got {split!r}, expected one of {HO3D_SPLITS}")
    path = Path(root) / f"{split}.txt"
    if not path.is_file():
        raise MissingFileError(f"HO3D split file not found: {path} (lines 'SEQ/FRAME')")
    out: dict[str, list[str]] = {}
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        parts = line.split("/")
        if len(parts) != 2 or not all(parts):
            raise FormatError(f"{path}:{n}: expected 'SEQ/FRAME', got {line!r}")
        out.setdefault(parts[0], []).append(parts[1])
    if not out:
        raise FormatError(f"{path}: no 'SEQ/FRAME' lines")
    return {seq: sorted(set(frames)) for seq, frames in out.items()}


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """HO3D depth png -> (H, W) float32 [m]: depth = (R + 256 G) * HO3D_DEPTH_SCALE (0 = none)."""
    from PIL import Image
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"HO3D depth image not found: {path}")
    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB"), dtype=np.float32)
    return ((rgb[..., 0] + 256.0 * rgb[..., 1]) * HO3D_DEPTH_SCALE).astype(np.float32)


def ho3d_object_name(obj_name: Any, path: Path) -> str:
    """YCB catalog name of HO3D's objName ("006_mustard_bottle"; the bare "mustard_bottle" is accepted)."""
    from dhoi_bench.core.world.objects import UnknownObjectError, resolve_name
    if isinstance(obj_name, bytes):
        obj_name = obj_name.decode("latin1")
    if not isinstance(obj_name, str):
        raise FormatError(f"{path}: objName must be a string, got {type(obj_name).__name__}")
    try:
        return resolve_name(obj_name.strip())
    except UnknownObjectError as exc:
        raise FormatError(f"{path}: objName {obj_name!r} is not a known YCB object ({exc})") from exc


# ----------------------------------------------------------------------------------------------- clips
@dataclass(frozen=True)
class HO3DClip:
    """One HO3D-v2 sequence (same core interface as `dexycb.HOIClip`: trajectory, clip_id, object_name,
    num_frames, width, height, joints_3d, frame(i), depth(i), seg(i), object_mesh()).

    Attributes:
        trajectory: ground truth in the OpenCV camera frame (module docstring for validity and gravity).
        split: "train" or "evaluation"; sequence: e.g. "ABF10"; seq_dir: ROOT/<split>/<SEQ>.
        frames: (F,) frame names ("0000", ...), sorted.
        object_name: YCB name. joints_3d: (F, 21, 3) [m] camera-frame keypoints (common order), NaN if missing.
        hand_valid, obj_valid: (F,) bool per-frame annotation flags. obj_corners_rest: (8, 3) [m] or None.
        models_root: directory with `models/<ycb_name>/textured_simple.obj` for `object_mesh` (None =
            procedural). gravity_is_approximate: always True for HO3D.
    """

    trajectory: HOITrajectory
    split: str
    sequence: str
    seq_dir: Path
    frames: tuple[str, ...]
    object_name: str
    num_frames: int
    width: int
    height: int
    joints_3d: np.ndarray
    hand_valid: np.ndarray
    obj_valid: np.ndarray
    obj_corners_rest: np.ndarray | None = None
    models_root: Path | None = None
    gravity_is_approximate: bool = True

    @property
    def clip_id(self) -> str:
        return self.trajectory.clip_id

    def _path(self, sub: str, i: int, exts: Sequence[str]) -> Path:
        if not 0 <= i < self.num_frames:
            raise ValidationError(f"{self.clip_id}: frame {i} out of range [0, {self.num_frames})")
        for ext in exts:
            p = self.seq_dir / sub / f"{self.frames[i]}.{ext}"
            if p.is_file():
                return p
        raise MissingFileError(f"HO3D {sub} image not found: {self.seq_dir / sub / self.frames[i]}."
                               f"{{{','.join(exts)}}}")

    def frame(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame i (rgb/<FRAME>.png, or .jpg)."""
        from PIL import Image
        with Image.open(self._path("rgb", i, ("png", "jpg"))) as im:
            return np.asarray(im.convert("RGB"))

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float32 depth [m] of frame i (`read_depth`)."""
        return read_depth(self._path("depth", i, ("png",)))

    def seg(self, i: int) -> np.ndarray:
        """Segmentation image of frame i as stored in seg/ (no relabelling)."""
        from PIL import Image
        with Image.open(self._path("seg", i, ("png", "jpg"))) as im:
            return np.asarray(im)

    def meta(self, i: int) -> dict[str, Any]:
        """The raw meta dict of frame i."""
        return read_meta(self._path("meta", i, ("pkl",)))

    def object_mesh(self):
        """trimesh of the object (real YCB file under models_root when present, else procedural)."""
        from dhoi_bench.core.world.objects import load_object
        return load_object(self.object_name, self.models_root)


@lru_cache(maxsize=4)
def _bundled_layer(mano_dir: str | None, side: str):
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    return ManoLayer(load_mano(mano_dir, side=side))


class HO3D:
    """HO3D-v2 dataset: one `HO3DClip` per sequence of the official split.

    Args:
        root: HO3D-v2 root (holding train/, evaluation/, train.txt, evaluation.txt).
        split: "train" or "evaluation".
        mano_dir: directory with MANO_RIGHT.pkl (J0(betas) for the frame change); None = bundled hand.
        hand_model: a `ManoModel` or `ManoLayer` overriding mano_dir (HO3D hands are right hands).
        models_root: passed to `HO3DClip.object_mesh`.
        sequences: optional subset of sequence names (kept in split-file order).
    """

    def __init__(self, root: str | os.PathLike, split: str = "train", mano_dir: str | os.PathLike | None = None,
                 hand_model: Any = None, models_root: str | os.PathLike | None = None,
                 sequences: Sequence[str] | None = None) -> None:
        self.root, self.split = Path(root), split
        if not self.root.is_dir():
            raise MissingFileError(f"HO3D root not found: {self.root}")
        self._frames = read_split_file(self.root, split)
        if sequences is not None:
            unknown = sorted(set(sequences) - set(self._frames))
            if unknown:
                raise ValidationError(f"HO3D {split}: sequences {unknown} are not in {self.root / (split + '.txt')}")
            self._frames = {s: f for s, f in self._frames.items() if s in set(sequences)}
        self.models_root = None if models_root is None else Path(models_root)
        if hand_model is None:
            self._layer = _bundled_layer(None if mano_dir is None else str(mano_dir), "right")
        else:
            from dhoi_bench.core.hand.mano import ManoLayer, ManoModel
            self._layer = ManoLayer(hand_model) if isinstance(hand_model, ManoModel) else hand_model

    @property
    def sequences(self) -> list[str]:
        return list(self._frames)

    def __len__(self) -> int:
        return len(self._frames)

    def __iter__(self) -> Iterator[HO3DClip]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, index: int) -> HO3DClip:
        if not -len(self) <= index < len(self):
            raise IndexError(f"HO3D {self.split}: clip {index} out of range ({len(self)} clips)")
        seq = self.sequences[index]
        return self._load(seq, self._frames[seq])

    def _J0(self, betas: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self._layer.rest_joints(torch.as_tensor(betas, dtype=torch.float64))[..., 0, :].numpy()

    def _load(self, seq: str, frames: list[str]) -> HO3DClip:
        seq_dir = self.root / self.split / seq
        if not seq_dir.is_dir():
            raise MissingFileError(f"HO3D sequence directory not found: {seq_dir} (listed in {self.split}.txt)")
        n = len(frames)
        pose, trans, betas = np.zeros((n, 48)), np.zeros((n, 3)), np.zeros((n, 10))
        obj_aa, obj_t = np.zeros((n, 3)), np.zeros((n, 3))
        joints_gl = np.full((n, 21, 3), np.nan)
        hand_ok, obj_ok = np.zeros(n, bool), np.zeros(n, bool)
        K, name, corners = None, None, None
        for f, frame in enumerate(frames):
            path = seq_dir / "meta" / f"{frame}.pkl"
            meta = read_meta(path)
            hp, ht, hb = (_meta_array(meta, k, path) for k in ("handPose", "handTrans", "handBeta"))
            if hp is not None and ht is not None and hb is not None:
                pose[f], trans[f], betas[f], hand_ok[f] = hp, ht, hb, True
            j = meta.get("handJoints3D")
            if j is not None:
                j = np.asarray(j, dtype=np.float64)
                if j.size == 3:
                    joints_gl[f, 0] = j.reshape(3)
                elif j.shape == (21, 3):
                    joints_gl[f] = j
                else:
                    raise FormatError(f"{path}: handJoints3D has shape {j.shape}, expected (21, 3) or (3,)")
            r, t = _meta_array(meta, "objRot", path), _meta_array(meta, "objTrans", path)
            if r is not None and t is not None:
                obj_aa[f], obj_t[f], obj_ok[f] = r, t, True
            cam = _meta_array(meta, "camMat", path)
            if cam is not None and K is None:
                K = cam
            if meta.get("objName") is not None:
                fname = ho3d_object_name(meta["objName"], path)
                if name is not None and fname != name:
                    raise FormatError(f"{path}: objName {fname!r} differs from {name!r} earlier in {seq}")
                name = fname
            if corners is None:
                corners = _meta_array(meta, "objCorners3DRest", path)
        if K is None:
            raise FormatError(f"{seq_dir / 'meta'}: no frame of {seq} has camMat")
        if name is None:
            raise FormatError(f"{seq_dir / 'meta'}: no frame of {seq} has objName")

        F = OPENGL_TO_OPENCV
        # hand: OpenGL parameters -> OpenCV parameters (rotation about J0(betas), module docstring)
        if hand_ok.any():
            src = fill_nearest(hand_ok)
            beta = betas[np.flatnonzero(hand_ok)[0]]
            R_local = _rodrigues(pose[src].reshape(n, 16, 3))  # (F, 16, 3, 3)
            R0, hand_t = rigid_transform_mano(R_local[:, 0], trans[src], self._J0(beta), F, np.zeros(3))
            R_local[:, 0] = R0
        else:  # evaluation split: flat placeholder hand at the root joint
            beta = np.zeros(10)
            R_local = np.tile(np.eye(3), (n, 16, 1, 1))
            root = joints_gl[:, 0] @ F.T
            have = np.all(np.isfinite(root), axis=1)
            hand_t = np.zeros((n, 3))
            if have.any():
                hand_t = root[fill_nearest(have)] - self._J0(beta)
        if obj_ok.any():
            src = fill_nearest(obj_ok)
            obj_R, obj_tc = F @ _rodrigues(obj_aa[src]), obj_t[src] @ F.T
        else:
            obj_R, obj_tc = np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3))
        from dhoi_bench.core.hand.mano import KEYPOINT21_FROM_MANO
        joints_cv = (joints_gl @ F.T)[:, list(KEYPOINT21_FROM_MANO)]  # HO3D order -> common order
        traj = HOITrajectory(
            hand_rotmats=R_local, hand_trans=hand_t, betas=beta, side="right", obj_rotmat=obj_R, obj_trans=obj_tc,
            object_name=name, fps=HO3D_FPS, frame="camera", gravity=HO3D_GRAVITY_CAM.copy(), K=K,
            T_world_cam=None, contact=None, valid=hand_ok & obj_ok, clip_id=f"ho3d_{self.split}_{seq}")
        return HO3DClip(trajectory=traj, split=self.split, sequence=seq, seq_dir=seq_dir, frames=tuple(frames),
                        object_name=name, num_frames=n, width=HO3D_IMAGE_SIZE[0], height=HO3D_IMAGE_SIZE[1],
                        joints_3d=joints_cv, hand_valid=hand_ok, obj_valid=obj_ok, obj_corners_rest=corners,
                        models_root=self.models_root)
