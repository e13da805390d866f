"""MANO layer against smplx (independent LBS), loading real-format pickles, malformed files, the bundled hand."""
from __future__ import annotations

import contextlib
import dataclasses
import pickle
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse
import torch
import trimesh

from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError, ValidationError
from dhoi_bench.core.hand.mano import (
    JOINT_NAMES, KEYPOINT21_FROM_MANO, TIP_IDS, ManoLayer, export_mano_pickle, hand_statistics, load_mano,
)

smplx = pytest.importorskip("smplx")
TOL = 1e-6  # [m]
DISTAL = {"thumb": 15, "index": 3, "middle": 6, "ring": 12, "little": 9}


def _inputs(n: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    kw = dict(generator=g, dtype=torch.float64)
    return (torch.randn(n, 3, **kw), 0.6 * torch.randn(n, 45, **kw), torch.randn(n, 10, **kw),
            0.2 * torch.randn(n, 3, **kw))


def _with_posedirs(model):
    """The bundled hand has zero posedirs; give it float32-exact random ones so the lrotmin path is tested."""
    rng = np.random.default_rng(1)
    pd = (1e-3 * rng.standard_normal(model.posedirs.shape)).astype(np.float32).astype(np.float64)
    return dataclasses.replace(model, posedirs=pd)


def _smplx_model(tmp_path: Path, model, side: str, **kw):
    export_mano_pickle(model, tmp_path / "mano" / f"MANO_{side.upper()}.pkl")
    return smplx.create(str(tmp_path), model_type="mano", is_rhand=side == "right", dtype=torch.float64, **kw)


@pytest.fixture(scope="module", params=["right", "left"])
def side(request) -> str:
    return request.param


@pytest.mark.parametrize("posedirs", ["zero", "random"])
def test_matches_smplx(tmp_path, side, posedirs):
    model = load_mano(None, side)
    if posedirs == "random":
        model = _with_posedirs(model)
    ref = _smplx_model(tmp_path, model, side, use_pca=False, flat_hand_mean=True)
    go, hp, betas, trans = _inputs(6, seed=3)
    out = ManoLayer(model)(go, hp, betas, trans)
    exp = ref(betas=betas, global_orient=go, hand_pose=hp, transl=trans)
    assert (out.verts - exp.vertices).abs().max() < TOL
    assert (out.joints16 - exp.joints).abs().max() < TOL
    # smplx's MANO tips (VERTEX_IDS["mano"]) are our "smplx" convention
    tips = ManoLayer(model, "smplx")(go, hp, betas, trans).joints[:, [4, 8, 12, 16, 20]]
    assert (tips - exp.vertices[:, list(TIP_IDS["smplx"])]).abs().max() < TOL


@pytest.mark.parametrize("flat_hand_mean", [True, False])
def test_pca_matches_smplx(tmp_path, flat_hand_mean):
    model = load_mano(None, "right")
    ref = _smplx_model(tmp_path, model, "right", use_pca=True, num_pca_comps=12, flat_hand_mean=flat_hand_mean)
    go, _, betas, trans = _inputs(4, seed=5)
    coeffs = torch.randn(4, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    layer = ManoLayer(model)
    out = layer(go, layer.pca_to_full(coeffs, flat_hand_mean=flat_hand_mean), betas, trans)
    exp = ref(betas=betas, global_orient=go, hand_pose=coeffs, transl=trans)
    assert (out.verts - exp.vertices).abs().max() < TOL
    assert (out.joints16 - exp.joints).abs().max() < TOL


def test_keypoints_transforms_and_translation_convention():
    layer = ManoLayer(load_mano())
    go, hp, betas, trans = _inputs(3, seed=7)
    out = layer(go, hp, betas, trans)
    tips = out.verts[:, list(TIP_IDS["manopth"])]
    assert torch.allclose(out.joints, torch.cat([out.joints16, tips], 1)[:, list(KEYPOINT21_FROM_MANO)])
    assert torch.allclose(out.joints[:, 0], layer.rest_joints(betas)[:, 0] + trans)  # wrist = J0(beta) + trans
    assert torch.allclose(out.transforms[..., :3, 3], out.joints16)
    from dhoi_bench.core.rotations import axis_angle_to_matrix
    R = axis_angle_to_matrix(torch.cat([go, hp], -1).reshape(3, 16, 3))
    world = R[:, 0] @ R[:, 13] @ R[:, 14] @ R[:, 15]  # thumb3 chain 0 -> 13 -> 14 -> 15
    assert torch.allclose(out.transforms[:, 15, :3, :3], world)
    assert torch.all(out.transforms[..., 3, :] == torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64))
    # zero pose, zero trans: verts are the shaped rest verts
    zero = layer(torch.zeros(3, 3, dtype=torch.float64), torch.zeros(3, 45, dtype=torch.float64), betas)
    assert torch.allclose(zero.verts, layer.shaped_verts(betas))


def test_batch_dims_rotmats_and_float32():
    layer = ManoLayer(load_mano(None, "left"), tip_convention="ho3d")
    go, hp, betas, trans = (x.reshape(2, 3, -1) for x in _inputs(6, seed=9))
    out = layer(go, hp, betas, trans)
    assert out.verts.shape == (2, 3, 778, 3) and out.joints.shape == (2, 3, 21, 3)
    assert out.transforms.shape == (2, 3, 16, 4, 4)
    from dhoi_bench.core.rotations import axis_angle_to_matrix
    rot = axis_angle_to_matrix(torch.cat([go, hp], -1).reshape(2, 3, 16, 3))
    assert torch.allclose(layer.forward_rotmats(rot, betas, trans).verts, out.verts)
    out32 = layer(go.float(), hp.float(), betas.float(), trans.float())
    assert out32.verts.dtype == torch.float32
    assert (out32.verts.double() - out.verts).abs().max() < 1e-5
    one = layer(go[0, 0], hp[0, 0], betas[0, 0], trans[0, 0])  # no batch dims at all
    assert one.verts.shape == (778, 3) and torch.allclose(one.verts, out.verts[0, 0])


def test_bad_inputs_raise():
    layer = ManoLayer(load_mano())
    with pytest.raises(ShapeError, match="hand_pose"):
        layer(torch.zeros(2, 3), torch.zeros(2, 44), torch.zeros(2, 10), torch.zeros(2, 3))
    with pytest.raises(ShapeError, match="rotmats"):
        layer.forward_rotmats(torch.zeros(2, 15, 3, 3), torch.zeros(2, 10), torch.zeros(2, 3))
    with pytest.raises(ValidationError, match="tip_convention"):
        ManoLayer(load_mano(), tip_convention="freihand")
    with pytest.raises(ValidationError, match="side"):
        load_mano(None, side="both")


def test_gradcheck_float64():
    layer = ManoLayer(load_mano())
    go, hp, betas, trans = (x.requires_grad_() for x in _inputs(1, seed=11))

    def f(go, hp, betas, trans):
        out = layer(go, hp, betas, trans)
        return out.joints, out.verts[:, ::97]

    assert torch.autograd.gradcheck(f, (go, hp, betas, trans), eps=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------------------------- loading
@contextlib.contextmanager
def _fake_chumpy():
    """Put stand-in modules chumpy.ch (Ch), chumpy.reordering (transpose), chumpy.ch_ops (add) in sys.modules
    while pickling, and remove them afterwards (so loading must work without chumpy)."""
    mods = {name: types.ModuleType(name) for name in ("chumpy", "chumpy.ch", "chumpy.reordering", "chumpy.ch_ops")}

    class Ch:  # chumpy.ch.Ch keeps its value in its state dict under 'x'
        def __init__(self, x):
            self.x = x

    class transpose:  # noqa: N801  chumpy.reordering.transpose: state {'a': Ch, 'axes': ...}
        def __init__(self, a, axes):
            self.a, self.axes = a, axes

    class add:  # noqa: N801  an op whose value needs chumpy to evaluate
        def __init__(self, a, b):
            self.a0, self.b0 = a, b

    for cls, mod in ((Ch, "chumpy.ch"), (transpose, "chumpy.reordering"), (add, "chumpy.ch_ops")):
        cls.__module__, cls.__qualname__ = mod, cls.__name__
        setattr(mods[mod], cls.__name__, cls)
    saved = {k: sys.modules.get(k) for k in mods}
    sys.modules.update(mods)
    try:
        yield types.SimpleNamespace(Ch=Ch, transpose=transpose, add=add)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def _fake_chumpy_pickle(path: Path, model) -> None:
    """A MANO-like pickle whose v_template/shapedirs/posedirs/J are chumpy objects, J_regressor sparse csc."""
    with _fake_chumpy() as ch:
        data = {
            "v_template": ch.Ch(model.v_template), "f": model.faces.astype(np.uint32),
            "shapedirs": ch.Ch(model.shapedirs),
            "posedirs": ch.transpose(ch.Ch(np.ascontiguousarray(np.transpose(model.posedirs, (2, 0, 1)))), (1, 2, 0)),
            "J_regressor": scipy.sparse.csc_matrix(model.J_regressor), "weights": model.weights,
            "kintree_table": np.stack([np.r_[4294967295, model.parents[1:]], np.arange(16)]),
            "J": ch.Ch(model.J_regressor @ model.v_template), "hands_components": model.hands_components,
            "hands_mean": model.hands_mean, "bs_style": "lbs", "bs_type": "lrotmin",
        }
        path.write_bytes(pickle.dumps(data, protocol=2))


def test_chumpy_pickle_loads_without_chumpy(tmp_path):
    model = _with_posedirs(load_mano())
    _fake_chumpy_pickle(tmp_path / "MANO_RIGHT.pkl", model)
    assert "chumpy" not in sys.modules
    loaded = load_mano(tmp_path, "right")
    for f in dataclasses.fields(model):
        a, b = getattr(loaded, f.name), getattr(model, f.name)
        assert a == b if f.name == "side" else np.array_equal(a, b), f.name


def test_left_shapedirs_fix(tmp_path):
    right, left = load_mano(None, "right"), load_mano(None, "left")
    export_mano_pickle(right, tmp_path / "MANO_RIGHT.pkl")
    buggy = left.shapedirs.copy()
    buggy[:, 0, :] = right.shapedirs[:, 0, :]  # the released left file's bug
    export_mano_pickle(dataclasses.replace(left, shapedirs=buggy), tmp_path / "MANO_LEFT.pkl")
    assert np.array_equal(load_mano(tmp_path, "left").shapedirs, left.shapedirs)
    export_mano_pickle(left, tmp_path / "MANO_LEFT.pkl")  # a correct left file is left alone
    assert np.array_equal(load_mano(tmp_path, "left").shapedirs, left.shapedirs)


def _export_dict(tmp_path: Path) -> tuple[Path, dict]:
    path = export_mano_pickle(load_mano(), tmp_path / "MANO_RIGHT.pkl")
    with open(path, "rb") as fh:
        return path, pickle.load(fh)


@pytest.mark.parametrize("case,match", [
    ("missing_key", "'weights'"), ("wrong_shape", "'shapedirs' has shape"), ("truncated", "not a readable"),
    ("not_dict", "expected a dict"), ("unknown_chumpy", "chumpy"),
])
def test_malformed_files_raise(tmp_path, case, match):
    path, data = _export_dict(tmp_path)
    if case == "missing_key":
        del data["weights"]
    elif case == "wrong_shape":
        data["shapedirs"] = data["shapedirs"][:, :2]
    if case == "truncated":
        raw = path.read_bytes()
        path.write_bytes(raw[: len(raw) // 2])
    elif case == "not_dict":
        path.write_bytes(pickle.dumps([1, 2, 3]))
    elif case == "unknown_chumpy":  # an op whose state holds no recoverable value
        with _fake_chumpy() as ch:
            data["shapedirs"] = ch.add(ch.Ch(data["shapedirs"]), 1.0)
            path.write_bytes(pickle.dumps(data, protocol=2))
    if case in ("missing_key", "wrong_shape"):
        path.write_bytes(pickle.dumps(data, protocol=2))
    with pytest.raises(FormatError, match=match) as info:
        load_mano(path)
    assert str(path) in str(info.value)


def test_missing_file_raises(tmp_path):
    with pytest.raises(MissingFileError, match="MANO_LEFT.pkl"):
        load_mano(tmp_path, "left")


# ----------------------------------------------------------------------------------------------- bundled hand
def test_bundled_hand_geometry(side):
    model = load_mano(None, side)
    mesh = trimesh.Trimesh(model.v_template, model.faces, process=False)
    assert model.v_template.shape == (778, 3) and model.faces.shape == (1552, 3)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.euler_number == 2  # closed, genus 0
    assert mesh.volume > 1e-4  # outward normals on both sides (left faces flipped)
    stats = hand_statistics(model)
    assert 0.17 <= stats["hand_length"] <= 0.20
    assert np.allclose(model.weights.sum(1), 1.0, atol=1e-6) and model.weights.min() >= 0
    assert np.allclose(model.J_regressor.sum(1), 1.0, atol=1e-6)
    assert np.allclose(model.hands_components @ model.hands_components.T, np.eye(45), atol=1e-5)
    assert not model.posedirs.any()
    part = model.weights.argmax(1)
    for conv, ids in TIP_IDS.items():  # every convention's tips sit on the distal phalanx of the right finger
        for finger, vid in zip(("thumb", "index", "middle", "ring", "little"), ids):
            assert part[vid] == DISTAL[finger], (conv, finger, JOINT_NAMES[part[vid]])
    J = model.J_regressor @ model.v_template
    assert (part == 0).sum() > 200 and np.linalg.norm(model.v_template[part == 0].mean(0) - J[0]) < 0.08


def test_left_is_mirror_of_right():
    right, left = load_mano(None, "right"), load_mano(None, "left")
    assert np.allclose(left.v_template, right.v_template * [-1, 1, 1])
    layer_r, layer_l = ManoLayer(right), ManoLayer(left)
    go, hp, betas, trans = _inputs(2, seed=13)
    flip = torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)
    out_r = layer_r(go, hp, betas, trans)
    out_l = layer_l(go * flip, (hp.reshape(2, 15, 3) * flip).reshape(2, 45), betas, trans * -flip)
    assert (out_l.verts - out_r.verts * torch.tensor([-1.0, 1, 1], dtype=torch.float64)).abs().max() < 1e-9


def test_each_beta_changes_the_hand():
    model = load_mano()
    layer = ManoLayer(model)
    stats = hand_statistics(model)
    zero = torch.zeros(10, dtype=torch.float64)
    for k in range(10):
        e = torch.eye(10, dtype=torch.float64)[k]
        dv = (layer.shaped_verts(e) - layer.shaped_verts(zero)).norm(dim=-1).max()
        dj = (layer.rest_joints(e) - layer.rest_joints(zero)).norm(dim=-1).max()
        assert dv > 1e-3, k  # > 1 mm somewhere
        assert dj > 1e-4 or k == 9, k  # joints follow (beta 9 is thickness: joints stay on the mid-plane)
    assert stats["hand_length_per_beta"][0] > 0.005  # beta 0 = overall size


def test_bundled_asset_is_small():
    asset = Path(__file__).resolve().parents[1] / "core" / "assets" / "bundled_hand.npz"
    assert asset.stat().st_size < 1_000_000
