"""`dhoi-bench data synth` as an instrument: a resumed dataset is the uninterrupted one byte for byte, a root
only resumes under the configuration it was made with, Ctrl-C stops within seconds leaving complete sequences."""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from dhoi_bench.cli import main
from dhoi_bench.configs import DataSynthConfig
from dhoi_bench.core.errors import ValidationError

TINY = dict(subjects=1, sequences=3, cameras=1, width=64, height=48, seed=5, workers=1)


def _files(root: Path) -> dict[Path, bytes]:
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _assert_same_files(a: Path, b: Path) -> None:
    fa, fb = _files(a), _files(b)
    assert sorted(fa) == sorted(fb), (sorted(set(fa) - set(fb)), sorted(set(fb) - set(fa)))
    assert [p for p in fa if fa[p] != fb[p]] == []


def _complete(root: Path, key: str) -> bool:
    """Every file of a recorded sequence exists: meta.yml, pose.npz and per camera F colour, depth and labels."""
    seq = root / key
    meta = yaml.safe_load((seq / "meta.yml").read_text())
    F = meta["num_frames"]
    return (seq / "pose.npz").is_file() and all(
        (seq / s / f"{kind}_{f:06d}.{ext}").is_file() for s in meta["serials"] for f in range(F)
        for kind, ext in (("color", "jpg"), ("aligned_depth_to_color", "png"), ("labels", "npz")))


def test_resumed_dataset_is_byte_identical_to_an_uninterrupted_one(tmp_path, monkeypatch, capsys):
    from dhoi_bench.synthdata import SynthInterrupted, generate_dataset
    import dhoi_bench.core.world.render as render

    whole = tmp_path / "whole"
    assert generate_dataset(DataSynthConfig(out=whole, **TINY)) == 3

    # Interrupt in the middle of the second sequence (Ctrl-C inside a file write), as the sequential path sees it.
    resumed = tmp_path / "resumed"
    first = sorted(json.loads((whole / "manifest.json").read_text())["sequences"])[0]
    n_first = yaml.safe_load((whole / first / "meta.yml").read_text())["num_frames"]   # 1 camera: 1 jpeg a frame
    calls = {"n": 0}
    save_jpeg = render.save_jpeg

    def interrupting_save_jpeg(path, rgb, quality=90):
        calls["n"] += 1
        if calls["n"] == n_first + 5:
            raise KeyboardInterrupt
        save_jpeg(path, rgb, quality=quality)

    monkeypatch.setattr(render, "save_jpeg", interrupting_save_jpeg)
    with pytest.raises(SynthInterrupted) as info:
        generate_dataset(DataSynthConfig(out=resumed, **TINY))
    assert (info.value.done, info.value.total) == (1, 3)
    monkeypatch.setattr(render, "save_jpeg", save_jpeg)
    recorded = json.loads((resumed / "manifest.json").read_text())["sequences"]
    assert len(recorded) == 1 and all(_complete(resumed, k) for k in recorded)
    partial = sorted(p for p in resumed.glob("*-subject-*/*") if p.is_dir() and
                     f"{p.parent.name}/{p.name}" not in recorded)
    assert len(partial) == 1 and list(partial[0].rglob("*.jpg"))   # half-written, not recorded
    assert not list(resumed.rglob("*.tmp"))                          # the interrupted write removed its temp file
    # What a killed (not interrupted) writer leaves behind: temporary files.
    camera_dir = next(p for p in partial[0].iterdir() if p.is_dir())
    (camera_dir / ".color_000009.jpg.x1y2.tmp").write_bytes(b"junk")
    (resumed / "calibration" / ".stale.yml.abcd.tmp").write_bytes(b"junk")
    (resumed / ".manifest.json.efgh.tmp").write_bytes(b"junk")

    capsys.readouterr()
    assert generate_dataset(DataSynthConfig(out=resumed, **{**TINY, "workers": 2})) == 2   # workers may change
    assert "1 of 3 sequences present, generating 2" in capsys.readouterr().out
    _assert_same_files(whole, resumed)


def test_writer_renders_the_generators_mesh_whatever_root_models_holds(tmp_path):
    """The images of a sequence must not depend on ROOT/models: there the object is a rounded copy (8 decimals)
    that the first sequence of the object writes, and a resumed run finds it where an uninterrupted one did not."""
    from dhoi_bench.core.data.dexycb_writer import write_sequence
    from dhoi_bench.core.world.objects import object_mesh_path, procedural_mesh, write_obj
    from dhoi_bench.core.world.synth import SynthConfig, make_camera_rig, make_sequence
    from dhoi_bench.synthdata import _layer

    cfg = SynthConfig(subjects=1, sequences=1, num_cameras=1, width=96, height=72, seed=2)
    seq = make_sequence(cfg, _layer, 0, 0, "025_mug", make_camera_rig(cfg, np.random.default_rng(0)))
    seq = dataclasses.replace(seq, mano_pose=seq.mano_pose[:6], mano_trans=seq.mano_trans[:6],
                              object_pose=seq.object_pose[:6], contact=seq.contact[:6])
    fresh, used = tmp_path / "fresh", tmp_path / "used"
    other = procedural_mesh("025_mug")
    other.apply_scale(1.2)              # a model file unlike the catalog mesh (the old writer rendered this)
    write_obj(other, object_mesh_path("025_mug", used))
    key = Path(seq.subject_dir) / seq.name
    write_sequence(fresh, seq, _layer(seq.side))
    write_sequence(used, seq, _layer(seq.side))
    _assert_same_files(fresh / key, used / key)
    assert object_mesh_path("025_mug", fresh).is_file()    # the first sequence of an object writes its model


def test_a_root_resumes_only_under_its_configuration(tmp_path, capsys):
    from dhoi_bench.synthdata import CONFIG_FILE, generate_dataset

    root = tmp_path / "d"
    base = dict(out=root, subjects=1, sequences=1, cameras=1, width=32, height=24, render=False, workers=1)
    assert generate_dataset(DataSynthConfig(**base)) == 1
    recorded = json.loads((root / CONFIG_FILE).read_text())
    assert recorded == DataSynthConfig(**base).identity() and "workers" not in recorded and "out" not in recorded
    assert json.loads((root / "manifest.json").read_text())["config"] == recorded

    with pytest.raises(ValidationError) as info:
        generate_dataset(DataSynthConfig(**{**base, "seed": 7, "width": 640}))
    msg = str(info.value)
    assert "\n" not in msg and "seed: 0 there, 7 asked" in msg and "width: 32 there, 640 asked" in msg
    assert f"delete {root} or choose another --out" in msg and "height" not in msg
    assert main(["data", "synth", "--out", str(root), "--subjects", "1", "--sequences", "1", "--cameras", "1",
                 "--width", "32", "--height", "24", "--no-render", "--seed", "7"]) == 2
    assert "seed: 0 there, 7 asked" in capsys.readouterr().err

    capsys.readouterr()
    assert generate_dataset(DataSynthConfig(**{**base, "workers": 3})) == 0     # workers is not part of it
    assert "1 of 1 sequences present, generating 0" in capsys.readouterr().out

    # A root written before synth_config.json existed: its manifest recorded every field as a string.
    (root / CONFIG_FILE).unlink()
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["config"] = {k: str(v) for k, v in dataclasses.asdict(DataSynthConfig(**base)).items()}
    (root / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValidationError, match="subjects: '1' there, '2' asked"):
        generate_dataset(DataSynthConfig(**{**base, "subjects": 2}))
    assert not (root / CONFIG_FILE).exists()
    assert generate_dataset(DataSynthConfig(**base)) == 0                       # adopted, then recorded
    assert json.loads((root / CONFIG_FILE).read_text()) == recorded

    manifest.pop("config")
    (root / "manifest.json").write_text(json.dumps(manifest))
    (root / CONFIG_FILE).unlink()
    with pytest.raises(ValidationError, match="no recorded data synth configuration"):
        generate_dataset(DataSynthConfig(**base))


@pytest.mark.slow
def test_sigint_stops_within_seconds_leaving_complete_sequences(tmp_path):
    root = tmp_path / "d"
    # 30 sequences at 128x96: far more work than the time to the first recorded one, so SIGINT lands mid-run
    cmd = [sys.executable, "-m", "dhoi_bench.cli", "data", "synth", "--out", str(root), "--subjects", "2",
           "--sequences", "15", "--cameras", "1", "--width", "128", "--height", "96", "--workers", "2"]
    # A shell without job control starts background jobs with SIGINT ignored, and Python then never raises
    # KeyboardInterrupt: give the child the default disposition, as a terminal's foreground job has.
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    manifest = root / "manifest.json"
    deadline = time.monotonic() + 240
    while not (manifest.is_file() and json.loads(manifest.read_text()).get("sequences")):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)            # the main process only (a terminal's Ctrl-C reaches the workers too)
    sent = time.monotonic()
    try:
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    stopped_s = time.monotonic() - sent
    assert proc.returncode == 130
    recorded = json.loads(manifest.read_text())["sequences"]
    assert 1 <= len(recorded) < 30, len(recorded)  # the queued sequences were dropped, not finished
    assert stopped_s < 10, stopped_s
    assert err.strip().splitlines()[-1] == (f"dhoi-bench: interrupted: {len(recorded)} of 30 sequences complete; "
                                            "rerun the same command to resume")
    assert all(_complete(root, k) for k in recorded)
    assert not list(root.rglob("*.tmp"))


def test_written_dataset_files_honour_the_umask(tmp_path):
    from dhoi_bench.cli import main

    old = os.umask(0o022)
    try:
        assert main(["data", "synth", "--out", str(tmp_path / "d"), "--subjects", "1", "--sequences", "1",
                     "--cameras", "1", "--width", "64", "--height", "48", "--workers", "1"]) == 0
    finally:
        os.umask(old)
    modes = {f.stat().st_mode & 0o777 for f in (tmp_path / "d").rglob("*") if f.is_file()}
    assert modes == {0o644}
