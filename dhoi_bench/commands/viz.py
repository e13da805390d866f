"""`dhoi-bench viz recon|retarget`: overlay videos of reconstructions, and human clips beside their robot replays."""
from __future__ import annotations

from dhoi_bench.configs import VizReconConfig, VizRetargetConfig


def recon(cfg: VizReconConfig) -> int:
    """Write the overlay of `cfg.sources` on clip `cfg.clip` (`dhoi_bench.viz.recon`)."""
    from dhoi_bench.viz import viz_recon

    res = viz_recon(cfg)
    _report(res)
    return 0


def retarget(cfg: VizRetargetConfig) -> int:
    """Write the human clip, its robot reference (and `cfg.policy`'s episode) side by side (`dhoi_bench.viz.robot`)."""
    from dhoi_bench.viz import viz_retarget

    res = viz_retarget(cfg)
    _report(res, f", MuJoCo on {res['backend']}")
    return 0


def _report(res: dict, extra: str = "") -> None:
    fps = res["frames"] / max(res["seconds"], 1e-9)
    print(f"wrote {res['out']}: {res['frames']} frames x {res['panels']} panels of {res['width']}x{res['height']} in "
          f"{res['seconds']:.1f} s ({fps:.1f} frames/s, {fps * res['panels']:.1f} panels/s{extra})")
