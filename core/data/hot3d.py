"""HOT3D-Clips loader: Fisheye624 camera, pose json parsing, one clip per (clip, hand side, grasped object).

Glossary: F frames of a clip (150 in HOT3D-Clips); 16 MANO joints; 21 keypoints (common order); ... batch dims.

Layout: a directory of `clip-<ID>.tar` archives; inside each, per frame `<FRAME>.image_214-1.jpg`,
`<FRAME>.cameras.json`, `<FRAME>.objects.json`, `<FRAME>.hands.json` (FRAME = zero-padded 6 digits, frames are
the sorted FRAME keys of the `.cameras.json` members), and once `__hand_shapes.json__`. JSON field names used
are the constants below (`F_*`), read from the HOT3D-Clips README:
- cameras.json: {stream: {"calibration": {"image_width", "image_height", "projection_model_type",
  "projection_params"}, "T_world_from_camera": {"quaternion_wxyz", "translation_xyz"}}}; stream "214-1" (RGB).
- objects.json: {uid: [instance, ...]} with instance {"T_world_from_object": {...}, "object_bop_id",
  "visibilities_modeled": {stream: fraction}, masks ...}; the first instance is used (a bare dict is accepted).
- hands.json: {"left"/"right": {"mano_pose": {"thetas": 15 PCA coefficients, "wrist_xform": 6 = axis-angle
  global orientation + smplx transl}}}; a side may be missing (frame invalid for that hand). 45 thetas (all
  components, lossless) are read too: the built-in world's egocentric clips (`hot3d_writer`) hold them.
- __hand_shapes.json__: {"mano": 10 betas (shared by both hands)}.
Poses: `quaternion_wxyz` is read scalar first (as its name and hot3d's `clip_util.se3_from_dict` say).

Hand decoding (HOT3D's MANOHandModel = smplx `use_pca=True, num_pca_comps=15` with smplx's default
flat_hand_mean=False): pose45 = thetas @ hands_components[:n] + hands_mean of the side's MANO model (n = 15, or
45); the world pose is smplx's (root rotates about J0(betas), then transl), the same as `HOITrajectory`.

Camera frame: per frame, x_cam = T_cam_world x_world with T_cam_world = inv(T_world_from_camera) of stream 214-1
(the camera moves; every frame uses its own camera pose). Hands move with `ho3d.rigid_transform_mano`. The
trajectory's `T_world_cam` is frame 0's; all of them are in `HOT3DClip.T_world_cam`. `K` is the pinhole part
[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] of the fisheye (required by camera-frame trajectories; project with
`HOT3DClip.camera`, not with K). Gravity: `HOT3DConfig.gravity_world` (default (0, 0, -9.81), an assumption about
HOT3D's world frame that is not verified against real data) rotated into frame 0's camera.

Grasped object (our rule, `HOT3DConfig`): an object moves when its translation range over the clip exceeds
`min_motion_m`; a moving object is held by the annotated hand whose 21-keypoint centroid has the smaller median
distance to the object origin, provided that median is <= `max_hand_object_dist_m`. Each (hand, object) pair is
one clip; `valid` = both annotated in the frame (invalid frames filled with the nearest valid one).

Object models (what `dhoi-bench reconstruct` scores objects with): HOT3D-Clips ships them as
`object_models_eval/obj_<BOP-ID:06d>.glb` (simplified, the BOP evaluation models) and `object_models/` beside the
clip folders (the built-in egocentric data has them inside its clip folder), in metres in the object frame of
`T_world_from_object` (hot3d `clips/vis_clips.py` and `clip_util.load_mesh`). `load_object_model` reads one
(geometry only, the glTF scene concatenated); `model_symmetric` reads BOP's `models_info.json` in the same folder
when present (`symmetries_discrete` / `symmetries_continuous` non-empty = symmetric) and is False otherwise, so
0.1d then uses ADD.

Aria video split: `clip_sequences` reads `clip_definitions.json` ({clip_id: {"sequence_id"|"sequence_name"|
"sequence": ...}}, the first key present is used) and `aria_video_split` holds a clip out when its source
sequence is in the given list (the paper uses HaWoR's 27 Aria evaluation sequences).
"""
from __future__ import annotations

import io
import json
import os
import re
import tarfile
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dhoi_bench.core.data.fisheye624 import Fisheye624
from dhoi_bench.core.data.ho3d import fill_nearest, rigid_transform_mano
from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError, ValidationError
from dhoi_bench.core.rotations import axis_angle_to_matrix, quat_to_matrix
from dhoi_bench.core.trajectory import HOITrajectory

__all__ = ["HOT3D", "HOT3DClip", "HOT3DConfig", "pose_from_json",
           "clip_sequences", "aria_video_split", "clip_key", "HOT3D_FPS", "RGB_STREAM", "MODELS_DIRS",
           "default_models_dir", "object_model_path", "load_object_model", "model_symmetric"]

HOT3D_FPS = 30.0
RGB_STREAM = "214-1"
# ---- json field names (one place)
F_CALIBRATION, F_WIDTH, F_HEIGHT = "calibration", "image_width", "image_height"
F_MODEL_TYPE, F_PARAMS = "projection_model_type", "projection_params"
F_T_WORLD_CAMERA, F_T_WORLD_OBJECT = "T_world_from_camera", "T_world_from_object"
F_QUAT_WXYZ, F_TRANS_XYZ = "quaternion_wxyz", "translation_xyz"
F_MANO_POSE, F_THETAS, F_WRIST_XFORM = "mano_pose", "thetas", "wrist_xform"
F_BOP_ID, F_OBJECT_NAME, F_VISIBILITY = "object_bop_id", "object_name", "visibilities_modeled"
F_SHAPE_MANO = "mano"
F_SEQUENCE_KEYS = ("sequence_id", "sequence_name", "sequence")
HAND_SHAPES_MEMBER = "__hand_shapes.json__"
SIDES = ("left", "right")
FISHEYE624_TYPES = ("CameraModelType.FISHEYE624", "FISHEYE624", "Fisheye624")
_CLIP_RE = re.compile(r"^clip-(.+)\.tar$")
MODELS_DIRS = ("object_models_eval", "object_models")  # beside the clip folders, in this order of preference
THETA_SIZES = (15, 45)  # PCA coefficients per hand: HOT3D-Clips' 15; 45 (all, lossless) in the built-in world's clips


# ----------------------------------------------------------------------------------------------- camera
def pose_from_json(d: Any, where: str) -> np.ndarray:
    """{"quaternion_wxyz": [w, x, y, z], "translation_xyz": [x, y, z]} -> (4, 4) transform."""
    try:
        q = np.asarray(d[F_QUAT_WXYZ], dtype=np.float64)
        t = np.asarray(d[F_TRANS_XYZ], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise FormatError(f"{where}: pose needs {F_QUAT_WXYZ!r} (4) and {F_TRANS_XYZ!r} (3) ({exc!r})") from exc
    if q.shape != (4,) or t.shape != (3,) or not np.all(np.isfinite(q)) or not np.all(np.isfinite(t)) \
            or np.linalg.norm(q) < 1e-8:
        raise FormatError(f"{where}: bad pose (quaternion {q.tolist()}, translation {t.tolist()})")
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(torch.as_tensor(q)).numpy()
    T[:3, 3] = t
    return T


# ----------------------------------------------------------------------------------------------- splits
def clip_key(name: Any) -> str:
    """Canonical clip id: "clip-001849.tar", "clip-001849", "001849" and 1849 all give "001849"."""
    s = str(name)
    s = s[:-4] if s.endswith(".tar") else s
    s = s[5:] if s.startswith("clip-") else s
    return f"{int(s):06d}" if s.isdigit() else s


def clip_sequences(path: str | os.PathLike) -> dict[str, str]:
    """clip_definitions.json -> {clip id (`clip_key`): source sequence id}."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"HOT3D clip definitions not found: {path}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(f"{path}: not valid json ({exc})") from exc
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected {{clip_id: {{...}}}}, got {type(data).__name__}")
    out = {}
    for cid, info in data.items():
        key = next((k for k in F_SEQUENCE_KEYS if isinstance(info, dict) and k in info), None)
        if key is None:
            raise FormatError(f"{path}: clip {cid!r} has none of the sequence fields {F_SEQUENCE_KEYS}")
        out[clip_key(cid)] = str(info[key])
    return out


def aria_video_split(clip_ids: Iterable[Any], clip_to_sequence: Mapping[str, str],
                     heldout_sequences: Iterable[str]) -> tuple[list[str], list[str]]:
    """(train, evaluation) clip ids (`clip_key`, input order kept): held out when the source sequence is listed."""
    held = set(heldout_sequences)
    seqs = {clip_key(k): v for k, v in clip_to_sequence.items()}
    train, evaluation = [], []
    for c in clip_ids:
        k = clip_key(c)
        if k not in seqs:
            raise ValidationError(f"aria_video_split: clip {k!r} has no source sequence in clip_to_sequence")
        (evaluation if seqs[k] in held else train).append(k)
    return train, evaluation


# ----------------------------------------------------------------------------------------------- tar access
class _Tar:
    def __init__(self, path: Path) -> None:
        if not path.is_file():
            raise MissingFileError(f"HOT3D clip archive not found: {path}")
        self.path = path
        try:
            self.tar = tarfile.open(path, "r")
            self.names = set(self.tar.getnames())
        except (tarfile.TarError, OSError, EOFError) as exc:
            raise FormatError(f"{path}: not a readable tar archive ({exc})") from exc

    def __enter__(self) -> "_Tar":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.tar.close()

    def read(self, member: str) -> bytes:
        if member not in self.names:
            raise FormatError(f"{self.path}: missing member {member!r}")
        try:
            return self.tar.extractfile(member).read()
        except (tarfile.TarError, OSError, EOFError, AttributeError) as exc:
            raise FormatError(f"{self.path}: member {member!r} cannot be read ({exc})") from exc

    def json(self, member: str) -> Any:
        try:
            return json.loads(self.read(member))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FormatError(f"{self.path}: member {member!r} is not valid json ({exc})") from exc

    def frame_keys(self) -> list[str]:
        keys = sorted(n[: -len(".cameras.json")] for n in self.names if n.endswith(".cameras.json"))
        if not keys:
            raise FormatError(f"{self.path}: no '<FRAME>.cameras.json' members; not a HOT3D clip")
        return keys


# ----------------------------------------------------------------------------------------------- clips
@dataclass(frozen=True)
class HOT3DConfig:
    """stream: image stream; min_motion_m, max_hand_object_dist_m [m]: grasp rule (module docstring);
    gravity_world (3,) [m/s^2] in HOT3D's world frame (assumption)."""

    stream: str = RGB_STREAM
    min_motion_m: float = 0.02
    max_hand_object_dist_m: float = 0.15
    gravity_world: tuple[float, float, float] = (0.0, 0.0, -9.81)

    def __post_init__(self) -> None:
        if not (self.min_motion_m >= 0 and self.max_hand_object_dist_m > 0):
            raise ValidationError(f"HOT3DConfig: thresholds must be >= 0 / > 0, got {self}")
        if len(self.gravity_world) != 3:
            raise ValidationError(f"HOT3DConfig.gravity_world: need 3 values, got {self.gravity_world}")


@dataclass(frozen=True)
class HOT3DClip:
    """One (clip, hand side, grasped object) of HOT3D-Clips; core interface as `dexycb.HOIClip` (trajectory,
    clip_id, object_name, num_frames, width, height, joints_3d, frame(i)).

    Attributes: trajectory (camera frame, module docstring); tar_path; clip (`clip_key`); side; object_uid;
    object_name; frame_keys (F,); num_frames; width, height [px]; camera (`Fisheye624`); T_world_cam (F, 4, 4)
    per-frame camera poses; joints_3d (F, 21, 3) [m] camera-frame keypoints of the decoded MANO (smplx tips);
    visibility (F,) object visibility in the stream (NaN when absent); stream.
    """

    trajectory: HOITrajectory
    tar_path: Path
    clip: str
    side: str
    object_uid: str
    object_name: str
    frame_keys: tuple[str, ...]
    num_frames: int
    width: int
    height: int
    camera: Fisheye624
    T_world_cam: np.ndarray
    joints_3d: np.ndarray
    visibility: np.ndarray
    stream: str = RGB_STREAM
    object_bop_id: int | None = None

    @property
    def clip_id(self) -> str:
        return self.trajectory.clip_id

    def frame(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame i, read lazily from the tar."""
        from PIL import Image
        if not 0 <= i < self.num_frames:
            raise ValidationError(f"{self.clip_id}: frame {i} out of range [0, {self.num_frames})")
        member = f"{self.frame_keys[i]}.image_{self.stream}.jpg"
        with _Tar(self.tar_path) as tar:
            raw = tar.read(member)
        try:
            with Image.open(io.BytesIO(raw)) as im:
                return np.asarray(im.convert("RGB"))
        except OSError as exc:
            raise FormatError(f"{self.tar_path}: member {member!r} is not a readable image ({exc})") from exc

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points [m] -> (..., 2) fisheye pixels."""
        return self.camera.project(points_cam)


class HOT3D:
    """HOT3D-Clips: every (clip, hand, grasped object) of the `clip-*.tar` files under `root`.

    Args:
        root: directory of clip-<ID>.tar (e.g. train_aria), or a list of tar paths.
        mano_dir: directory with MANO_RIGHT.pkl / MANO_LEFT.pkl; None = bundled hand.
        hand_models: optional {"right": ManoModel|ManoLayer, "left": ...} overriding mano_dir.
        config: `HOT3DConfig`. clips: optional subset of clip ids (`clip_key`).
    """

    def __init__(self, root: str | os.PathLike | Iterable[str | os.PathLike], mano_dir: str | os.PathLike | None = None,
                 hand_models: Mapping[str, Any] | None = None, config: HOT3DConfig = HOT3DConfig(),
                 clips: Iterable[Any] | None = None) -> None:
        if isinstance(root, (str, os.PathLike)):
            root = Path(root)
            if not root.is_dir():
                raise MissingFileError(f"HOT3D-Clips directory not found: {root}")
            paths = sorted(p for p in root.iterdir() if _CLIP_RE.match(p.name))
            if not paths:
                raise MissingFileError(f"{root}: no clip-<ID>.tar files")
        else:
            paths = [Path(p) for p in root]
        if clips is not None:
            keep = {clip_key(c) for c in clips}
            paths = [p for p in paths if clip_key(p.name) in keep]
        self.tar_paths = paths
        self.config = config
        self._mano_dir = None if mano_dir is None else str(mano_dir)
        self._layers: dict[str, Any] = {}
        for side, m in (hand_models or {}).items():
            from dhoi_bench.core.hand.mano import ManoLayer, ManoModel
            self._layers[side] = ManoLayer(m, "smplx") if isinstance(m, ManoModel) else m

    def layer(self, side: str):
        if side not in self._layers:
            from dhoi_bench.core.hand.mano import ManoLayer, load_mano
            self._layers[side] = ManoLayer(load_mano(self._mano_dir, side=side), tip_convention="smplx")
        return self._layers[side]

    def __iter__(self) -> Iterator[HOT3DClip]:
        for p in self.tar_paths:
            yield from self.load_tar(p)

    def load_tar(self, path: str | os.PathLike) -> list[HOT3DClip]:
        """All (hand, grasped object) clips of one clip-<ID>.tar."""
        path = Path(path)
        with _Tar(path) as tar:
            keys = tar.frame_keys()
            shapes = tar.json(HAND_SHAPES_MEMBER)
            try:
                betas = np.asarray(shapes[F_SHAPE_MANO], dtype=np.float64).reshape(10)
            except (KeyError, TypeError, ValueError) as exc:
                raise FormatError(f"{path}: {HAND_SHAPES_MEMBER} needs {F_SHAPE_MANO!r} with 10 betas ({exc!r})") \
                    from exc
            cams = [self._camera(tar, k) for k in keys]
            hands = [tar.json(f"{k}.hands.json") for k in keys]
            objects = [tar.json(f"{k}.objects.json") for k in keys]
        camera = cams[0][0]
        T_wc = np.stack([c[1] for c in cams])
        n = len(keys)
        hand_data = {s: self._hand_world(path, keys, hands, s, betas) for s in SIDES}
        obj_data = self._objects_world(path, keys, objects)
        out = []
        for uid, (T_wo, ok_o, name, vis, bop) in obj_data.items():
            motion = np.ptp(T_wo[ok_o, :3, 3], axis=0).max() if ok_o.any() else 0.0
            if motion < self.config.min_motion_m:
                continue
            best, best_d = None, np.inf
            for side, (_, _, joints_w, ok_h) in hand_data.items():
                both = ok_h & ok_o
                if not both.any():
                    continue
                d = np.median(np.linalg.norm(joints_w[both].mean(axis=1) - T_wo[both, :3, 3], axis=1))
                if d < best_d:
                    best, best_d = side, d
            if best is None or best_d > self.config.max_hand_object_dist_m:
                continue
            out.append(self._clip(path, keys, best, uid, name, vis, camera, T_wc, hand_data[best], T_wo, ok_o,
                                  betas, n, bop))
        return out

    def _camera(self, tar: _Tar, key: str) -> tuple[Fisheye624, np.ndarray]:
        where = f"{tar.path}:{key}.cameras.json"
        data = tar.json(f"{key}.cameras.json")
        if not isinstance(data, dict) or self.config.stream not in data:
            raise FormatError(f"{where}: no stream {self.config.stream!r} (found "
                              f"{sorted(data) if isinstance(data, dict) else type(data).__name__})")
        cam = data[self.config.stream]
        try:
            calib = cam[F_CALIBRATION]
            model, params = calib[F_MODEL_TYPE], calib[F_PARAMS]
            w, h = int(calib[F_WIDTH]), int(calib[F_HEIGHT])
            T = cam[F_T_WORLD_CAMERA]
        except (KeyError, TypeError, ValueError) as exc:
            raise FormatError(f"{where}: camera needs {F_CALIBRATION}.{{{F_MODEL_TYPE}, {F_PARAMS}, {F_WIDTH}, "
                              f"{F_HEIGHT}}} and {F_T_WORLD_CAMERA} ({exc!r})") from exc
        if model not in FISHEYE624_TYPES:
            raise FormatError(f"{where}: projection_model_type {model!r}, this loader reads {FISHEYE624_TYPES[0]}")
        try:
            return Fisheye624(params, w, h), pose_from_json(T, f"{where} {F_T_WORLD_CAMERA}")
        except ShapeError as exc:
            raise FormatError(f"{where}: {exc}") from exc

    def _hand_world(self, path: Path, keys: list[str], hands: list[Any], side: str, betas: np.ndarray):
        """(rotmats (F, 16, 3, 3), trans (F, 3), joints (F, 21, 3), ok (F,)) in the world frame."""
        n = len(keys)
        rows, xform, ok = {}, np.zeros((n, 6)), np.zeros(n, bool)
        for f, (k, h) in enumerate(zip(keys, hands)):
            entry = h.get(side) if isinstance(h, dict) else None
            if not entry:
                continue
            try:
                mp = entry[F_MANO_POSE]
                th = np.asarray(mp[F_THETAS], dtype=np.float64).reshape(-1)
                wx = np.asarray(mp[F_WRIST_XFORM], dtype=np.float64).reshape(6)
                if th.size not in THETA_SIZES:
                    raise ValueError(f"{th.size} thetas")
            except (KeyError, TypeError, ValueError) as exc:
                raise FormatError(f"{path}:{k}.hands.json: {side}.{F_MANO_POSE} needs {F_THETAS} (15, or 45) and "
                                  f"{F_WRIST_XFORM} (6) ({exc!r})") from exc
            rows[f], xform[f], ok[f] = th, wx, True
        sizes = {th.size for th in rows.values()}
        if len(sizes) > 1:
            raise FormatError(f"{path}: the {side} hand has {F_THETAS} of lengths {sorted(sizes)}; one clip uses one")
        thetas = np.zeros((n, sizes.pop() if sizes else THETA_SIZES[0]))
        for f, th in rows.items():
            thetas[f] = th
        layer = self.layer(side)
        with torch.no_grad():
            pose45 = layer.pca_to_full(torch.as_tensor(thetas), flat_hand_mean=False)  # (F, 45)
            aa = torch.cat([torch.as_tensor(xform[:, :3]), pose45], dim=-1).reshape(n, 16, 3)
            R = axis_angle_to_matrix(aa).double()
            joints = layer.forward_rotmats(R, torch.as_tensor(betas), torch.as_tensor(xform[:, 3:])).joints
        return R.numpy(), xform[:, 3:].copy(), joints.double().numpy(), ok

    def _objects_world(self, path: Path, keys: list[str], objects: list[Any]):
        """{uid: (T_world_obj (F, 4, 4), ok (F,), name, visibility (F,), BOP id or None)}."""
        n = len(keys)
        out: dict[str, Any] = {}
        for f, (k, objs) in enumerate(zip(keys, objects)):
            if not isinstance(objs, dict):
                raise FormatError(f"{path}:{k}.objects.json: expected {{uid: [instance, ...]}}")
            for uid, inst in objs.items():
                inst = inst[0] if isinstance(inst, list) and inst else inst
                if not isinstance(inst, dict) or F_T_WORLD_OBJECT not in inst:
                    raise FormatError(f"{path}:{k}.objects.json: object {uid!r} has no {F_T_WORLD_OBJECT}")
                if uid not in out:
                    bop = inst.get(F_BOP_ID, uid)
                    name = inst.get(F_OBJECT_NAME) or (f"hot3d_{int(bop):06d}" if str(bop).isdigit() else str(bop))
                    out[uid] = (np.tile(np.eye(4), (n, 1, 1)), np.zeros(n, bool), str(name), np.full(n, np.nan),
                                int(bop) if str(bop).isdigit() else None)
                T, ok, _, vis, _ = out[uid]
                T[f] = pose_from_json(inst[F_T_WORLD_OBJECT], f"{path}:{k}.objects.json {uid}")
                ok[f] = True
                v = (inst.get(F_VISIBILITY) or {}).get(self.config.stream)
                vis[f] = np.nan if v is None else float(v)
        return out

    def _clip(self, path, keys, side, uid, name, vis, camera, T_wc, hand, T_wo, ok_o, betas, n, bop) -> HOT3DClip:
        R_w, trans_w, joints_w, ok_h = hand
        T_cw = np.linalg.inv(T_wc)  # (F, 4, 4)
        layer = self.layer(side)
        with torch.no_grad():
            J0 = layer.rest_joints(torch.as_tensor(betas))[0].double().numpy()
        R_c, trans_c = R_w.copy(), np.zeros((n, 3))
        for f in range(n):
            R_c[f, 0], trans_c[f] = rigid_transform_mano(R_w[f, 0], trans_w[f], J0, T_cw[f, :3, :3], T_cw[f, :3, 3])
        joints_c = np.einsum("fij,fkj->fki", T_cw[:, :3, :3], joints_w) + T_cw[:, None, :3, 3]
        T_co = T_cw @ T_wo
        valid = ok_h & ok_o
        src_h = fill_nearest(ok_h)
        src_o = fill_nearest(ok_o)
        g = T_cw[0, :3, :3] @ np.asarray(self.config.gravity_world, dtype=np.float64)
        cid = clip_key(path.name)
        traj = HOITrajectory(
            hand_rotmats=R_c[src_h], hand_trans=trans_c[src_h], betas=betas, side=side,
            obj_rotmat=T_co[src_o, :3, :3], obj_trans=T_co[src_o, :3, 3], object_name=name, fps=HOT3D_FPS,
            frame="camera", gravity=g, K=camera.K, T_world_cam=T_wc[0], contact=None, valid=valid,
            clip_id=f"hot3d_{cid}_{side}_{uid}")
        return HOT3DClip(trajectory=traj, tar_path=path, clip=cid, side=side, object_uid=str(uid), object_name=name,
                         frame_keys=tuple(keys), num_frames=n, width=camera.width, height=camera.height,
                         camera=camera, T_world_cam=T_wc, joints_3d=np.where(ok_h[:, None, None], joints_c, np.nan),
                         visibility=vis, stream=self.config.stream, object_bop_id=bop)


# ----------------------------------------------------------------------------------------------- object models
def default_models_dir(root: str | os.PathLike) -> Path | None:
    """The first of ROOT/../object_models_eval, ROOT/../object_models (ROOT = a clip folder such as train_aria),
    then ROOT/object_models_eval, ROOT/object_models (the built-in egocentric data, `hot3d_writer`) that exists,
    else None."""
    root = Path(root).resolve()
    return next((base / d for base in (root.parent, root) for d in MODELS_DIRS if (base / d).is_dir()), None)


def object_model_path(models_dir: str | os.PathLike, bop_id: int) -> Path:
    """`models_dir/obj_<bop_id:06d>.glb` (HOT3D-Clips model file name)."""
    return Path(models_dir) / f"obj_{int(bop_id):06d}.glb"


def load_object_model(models_dir: str | os.PathLike, bop_id: int):
    """The trimesh [m] of object `bop_id` from `object_model_path` (geometry only: the glTF scene's meshes
    concatenated, vertices merged). `MissingFileError` / `FormatError` naming the file."""
    from dhoi_bench.core.world.objects import read_mesh

    path = object_model_path(models_dir, bop_id)
    if not path.is_file():
        raise MissingFileError(f"HOT3D object model not found: {path} (HOT3D-Clips object_models_eval/ or "
                               "object_models/; pass its folder with --models)")
    return read_mesh(path)


def model_symmetric(models_dir: str | os.PathLike, bop_id: int) -> bool:
    """Whether BOP's `models_dir/models_info.json` lists a symmetry of object `bop_id`; False without the file."""
    path = Path(models_dir) / "models_info.json"
    if not path.is_file():
        return False
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FormatError(f"{path}: not valid json ({exc})") from exc
    entry = info.get(str(int(bop_id)), {}) if isinstance(info, dict) else {}
    return bool(entry.get("symmetries_discrete") or entry.get("symmetries_continuous"))
