"""Train the shipped DynamicHOI checkpoint `core/assets/dynamichoi_default.pt` on the default built-in dataset.

    .venv/bin/dhoi-bench data synth                       # the default built-in dataset (data/synth)
    .venv/bin/python scripts/train_default_model.py       # trains runs/default, writes the asset

Runs `dhoi-bench train` with the `TrainConfig` defaults (simulated `dexycb` estimates, L_diff + L_dyn + L_act,
Student-t prior; `--steps` overrides the schedule), resumable like any training run, then writes the inference
part of the checkpoint (model weights, model / diffusion / train configs, step; no optimizer or RNG state) to
`--asset` atomically. `dhoi-bench reconstruct` loads that file when no `--checkpoint` is given.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import torch

from dhoi_bench.commands.train import run as train
from dhoi_bench.configs import TrainConfig
from dhoi_bench.core.train import CKPT_NAME, load_checkpoint
from dhoi_bench.core.trajectory import atomic_write_bytes

ASSET = Path(__file__).resolve().parents[1] / "core" / "assets" / "dynamichoi_default.pt"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=Path("data/synth"))
    ap.add_argument("--out", type=Path, default=Path("runs/default"))
    ap.add_argument("--steps", type=int, default=TrainConfig().steps)
    ap.add_argument("--asset", type=Path, default=ASSET)
    args = ap.parse_args()
    cfg = replace(TrainConfig(), dataset=args.dataset, out=args.out, steps=args.steps)
    train(cfg)
    ck = load_checkpoint(args.out / CKPT_NAME)
    keep = {k: ck[k] for k in ("model", "step", "config", "model_config", "diffusion_config")}
    atomic_write_bytes(args.asset, lambda f: torch.save(keep, f))
    print(f"wrote {args.asset} (step {keep['step']}, {args.asset.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
