"""Files of the suite: atomic writes that honour the umask, and `.npz` archives read with corruption checks.

Every file the suite writes goes through `atomic_write_bytes` (a temporary file in the same directory, fsync,
`os.replace`), so a crash never leaves a half-written file under the final name; the file gets the mode a plain
`open(path, "w")` would give (0666 minus the umask), not `mkstemp`'s 0600.
`read_npz` reads a whole archive and refuses truncated files, flipped bytes (zip CRC, zlib, array headers) and
trailing garbage after the zip directory, naming the file.
`DataUnpickler` reads pickles of plain data (containers, numpy arrays, scipy csc/csr matrices; Python-2 pickles
too) and refuses every other class or function before the pickle can call it.
"""
from __future__ import annotations

import _compat_pickle
import builtins
import codecs
import collections
import copyreg
import functools
import importlib
import io
import os
import pickle
import tempfile
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse

from dhoi_bench.core.errors import FormatError, MissingFileError

_EOCD = b"PK\x05\x06"  # end-of-central-directory signature; its record is 22 bytes plus a comment


def current_umask() -> int:
    """The process umask (read by setting and restoring it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, write) -> None:
    """Call `write(file_object)` on a temporary file next to `path`, then rename it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~current_umask())
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


class NpzData(dict):
    """The arrays of an archive ({name: array}); `files` and `with` work as on `numpy.lib.npyio.NpzFile`."""

    @property
    def files(self) -> list[str]:
        return list(self)

    def __enter__(self) -> "NpzData":
        return self

    def __exit__(self, *exc) -> None:
        return None


def read_npz(path: str | Path, what: str = "archive", keys=None) -> NpzData:
    """The arrays of the `.npz` at `path` (all, or those of `keys` that it has; no pickles).

    Raises:
        MissingFileError: no such file.
        FormatError: the file is truncated, has flipped bytes or bytes after the archive's end, or is no zip.
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{what} not found: {path}")
    raw = path.read_bytes()
    fix = "the file is damaged; regenerate it (or restore a good copy)"
    end = raw.rfind(_EOCD, max(0, len(raw) - 22 - 65535))
    if end < 0 or len(raw) < end + 22:
        raise FormatError(f"{path}: corrupt {what} (no zip directory at its end: truncated or not an .npz); {fix}")
    extra = len(raw) - (end + 22 + int.from_bytes(raw[end + 20:end + 22], "little"))
    if extra != 0:
        raise FormatError(f"{path}: corrupt {what} ({abs(extra)} bytes {'after' if extra > 0 else 'missing from'} "
                          f"the end of the zip archive); {fix}")
    try:
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            names = z.files if keys is None else [k for k in keys if k in z.files]
            return NpzData({k: z[k] for k in names})
    except (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError, KeyError) as exc:
        raise FormatError(f"{path}: corrupt {what} ({type(exc).__name__}: {exc}); {fix}") from exc


def _numpy_core_module(name: str) -> Any:
    """numpy's `_core.<name>` (numpy >= 2) or `core.<name>` (numpy 1.x), whichever this numpy has."""
    try:
        return importlib.import_module(f"numpy._core.{name}")
    except ImportError:  # numpy 1.x
        return importlib.import_module(f"numpy.core.{name}")


@functools.lru_cache(maxsize=1)
def data_pickle_globals() -> dict[tuple[str, str], Any]:
    """Every (module, name) a data pickle may name, after Python-2 names are mapped (`_compat_pickle`), and the
    object it resolves to. Data constructors only: containers, numpy arrays / dtypes / scalars, scipy csc/csr."""
    multiarray, numeric = _numpy_core_module("multiarray"), _numpy_core_module("numeric")
    allowed: dict[tuple[str, str], Any] = {
        ("builtins", n): getattr(builtins, n)
        for n in ("object", "set", "frozenset", "list", "dict", "tuple", "slice", "complex", "bytearray", "bytes",
                  "str", "int", "float", "bool")
    }
    allowed[("copyreg", "_reconstructor")] = copyreg._reconstructor  # protocol 0/1 instances: cls.__new__
    allowed[("_codecs", "encode")] = codecs.encode  # bytes in a protocol 0-2 pickle written by Python 3
    allowed[("collections", "OrderedDict")] = collections.OrderedDict
    for core in ("numpy.core", "numpy._core"):
        allowed[(f"{core}.multiarray", "_reconstruct")] = multiarray._reconstruct
        allowed[(f"{core}.multiarray", "scalar")] = multiarray.scalar
        allowed[(f"{core}.numeric", "_frombuffer")] = numeric._frombuffer  # protocol 5 arrays
    allowed[("numpy", "ndarray")] = np.ndarray
    allowed[("numpy", "dtype")] = np.dtype
    for module in ("scipy.sparse", "scipy.sparse.csc", "scipy.sparse.csr", "scipy.sparse._csc", "scipy.sparse._csr"):
        for name in ("csc_matrix", "csr_matrix", "csc_array", "csr_array"):
            if hasattr(scipy.sparse, name):
                allowed[(module, name)] = getattr(scipy.sparse, name)
    return allowed


class DataUnpickler(pickle.Unpickler):
    """Unpickler that admits only `data_pickle_globals` (latin1 strings, as Python-2 pickles need).

    Any other class or function is refused in `find_class`, before the pickle can call it: a `FormatError`
    "`path`: refused to load `module.name`: `what` (nothing in it was run); `fix`".
    """

    def __init__(self, file: io.BytesIO, path: Path, what: str, fix: str) -> None:
        super().__init__(file, encoding="latin1")
        self.path, self.what, self.fix = path, what, fix

    def find_class(self, module: str, name: str) -> Any:
        key = _compat_pickle.NAME_MAPPING.get((module, name))  # Python-2 names (__builtin__, copy_reg)
        if key is None:
            key = (_compat_pickle.IMPORT_MAPPING.get(module, module), name)
        found = data_pickle_globals().get(key)
        if found is None:
            raise FormatError(f"{self.path}: refused to load {module}.{name}: {self.what} (nothing in it was run); "
                              f"{self.fix}")
        return found
