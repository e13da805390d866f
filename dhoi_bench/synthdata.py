"""The built-in dataset in the DexYCB layout (`dhoi-bench data synth`): resumable, parallel generation."""
from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path

from tqdm import tqdm

from dhoi_bench.configs import DataSynthConfig
from dhoi_bench.core.world.synth import (SynthConfig, make_camera_rig, make_sequence_or_fallback, object_assignment,
                                   sequence_names)

_LAYERS: dict = {}


def _layer(side: str):
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano

    if side not in _LAYERS:
        _LAYERS[side] = ManoLayer(load_mano(None, side=side)).double()
    return _LAYERS[side]


def _synth_config(cfg: DataSynthConfig) -> SynthConfig:
    return SynthConfig(subjects=cfg.subjects, sequences=cfg.sequences, seed=cfg.seed, num_cameras=cfg.cameras,
                       width=cfg.width, height=cfg.height)


def _done_sequences(root: Path) -> set[str]:
    """Sequences already recorded in ROOT/manifest.json (the writer records a sequence after all its files)."""
    path = root / "manifest.json"
    if not path.is_file():
        return set()
    try:
        return set(json.loads(path.read_text()).get("sequences", {}))
    except json.JSONDecodeError:
        return set()


def _make_one(args) -> str:
    import numpy as np
    import torch

    from dhoi_bench.core.data.dexycb_writer import write_sequence

    torch.set_num_threads(1)
    cfg, synth_cfg, subject, index, object_name = args
    cams = make_camera_rig(synth_cfg, np.random.default_rng([synth_cfg.seed, 7]))
    seq = make_sequence_or_fallback(synth_cfg, _layer, subject, index, object_name, cams)
    write_sequence(cfg.out, seq, _layer(seq.side), render=cfg.render,
                   config={k: str(v) for k, v in asdict(cfg).items()}, seed=cfg.seed)
    return f"{seq.subject_dir}/{seq.name}"


def generate_dataset(cfg: DataSynthConfig) -> int:
    """Generate (or finish generating) the built-in dataset; sequences already in the manifest are skipped.

    Returns the number of sequences generated."""
    synth_cfg = _synth_config(cfg)
    objects = object_assignment(synth_cfg)
    done = _done_sequences(Path(cfg.out))
    todo = []
    for (s, i), name in sorted(objects.items()):
        if "/".join(sequence_names(s, i)) not in done:
            todo.append((cfg, synth_cfg, s, i, name))
    total = len(objects)
    print(f"built-in dataset at {cfg.out}: {total - len(todo)} of {total} sequences present, generating {len(todo)}")
    bar = tqdm(total=len(todo), desc="sequences", unit="seq")
    if cfg.workers == 1:
        for job in todo:
            _make_one(job)
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=cfg.workers) as pool:
            for future in as_completed([pool.submit(_make_one, job) for job in todo]):
                future.result()
                bar.update()
    bar.close()
    return len(todo)
