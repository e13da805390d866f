"""`dhoi-bench reconstruct`: refine framewise estimates of every test clip and print the paper's metric table.

The work is `dhoi_bench.reconstruct.reconstruct`; this command runs it and prints the table.
"""
from __future__ import annotations

from dhoi_bench.configs import ReconstructConfig


def run(cfg: ReconstructConfig) -> int:
    from dhoi_bench.reconstruct import format_table, reconstruct

    result = reconstruct(cfg)
    print(f"\n{result['clips']} test clips, {result['frames']} frames; DynamicHOI inference "
          f"{result['inference_fps']:.0f} frames/s (features excluded)\n")
    print(format_table(result["rows"], result["dataset"]))
    return 0
