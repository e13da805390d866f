"""Files from outside are read without running code (issue 14, item 3): MANO pickles (core/hand/mano.py), training
checkpoints (core/model/train.py) and encoder weights (core/inputs/features.py).

Each hostile file carries a `__reduce__` payload that would create a marker file (`os.system("touch ...")`,
`builtins.exec(...)`, `pathlib.Path.touch`, `scipy.sparse.save_npz`); every loader must raise `FormatError`
naming the file and the refused global, and the marker must not exist afterwards. The genuine formats (every
pickle protocol, the numpy 1.x / old scipy module paths of the released MANO files, the shipped checkpoints)
still load.
"""
from __future__ import annotations

import builtins
import dataclasses
import os
import pathlib
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse
import torch

from dhoi_bench.cli import main
from dhoi_bench.core.errors import FormatError
from dhoi_bench.core.hand.mano import export_mano_pickle, load_mano
from dhoi_bench.core.inputs.default_encoder import DefaultEncoder
from dhoi_bench.core.inputs.features import Dinov2Encoder
from dhoi_bench.core.model.checkpoint import load_checkpoint

ASSETS = Path(__file__).resolve().parents[1] / "core" / "assets"


class _Payload:
    """Unpickling this object makes the marker file exist, by the means `kind` names."""

    def __init__(self, kind: str, marker: Path) -> None:
        self.kind, self.marker = kind, str(marker)

    def __reduce__(self):
        if self.kind == "os.system":
            return os.system, (f"touch '{self.marker}'",)
        if self.kind == "exec":
            return builtins.exec, (f"open({self.marker!r}, 'w').close()",)
        if self.kind == "Path.touch":
            return pathlib.Path.touch, (pathlib.Path(self.marker),)
        if self.kind == "save_npz":  # a scipy.sparse function, not a matrix class: writes marker (.npz)
            return scipy.sparse.save_npz, (self.marker, scipy.sparse.csc_matrix(np.eye(2)))
        raise AssertionError(self.kind)


# the first global each payload makes the unpickler look up (protocol 2 writes Python-2 names for builtins and
# a method as getattr(class, name))
REFUSED = {"os.system": rf"{os.system.__module__}\.system", "exec": r"(__builtin__|builtins)\.exec",
           "Path.touch": r"__builtin__\.getattr", "save_npz": r"scipy\.sparse\.\w+\.save_npz"}


def _mano_dict(tmp_path: Path) -> dict:
    with open(export_mano_pickle(load_mano(), tmp_path / "genuine.pkl"), "rb") as fh:
        return pickle.load(fh)


@pytest.fixture
def marker(tmp_path) -> Path:
    path = tmp_path / "payload_ran.npz"
    yield path
    assert not path.exists(), "the payload ran"
    assert not path.with_name(path.name + ".npz").exists(), "the payload ran"


# ----------------------------------------------------------------------------------------------- MANO pickles
@pytest.mark.parametrize("kind", sorted(REFUSED))
@pytest.mark.parametrize("where", ["whole_file", "inside_valid_dict"])
def test_mano_pickle_with_payload_is_refused_before_it_runs(tmp_path, marker, kind, where):
    payload = _Payload(kind, marker)
    if where == "whole_file":
        obj = payload
    else:  # a genuine MANO dict (numpy, scipy csc) with the payload as one more value, after the arrays
        obj = _mano_dict(tmp_path)
        obj["bs_style"] = payload
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(pickle.dumps(obj, protocol=2))
    with pytest.raises(FormatError) as info:
        load_mano(path)
    msg = str(info.value)
    assert str(path) in msg and "not a MANO model file" in msg
    assert re.search(rf"refused to load {REFUSED[kind]}\b", msg), msg


def test_mano_payload_in_the_right_file_next_to_a_left_one_is_refused(tmp_path, marker):
    export_mano_pickle(load_mano(None, "left"), tmp_path / "MANO_LEFT.pkl")
    (tmp_path / "MANO_RIGHT.pkl").write_bytes(pickle.dumps(_Payload("exec", marker), protocol=2))
    with pytest.raises(FormatError, match="MANO_RIGHT.pkl: refused to load"):
        load_mano(tmp_path, "left")  # the left-hand fix reads the right file too


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_genuine_mano_dict_loads_under_every_protocol(tmp_path, protocol):
    """numpy arrays, numpy scalars, scipy csc and csr, sets, OrderedDict, bytes: what MANO-format files hold."""
    data = _mano_dict(tmp_path)
    data["J_regressor"] = scipy.sparse.csr_matrix(data["J_regressor"])
    data.update(scalar=np.float64(0.5), count=np.uint32(16), tags={"lbs"}, raw=b"\x00\xff", empty=b"")
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    loaded, model = load_mano(path), load_mano()
    for f in dataclasses.fields(model):
        assert getattr(loaded, f.name) == getattr(model, f.name) if f.name == "side" else \
            np.array_equal(getattr(loaded, f.name), getattr(model, f.name)), f.name


def test_released_module_paths_load(tmp_path):
    """The released files were written by Python 2 with numpy 1.x and an old scipy: numpy.core.multiarray,
    scipy.sparse.csc.csc_matrix, __builtin__ / copy_reg names (protocol 0-2 store module paths as text)."""
    raw = pickle.dumps(_mano_dict(tmp_path), protocol=1)
    assert b"copy_reg\n_reconstructor" in raw and b"__builtin__\nobject" in raw
    for new, old in ((b"numpy._core.", b"numpy.core."), (b"scipy.sparse._csc\n", b"scipy.sparse.csc\n")):
        assert new in raw
        raw = raw.replace(new, old)
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(raw)
    assert np.array_equal(load_mano(path).J_regressor, load_mano().J_regressor)


# ----------------------------------------------------------------------------------------------- torch files
@pytest.mark.parametrize("kind", ["os.system", "exec"])
def test_checkpoint_with_payload_is_refused_before_it_runs(tmp_path, marker, kind):
    path = tmp_path / "checkpoint.pt"
    torch.save({"model": {"w": torch.zeros(2)}, "step": 1, "model_config": {}, "diffusion_config": {},
                "config": _Payload(kind, marker)}, path)
    with pytest.raises(FormatError) as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: refused to load ") and "nothing in it was run" in msg
    assert re.search(REFUSED[kind].replace("(__builtin__|builtins)", "builtins"), msg), msg
    assert "\n" not in msg and "weights_only` set to `False" not in msg


@pytest.mark.parametrize("loader", ["default_encoder", "dinov2"])
def test_encoder_weights_with_payload_are_refused_before_they_run(tmp_path, marker, loader):
    path = tmp_path / "weights.pt"
    torch.save({"state_dict": {"proj.weight": _Payload("os.system", marker)}, "dim": 64}, path)
    with pytest.raises(FormatError, match=rf"{re.escape(str(path))}: .*refused to load .*system") as info:
        DefaultEncoder(path) if loader == "default_encoder" else Dinov2Encoder.from_checkpoint(path)
    assert "\n" not in str(info.value)


def test_shipped_checkpoints_load_with_the_safe_loaders():
    for name in ("dynamichoi_default.pt", "default_encoder.pt"):
        assert torch.serialization.get_unsafe_globals_in_checkpoint(ASSETS / name) == []
    ck = load_checkpoint(ASSETS / "dynamichoi_default.pt")
    assert {"model", "step", "model_config", "diffusion_config"} <= set(ck)
    assert DefaultEncoder().dim == 64


# ----------------------------------------------------------------------------------------------- CLI
def test_cli_hand_info_refuses_a_hostile_mano_file(tmp_path, marker, capsys):
    evil = tmp_path / "EVIL.pkl"
    evil.write_bytes(pickle.dumps(_Payload("os.system", marker), protocol=2))
    assert main(["hand", "info", "--mano-path", str(evil)]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert err.count("\n") == 1 and err.startswith("dhoi-bench: error: ") and str(evil) in err
    assert "not a MANO model file" in err


# ------------------------------------------------------------------------------------------ HO3D meta pickles
@pytest.mark.parametrize("kind", ["os.system", "exec"])
def test_ho3d_meta_pickle_with_payload_is_refused_before_it_runs(tmp_path, marker, kind):
    from dhoi_bench.core.data.ho3d import read_meta

    path = tmp_path / "0000.pkl"
    path.write_bytes(pickle.dumps({"handPose": np.zeros(48), "evil": _Payload(kind, marker)}, protocol=2))
    with pytest.raises(FormatError, match="not an HO3D meta file"):
        read_meta(path)


def test_ho3d_meta_of_plain_arrays_loads(tmp_path):
    from dhoi_bench.core.data.ho3d import read_meta

    path = tmp_path / "0000.pkl"
    path.write_bytes(pickle.dumps({"handPose": np.arange(48.0), "objName": "006_mustard_bottle"}, protocol=2))
    meta = read_meta(path)
    assert meta["objName"] == "006_mustard_bottle" and np.array_equal(meta["handPose"], np.arange(48.0))


# ----------------------------------------------------------------------------------------------------- umask
def test_atomic_writes_honour_the_umask(tmp_path):
    from dhoi_bench.core.files import atomic_write_bytes

    old = os.umask(0o027)
    try:
        atomic_write_bytes(tmp_path / "a.bin", lambda f: f.write(b"x"))
        os.umask(0o022)
        atomic_write_bytes(tmp_path / "b.bin", lambda f: f.write(b"x"))
    finally:
        os.umask(old)
    assert (tmp_path / "a.bin").stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "b.bin").stat().st_mode & 0o777 == 0o644
