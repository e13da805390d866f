"""`dhoi-bench data synth|estimates`: the built-in dataset and simulated estimates as a trajectory source."""
from __future__ import annotations

from dhoi_bench.configs import DataSynthConfig


def synth(cfg: DataSynthConfig) -> int:
    """Generate (or finish generating) the built-in dataset (`dhoi_bench.synthdata.generate_dataset`); exit status
    130 after Ctrl-C, with one line saying how many sequences are complete."""
    import sys

    from dhoi_bench.synthdata import SynthInterrupted, generate_dataset

    try:
        generate_dataset(cfg)
    except SynthInterrupted as exc:
        print(f"dhoi-bench: {exc}", file=sys.stderr)
        return 130
    return 0


def estimates(cfg) -> int:
    """`dhoi-bench data estimates`: simulated framewise estimates (or `--profile gt`) as a trajectory source."""
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.inputs.estimators import write_estimates

    subsets = ("val", "test") if cfg.subset == "eval" else (cfg.subset,)
    clips = [c for subset in subsets for c in DexYCB(cfg.root, split=cfg.split, subset=subset)]
    write_estimates(clips, cfg.profile, cfg.out, cfg.seed)
    print(f"wrote {len(clips)} clips ({'+'.join(subsets)} of {cfg.split}, {cfg.profile} profile, seed {cfg.seed}) "
          f"to {cfg.out}")
    return 0
