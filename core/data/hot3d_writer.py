"""Write a `SynthSequence` seen by its head camera (`world.egocentric.EgoCamera`) as one HOT3D-Clips clip, so the
HOT3D loader (`core/data/hot3d.py`) reads it.

Glossary: F frames, W x H image [px], 45 MANO PCA coefficients, 16 Fisheye624 parameters.

Layout written (ROOT = `root`; field names are the loader's `F_*` constants):
```
ROOT/clip-<ID>.tar            ID = 1000 * subject + sequence index, 6 digits; members per FRAME (000000, 000001, ...):
    <FRAME>.cameras.json      {"214-1": {"calibration": {label, stream_id, image_width, image_height,
                              projection_model_type "CameraModelType.FISHEYE624", projection_params (16),
                              T_device_from_camera (identity)}, "T_world_from_camera": this frame's head camera}}
    <FRAME>.objects.json      {uid: [{object_uid, object_bop_id, object_name, T_world_from_object,
                              visibilities_modeled: {"214-1": fraction}}]}   (no visibilities without images)
    <FRAME>.hands.json        {side: {"mano_pose": {"thetas": 45 PCA coefficients, "wrist_xform": 6}}}
    <FRAME>.image_214-1.jpg   (H, W, 3) the frame rendered from the head camera (not written with render=False)
  __hand_shapes.json__        {"mano": 10 betas}
ROOT/clip_definitions.json    {ID: {"sequence_id": "<subject_dir>/<name>", "split_s0", "object_name", "side"}}
ROOT/object_models_eval/obj_<BOP:06d>.glb   the catalog mesh [m], object frame of T_world_from_object
ROOT/object_models_eval/models_info.json    BOP-style {BOP id: {diameter [mm], symmetries_*}} of every catalog object
ROOT/manifest.json            generator, version, layout, config, seed, sequences {<subject_dir>/<name>: {clip, ...}}
```
Conventions and choices:
- Poses are {"quaternion_wxyz", "translation_xyz"} in the synthetic world frame (z up, table top z = 0), which
  is the loader's default `HOT3DConfig.gravity_world` (0, 0, -9.81).
- Hands: `wrist_xform` = (world global orientation axis-angle, smplx transl), the generator's `mano_pose[:3]`
  and `mano_trans` unchanged (both follow smplx: the root rotates about J0(betas), then transl). `thetas` are
  ALL 45 PCA coefficients (flat_hand_mean=False: pose45 = thetas @ hands_components + hands_mean), so the written
  hand is the generated one; real HOT3D-Clips hold 15 (smplx num_pca_comps=15), which would move the generated
  hand's vertices by 1.0-3.7 mm on average and up to 24 mm (5 sequences of seed 5), breaking the contacts.
  The loader reads both lengths. Only the sequence's hand is written (the other is absent, as an unannotated
  hand is in HOT3D).
- Object: the BOP id is the DexYCB (ycb) id of the catalog object, the uid its decimal string, and
  `object_name` the catalog name, so estimators and metrics find the same catalog object; the model files are
  written from the catalog mesh, once per object (atomically; same bytes every time). `visibilities_modeled` =
  visible object pixels / pixels of the object rendered alone (0 when out of view).
- Camera: the rectified pinhole the images are rendered with, written as the equivalent Fisheye624
  (`egocentric.pinhole_fisheye624_params`): the loader's projection and its pinhole part `K` both reproduce it.
- Files: the tar is written to a temporary file and renamed (members in a fixed order, mtime 0, uid/gid 0, mode
  0644, USTAR format), JSON with sorted keys and float repr, images with `render.save_jpeg`'s fixed settings: the
  same sequence gives the same bytes. ROOT/manifest.json and ROOT/clip_definitions.json are updated under a lock
  file after the tar is in place, so a recorded sequence is complete.
"""
from __future__ import annotations

import fcntl
import io
import json
import os
import tarfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dhoi_bench.core.data.dexycb import pca_basis
from dhoi_bench.core.data.dexycb_writer import HAND_LABEL, object_color, pose_to_pca, skin_color
from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.core.files import atomic_write_bytes
from dhoi_bench.core.rotations import matrix_to_quat

__all__ = ["write_clip", "clip_id_of", "clip_tar_name", "write_models_info", "WRITER_FORMAT", "LAYOUT",
           "MODELS_DIR", "HAND_LABEL"]

WRITER_FORMAT = 1  # bump when the files written change
LAYOUT = "HOT3D-Clips"
MODELS_DIR = "object_models_eval"
_FISHEYE624 = "CameraModelType.FISHEYE624"


# ------------------------------------------------------------------------------------------------ naming
def clip_id_of(subject: int, index: int) -> str:
    """The 6-digit clip id of sequence `index` of `subject` (0-based): 1000 subject + index."""
    if not (0 <= subject < 1000 and 0 <= index < 1000):
        raise ValidationError(f"clip_id_of: subject {subject} and sequence {index} must be in 0..999")
    return f"{1000 * subject + index:06d}"


def clip_tar_name(subject: int, index: int) -> str:
    """`clip-<ID>.tar` of a sequence."""
    return f"clip-{clip_id_of(subject, index)}.tar"


# ------------------------------------------------------------------------------------------------ json pieces
def _pose(T: np.ndarray) -> dict[str, list[float]]:
    q = matrix_to_quat(torch.as_tensor(np.asarray(T, dtype=np.float64)[:3, :3])).numpy()
    return {"quaternion_wxyz": [float(x) for x in q], "translation_xyz": [float(x) for x in T[:3, 3]]}


def _json(data: Any) -> bytes:
    return json.dumps(data, sort_keys=True).encode()


def _jpeg_bytes(rgb: np.ndarray, quality: int) -> bytes:
    """JPEG bytes with `render.save_jpeg`'s fixed settings (baseline, 4:4:4, not optimised)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="JPEG", quality=quality, subsampling=0,
                                                    optimize=False, progressive=False)
    return buf.getvalue()


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode, info.uid, info.gid, info.uname, info.gname = len(data), 0, 0o644, 0, 0, "", ""
    tar.addfile(info, io.BytesIO(data))


# ------------------------------------------------------------------------------------------------ models
def _symmetries(name: str) -> dict[str, list]:
    """BOP `symmetries_continuous` / `symmetries_discrete` (4x4 row-major, mm) of a catalog object."""
    from scipy.spatial.transform import Rotation

    from dhoi_bench.core.world.objects import SYM_AXIAL, SYM_BOX, SYM_FLIP, SYM_NONE, SYM_SQUARE_BOX, get_spec

    sym = get_spec(name).symmetry
    if sym == SYM_NONE:
        return {}
    if sym == SYM_AXIAL:
        return {"symmetries_continuous": [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]}
    half = [[1, 0, 0], [0, 1, 0], [0, 0, 1]] if sym == SYM_BOX else [[0, 1, 0]] if sym == SYM_FLIP else None
    if sym == SYM_SQUARE_BOX:
        rotvecs = [[0, 0, k * np.pi / 2] for k in (1, 2, 3)] + [
            np.pi * np.asarray(a, float) / np.linalg.norm(a) for a in ([1, 0, 0], [0, 1, 0], [1, 1, 0], [1, -1, 0])]
    elif half is not None:
        rotvecs = [np.pi * np.asarray(a, float) for a in half]
    else:
        raise ValidationError(f"models_info: no BOP symmetry for the catalog symmetry {sym!r} of {name}")
    mats = []
    for rv in rotvecs:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rv).as_matrix()
        mats.append([float(x) for x in T.reshape(-1)])
    return {"symmetries_discrete": mats}


def write_models_info(models_dir: str | os.PathLike) -> Path:
    """models_dir/models_info.json for every catalog object (same content whatever was generated); returns it."""
    from dhoi_bench.core.world.objects import OBJECT_NAMES, diameter, get_spec, load_object

    info = {}
    for name in OBJECT_NAMES:
        entry: dict[str, Any] = {"diameter": 1000.0 * float(diameter(load_object(name)))}
        entry.update(_symmetries(name))
        info[str(get_spec(name).ycb_id)] = entry
    path = Path(models_dir) / "models_info.json"
    text = json.dumps(dict(sorted(info.items(), key=lambda kv: int(kv[0]))), indent=1) + "\n"
    atomic_write_bytes(path, lambda f: f.write(text.encode()))
    return path


def _write_model(models_dir: Path, mesh, bop: int) -> None:
    from dhoi_bench.core.data.hot3d import object_model_path

    path = object_model_path(models_dir, bop)
    if not path.is_file():
        data = mesh.export(file_type="glb")
        atomic_write_bytes(path, lambda f: f.write(data))
    if not (models_dir / "models_info.json").is_file():
        write_models_info(models_dir)


# ------------------------------------------------------------------------------------------------ checks
def _check(seq, camera) -> int:
    pose = np.asarray(seq.mano_pose)
    if pose.ndim != 2 or pose.shape[1] != 48 or pose.shape[0] < 1:
        raise ShapeError(f"SynthSequence.mano_pose: got shape {pose.shape}, expected (F, 48) with F >= 1")
    F = pose.shape[0]
    for name, shape in (("mano_trans", (F, 3)), ("object_pose", (F, 4, 4)), ("betas", (10,))):
        if np.shape(getattr(seq, name)) != shape:
            raise ShapeError(f"SynthSequence.{name}: got shape {np.shape(getattr(seq, name))}, expected {shape}")
    if np.shape(camera.T_world_cam) != (F, 4, 4):
        raise ShapeError(f"EgoCamera.T_world_cam: got shape {np.shape(camera.T_world_cam)}, expected ({F}, 4, 4) "
                         "(one pose per frame of the sequence)")
    if seq.side not in ("right", "left"):
        raise ValidationError(f"SynthSequence.side: got {seq.side!r}, expected 'right' or 'left'")
    return F


# ------------------------------------------------------------------------------------------------ main entry
def write_clip(root: str | os.PathLike, seq, camera, hand_model, render: bool = True, *,
               config: Mapping[str, Any] | None = None, seed: int | None = None, jpeg_quality: int = 90) -> Path:
    """Write one sequence as ROOT/clip-<ID>.tar (and its object model, the manifest); returns the tar's path.

    Args:
        root: the clip directory (created).
        seq: `dhoi_bench.core.world.synth.SynthSequence` (world frame); `seq.cameras` is not used.
        camera: `dhoi_bench.core.world.egocentric.EgoCamera` with one pose per frame of `seq`.
        hand_model: `ManoLayer` of `seq.side` (float64; PCA basis, skinning, faces).
        render: render the images (`render.render_frame`) and the object's visibility; False writes neither.
        config, seed: recorded in ROOT/manifest.json.
    """
    from dhoi_bench.core.world.objects import get_spec, load_object
    from dhoi_bench.core.world.synth import s0_split

    root = Path(root)
    F = _check(seq, camera)
    bop = int(get_spec(seq.object_name).ycb_id)
    uid = str(bop)
    cid = clip_id_of(int(seq.subject), int(seq.sequence_index))
    path = root / f"clip-{cid}.tar"

    pose = np.asarray(seq.mano_pose, dtype=np.float64)                  # (F, 48) world, flat-hand zero
    trans = np.asarray(seq.mano_trans, dtype=np.float64)                # (F, 3) smplx transl
    betas = np.asarray(seq.betas, dtype=np.float64)
    components, mean = pca_basis(hand_model)
    thetas = pose_to_pca(pose[:, 3:], components, mean)                  # (F, 45)
    T_wo = np.asarray(seq.object_pose, dtype=np.float64)
    T_wc = np.asarray(camera.T_world_cam, dtype=np.float64)
    mesh = load_object(seq.object_name)
    W, H = int(camera.width), int(camera.height)
    calib = {"label": "camera-rgb", "stream_id": camera.stream, "image_width": W, "image_height": H,
             "projection_model_type": _FISHEYE624,
             "projection_params": [float(x) for x in np.asarray(camera.fisheye_params, dtype=np.float64)],
             "T_device_from_camera": _pose(np.eye(4))}
    if render:
        from dhoi_bench.core.world.render import RenderMesh, render_frame
        with torch.no_grad():
            verts = hand_model(torch.as_tensor(pose[:, :3]), torch.as_tensor(pose[:, 3:]),
                               torch.as_tensor(betas).expand(F, 10), torch.as_tensor(trans)).verts.double().numpy()
        faces = np.asarray(hand_model.faces.cpu().numpy(), dtype=np.int64)
        obj_v, obj_f = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)
        K = np.asarray(camera.K, dtype=np.float64)

    def write(f) -> None:
        with tarfile.open(fileobj=f, mode="w", format=tarfile.USTAR_FORMAT) as tar:
            _add(tar, "__hand_shapes.json__", _json({"mano": [float(x) for x in betas]}))
            for i in range(F):
                key = f"{i:06d}"
                obj = {"object_uid": uid, "object_bop_id": bop, "object_name": seq.object_name,
                       "T_world_from_object": _pose(T_wo[i])}
                image = None
                if render:
                    obj_mesh = RenderMesh(obj_v @ T_wo[i, :3, :3].T + T_wo[i, :3, 3], obj_f,
                                          object_color(bop), bop)
                    rgb, seg, _ = render_frame([RenderMesh(verts[i], faces, skin_color(seq.subject), HAND_LABEL),
                                                obj_mesh], K, T_wc[i], W, H)
                    alone = int((render_frame([obj_mesh], K, T_wc[i], W, H)[1] > 0).sum())
                    obj["visibilities_modeled"] = {camera.stream: float((seg == bop).sum()) / alone if alone else 0.0}
                    image = _jpeg_bytes(rgb, jpeg_quality)
                hands = {seq.side: {"mano_pose": {"thetas": [float(x) for x in thetas[i]],
                                                  "wrist_xform": [float(x) for x in np.r_[pose[i, :3], trans[i]]]}}}
                _add(tar, f"{key}.cameras.json",
                     _json({camera.stream: {"calibration": calib, "T_world_from_camera": _pose(T_wc[i])}}))
                _add(tar, f"{key}.hands.json", _json(hands))
                _add(tar, f"{key}.objects.json", _json({uid: [obj]}))
                if image is not None:
                    _add(tar, f"{key}.image_{camera.stream}.jpg", image)

    atomic_write_bytes(path, write)
    _write_model(root / MODELS_DIR, mesh, bop)
    seq_key = f"{seq.subject_dir}/{seq.name}"
    definition = {"sequence_id": seq_key, "split_s0": s0_split(int(seq.subject), int(seq.sequence_index)),
                  "object_name": seq.object_name, "side": seq.side}
    _update_records(root, seq_key, cid, definition, config, seed, render)
    return path


def _update_records(root: Path, seq_key: str, cid: str, definition: dict, config, seed, render: bool) -> None:
    """ROOT/manifest.json and ROOT/clip_definitions.json, read-modified-written under ROOT/.manifest.lock."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        gen_version = version("dhoi-bench")
    except PackageNotFoundError:
        gen_version = "unknown"
    with open(root / ".manifest.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        defs = _read(root / "clip_definitions.json")
        defs[cid] = definition
        text = json.dumps(dict(sorted(defs.items())), indent=2, sort_keys=True) + "\n"
        atomic_write_bytes(root / "clip_definitions.json", lambda f: f.write(text.encode()))
        manifest = _read(root / "manifest.json")
        manifest.update(generator="dhoi-bench built-in HOI world (egocentric camera)", generator_version=gen_version,
                        writer_format=WRITER_FORMAT, layout=LAYOUT)
        if config is not None:
            manifest["config"] = json.loads(json.dumps(dict(config), default=str))
        if seed is not None:
            manifest["seed"] = int(seed)
        sequences = dict(manifest.get("sequences", {}))
        sequences[seq_key] = {"clip": f"clip-{cid}.tar", "seed": None if seed is None else int(seed),
                              "rendered": bool(render)}
        manifest["sequences"] = dict(sorted(sequences.items()))
        text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
        atomic_write_bytes(root / "manifest.json", lambda f: f.write(text.encode()))


def _read(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}
    return data if isinstance(data, dict) else {}
