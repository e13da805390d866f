"""Checkpoints of the refinement network: atomic save, safe load (`torch.load(weights_only=True)`) and the RNG
state that makes a resumed run step for step equal to an uninterrupted one (see `dhoi_bench.core.model.train`).
"""
from __future__ import annotations

import random
import re
from dataclasses import asdict
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from dhoi_bench.core.errors import FormatError, MissingFileError
from dhoi_bench.core.files import atomic_write_bytes
from dhoi_bench.core.model.diffusion import Diffusion, DiffusionConfig
from dhoi_bench.core.model.network import ModelConfig, RefinementNet

__all__ = ["save_checkpoint", "load_checkpoint", "load_model", "restore_rng"]


def _plain(cfg: Any) -> dict:
    return {k: (str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v)
            for k, v in asdict(cfg).items()}


def _rng_state() -> dict[str, Any]:
    """The torch / numpy / python (/ cuda) RNG states in a form `torch.load(weights_only=True)` reads: tensors,
    ints, floats, strings, lists and tuples. numpy's is `np.random.get_state(legacy=False)` with the MT19937 key
    as a list of ints instead of a uint32 array."""
    np_state = np.random.get_state(legacy=False)
    np_state["state"] = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in np_state["state"].items()}
    return {"torch": torch.get_rng_state(), "numpy": np_state, "python": random.getstate(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None}


def restore_rng(rng: Mapping[str, Any]) -> None:
    """Set the RNGs to a state saved by `_rng_state`, or by older checkpoints (numpy state as the legacy tuple
    ('MT19937', uint32 key array, pos, has_gauss, gauss))."""
    torch.set_rng_state(rng["torch"].cpu())
    np_state = rng["numpy"]
    if isinstance(np_state, Mapping):
        np_state = {**np_state, "state": {**np_state["state"],
                                          "key": np.asarray(np_state["state"]["key"], dtype=np.uint32)}}
    np.random.set_state(np_state)
    random.setstate(rng["python"])
    if rng.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in rng["cuda"]])


def _legacy_checkpoint_globals() -> list[Any]:
    """The numpy classes a checkpoint written before the weights_only-safe RNG format holds (the uint32 key of
    `np.random.get_state()`), and nothing else: array reconstruction, ndarray, dtype, the uint32 dtype class.
    Written under numpy 1.x the reconstruct function is named numpy.core.multiarray._reconstruct."""
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # numpy 1.x
        from numpy.core.multiarray import _reconstruct
    allowed: list[Any] = [_reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]
    torch_version = tuple(int(x) for x in torch.__version__.split("+")[0].split(".")[:2])
    if _reconstruct.__module__ != "numpy.core.multiarray" and torch_version >= (2, 6):  # (obj, name) aliases
        allowed.append((_reconstruct, "numpy.core.multiarray._reconstruct"))
    return allowed


def save_checkpoint(path: Path, model: torch.nn.Module, optimizer, scheduler, step: int, cfg: Any,
                    model_cfg: ModelConfig, diffusion_cfg: DiffusionConfig) -> Path:
    """Atomic torch.save of everything needed to resume (or to run inference)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "model": model.state_dict(), "optimizer": optimizer.state_dict() if optimizer else None,
        "scheduler": scheduler.state_dict() if scheduler else None, "step": int(step),
        "rng": _rng_state(),
        "config": None if cfg is None else _plain(cfg), "model_config": asdict(model_cfg),
        "diffusion_config": asdict(diffusion_cfg),
    }
    atomic_write_bytes(path, lambda f: torch.save(payload, f))
    return path


def _load_failure(path: Path, exc: Exception) -> str:
    """Why torch.load(weights_only=True) failed on `path`, in one line: the refused `module.name`s when it was
    the allow-list (torch's advice to allow them is dropped on purpose), else torch's message."""
    text = " ".join(str(exc).split())
    if "Weights only load failed" not in text:
        return f"not a readable dhoi-bench checkpoint ({text[:300]})"
    try:  # lists the pickle's globals without running it
        allowed = {f"{g.__module__}.{g.__qualname__}" for g in _legacy_checkpoint_globals()
                   if not isinstance(g, tuple)}
        refused = [g for g in torch.serialization.get_unsafe_globals_in_checkpoint(path)
                   if g not in allowed | {"numpy.core.multiarray._reconstruct"}]
    except Exception:  # noqa: BLE001 - older torch: the names in torch's message
        refused = re.findall(r"GLOBAL ([\w.]+)", text)
    return (f"refused to load {', '.join(refused[:5]) or 'an object outside the allow-list'}: a dhoi-bench "
            f"checkpoint holds only tensors, plain containers and numbers, so this is not one (nothing in it was run)")


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """A checkpoint written by `save_checkpoint` (or the inference part of one), read with
    `torch.load(weights_only=True)`: tensors and plain containers, plus exactly the numpy classes of the RNG
    state of older checkpoints (`_legacy_checkpoint_globals`). Anything else in the pickle (a class or function
    it would call) is refused before it runs: `FormatError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"checkpoint not found: {path}")
    safe_globals = getattr(torch.serialization, "safe_globals", None)  # torch >= 2.5
    try:
        if safe_globals is None:
            ck = torch.load(path, map_location=map_location, weights_only=True)
        else:
            with safe_globals(_legacy_checkpoint_globals()):
                ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types on a corrupt or unsafe file
        raise FormatError(f"{path}: {_load_failure(path, exc)}") from exc
    if not isinstance(ck, dict):
        raise FormatError(f"{path}: expected a dict checkpoint, got {type(ck).__name__}")
    missing = {"model", "step", "model_config", "diffusion_config"} - set(ck)
    if missing:
        raise FormatError(f"{path}: checkpoint lacks {sorted(missing)}")
    return ck


def load_model(path: str | Path, device: str = "cpu") -> tuple[RefinementNet, Diffusion]:
    """(model in eval mode, its Diffusion) from a checkpoint written by `train`."""
    ck = load_checkpoint(path)
    # checkpoints from before per-anchor grounding tokens pooled the features over the anchors
    model = RefinementNet(ModelConfig(**{"grounding_tokens": "mean", **ck["model_config"]}))
    model.load_state_dict(ck["model"])
    return model.to(device).eval(), Diffusion(DiffusionConfig(**ck["diffusion_config"]))
