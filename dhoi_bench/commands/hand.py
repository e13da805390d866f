"""`dhoi-bench hand info` and `dhoi-bench hand export`."""
from __future__ import annotations

from dhoi_bench.configs import HandExportConfig, HandInfoConfig


def info(cfg: HandInfoConfig) -> int:
    """Print the statistics of the bundled (or a real) MANO hand."""
    from dhoi_bench.core.hand.mano import hand_statistics, load_mano

    model = load_mano(cfg.mano_path, side=cfg.side)
    source = str(cfg.mano_path) if cfg.mano_path else "bundled dhoi-bench hand"
    print(f"hand model: {source} ({cfg.side})")
    for key, value in hand_statistics(model).items():
        print(f"  {key}: {value}")
    return 0


def export(cfg: HandExportConfig) -> int:
    """Write the bundled hand as a MANO-format pickle that smplx/manopth read."""
    from dhoi_bench.core.hand.mano import export_mano_pickle, load_mano

    path = export_mano_pickle(load_mano(None, side=cfg.side), cfg.out)
    print(f"wrote {path}")
    return 0
