"""Retargeting of MANO hand-object trajectories onto the Adroit hand with mink IK.

Modules: `constants` (joint/site names, the floating base's ranges), `adroit` (hand-only and hand+object MuJoCo
models, the J0/J1 coupling tendons), `mapping` (clip frame -> table frame, keypoint correspondence, scale, IK
targets), `ik` (per-frame mink IK with the coupling as a hard limit), `closure` (the staged grasp closure:
contact targets, pre-shape, all fingers closing together), `realizability` (the report stored with every
reference), `reference` (`RobotReference`, `retarget_trajectory`, `retarget_hoi_trajectory`), `synthetic`
(robot-generated clips).
"""
from dhoi_bench.retarget.ik import IKConfig, solve_ik
from dhoi_bench.retarget.mapping import Correspondence, FrameInfo, MappingConfig, PositionPair, mirror_clip
from dhoi_bench.retarget.reference import RetargetConfig, RobotReference, retarget_hoi_trajectory, retarget_trajectory

__all__ = [
    "Correspondence", "FrameInfo", "IKConfig", "MappingConfig", "PositionPair", "RetargetConfig", "RobotReference",
    "mirror_clip", "retarget_hoi_trajectory", "retarget_trajectory", "solve_ik",
]
