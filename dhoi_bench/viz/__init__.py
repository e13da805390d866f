"""Visualisation of reconstructions and of their robot replays (`dhoi-bench viz recon|retarget`).

Modules: `recon` (one clip's camera frames with every source's hand and object overlaid, one panel per source,
with per-frame MPJPE and hand-object offset error), `robot` (a human clip beside its retargeted Adroit reference
replayed in MuJoCo and, optionally, a trained policy's evaluation episode), `output` (checking `--out`,
captions, mp4 / PNG writing).

Headless: `recon` and the human panel use only the numpy renderer (`dhoi_bench.core.world.render`); the robot
panels use MuJoCo offscreen rendering on EGL, then OSMesa (see `robot`), and fail with one line when neither opens.
"""
from dhoi_bench.viz.recon import ReconViz, viz_recon
from dhoi_bench.viz.robot import viz_retarget

__all__ = ["ReconViz", "viz_recon", "viz_retarget"]
