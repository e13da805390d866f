"""The refinement state: one flat vector per frame that the diffusion, the network and training work on.

Glossary: `...` leading batch dims (B); T frames; D = 108 state dims.

Layout of one frame (D = 108), in this order (`HAND_ROT6D`, `HAND_TRANS`, `OBJ_ROT6D`, `OBJ_TRANS` slices):
    [0:96)    hand: 16 x rot6d, MANO joint order (index 0 = global orientation, 1..15 local joint rotations)
    [96:99)   hand translation [m] (manopth/smplx convention: wrist = J0(betas) + trans)
    [99:105)  object rotation, rot6d
    [105:108) object translation [m]
rot6d is `dhoi_bench.core.rotations.matrix_to_rot6d`: the first two columns of R, column after column. The hand
part is the first `HAND_DIM` = 99 dims, the object part the last `OBJ_DIM` = 9. Betas are not in the state: they are
fixed per clip (taken from the estimate).

Every function accepts numpy arrays or torch tensors and returns the same kind (numpy float64 in, float64 out).
"""
from __future__ import annotations

from typing import overload

import numpy as np
import torch

from dhoi_bench.core.errors import ShapeError, check_shape
from dhoi_bench.core.rotations import matrix_to_rot6d, rot6d_to_matrix
from dhoi_bench.core.trajectory import HOITrajectory

__all__ = [
    "STATE_DIM", "HAND_DIM", "OBJ_DIM", "NUM_JOINTS", "HAND_ROT6D", "HAND_TRANS", "OBJ_ROT6D", "OBJ_TRANS",
    "ROT_DIMS", "TRANS_DIMS", "trajectory_to_state", "rotations_to_state", "state_to_rotations",
    "state_to_trajectory", "project_state", "state_scale",
]

NUM_JOINTS = 16
HAND_ROT6D = slice(0, 6 * NUM_JOINTS)
HAND_TRANS = slice(96, 99)
OBJ_ROT6D = slice(99, 105)
OBJ_TRANS = slice(105, 108)
HAND_DIM = 99
OBJ_DIM = 9
STATE_DIM = HAND_DIM + OBJ_DIM
ROT_DIMS = np.r_[np.arange(0, 96), np.arange(99, 105)]  # the 102 rot6d dims
TRANS_DIMS = np.r_[np.arange(96, 99), np.arange(105, 108)]  # the 6 translation dims [m]


def _to_torch(x) -> tuple[torch.Tensor, bool]:
    if isinstance(x, torch.Tensor):
        return x, False
    return torch.as_tensor(np.asarray(x, dtype=np.float64)), True


def rotations_to_state(hand_rotmats, hand_trans, obj_R, obj_t):
    """(..., T, 16, 3, 3), (..., T, 3), (..., T, 3, 3), (..., T, 3) -> state (..., T, 108); numpy or torch."""
    hr, is_np = _to_torch(hand_rotmats)
    ht, ot = _to_torch(hand_trans)[0], _to_torch(obj_t)[0]
    oR = _to_torch(obj_R)[0]
    check_shape("hand_rotmats", hr.shape, (NUM_JOINTS, 3, 3))
    check_shape("hand_trans", ht.shape, (3,))
    check_shape("obj_R", oR.shape, (3, 3))
    check_shape("obj_t", ot.shape, (3,))
    lead = hr.shape[:-3]
    x = torch.cat([matrix_to_rot6d(hr).reshape(lead + (96,)), ht.to(hr.dtype), matrix_to_rot6d(oR).to(hr.dtype),
                   ot.to(hr.dtype)], dim=-1)
    return x.numpy() if is_np else x


def trajectory_to_state(traj: HOITrajectory, as_tensor: bool = False, dtype: torch.dtype = torch.float32):
    """State (T, 108) of a trajectory: numpy float64, or a torch tensor of `dtype` when `as_tensor`."""
    x = rotations_to_state(traj.hand_rotmats, traj.hand_trans, traj.obj_rotmat, traj.obj_trans)
    return torch.as_tensor(x, dtype=dtype) if as_tensor else x


@overload
def state_to_rotations(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]: ...
@overload
def state_to_rotations(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]: ...


def state_to_rotations(x):
    """State (..., T, 108) -> (hand_rotmats (..., T, 16, 3, 3), hand_trans (..., T, 3), obj_R (..., T, 3, 3),
    obj_t (..., T, 3)). rot6d is orthonormalised by Gram-Schmidt (differentiable for torch inputs)."""
    xt, is_np = _to_torch(x)
    if xt.ndim < 2 or xt.shape[-1] != STATE_DIM:
        raise ShapeError(f"state: got shape {tuple(xt.shape)}, expected (..., T, {STATE_DIM})")
    lead = xt.shape[:-1]
    hand_R = rot6d_to_matrix(xt[..., HAND_ROT6D].reshape(lead + (NUM_JOINTS, 6)))
    obj_R = rot6d_to_matrix(xt[..., OBJ_ROT6D])
    out = (hand_R, xt[..., HAND_TRANS], obj_R, xt[..., OBJ_TRANS])
    return tuple(o.numpy().copy() for o in out) if is_np else out


def project_state(x):
    """Re-orthonormalise the rot6d parts of a state (..., T, 108) (numpy or torch); translations unchanged."""
    return rotations_to_state(*state_to_rotations(x))


def state_to_trajectory(x, like: HOITrajectory) -> HOITrajectory:
    """State (T, 108) -> `HOITrajectory`, copying betas, side, object, fps, frame, camera, gravity, contact, valid
    and clip id from `like` (which must have the same T)."""
    xt, _ = _to_torch(x)
    xt = xt.detach().cpu().to(torch.float64)
    if xt.ndim != 2 or xt.shape[1] != STATE_DIM:
        raise ShapeError(f"state: got shape {tuple(xt.shape)}, expected (T, {STATE_DIM})")
    if xt.shape[0] != like.num_frames:
        raise ShapeError(f"state has {xt.shape[0]} frames, the template trajectory {like.num_frames}")
    hand_R, hand_t, obj_R, obj_t = state_to_rotations(xt.numpy())
    return like.replace(hand_rotmats=hand_R, hand_trans=hand_t, obj_rotmat=obj_R, obj_trans=obj_t)


def state_scale(trans_scale: float = 0.1, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(108,) natural scale of each state dim: 1 for rot6d entries (unit-vector components, 1 ~ 1 rad), and
    `trans_scale` [m] for translations. Used as the per-dimension noise scale and loss normaliser."""
    s = torch.ones(STATE_DIM, dtype=dtype)
    s[torch.as_tensor(TRANS_DIMS)] = trans_scale
    return s
