"""Write a `SynthSequence` in the exact DexYCB (dex-ycb-toolkit) layout, so the real-data loader reads it.

Glossary: F frames, C cameras, O objects in the scene (always 1 here: the grasped object), H x W image [px],
21 keypoints (common order), 16 MANO joints, 45 PCA coefficients.

Layout written (ROOT = `root`):
```
ROOT/manifest.json                                         generator, version, config, seed, sequences
ROOT/<YYYYMMDD>-subject-<NN>/<YYYYMMDD_HHMMSS>/meta.yml   serials, num_frames, ycb_ids, ycb_grasp_ind,
                                                           mano_sides, mano_calib, extrinsics
                                              /pose.npz    pose_y (F,O,7) quat xyzw + t, pose_m (F,1,51), WORLD
                                              /<serial>/color_%06d.jpg                   (H,W,3)
                                              /<serial>/aligned_depth_to_color_%06d.png  uint16 [mm], 0 = none
                                              /<serial>/labels_%06d.npz                  camera frame
ROOT/calibration/intrinsics/<serial>_640x480.yml   color: {fx, fy, ppx, ppy[, width, height]}
ROOT/calibration/extrinsics_<seq name>/extrinsics.yml   extrinsics: {serial: 12 floats cam->world, apriltag: 12}
ROOT/calibration/mano_<YYYYMMDD>_subject_<NN>/mano.yml betas: 10 floats
ROOT/models/<ycb name>/textured_simple.obj
```
Conventions and choices:
- The subject directory is `seq.subject_dir` when the sequence has one (the generator's); otherwise it is
  `<seq.name[:8]>-subject-<NN>` with NN = seq.subject + 1 (0-based subject index; DexYCB numbers 01..10), or an
  existing `*-subject-<NN>` directory under ROOT (one directory per subject, as in DexYCB).
- The world frame is the synthetic world (z up, table top z = 0); the `apriltag` extrinsic is the identity, so
  the loader's rule "gravity = -9.81 x (apriltag z axis)" gives (0, 0, -9.81). `master` is the first serial.
- Intrinsics files are always named `<serial>_640x480.yml` (the name the toolkit opens); when a camera renders
  another size, the `color` block also holds `width` and `height` (the loader reads them; absent = 640 x 480).
- `labels` keys: `seg` uint8 (H,W) 0 background, ycb id for the object, 255 hand; `pose_y` float32 (O,3,4)
  [R|t] object->camera; `pose_m` float32 (1,51) = camera-frame global axis-angle, the 45 PCA coefficients of
  the hand model (all components, flat_hand_mean=False: pose45 = coeffs @ hands_components + hands_mean), and
  camera-frame trans; `joint_3d` float32 (1,21,3) [m] camera frame; `joint_2d` float32 (1,21,2) [px]
  (-1 for a joint at z <= 0). With `render=False` no image is written and `seg` is all zeros.
- Changing frame for MANO parameters: the root rotates about J0(beta), so with x_c = R_cw x_w + t_cw,
  global_c = R_cw global_w and trans_c = R_cw (J0 + trans_w) + t_cw - J0.
- Every file is written atomically (temporary file + rename); .npz files are built with a fixed zip timestamp,
  so the same input gives byte-identical files. The object is rendered from its catalog mesh (the one the
  generator posed), not from ROOT/models, so a sequence's files do not depend on what ROOT already holds.
"""
from __future__ import annotations

import io
import fcntl
import json
import os
import re
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from dhoi_bench.core.data.dexycb import pca_basis
from dhoi_bench.core.files import current_umask
from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle, matrix_to_quat
from dhoi_bench.core.trajectory import atomic_write_bytes

__all__ = ["write_sequence", "npz_bytes", "HAND_LABEL", "WRITER_FORMAT", "subject_dir_name", "mano_calib_id"]

WRITER_FORMAT = 1  # bump when the files written change
HAND_LABEL = 255
# Skin tones (linear RGB albedo), one per subject in turn, from light to dark.
SKIN_TONES = ((0.93, 0.76, 0.65), (0.86, 0.66, 0.54), (0.78, 0.57, 0.44), (0.66, 0.46, 0.34),
              (0.53, 0.36, 0.26), (0.40, 0.27, 0.19), (0.30, 0.20, 0.14))


def skin_color(subject: int) -> np.ndarray:
    """(3,) albedo of a subject's hand: the subjects cycle through `SKIN_TONES`."""
    return np.array(SKIN_TONES[int(subject) % len(SKIN_TONES)])


def object_color(ycb_id: int) -> np.ndarray:
    """(3,) albedo of an object: hues spread around the colour wheel by DexYCB id, never skin-like."""
    import colorsys

    return np.array(colorsys.hsv_to_rgb((0.47 + 0.61803 * int(ycb_id)) % 1.0 * 0.8 + 0.15, 0.65, 0.8))
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


# ------------------------------------------------------------------------------------------------ file helpers
def npz_bytes(arrays: Mapping[str, np.ndarray], compress: bool = True) -> bytes:
    """The bytes of an .npz holding `arrays` (np.load reads it); fixed timestamps, so deterministic."""
    buf = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", compression=method) as zf:
        for key, value in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_DATE)
            info.compress_type = method
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def _write_bytes(path: Path, data: bytes) -> None:
    atomic_write_bytes(path, lambda f: f.write(data))


def _write_yaml(path: Path, data: Any) -> None:
    _write_bytes(path, yaml.safe_dump(data, sort_keys=False, default_flow_style=None).encode())


def _write_via_tmp(path: Path, writer) -> None:
    """Atomic write for writers that take a path (PIL, save_jpeg, write_obj): temp name, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        writer(Path(tmp))
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp's 0600 otherwise
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _floats(a: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=np.float64).reshape(-1)]


# ------------------------------------------------------------------------------------------------ naming
def subject_dir_name(root: Path, subject: int, seq_name: str) -> str:
    """`<YYYYMMDD>-subject-<NN>` (NN = subject + 1); reuses an existing directory of that subject under root."""
    nn = f"subject-{subject + 1:02d}"
    existing = sorted(p.name for p in Path(root).glob(f"*-{nn}") if p.is_dir()) if Path(root).is_dir() else []
    return existing[0] if existing else f"{seq_name[:8]}-{nn}"


def mano_calib_id(subject_dir: str) -> str:
    """DexYCB's MANO calibration id of a subject directory: '20200709-subject-01' -> '20200709_subject_01'."""
    return subject_dir.replace("-", "_")


# ------------------------------------------------------------------------------------------------ hand model
def _faces(hand_model) -> np.ndarray:
    for obj in (hand_model, getattr(hand_model, "model", None)):
        faces = getattr(obj, "faces", None) if obj is not None else None
        if faces is not None:
            return np.asarray(faces.detach().cpu().numpy() if torch.is_tensor(faces) else faces, dtype=np.int64)
    raise ValidationError("write_sequence: hand_model exposes no `faces` (nor `model.faces`); pass a ManoLayer")


def pose_to_pca(pose45: np.ndarray, components: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """Full axis-angle (..., 45) (flat-hand zero) -> PCA coefficients (..., 45) with flat_hand_mean=False.

    Solves coeffs @ components = pose45 - mean (all 45 components; equals (pose45 - mean) @ components^T when the
    components are orthonormal).
    """
    rhs = (np.asarray(pose45, dtype=np.float64) - mean).reshape(-1, 45)
    coeffs = np.linalg.solve(components.T, rhs.T).T
    return coeffs.reshape(np.shape(pose45))


# ------------------------------------------------------------------------------------------------ checks
def _check_sequence(seq) -> int:
    pose = np.asarray(seq.mano_pose)
    if pose.ndim != 2 or pose.shape[1] != 48:
        raise ShapeError(f"SynthSequence.mano_pose: got shape {pose.shape}, expected (F, 48)")
    F = pose.shape[0]
    if F < 1:
        raise ShapeError("SynthSequence: needs at least one frame")
    for name, shape in (("mano_trans", (F, 3)), ("object_pose", (F, 4, 4)), ("betas", (10,))):
        got = np.shape(getattr(seq, name))
        if got != shape:
            raise ShapeError(f"SynthSequence.{name}: got shape {got}, expected {shape}")
    if seq.side not in ("right", "left"):
        raise ValidationError(f"SynthSequence.side: got {seq.side!r}, expected 'right' or 'left'")
    if not (isinstance(seq.ycb_id, (int, np.integer)) and 1 <= int(seq.ycb_id) <= 21):
        raise ValidationError(f"SynthSequence.ycb_id: got {seq.ycb_id!r}, expected a DexYCB id 1..21")
    if len(seq.name) != 15 or seq.name[8] != "_" or not (seq.name[:8] + seq.name[9:]).isdigit():
        raise ValidationError(f"SynthSequence.name: got {seq.name!r}, expected 'YYYYMMDD_HHMMSS'")
    if not seq.cameras:
        raise ValidationError("SynthSequence.cameras: needs at least one camera")
    serials = [c.serial for c in seq.cameras]
    if len(set(serials)) != len(serials):
        raise ValidationError(f"SynthSequence.cameras: duplicate serials {serials}")
    for c in seq.cameras:
        if np.shape(c.K) != (3, 3) or np.shape(c.T_world_cam) != (4, 4):
            raise ShapeError(f"SynthCamera {c.serial}: K {np.shape(c.K)} / T_world_cam {np.shape(c.T_world_cam)}, "
                             "expected (3, 3) / (4, 4)")
    return F


def _write_consistent_yaml(path: Path, data: dict, what: str) -> None:
    """Write a shared calibration file; an existing one must hold the same values (it belongs to many sequences)."""
    if path.is_file():
        old = yaml.safe_load(path.read_text())
        if old != data:
            raise ValidationError(f"{path}: already holds a different {what} ({old}) than this sequence's ({data}); "
                                  "one serial / subject must keep one calibration across sequences")
        return
    _write_yaml(path, data)


# ------------------------------------------------------------------------------------------------ main entry
def write_sequence(root: str | os.PathLike, seq, hand_model, render: bool = True, *,
                   config: Mapping[str, Any] | None = None, seed: int | None = None,
                   jpeg_quality: int = 90) -> Path:
    """Write one synthetic sequence in the DexYCB layout under `root`; returns the sequence directory.

    Args:
        root: dataset root (created).
        seq: `dhoi_bench.core.world.synth.SynthSequence` (world frame; see notes/CONTRACTS.md).
        hand_model: `ManoLayer` of `seq.side` (PCA basis, rest joints, skinning, faces).
        render: render color/depth/seg with `dhoi_bench.core.world.render.render_frame`; False = no images, seg zeros.
        config, seed: recorded in ROOT/manifest.json (the generator's configuration and seed).
        jpeg_quality: quality of color_*.jpg.
    """
    root = Path(root)
    F = _check_sequence(seq)
    model_side = getattr(hand_model, "side", getattr(getattr(hand_model, "model", None), "side", seq.side))
    if model_side != seq.side:
        raise ValidationError(f"write_sequence: hand_model is a {model_side} hand, the sequence has a {seq.side} hand")

    subject_dir = getattr(seq, "subject_dir", None) or subject_dir_name(root, int(seq.subject), seq.name)
    if not re.match(r"^\d{8}-subject-\d{2}$", subject_dir):
        raise ValidationError(f"SynthSequence.subject_dir: got {subject_dir!r}, expected 'YYYYMMDD-subject-NN'")
    seq_dir = root / subject_dir / seq.name
    mano_id = mano_calib_id(subject_dir)
    extr_id = seq.name
    serials = [c.serial for c in seq.cameras]

    # ---- hand in the world frame
    pose = np.asarray(seq.mano_pose, dtype=np.float64)            # (F, 48)
    trans_w = np.asarray(seq.mano_trans, dtype=np.float64)        # (F, 3)
    betas = np.asarray(seq.betas, dtype=np.float64)               # (10,)
    components, mean = pca_basis(hand_model)
    coeffs = pose_to_pca(pose[:, 3:], components, mean)           # (F, 45)
    with torch.no_grad():
        tb = torch.as_tensor(betas).expand(F, 10)
        out = hand_model(torch.as_tensor(pose[:, :3]), torch.as_tensor(pose[:, 3:]), tb, torch.as_tensor(trans_w))
        verts_w = out.verts.double().numpy()                      # (F, V, 3)
        joints_w = out.joints.double().numpy()                    # (F, 21, 3)
        J0 = hand_model.rest_joints(torch.as_tensor(betas)).double().numpy()[0]  # (3,)
        R_glob_w = axis_angle_to_matrix(torch.as_tensor(pose[:, :3])).numpy()    # (F, 3, 3)
    faces = _faces(hand_model)

    # ---- object: the catalog mesh the generator posed (`make_sequence` loads it without a root), never a mesh
    # re-read from ROOT/models: that file is a rounded copy (8 decimals) written by the first sequence of the
    # object, so reading it back would make a sequence's images depend on which sequences were written before it
    # (a resumed or parallel run would differ from an uninterrupted one).
    from dhoi_bench.core.world.objects import load_object, object_mesh_path, write_obj
    mesh = load_object(seq.object_name)
    T_wo = np.asarray(seq.object_pose, dtype=np.float64)           # (F, 4, 4)
    obj_v = np.asarray(mesh.vertices, dtype=np.float64)
    obj_f = np.asarray(mesh.faces, dtype=np.int64)

    # ---- calibration, models
    for c in seq.cameras:
        K = np.asarray(c.K, dtype=np.float64)
        color = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "ppx": float(K[0, 2]), "ppy": float(K[1, 2])}
        if (int(c.width), int(c.height)) != (640, 480):
            color.update(width=int(c.width), height=int(c.height))
        _write_consistent_yaml(root / "calibration" / "intrinsics" / f"{c.serial}_640x480.yml", {"color": color},
                               f"intrinsics of camera {c.serial}")
    extr = {"extrinsics": {c.serial: _floats(np.asarray(c.T_world_cam)[:3]) for c in seq.cameras}}
    extr["extrinsics"]["apriltag"] = _floats(np.eye(4)[:3])
    extr["master"] = serials[0]
    _write_yaml(root / "calibration" / f"extrinsics_{extr_id}" / "extrinsics.yml", extr)
    _write_consistent_yaml(root / "calibration" / f"mano_{mano_id}" / "mano.yml", {"betas": _floats(betas)},
                           f"betas of subject {subject_dir}")
    model_path = object_mesh_path(seq.object_name, root)
    if not model_path.is_file():
        _write_via_tmp(model_path, lambda p: write_obj(mesh, p))

    # ---- sequence files
    meta = {
        "serials": serials, "num_frames": int(F), "ycb_ids": [int(seq.ycb_id)], "ycb_grasp_ind": 0,
        "mano_sides": [seq.side], "mano_calib": [mano_id], "extrinsics": extr_id,
    }
    _write_yaml(seq_dir / "meta.yml", meta)
    q_wxyz = matrix_to_quat(torch.as_tensor(T_wo[:, :3, :3])).numpy()
    pose_y_w = np.concatenate([q_wxyz[:, [1, 2, 3, 0]], T_wo[:, :3, 3]], axis=1)[:, None]   # (F, 1, 7)
    pose_m_w = np.concatenate([pose[:, :3], coeffs, trans_w], axis=1)[:, None]               # (F, 1, 51)
    _write_bytes(seq_dir / "pose.npz", npz_bytes({"pose_y": pose_y_w.astype(np.float32),
                                                   "pose_m": pose_m_w.astype(np.float32)}))

    # ---- per camera
    if render:
        from dhoi_bench.core.world.render import RenderMesh, render_frame, save_jpeg
    for c in seq.cameras:
        K = np.asarray(c.K, dtype=np.float64)
        T_wc = np.asarray(c.T_world_cam, dtype=np.float64)
        R_cw = T_wc[:3, :3].T
        t_cw = -R_cw @ T_wc[:3, 3]
        T_cw = np.eye(4)
        T_cw[:3, :3], T_cw[:3, 3] = R_cw, t_cw
        T_co = T_cw @ T_wo                                              # (F, 4, 4)
        glob_c = matrix_to_axis_angle(torch.as_tensor(R_cw @ R_glob_w)).numpy()  # (F, 3)
        trans_c = (J0 + trans_w) @ R_cw.T + t_cw - J0                   # (F, 3)
        joints_c = joints_w @ R_cw.T + t_cw                             # (F, 21, 3)
        uvw = joints_c @ K.T
        z = uvw[..., 2:3]
        joint_2d = np.where(z > 0, uvw[..., :2] / np.where(z > 0, z, 1.0), -1.0)
        cam_dir = seq_dir / c.serial
        H, W = int(c.height), int(c.width)
        for f in range(F):
            if render:
                meshes = [RenderMesh(verts_w[f], faces, skin_color(seq.subject), HAND_LABEL),
                          RenderMesh(obj_v @ T_wo[f, :3, :3].T + T_wo[f, :3, 3], obj_f, object_color(seq.ycb_id),
                                     int(seq.ycb_id))]
                rgb, seg, depth = render_frame(meshes, K, T_wc, W, H)
                _write_via_tmp(cam_dir / f"color_{f:06d}.jpg", lambda p: save_jpeg(p, rgb, quality=jpeg_quality))
                depth_mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
                _write_via_tmp(cam_dir / f"aligned_depth_to_color_{f:06d}.png", lambda p: _save_png16(p, depth_mm))
            else:
                seg = np.zeros((H, W), dtype=np.uint8)
            labels = {
                "seg": np.asarray(seg, dtype=np.uint8),
                "pose_y": T_co[f, :3, :][None].astype(np.float32),                              # (1, 3, 4)
                "pose_m": np.concatenate([glob_c[f], coeffs[f], trans_c[f]])[None].astype(np.float32),
                "joint_3d": joints_c[f][None].astype(np.float32),                               # (1, 21, 3)
                "joint_2d": joint_2d[f][None].astype(np.float32),                               # (1, 21, 2)
            }
            _write_bytes(cam_dir / f"labels_{f:06d}.npz", npz_bytes(labels))

    _update_manifest(root, f"{subject_dir}/{seq.name}", config, seed, render)
    return seq_dir


def _save_png16(path: Path, depth_mm: np.ndarray) -> None:
    from PIL import Image
    Image.fromarray(depth_mm).save(path, format="PNG")


def _update_manifest(root: Path, seq_key: str, config: Mapping[str, Any] | None, seed: int | None,
                     render: bool) -> None:
    """ROOT/manifest.json: generator and version, config and seed of the run, and the sequences written."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        gen_version = version("dhoi-bench")
    except PackageNotFoundError:
        gen_version = "unknown"
    path = root / "manifest.json"
    # Several writer processes may finish sequences at once: serialise the read-modify-write with a lock file.
    with open(root / ".manifest.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        _update_manifest_locked(path, seq_key, config, seed, render, gen_version)


def _update_manifest_locked(path: Path, seq_key: str, config, seed, render: bool, gen_version: str) -> None:
    manifest: dict[str, Any] = {}
    if path.is_file():
        try:
            manifest = json.loads(path.read_text())
        except json.JSONDecodeError:
            manifest = {}
    manifest.update(generator="dhoi-bench built-in HOI world", generator_version=gen_version,
                    writer_format=WRITER_FORMAT, layout="DexYCB (dex-ycb-toolkit)")
    if config is not None:
        manifest["config"] = json.loads(json.dumps(dict(config), default=str))
    if seed is not None:
        manifest["seed"] = int(seed)
    sequences = dict(manifest.get("sequences", {}))
    sequences[seq_key] = {"seed": None if seed is None else int(seed), "rendered": bool(render)}
    manifest["sequences"] = dict(sorted(sequences.items()))
    text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
    _write_bytes(path, text.encode())
