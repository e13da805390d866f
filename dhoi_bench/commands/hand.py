"""`dhoi-bench hand info` and `dhoi-bench hand export`."""
from __future__ import annotations

from dhoi_bench.configs import HandExportConfig, HandInfoConfig


def info(cfg: HandInfoConfig) -> int:
    """Print the statistics of the bundled (or a real) MANO hand."""
    from dhoi_bench.core.errors import ValidationError
    from dhoi_bench.core.hand.mano import hand_statistics, load_mano

    name = cfg.mano_path.name.upper() if cfg.mano_path is not None and cfg.mano_path.suffix else ""
    named = "right" if "RIGHT" in name else "left" if "LEFT" in name else None
    if named is not None and named != cfg.side:
        raise ValidationError(f"--mano-path {cfg.mano_path} is the {named} hand's file but --side is {cfg.side}; "
                              f"pass --side {named}, or the directory holding both files")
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
