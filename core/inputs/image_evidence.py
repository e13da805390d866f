"""What the image constrains in the simulated estimators (`core.inputs.estimator_profiles`): a clip's camera, the
hand's geometry and the image Jacobians of hand and object poses (px per unit of each error parameter), the
object's surface samples, and its symmetries (which rotations leave its image unchanged).

Glossary: T frames, K = 21 hand keypoints, N object surface samples, P error parameters; px are reference pixels
at `REFERENCE_FOCAL_PX`.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from dhoi_bench.core.inputs.estimator_profiles import projection_jacobian, skew
from dhoi_bench.core.trajectory import HOITrajectory

__all__ = ["camera_of", "HandGeometry", "hand_geometry", "hand_image_jacobian", "object_surface",
           "object_image_jacobian", "continuous_symmetry_axis", "symmetry_rotations", "symmetry_axis"]


# ------------------------------------------------------------------------------------------------ image evidence
def camera_of(traj: HOITrajectory) -> tuple[np.ndarray, np.ndarray]:
    """(R_cam_traj (3, 3), centre (3,)): p_cam = R (p - centre) for points of `traj`'s frame. Identity for a
    camera-frame trajectory or one without `T_world_cam` (then the trajectory frame is taken as the camera's)."""
    if traj.frame == "camera" or traj.T_world_cam is None:
        return np.eye(3), np.zeros(3)
    return traj.T_world_cam[:3, :3].T, traj.T_world_cam[:3, 3].copy()


@dataclass(frozen=True)
class HandGeometry:
    """GT hand of one clip, trajectory frame: keypoints (T, 21, 3) = 16 joint centres then 5 tips (T, I, M, R, L)
    [m]; G (T, 16, 3, 3) global joint rotations; influence (21, 16) bool, keypoint k moves when joint j rotates;
    parents (16,)."""

    keypoints: np.ndarray
    G: np.ndarray
    influence: np.ndarray
    parents: np.ndarray


def hand_geometry(layer, traj: HOITrajectory) -> HandGeometry:
    """`HandGeometry` of `traj` from one MANO forward pass (`layer`: `ManoLayer` of `traj.side`, float64)."""
    import torch
    with torch.no_grad():
        out = layer.forward_rotmats(torch.as_tensor(traj.hand_rotmats), torch.as_tensor(traj.betas),
                                    torch.as_tensor(traj.hand_trans))
    tips = out.verts[:, layer.tip_ids].double().numpy()
    kp = np.concatenate([out.joints16.double().numpy(), tips], axis=1)
    return HandGeometry(kp, out.transforms[..., :3, :3].double().numpy(), _influence(layer), np.asarray(layer.parents))


@functools.lru_cache(maxsize=8)
def _influence_cached(parents: tuple[int, ...], tip_joints: tuple[int, ...]) -> np.ndarray:
    J = len(parents)
    anc = np.zeros((J, J), bool)          # anc[i, j]: j is a strict ancestor of i
    for i in range(1, J):
        anc[i] = anc[parents[i]]
        anc[i, parents[i]] = True
    tip = np.stack([anc[j] | (np.arange(J) == j) for j in tip_joints])
    return np.concatenate([anc, tip])


def _influence(layer) -> np.ndarray:
    """(21, 16) bool: a joint centre moves with its strict ancestors' rotations, a tip with its finger's last joint
    (the joint with the largest skinning weight at the tip vertex) and that joint's ancestors."""
    w = layer.weights.double().numpy()[layer.tip_ids.numpy()]
    return _influence_cached(tuple(layer.parents), tuple(int(j) for j in w.argmax(1)))


def hand_image_jacobian(geo: HandGeometry, R_cam: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(T, 2 * 21, 48) [ref px / rad]: projected keypoints w.r.t. the 16 left-applied joint rotation errors.

    A rotation error delta_j of joint j (R_j <- exp(delta_j) R_j) turns every keypoint k it moves about the joint
    centre c_j by omega = G_parent(j) delta_j (trajectory frame; G_parent(0) = I): dp_k = -[p_k - c_j]_x omega.
    """
    kp, G = geo.keypoints, geo.G
    T = kp.shape[0]
    Gp = np.concatenate([np.broadcast_to(np.eye(3), (T, 1, 3, 3)), G[:, geo.parents[1:]]], axis=1)
    lever = kp[:, :, None] - kp[:, None, :16]                           # (T, 21, 16, 3)
    D = -skew(lever) @ Gp[:, None]                                      # (T, 21, 16, 3, 3)
    D *= geo.influence[None, :, :, None, None]
    Pi = projection_jacobian((kp - centre) @ R_cam.T) @ R_cam           # (T, 21, 2, 3)
    Jk = Pi[:, :, None] @ D                                             # (T, 21, 16, 2, 3)
    return np.swapaxes(Jk, 2, 3).reshape(T, 42, 48)


@functools.lru_cache(maxsize=64)
def _surface_cached(key: tuple, n: int) -> tuple[np.ndarray, np.ndarray, float]:
    import trimesh
    from dhoi_bench.core.world.objects import diameter, load_object
    mesh = load_object(key[0], key[1])
    pts, fid = trimesh.sample.sample_surface(mesh, n, seed=0)
    return (np.asarray(pts, dtype=np.float64), np.asarray(mesh.face_normals, dtype=np.float64)[fid],
            diameter(mesh))


def object_surface(object_name: str, root: str | Path | None = None, n: int = 64, mesh=None
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """(points (n, 3), outward normals (n, 3), diameter [m]) of the object's mesh (`objects.load_object`, or
    `mesh` when given: a dataset's own mesh of an object outside the catalog, e.g. HOT3D's): surface samples
    (object frame, fixed seed) and the largest vertex distance."""
    if mesh is not None:
        import trimesh
        from dhoi_bench.core.world.objects import diameter
        pts, fid = trimesh.sample.sample_surface(mesh, n, seed=0)
        return (np.asarray(pts, dtype=np.float64), np.asarray(mesh.face_normals, dtype=np.float64)[fid],
                diameter(mesh))
    return _surface_cached((object_name, None if root is None else str(root)), n)


def _catalog_symmetry(object_name: str) -> str | None:
    """The catalog's symmetry class of `object_name`; None for an object outside the catalog (a dataset's own
    object, e.g. HOT3D's), which is then treated as having no symmetry."""
    from dhoi_bench.core.world.objects import UnknownObjectError, get_spec
    try:
        return get_spec(object_name).symmetry
    except UnknownObjectError:
        return None


def object_image_jacobian(R: np.ndarray, t: np.ndarray, points: np.ndarray, normals: np.ndarray,
                          R_cam: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projected surface points w.r.t. the object's pose error (omega (3) left-applied rotation about the object
    origin, then translation (3), trajectory frame): J (T, 2N, 6) [ref px / rad or m] and visibility (T, N) bool
    (outward normal facing the camera)."""
    q = points @ np.swapaxes(R, -1, -2)                                 # (T, N, 3) offsets from the origin
    p = q + t[:, None]
    D = np.concatenate([-skew(q), np.broadcast_to(np.eye(3), q.shape + (3,))], axis=-1)   # (T, N, 3, 6)
    pc = (p - centre) @ R_cam.T
    J = (projection_jacobian(pc) @ R_cam) @ D                           # (T, N, 2, 6)
    vis = np.einsum("tnc,tnc->tn", (normals @ np.swapaxes(R, -1, -2)) @ R_cam.T, pc) < 0
    return J.reshape(R.shape[0], -1, 6), vis


# ------------------------------------------------------------------------------------------------ symmetries
def continuous_symmetry_axis(object_name: str) -> np.ndarray | None:
    """(3,) object-frame axis of a continuous symmetry (catalog `SYM_AXIAL`: z), else None."""
    from dhoi_bench.core.world.objects import SYM_AXIAL
    return np.array([0.0, 0.0, 1.0]) if _catalog_symmetry(object_name) == SYM_AXIAL else None


def symmetry_rotations(object_name: str) -> np.ndarray:
    """(G, 3, 3) the non-identity elements of the object's discrete symmetry group (object frame), from the
    catalog: box (D2) 180 deg about x, y, z; square box (D4) 90/180/270 deg about z and the four 180-deg turns
    about horizontal axes; flat flipping object 180 deg about y; (0, 3, 3) for no or only continuous symmetry."""
    from dhoi_bench.core.world.objects import SYM_BOX, SYM_FLIP, SYM_SQUARE_BOX
    sym = _catalog_symmetry(object_name)
    half = lambda axis: Rotation.from_rotvec(np.pi * np.asarray(axis, float)).as_matrix()  # noqa: E731
    if sym == SYM_BOX:
        return np.stack([half([1, 0, 0]), half([0, 1, 0]), half([0, 0, 1])])
    if sym == SYM_SQUARE_BOX:
        z = [Rotation.from_rotvec([0, 0, k * np.pi / 2]).as_matrix() for k in (1, 2, 3)]
        h = [half(a) for a in ([1, 0, 0], [0, 1, 0], [1, 1, 0] / np.sqrt(2), [1, -1, 0] / np.sqrt(2))]
        return np.stack(z + h)
    if sym == SYM_FLIP:
        return half([0, 1, 0])[None]
    return np.zeros((0, 3, 3))


def symmetry_axis(object_name: str) -> np.ndarray:
    """(3,) unit object-frame axis of the object's main symmetry: z for revolution objects and boxes, y for flat
    flipping objects, else the longest extent's axis."""
    from dhoi_bench.core.world.objects import SYM_FLIP, SYM_NONE, get_spec
    spec = get_spec(object_name)
    k = 1 if spec.symmetry == SYM_FLIP else 2 if spec.symmetry != SYM_NONE else int(np.argmax(spec.dims_m))
    return np.eye(3)[k]
