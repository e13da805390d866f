"""The built-in dataset (`dhoi-bench data synth`): resumable, parallel, interruptible.

Cameras (`DataSynthConfig.camera`): "dexycb" writes each sequence from the static DexYCB-like rig in the DexYCB
layout (`core/data/dexycb_writer.py`, default root data/synth); "egocentric" writes it from one head-mounted camera
that moves with the head (`core/world/egocentric.py`; its random stream is (seed, 8, subject, index)) as
ROOT/clip-<ID>.tar in the HOT3D-Clips layout (`core/data/hot3d_writer.py`, default root data/synth_ego), which
`reconstruct --dataset hot3d` reads. The motions are the same for both (`make_sequence` does not depend on the
cameras). A root holds one kind: generating one kind into a root of the other is refused with one line.

Identity. A dataset root records the configuration that generates it, `DataSynthConfig.identity()` (every field
that decides the files: not `out`, not `workers`), in ROOT/synth_config.json, written atomically before the
first sequence. Generating into a root made with another configuration is refused with a `ValidationError`
that names the keys that differ, so a rerun either resumes the same dataset or fails; a root written before
synth_config.json existed is checked against the configuration its manifest records, then adopted.

Resume. Sequences recorded in ROOT/manifest.json are skipped; the writer records a sequence there only after
all its files are written, and a sequence that is not recorded is regenerated from scratch (its directory is
removed first, as are temporary files left by a killed writer), so a resumed dataset is byte for byte the
dataset an uninterrupted run writes (tests/test_synthdata.py).

Interrupt. On Ctrl-C (SIGINT to the main process, or to the whole process group: the workers ignore SIGINT)
the queued sequences are dropped and the worker processes are terminated (SIGTERM: a worker in the middle of
a sequence removes its temporary file and exits; one still busy after 2 s is killed and its temporary files
removed by the main process; that sequence stays unrecorded), and `generate_dataset`
raises `SynthInterrupted` with the number of complete sequences.
"""
from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import signal
from pathlib import Path

from tqdm import tqdm

from dhoi_bench.configs import SYNTH_ROOTS, DataSynthConfig
from dhoi_bench.core.errors import ValidationError
from dhoi_bench.core.world.synth import (SynthConfig, make_camera_rig, make_sequence_or_fallback, object_assignment,
                                         sequence_names)

CONFIG_FILE = "synth_config.json"
LAYOUTS = {"dexycb": "DexYCB layout, static cameras", "egocentric": "HOT3D-Clips layout, egocentric camera"}
_LAYERS: dict = {}


class SynthInterrupted(KeyboardInterrupt):
    """`generate_dataset` was interrupted; `done` of `total` sequences are complete (recorded in the manifest)."""

    def __init__(self, done: int, total: int) -> None:
        super().__init__(f"interrupted: {done} of {total} sequences complete; rerun the same command to resume")
        self.done, self.total = done, total


def _layer(side: str):
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano

    if side not in _LAYERS:
        _LAYERS[side] = ManoLayer(load_mano(None, side=side)).double()
    return _LAYERS[side]


def _synth_config(cfg: DataSynthConfig) -> SynthConfig:
    return SynthConfig(subjects=cfg.subjects, sequences=cfg.sequences, seed=cfg.seed,
                       num_cameras=cfg.cameras if cfg.camera == "dexycb" else 1, width=cfg.width, height=cfg.height)


def _done_sequences(root: Path) -> set[str]:
    """Sequences already recorded in ROOT/manifest.json (the writer records a sequence after all its files)."""
    manifest = _read_json(root / "manifest.json")
    return set(manifest.get("sequences", {})) if manifest else set()


def _read_json(path: Path) -> dict | None:
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    return data if isinstance(data, dict) else None


# ------------------------------------------------------------------------------------------------ identity
def check_or_record_config(cfg: DataSynthConfig) -> dict:
    """Check `cfg` against the configuration ROOT was generated with, or record it (ROOT/synth_config.json).

    Returns the identity written. Raises `ValidationError` when ROOT holds a dataset of another configuration
    (or sequences without a recorded configuration), naming the keys that differ.
    """
    from dhoi_bench.core.trajectory import atomic_write_bytes

    root = Path(cfg.out)
    kind = root_kind(root)
    if kind is not None and kind != cfg.camera:
        raise ValidationError(f"data synth: {root} holds a {kind} dataset ({LAYOUTS[kind]}); --camera {cfg.camera} "
                              f"writes the {LAYOUTS[cfg.camera]} and cannot add to it: choose another --out (the "
                              f"default for --camera {cfg.camera} is {SYNTH_ROOTS[cfg.camera]})")
    want = cfg.identity()
    have = _read_json(root / CONFIG_FILE)
    if have is None:
        manifest = _read_json(root / "manifest.json") or {}
        if manifest.get("sequences"):
            # Written before synth_config.json existed: the manifest holds the run's fields as strings.
            old = manifest.get("config")
            if not isinstance(old, dict):
                raise ValidationError(f"data synth: {root} holds sequences but no recorded data synth configuration; "
                                      f"delete {root} or choose another --out")
            have = {k: old.get(k) for k in want}
            want_cmp = {k: str(v) for k, v in want.items()}
        else:
            have, want_cmp = want, want
    else:
        want_cmp = want
    diff = [k for k in sorted(set(want_cmp) | set(have)) if have.get(k) != want_cmp.get(k)]
    if diff:
        parts = "; ".join(f"{k}: {have.get(k)!r} there, {want_cmp.get(k)!r} asked" for k in diff)
        raise ValidationError(f"data synth: {root} was generated with another configuration ({parts}); "
                              f"delete {root} or choose another --out")
    if not (root / CONFIG_FILE).is_file():
        text = json.dumps(want, indent=2, sort_keys=True) + "\n"
        atomic_write_bytes(root / CONFIG_FILE, lambda f: f.write(text.encode()))
    return want


def root_kind(root: Path) -> str | None:
    """The camera kind ("dexycb" or "egocentric") of the built-in dataset in `root`: from synth_config.json (no
    `camera` key: dexycb), else the manifest's layout, else its files (clip-*.tar / *-subject-* directories);
    None for a missing root or one holding neither."""
    from dhoi_bench.core.data.hot3d_writer import LAYOUT

    have = _read_json(root / CONFIG_FILE)
    if have is not None:
        return str(have.get("camera", "dexycb"))
    layout = (_read_json(root / "manifest.json") or {}).get("layout")
    if layout is not None:
        return "egocentric" if layout == LAYOUT else "dexycb"
    if not root.is_dir():
        return None
    if any(root.glob("clip-*.tar")):
        return "egocentric"
    if any(p.is_dir() for p in root.glob("*-subject-*")) or (root / "calibration").is_dir():
        return "dexycb"
    return None


def _remove_stale_temporaries(root: Path) -> None:
    """Temporary files (`.<name>.<random>.tmp`) a killed writer left in ROOT, ROOT/calibration, ROOT/models and
    ROOT/object_models_eval."""
    for pattern in (".*.tmp", "calibration/**/.*.tmp", "models/**/.*.tmp", "object_models_eval/.*.tmp"):
        for path in root.glob(pattern):
            if path.is_file():
                path.unlink()


# ------------------------------------------------------------------------------------------------ workers
_BUSY = False  # in a worker: a sequence is being generated (SIGTERM then unwinds it, removing temporary files)


class _Terminated(BaseException):
    """Raised in a worker by SIGTERM while it writes a sequence (a BaseException: nothing catches it on the way)."""


def _on_sigterm(signum, frame) -> None:
    if _BUSY:
        raise _Terminated()
    os._exit(128 + signum)


def _init_worker() -> None:
    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C reaches the whole process group; the main process decides
    signal.signal(signal.SIGTERM, _on_sigterm)
    torch.set_num_threads(1)


def _make_one(args) -> str:
    """Generate and write one sequence (removing any partial earlier attempt first); returns its manifest key."""
    global _BUSY
    import numpy as np
    import torch

    torch.set_num_threads(1)
    cfg, synth_cfg, subject, index, object_name, identity = args
    _BUSY = True
    try:
        if cfg.camera == "egocentric":
            from dhoi_bench.core.data.hot3d_writer import clip_tar_name, write_clip
            from dhoi_bench.core.world.egocentric import sequence_camera

            (Path(cfg.out) / clip_tar_name(subject, index)).unlink(missing_ok=True)   # not recorded
            seq = make_sequence_or_fallback(synth_cfg, _layer, subject, index, object_name, ())
            cam = sequence_camera(seq, _layer(seq.side), cfg.width, cfg.height,
                                  np.random.default_rng([synth_cfg.seed, 8, subject, index]))
            write_clip(cfg.out, seq, cam, _layer(seq.side), render=cfg.render, config=identity, seed=cfg.seed)
            return f"{seq.subject_dir}/{seq.name}"
        from dhoi_bench.core.data.dexycb_writer import write_sequence

        subject_dir, name = sequence_names(subject, index)
        shutil.rmtree(Path(cfg.out) / subject_dir / name, ignore_errors=True)   # not recorded: a partial attempt
        cams = make_camera_rig(synth_cfg, np.random.default_rng([synth_cfg.seed, 7]))
        seq = make_sequence_or_fallback(synth_cfg, _layer, subject, index, object_name, cams)
        write_sequence(cfg.out, seq, _layer(seq.side), render=cfg.render, config=identity, seed=cfg.seed)
        return f"{seq.subject_dir}/{seq.name}"
    except _Terminated:
        os._exit(128 + signal.SIGTERM)   # temporary files are gone (the writers' handlers ran); nothing to report
    finally:
        _BUSY = False


# ------------------------------------------------------------------------------------------------ main entry
def generate_dataset(cfg: DataSynthConfig) -> int:
    """Generate (or finish generating) the built-in dataset; sequences already in the manifest are skipped.

    Returns the number of sequences generated. Raises `ValidationError` if ROOT was generated with another
    configuration, `SynthInterrupted` (a KeyboardInterrupt) on Ctrl-C.
    """
    root = Path(cfg.out)
    synth_cfg = _synth_config(cfg)
    objects = object_assignment(synth_cfg)
    identity = check_or_record_config(cfg)
    done = _done_sequences(root)
    todo = [(cfg, synth_cfg, s, i, name, identity) for (s, i), name in sorted(objects.items())
            if "/".join(sequence_names(s, i)) not in done]
    total = len(objects)
    print(f"built-in dataset ({LAYOUTS[cfg.camera]}) at {cfg.out}: {total - len(todo)} of {total} sequences present, "
          f"generating {len(todo)}")
    _remove_stale_temporaries(root)
    bar = tqdm(total=len(todo), desc="sequences", unit="seq")
    try:
        if cfg.workers == 1 or len(todo) <= 1:
            for job in todo:
                _make_one(job)
                bar.update()
        else:
            _run_pool(todo, min(cfg.workers, len(todo)), bar)
    except KeyboardInterrupt:
        bar.close()
        for path in root.rglob(".*.tmp"):  # left by a worker killed mid-write; its sequence is not recorded
            path.unlink(missing_ok=True)
        keys = {"/".join(sequence_names(s, i)) for s, i in objects}
        raise SynthInterrupted(len(_done_sequences(root) & keys), total) from None
    bar.close()
    return len(todo)


def _run_pool(todo: list, workers: int, bar) -> None:
    """Run the jobs on `workers` processes; on any exception (Ctrl-C included) terminate them, then re-raise."""
    pool = multiprocessing.get_context().Pool(workers, initializer=_init_worker)
    try:
        for _ in pool.imap_unordered(_make_one, todo):
            bar.update()
        pool.close()
    except BaseException:
        _stop_workers(pool)
        raise
    finally:
        pool.join()


def _stop_workers(pool, grace_s: float = 2.0) -> None:
    """SIGTERM every worker (one mid-sequence unwinds and removes its temporary file), SIGKILL those still alive
    after `grace_s` (one stuck in a long C call), then terminate the pool (drops the queued jobs)."""
    import time

    procs = list(getattr(pool, "_pool", ()))  # multiprocessing.Pool keeps its worker processes there
    for proc in procs:
        if proc.exitcode is None:
            proc.terminate()
    deadline = time.monotonic() + grace_s
    for proc in procs:
        proc.join(max(0.0, deadline - time.monotonic()))
        if proc.exitcode is None:
            proc.kill()
    pool.terminate()
