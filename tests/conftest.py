"""Shared fixtures: a tiny rendered built-in dataset, generated once per test session; the repository's scripts
loaded from their paths."""
from __future__ import annotations

import contextlib
import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def _script(relpath: str):
    """The module of the repository file `relpath` (e.g. "benchmarks/bench_dose_response.py"), registered in
    sys.modules while in use (dataclasses and get_type_hints resolve annotations through it)."""
    spec = importlib.util.spec_from_file_location("_script_" + Path(relpath).stem, REPO / relpath)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        del sys.modules[spec.name]


@pytest.fixture(scope="session")
def repo_script():
    """`with repo_script("benchmarks/x.py") as mod:` loads a script that is not part of the package (the suite
    runs with --import-mode=importlib, so benchmarks/ and scripts/ are not importable)."""
    return _script


@pytest.fixture(scope="session")
def tiny_synth(tmp_path_factory):
    """Root of a 1-subject, 2-sequence, 1-camera 320x240 dataset (seed 123: unseen by any shipped weights)."""
    from dhoi_bench.cli import main

    root = tmp_path_factory.mktemp("tiny_synth")
    assert main(["data", "synth", "--out", str(root), "--subjects", "1", "--sequences", "2", "--cameras", "1",
                 "--seed", "123", "--workers", "1"]) == 0
    return root
