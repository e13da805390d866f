"""Shared fixtures: a tiny rendered built-in dataset, generated once per test session."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_synth(tmp_path_factory):
    """Root of a 1-subject, 2-sequence, 1-camera 320x240 dataset (seed 123: unseen by any shipped weights)."""
    from dhoi_bench.cli import main

    root = tmp_path_factory.mktemp("tiny_synth")
    assert main(["data", "synth", "--out", str(root), "--subjects", "1", "--sequences", "2", "--cameras", "1",
                 "--seed", "123", "--workers", "1"]) == 0
    return root
