"""MANO hand model: loading (real pickles without chumpy, or the bundled hand), skinning, export, statistics.

Glossary: `...` any leading batch dims; V vertices (778); F faces; J = 16 MANO joints; K = 10 shape coefficients;
P = 135 pose-corrective features (15 non-root joints x 9 entries of R - I).
MANO joint order: 0 wrist; 1-3 index; 4-6 middle; 7-9 little; 10-12 ring; 13-15 thumb (`JOINT_NAMES`).
Keypoints21 in the common order (wrist, thumb 1-4, index 1-4, middle 1-4, ring 1-4, little 1-4) =
`cat(joints16, tips(T, I, M, R, L))[KEYPOINT21_FROM_MANO]`.

Skinning (Romero et al. 2017, eq. 1-2, same as smplx/manopth):
    v_shaped = v_template + shapedirs . betas                       (V, 3)
    J        = J_regressor @ v_shaped                               (16, 3)
    v_posed  = v_shaped + posedirs . vec(R_1..15 - I)               (V, 3)   ("lrotmin" pose feature)
    G_j      = G_parent(j) [R_j | J_j - J_parent(j)]                world transform of joint j (root: [R_0 | J_0])
    verts    = sum_j w_ij (G_j [I | -J_j]) v_posed_i + trans
so the root rotates about J0(betas) and the wrist lands at J0(betas) + trans (manopth / smplx convention).

The bundled hand (`load_mano(None)`) is a synthetic MANO-format hand made by `scripts/build_bundled_hand.py`
from anatomical parameters, not the licensed MANO model: right hand with fingers along +x, back of the hand +y
(palm faces -y), thumb on the -z side; the left hand is its mirror image x -> -x. Its posedirs are all zero.
"""
from __future__ import annotations

import dataclasses
import importlib.resources
import io
import pickle
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse
import torch

from dhoi_bench.core.files import DataUnpickler
from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError, ValidationError, check_shape
from dhoi_bench.core.rotations import axis_angle_to_matrix

__all__ = [
    "ManoModel", "ManoLayer", "ManoOutput", "lbs", "load_mano", "mirror_model", "export_mano_pickle",
    "hand_statistics", "TIP_IDS", "JOINT_NAMES", "KEYPOINT21_NAMES", "KEYPOINT21_FROM_MANO", "PARENTS",
]

JOINT_NAMES = ("wrist", "index1", "index2", "index3", "middle1", "middle2", "middle3", "little1", "little2",
               "little3", "ring1", "ring2", "ring3", "thumb1", "thumb2", "thumb3")
PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
# Fingertip vertex ids (thumb, index, middle, ring, little) per convention.
TIP_IDS = {
    "manopth": (745, 317, 444, 556, 673),  # manopth / manotorch
    "smplx": (744, 320, 443, 554, 671),  # smplx VERTEX_IDS["mano"] (HaMeR, WiLoR, HaWoR, HOT3D)
    "ho3d": (744, 333, 444, 555, 672),
}
KEYPOINT21_FROM_MANO = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)
KEYPOINT21_NAMES = ("wrist",) + tuple(f"{f}{i}" for f in ("thumb", "index", "middle", "ring", "little")
                                      for i in range(1, 5))
NUM_BETAS, NUM_POSE_FEATURES = 10, 135
_ROOT_PARENT_IN_FILE = 4294967295  # kintree_table[0, 0] of the MANO pickles (uint32 -1)
_BUNDLED = "bundled_hand.npz"
_SIDES = ("right", "left")


# ----------------------------------------------------------------------------------------------- model
@dataclasses.dataclass(frozen=True)
class ManoModel:
    """Parameters of a MANO-format hand (numpy, float64 arrays, read-only).

    side "right"|"left"; v_template (V, 3) [m]; faces (F, 3) int64; shapedirs (V, 3, 10) [m];
    posedirs (V, 3, 135) [m]; J_regressor (16, V) dense; weights (V, 16); parents (16,) int64, parents[0] = -1;
    hands_components (45, 45) pose PCA rows; hands_mean (45,) [rad].
    """

    side: str
    v_template: np.ndarray
    faces: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    hands_components: np.ndarray
    hands_mean: np.ndarray

    def __post_init__(self) -> None:
        if self.side not in _SIDES:
            raise ValidationError(f"ManoModel.side: got {self.side!r}, expected 'right' or 'left'")
        for name in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "hands_components",
                     "hands_mean"):
            arr = np.array(getattr(self, name), dtype=np.float64)
            if not np.all(np.isfinite(arr)):
                raise ValidationError(f"ManoModel.{name}: contains NaN or inf")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        for name in ("faces", "parents"):
            arr = np.array(getattr(self, name), dtype=np.int64)
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        V = self.v_template.shape[0]
        for name, want in (("v_template", (V, 3)), ("shapedirs", (V, 3, NUM_BETAS)),
                           ("posedirs", (V, 3, NUM_POSE_FEATURES)), ("J_regressor", (16, V)),
                           ("weights", (V, 16)), ("parents", (16,)), ("hands_components", (45, 45)),
                           ("hands_mean", (45,))):
            got = getattr(self, name).shape
            if got != want:
                raise ShapeError(f"ManoModel.{name}: got shape {got}, expected {want}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ShapeError(f"ManoModel.faces: got shape {self.faces.shape}, expected (F, 3)")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= V):
            raise ValidationError(f"ManoModel.faces: indices must lie in [0, {V}), got [{self.faces.min()}, "
                                  f"{self.faces.max()}]")
        if self.parents[0] != -1 or any(not 0 <= p < j for j, p in enumerate(self.parents) if j > 0):
            raise ValidationError(f"ManoModel.parents: need parents[0] = -1 and parents[j] < j, got "
                                  f"{self.parents.tolist()}")

    @property
    def num_verts(self) -> int:
        return int(self.v_template.shape[0])


def mirror_model(model: ManoModel) -> ManoModel:
    """The mirror image x -> -x of a hand (right <-> left): faces flipped, axis-angle (x, -y, -z) per joint."""
    flip = np.array([-1.0, 1.0, 1.0])
    aa_flip = np.tile([1.0, -1.0, -1.0], 15)  # M R M with M = diag(-1, 1, 1) has axis-angle (wx, -wy, -wz)
    return ManoModel(
        side="left" if model.side == "right" else "right",
        v_template=model.v_template * flip, faces=model.faces[:, [0, 2, 1]],
        shapedirs=model.shapedirs * flip[None, :, None], posedirs=model.posedirs * flip[None, :, None],
        J_regressor=model.J_regressor, weights=model.weights, parents=model.parents,
        hands_components=model.hands_components * aa_flip[None, :], hands_mean=model.hands_mean * aa_flip,
    )


# ----------------------------------------------------------------------------------------------- loading
class _ChumpyStandIn:
    """Takes the place of any chumpy class while unpickling; `to_array` turns it into a numpy array."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def to_array(self, key: str, path: Path) -> np.ndarray:
        state = self.state[0] if isinstance(self.state, tuple) and self.state else self.state
        if isinstance(state, dict):
            if "x" in state:  # chumpy.ch.Ch keeps its value in 'x'
                return np.asarray(_plain(state["x"], key, path))
            if "a" in state:  # chumpy.reordering ops (Select, Reshape, transpose) act on 'a'
                a = np.asarray(_plain(state["a"], key, path))
                if "idxs" in state:
                    out = a.ravel()[np.asarray(state["idxs"])]
                    return out.reshape(state["preferred_shape"]) if state.get("preferred_shape") else out
                if "newshape" in state:
                    return a.reshape(state["newshape"])
                if "axes" in state:
                    return np.transpose(a, state["axes"])
        found = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise FormatError(f"{path}: key {key!r} holds a chumpy object ({type(self).__module__}."
                          f"{type(self).__name__}) whose value cannot be recovered without chumpy (state: {found})")


def _plain(value: Any, key: str, path: Path) -> Any:
    return value.to_array(key, path) if isinstance(value, _ChumpyStandIn) else value


class _ManoUnpickler(DataUnpickler):
    """`DataUnpickler` that also maps chumpy classes to stand-ins: anything else a MANO file cannot hold
    (`os.system`, `builtins.exec`, ...) is refused before the pickle can call it, naming the file."""

    def __init__(self, file: io.BytesIO, path: Path) -> None:
        super().__init__(file, path, what="a MANO model file holds only numpy arrays, scipy sparse matrices and "
                         "chumpy objects, so this is not a MANO model file",
                         fix="pass MANO_RIGHT.pkl / MANO_LEFT.pkl from https://mano.is.tue.mpg.de or a file "
                         "written by `dhoi-bench hand export`")

    def find_class(self, module: str, name: str) -> Any:
        if module == "chumpy" or module.startswith("chumpy."):
            return type(name, (_ChumpyStandIn,), {"__module__": module})
        return super().find_class(module, name)


def _read_pickle(path: Path) -> dict:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise MissingFileError(f"MANO file {path} cannot be read: {exc}") from exc
    try:
        data = _ManoUnpickler(io.BytesIO(raw), path).load()
    except FormatError:
        raise
    except Exception as exc:  # truncated or not a pickle at all
        raise FormatError(f"{path}: not a readable MANO pickle ({type(exc).__name__}: {exc}); is the file "
                          f"complete? Download MANO_RIGHT.pkl / MANO_LEFT.pkl again") from exc
    if not isinstance(data, dict):
        raise FormatError(f"{path}: expected a dict of MANO arrays, got {type(data).__name__}")
    return {k: _plain(v, k, path) for k, v in data.items()}


def _array(data: dict, key: str, path: Path, shape: tuple[int | None, ...]) -> np.ndarray:
    if key not in data:
        raise FormatError(f"{path}: missing key {key!r} (found {sorted(data)})")
    value = data[key]
    if scipy.sparse.issparse(value):
        value = value.toarray()
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FormatError(f"{path}: key {key!r} is not numeric ({type(value).__name__})") from exc
    ok = arr.ndim == len(shape) and all(s is None or a == s for a, s in zip(arr.shape, shape))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise FormatError(f"{path}: key {key!r} has shape {arr.shape}, expected {want}")
    return arr


def _model_from_dict(data: dict, side: str, path: Path) -> ManoModel:
    v = _array(data, "v_template", path, (None, 3))
    V = v.shape[0]
    shapedirs = _array(data, "shapedirs", path, (V, 3, None))
    if shapedirs.shape[2] < NUM_BETAS:
        raise FormatError(f"{path}: key 'shapedirs' has {shapedirs.shape[2]} shape directions, expected >= 10")
    kintree = _array(data, "kintree_table", path, (2, 16))
    parents = kintree[0].astype(np.int64)
    parents[0] = -1
    faces = _array(data, "f", path, (None, 3))
    return ManoModel(
        side=side, v_template=v, faces=faces.astype(np.int64), shapedirs=shapedirs[:, :, :NUM_BETAS],
        posedirs=_array(data, "posedirs", path, (V, 3, NUM_POSE_FEATURES)),
        J_regressor=_array(data, "J_regressor", path, (16, V)), weights=_array(data, "weights", path, (V, 16)),
        parents=parents, hands_components=_array(data, "hands_components", path, (45, 45)),
        hands_mean=_array(data, "hands_mean", path, (45,)),
    )


def _bundled(side: str) -> ManoModel:
    with importlib.resources.files("dhoi_bench.core").joinpath("assets", _BUNDLED).open("rb") as fh:
        d = dict(np.load(fh))
    right = ManoModel(
        side="right", v_template=d["v_template"], faces=d["faces"], shapedirs=d["shapedirs"],
        posedirs=np.zeros(d["v_template"].shape + (NUM_POSE_FEATURES,)), J_regressor=d["J_regressor"],
        weights=d["weights"], parents=d["parents"], hands_components=d["hands_components"],
        hands_mean=d["hands_mean"],
    )
    return right if side == "right" else mirror_model(right)


def load_mano(path: str | Path | None = None, side: str = "right") -> ManoModel:
    """Load a MANO hand.

    Args:
        path: None for the bundled hand; a directory holding MANO_RIGHT.pkl / MANO_LEFT.pkl; or a .pkl file.
        side: "right" or "left". With a directory it picks the file; with path=None, left is the mirrored
            bundled hand.

    Real MANO pickles are read without chumpy (chumpy objects become numpy arrays, the sparse J_regressor
    becomes dense), by an unpickler that admits only numpy arrays / dtypes / scalars, scipy csc/csr matrices,
    chumpy stand-ins and plain containers (`dhoi_bench.core.files.data_pickle_globals`). Left-hand fix: the released MANO_LEFT.pkl has shapedirs[:, 0, :] with the wrong sign (it
    equals the right file's column, although the left hand is the x-mirror of the right one). As smplx and
    manotorch users do, when side == "left" and MANO_RIGHT.pkl sits next to the left file, the column is negated
    if it is (close to) equal to the right file's: sum |left[:, 0] - right[:, 0]| < 1.

    Raises:
        MissingFileError: the file (or the directory's MANO_<SIDE>.pkl) is not there.
        FormatError: the file is truncated, not a pickle, lacks a key or has a key of the wrong shape, or its
            pickle names a class or function a MANO file never holds (refused before anything in it runs).
    """
    if side not in _SIDES:
        raise ValidationError(f"load_mano side: got {side!r}, expected 'right' or 'left'")
    if path is None:
        return _bundled(side)
    path = Path(path)
    if path.is_dir():
        path = path / f"MANO_{side.upper()}.pkl"
    if not path.is_file():
        raise MissingFileError(f"MANO file {path} not found; download MANO_RIGHT.pkl/MANO_LEFT.pkl from "
                               f"https://mano.is.tue.mpg.de or pass path=None for the bundled hand")
    model = _model_from_dict(_read_pickle(path), side, path)
    right_path = path.with_name(path.name.replace("LEFT", "RIGHT"))
    if side == "left" and right_path != path and right_path.is_file():
        right = _model_from_dict(_read_pickle(right_path), "right", right_path)
        if right.shapedirs.shape == model.shapedirs.shape and \
                np.abs(model.shapedirs[:, 0] - right.shapedirs[:, 0]).sum() < 1.0:
            fixed = model.shapedirs.copy()
            fixed[:, 0, :] *= -1.0
            model = dataclasses.replace(model, shapedirs=fixed)
    return model


# ----------------------------------------------------------------------------------------------- skinning
def lbs(betas: torch.Tensor, rotmats: torch.Tensor, v_template: torch.Tensor, shapedirs: torch.Tensor,
        posedirs: torch.Tensor, J_regressor: torch.Tensor, parents: tuple[int, ...], weights: torch.Tensor
        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Linear blend skinning with shape and pose blend shapes (no translation).

    Args:
        betas: (B, K); rotmats: (B, J, 3, 3) local rotations (index 0 = global orient); v_template (V, 3);
        shapedirs (V, 3, K); posedirs (V, 3, 9 (J - 1)); J_regressor (J, V); parents: J ints, parents[0] = -1;
        weights (V, J).
    Returns:
        verts (B, V, 3), joints (B, J, 3) posed joints, transforms (B, J, 4, 4) world transforms of the joints.
    """
    B, J = rotmats.shape[0], rotmats.shape[1]
    v_shaped = v_template + torch.einsum("vck,bk->bvc", shapedirs, betas)  # (B, V, 3)
    joints = torch.einsum("jv,bvc->bjc", J_regressor, v_shaped)  # (B, J, 3)
    eye = torch.eye(3, dtype=rotmats.dtype, device=rotmats.device)
    pose_feature = (rotmats[:, 1:] - eye).reshape(B, -1)  # (B, 9 (J - 1)) lrotmin
    v_posed = v_shaped + torch.einsum("vcp,bp->bvc", posedirs, pose_feature)  # (B, V, 3)
    rel = joints.clone()
    rel[:, 1:] = joints[:, 1:] - joints[:, list(parents[1:])]  # (B, J, 3) joint offsets from the parent
    local = torch.cat([torch.cat([rotmats, rel[..., None]], dim=-1),
                       torch.zeros(B, J, 1, 4, dtype=rotmats.dtype, device=rotmats.device)], dim=-2)
    local[..., 3, 3] = 1.0  # (B, J, 4, 4)
    chain = [local[:, 0]]
    for j in range(1, J):
        chain.append(chain[parents[j]] @ local[:, j])
    world = torch.stack(chain, dim=1)  # (B, J, 4, 4)
    posed_joints = world[..., :3, 3]  # (B, J, 3)
    # skinning transforms A_j = G_j [I | -J_j]: rotation R_j, translation t_j - R_j J_j
    A_t = posed_joints - torch.einsum("bjcd,bjd->bjc", world[..., :3, :3], joints)  # (B, J, 3)
    A = torch.cat([world[..., :3, :3], A_t[..., None]], dim=-1)  # (B, J, 3, 4)
    T = torch.einsum("vj,bjcd->bvcd", weights, A)  # (B, V, 3, 4)
    verts = torch.einsum("bvcd,bvd->bvc", T[..., :3], v_posed) + T[..., 3]  # (B, V, 3)
    return verts, posed_joints, world


class ManoOutput(NamedTuple):
    """verts (..., V, 3) [m]; joints (..., 21, 3) common order [m]; joints16 (..., 16, 3) MANO order [m];
    transforms (..., 16, 4, 4) world transforms of the joints (rotation = global joint rotation, translation =
    posed joint position, trans included)."""

    verts: torch.Tensor
    joints: torch.Tensor
    joints16: torch.Tensor
    transforms: torch.Tensor


class ManoLayer(torch.nn.Module):
    """Differentiable MANO forward kinematics (torch; float32 or float64 follows the inputs; any leading dims).

    Args:
        model: the `ManoModel`.
        tip_convention: "manopth" | "smplx" | "ho3d", which vertices are the 5 fingertip keypoints (`TIP_IDS`).
    """

    def __init__(self, model: ManoModel, tip_convention: str = "manopth") -> None:
        super().__init__()
        if tip_convention not in TIP_IDS:
            raise ValidationError(f"ManoLayer tip_convention: got {tip_convention!r}, expected one of "
                                  f"{sorted(TIP_IDS)}")
        if model.num_verts <= max(TIP_IDS[tip_convention]):
            raise ValidationError(f"ManoLayer: model has {model.num_verts} vertices, the {tip_convention} tip ids "
                                  f"need at least {max(TIP_IDS[tip_convention]) + 1}")
        self.model = model
        self.tip_convention = tip_convention
        self.side = model.side
        self.parents = tuple(int(p) for p in model.parents)
        self.register_buffer("faces", torch.tensor(np.array(model.faces)), persistent=False)
        for name in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "hands_components",
                     "hands_mean"):
            self.register_buffer(name, torch.tensor(np.array(getattr(model, name))), persistent=False)
        self.register_buffer("tip_ids", torch.as_tensor(TIP_IDS[tip_convention]), persistent=False)
        self.register_buffer("keypoint_order", torch.as_tensor(KEYPOINT21_FROM_MANO), persistent=False)

    def _buf(self, name: str, like: torch.Tensor) -> torch.Tensor:
        return getattr(self, name).to(dtype=like.dtype, device=like.device)

    def shaped_verts(self, betas: torch.Tensor) -> torch.Tensor:
        """betas (..., 10) -> rest-pose vertices v_template + shapedirs . betas (..., V, 3) [m]."""
        check_shape("betas", betas.shape, (NUM_BETAS,))
        return self._buf("v_template", betas) + torch.einsum("vck,...k->...vc", self._buf("shapedirs", betas),
                                                             betas)

    def rest_joints(self, betas: torch.Tensor) -> torch.Tensor:
        """betas (..., 10) -> J(betas) (..., 16, 3) [m] at zero pose and zero translation."""
        return torch.einsum("jv,...vc->...jc", self._buf("J_regressor", betas), self.shaped_verts(betas))

    def pca_to_full(self, coeffs: torch.Tensor, flat_hand_mean: bool) -> torch.Tensor:
        """coeffs (..., n), n <= 45 -> hand_pose (..., 45) = coeffs @ hands_components[:n] (+ hands_mean unless
        flat_hand_mean)."""
        n = coeffs.shape[-1]
        if coeffs.ndim < 1 or not 0 < n <= 45:
            raise ShapeError(f"pca coeffs: got shape {tuple(coeffs.shape)}, expected (..., n) with 1 <= n <= 45")
        pose = coeffs @ self._buf("hands_components", coeffs)[:n]
        return pose if flat_hand_mean else pose + self._buf("hands_mean", coeffs)

    def forward(self, global_orient: torch.Tensor, hand_pose: torch.Tensor, betas: torch.Tensor | None = None,
                trans: torch.Tensor | None = None) -> ManoOutput:
        """global_orient (..., 3) and hand_pose (..., 45) axis-angle [rad] (hand_pose relative to the flat hand,
        i.e. smplx flat_hand_mean=True), betas (..., 10), trans (..., 3) [m] (zeros if None)."""
        check_shape("global_orient", global_orient.shape, (3,))
        check_shape("hand_pose", hand_pose.shape, (45,))
        lead = torch.broadcast_shapes(global_orient.shape[:-1], hand_pose.shape[:-1])
        aa = torch.cat([global_orient.expand(lead + (3,)), hand_pose.expand(lead + (45,))], dim=-1)
        rotmats = axis_angle_to_matrix(aa.reshape(lead + (16, 3)))  # (..., 16, 3, 3)
        return self.forward_rotmats(rotmats, betas, trans)

    def forward_rotmats(self, rotmats: torch.Tensor, betas: torch.Tensor | None = None,
                        trans: torch.Tensor | None = None) -> ManoOutput:
        """rotmats (..., 16, 3, 3) local joint rotations (0 = global orient), betas (..., 10), trans (..., 3)."""
        check_shape("rotmats", rotmats.shape, (16, 3, 3))
        if betas is None:
            betas = rotmats.new_zeros(rotmats.shape[:-3] + (NUM_BETAS,))
        if trans is None:
            trans = rotmats.new_zeros(rotmats.shape[:-3] + (3,))
        check_shape("betas", betas.shape, (NUM_BETAS,))
        check_shape("trans", trans.shape, (3,))
        betas, trans = betas.to(rotmats.dtype), trans.to(rotmats.dtype)
        lead = torch.broadcast_shapes(rotmats.shape[:-3], betas.shape[:-1], trans.shape[:-1])
        B = int(np.prod(lead)) if lead else 1
        verts, joints16, world = lbs(
            betas.expand(lead + (NUM_BETAS,)).reshape(B, NUM_BETAS),
            rotmats.expand(lead + (16, 3, 3)).reshape(B, 16, 3, 3),
            self._buf("v_template", rotmats), self._buf("shapedirs", rotmats), self._buf("posedirs", rotmats),
            self._buf("J_regressor", rotmats), self.parents, self._buf("weights", rotmats),
        )
        t = trans.expand(lead + (3,)).reshape(B, 1, 3)
        verts, joints16 = verts + t, joints16 + t
        world = torch.cat([world[..., :3, :3], (world[..., :3, 3] + t)[..., None]], dim=-1)
        world = torch.cat([world, world.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(B, 16, 1, 4)], dim=-2)
        tips = verts[:, self.tip_ids]  # (B, 5, 3)
        joints21 = torch.cat([joints16, tips], dim=1)[:, self.keypoint_order]  # (B, 21, 3)
        V = verts.shape[1]
        return ManoOutput(verts.reshape(lead + (V, 3)), joints21.reshape(lead + (21, 3)),
                          joints16.reshape(lead + (16, 3)), world.reshape(lead + (16, 4, 4)))


# ----------------------------------------------------------------------------------------------- export, stats
def export_mano_pickle(model: ManoModel, path: str | Path, num_pose_samples: int = 64) -> Path:
    """Write `model` as a MANO-format pickle of plain numpy arrays (smplx / manopth read it without chumpy).

    Keys as in the released files: v_template, f (uint32), shapedirs, posedirs, J_regressor (scipy.sparse csc),
    weights, kintree_table (2, 16) (root parent 4294967295), J (16, 3) = J_regressor @ v_template,
    hands_components, hands_mean, hands_coeffs (num_pose_samples, 45) (deterministic samples with a decreasing
    spread per component), bs_style 'lbs', bs_type 'lrotmin'. Returns the path written (parents created).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    parents = model.parents.astype(np.int64).copy()
    parents[0] = _ROOT_PARENT_IN_FILE
    kintree = np.stack([parents, np.arange(16)]).astype(np.int64)
    spread = 1.0 / np.sqrt(1.0 + np.arange(45))
    coeffs = np.random.default_rng(0).standard_normal((num_pose_samples, 45)) * spread
    data = {
        "v_template": model.v_template.copy(), "f": model.faces.astype(np.uint32),
        "shapedirs": model.shapedirs.copy(), "posedirs": model.posedirs.copy(),
        "J_regressor": scipy.sparse.csc_matrix(model.J_regressor), "weights": model.weights.copy(),
        "kintree_table": kintree, "J": model.J_regressor @ model.v_template,
        "hands_components": model.hands_components.copy(), "hands_mean": model.hands_mean.copy(),
        "hands_coeffs": coeffs, "bs_style": "lbs", "bs_type": "lrotmin",
    }
    with open(path, "wb") as fh:
        pickle.dump(data, fh, protocol=2)
    return path


def hand_statistics(model: ManoModel, tip_convention: str = "manopth") -> dict[str, Any]:
    """Sizes of a hand at the mean shape.

    Returns a dict: side, num_verts, num_faces, watertight, volume [m^3] (None unless watertight),
    hand_length [m] (wrist J0 to the middle fingertip vertex), palm_width [m] (index MCP to little MCP),
    bone_lengths {"index1-index2": m, ..., "thumb3-tip": m}, hand_length_per_beta (10,) [m] change of
    hand_length at betas = e_k (one unit of beta k).
    """
    import trimesh

    mesh = trimesh.Trimesh(model.v_template, model.faces, process=False)
    tips = TIP_IDS[tip_convention]

    def length(betas: np.ndarray) -> float:
        v = model.v_template + model.shapedirs @ betas
        return float(np.linalg.norm(v[tips[2]] - model.J_regressor[0] @ v))

    J = model.J_regressor @ model.v_template
    bones = {f"{JOINT_NAMES[int(p)]}-{JOINT_NAMES[j]}": float(np.linalg.norm(J[j] - J[p]))
             for j, p in enumerate(model.parents) if p >= 0}
    for finger, last, tip in zip(("thumb", "index", "middle", "ring", "little"), (15, 3, 6, 12, 9), tips):
        bones[f"{finger}3-tip"] = float(np.linalg.norm(model.v_template[tip] - J[last]))
    base = length(np.zeros(NUM_BETAS))
    return {
        "side": model.side, "num_verts": model.num_verts, "num_faces": int(len(model.faces)),
        "watertight": bool(mesh.is_watertight), "volume": float(abs(mesh.volume)) if mesh.is_watertight else None,
        "hand_length": base, "palm_width": float(np.linalg.norm(J[1] - J[7])), "bone_lengths": bones,
        "hand_length_per_beta": [length(np.eye(NUM_BETAS)[k]) - base for k in range(NUM_BETAS)],
    }
