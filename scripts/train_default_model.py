"""Train the shipped DynamicHOI checkpoint `core/assets/dynamichoi_default.pt` on the default built-in dataset.

    .venv/bin/dhoi-bench data synth                       # the default built-in dataset (data/synth)
    .venv/bin/dhoi-bench data features --root data/synth   # default-encoder feature cache (data/synth/features)
    .venv/bin/python scripts/train_default_model.py       # trains runs/default, writes the asset

Runs `dhoi-bench train` with the `TrainConfig` defaults (simulated `dexycb` estimates, 4 estimate draws per clip,
Savitzky-Golay output filter, per-anchor grounding tokens, diffusion steps drawn in proportion to eta_n, 2000
steps) and visual grounding on the cached default-encoder features (`--features`; `--features none` trains
without grounding), but, unless `--physics` is given, with L_diff alone: with the physics terms at their default
weights the hand got worse on the built-in test split (MPJPE 11.60 -> 13.00 mm, PA-MPJPE 5.20 -> 6.10; ACCEL
1.69 -> 1.40; README, "Reconstruction"), and the shipped model should be the best one measured. Resumable like
any training run; then writes the inference part of the checkpoint (model weights, model / diffusion / train
configs, step; no optimizer or RNG state) to `--asset` atomically. `dhoi-bench reconstruct` loads that file when no `--checkpoint` is given.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import torch

from dhoi_bench.training import run_training as train
from dhoi_bench.configs import TrainConfig
from dhoi_bench.core.model.checkpoint import load_checkpoint
from dhoi_bench.core.model.train import CKPT_NAME
from dhoi_bench.core.trajectory import atomic_write_bytes

ASSET = Path(__file__).resolve().parents[1] / "core" / "assets" / "dynamichoi_default.pt"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=Path("data/synth"))
    ap.add_argument("--out", type=Path, default=Path("runs/default"))
    ap.add_argument("--steps", type=int, default=TrainConfig().steps)
    ap.add_argument("--asset", type=Path, default=ASSET)
    ap.add_argument("--physics", action="store_true", help="train with L_diff + L_dyn + L_act (TrainConfig weights)")
    ap.add_argument("--features", default="data/synth/features",
                    help="feature cache (`dhoi-bench data features`) for visual grounding; 'none' = no grounding")
    ap.add_argument("--hand-keypoints", action=argparse.BooleanOptionalAction, default=False,
                    help="hand tokens carry the default encoder's cached 2D hand keypoints (needs --features)")
    args = ap.parse_args()
    features = None if args.features.lower() == "none" else Path(args.features)
    cfg = replace(TrainConfig(), root=args.dataset, out=args.out, steps=args.steps, features=features,
                  use_dyn=args.physics, use_act=args.physics, hand_keypoints=args.hand_keypoints and features is not None)
    train(cfg)
    write_asset(args.out / CKPT_NAME, args.asset)


def write_asset(checkpoint: Path, asset: Path) -> None:
    """The inference part of a training checkpoint, written atomically to `asset`."""
    ck = load_checkpoint(checkpoint)
    keep = {k: ck[k] for k in ("model", "step", "config", "model_config", "diffusion_config")}
    atomic_write_bytes(asset, lambda f: torch.save(keep, f))
    print(f"wrote {asset} (step {keep['step']}, {asset.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
