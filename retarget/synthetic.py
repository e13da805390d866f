"""Synthetic, exactly reachable clips made from the robot itself (tests and the retargeting benchmark).

A smooth joint trajectory is drawn around mid-range (piecewise-cubic through random key configurations), and
its MANO-like keypoints are the robot's own keypoint analogues (`adroit.robot_keypoints21`), so with scale 1
and the identity frame mapping the retargeting has an exact solution.

Glossary: T frames, J = 30 joints, N key configurations.
"""
from __future__ import annotations

import mujoco
import numpy as np
from scipy.interpolate import CubicSpline

import dhoi_bench.retarget.constants as C
from dhoi_bench.retarget.adroit import Coupling, joint_ranges


def random_configurations(model: mujoco.MjModel, n: int, spread: float, rng: np.random.Generator) -> np.ndarray:
    """(n, J) uniform samples in mid-range +- spread * half-range (spread in [0, 1]), the coupled distal joints J0
    then set from J1 (`adroit.Coupling`): only such postures are ones the robot can take."""
    r = joint_ranges(model)
    mid, half = r.mean(axis=1), (r[:, 1] - r[:, 0]) / 2
    return Coupling.from_model(model).project(mid + rng.uniform(-spread, spread, (n, C.N_JOINTS)) * half, r)


def smooth_trajectory(model: mujoco.MjModel, T: int, n_keys: int, spread: float, rng: np.random.Generator) -> np.ndarray:
    """(T, J) a smooth joint trajectory through n_keys random configurations (clamped to the joint ranges and
    coupled: the spline of coupled keys is coupled, the clamp is redone through `Coupling.project`)."""
    keys = random_configurations(model, n_keys, spread, rng)
    s = CubicSpline(np.linspace(0.0, 1.0, n_keys), keys, axis=0, bc_type="clamped")
    r = joint_ranges(model)
    return Coupling.from_model(model).project(np.clip(s(np.linspace(0.0, 1.0, T)), r[:, 0], r[:, 1]), r)
