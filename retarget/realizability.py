"""How realizable a retargeted reference is on the robot: the numbers stored with every `RobotReference`.

| field | what | unit |
|---|---|---|
| tip_error_median_mm, tip_error_max_mm | forward kinematics of the IK solution (within the joint ranges, before the staged closure) against its fingertip targets, over all frames and the 5 tips | mm |
| penetration_max_mm | deepest penetration of any hand collision geom into the object's collision geometry, over all frames of the reference | mm |
| coupling_violation_rad | largest abs(J0 - 1.142 J1) of the coupling tendons over all frames | rad |
| tips_in_contact | distal phalanges within `CONTACT_TOLERANCE` of the object at the grasp frame (0-5) | - |

`LIMITS` are the documented bounds a usable reference stays within (`Realizability.violations` names the
ones it exceeds).

Glossary: T frames, J = 30 joints, G hand geoms.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Sequence

import mujoco
import numpy as np

from dhoi_bench.core.errors import FormatError
import dhoi_bench.retarget.constants as C
from dhoi_bench.retarget.adroit import Coupling, hand_object_distance, hand_object_model

#: A distal phalanx touches the object when their distance is at most this [m].
CONTACT_TOLERANCE = 0.001
#: Documented bounds: median / max fingertip FK error [mm], penetration [mm], coupling [rad], minimum number of
#: fingertips in contact at the grasp frame.
LIMITS: dict[str, float] = {"tip_error_median_mm": 5.0, "tip_error_max_mm": 50.0, "penetration_max_mm": 2.0,
                            "coupling_violation_rad": 0.05, "tips_in_contact": 2}


@dataclass(frozen=True)
class Realizability:
    """The realizability report of one reference (module table)."""

    tip_error_median_mm: float
    tip_error_max_mm: float
    penetration_max_mm: float
    coupling_violation_rad: float
    tips_in_contact: int

    def violations(self) -> list[str]:
        """Names of the fields outside `LIMITS` (empty = realizable)."""
        bad = [k for k in ("tip_error_median_mm", "tip_error_max_mm", "penetration_max_mm", "coupling_violation_rad")
               if getattr(self, k) > LIMITS[k]]
        if self.tips_in_contact < LIMITS["tips_in_contact"]:
            bad.append("tips_in_contact")
        return bad

    def to_array(self) -> np.ndarray:
        """(5,) float64 in field order (the .npz form)."""
        return np.array([float(v) for v in asdict(self).values()])

    @staticmethod
    def from_array(a: np.ndarray) -> "Realizability":
        names = [f.name for f in fields(Realizability)]
        a = np.asarray(a, dtype=np.float64).ravel()
        if a.shape != (len(names),):
            raise FormatError(f"realizability report: got {a.shape[0]} values, expected {len(names)} ({names})")
        vals = dict(zip(names, a.tolist()))
        vals["tips_in_contact"] = int(round(vals["tips_in_contact"]))
        return Realizability(**vals)


def _pose_object(m: mujoco.MjModel, d: mujoco.MjData, mocap: int, q: np.ndarray, T: np.ndarray) -> None:
    quat = np.empty(4)
    d.qpos[: C.N_JOINTS] = q
    d.mocap_pos[mocap] = T[:3, 3]
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T[:3, :3]).ravel())
    d.mocap_quat[mocap] = quat
    mujoco.mj_kinematics(m, d)


def realizability(
    model: mujoco.MjModel, ik_qpos: np.ndarray, tip_sites: Sequence[str], tip_targets: np.ndarray, robot_qpos: np.ndarray,
    object_pose: np.ndarray, parts: Sequence[tuple[np.ndarray, np.ndarray]], grasp: int, ho=None,
    distance: np.ndarray | None = None,
) -> Realizability:
    """The report of a reference.

    Args:
        model: the hand-only model; ik_qpos: (T, J) the IK solution; tip_sites: the fingertip sites it had
            targets for (normally all of `constants.TIP_SITES`; none gives NaN errors); tip_targets: (T, S, 3)
            those targets [m]; robot_qpos: (T, J) the final reference (after the staged closure);
        object_pose: (T, 4, 4); parts: the object's collision geometry; grasp: the grasp frame;
        ho: `adroit.hand_object_model(parts)` if already compiled; distance: (T,) [m]
            `adroit.hand_object_distance` of robot_qpos if already computed.
    """
    from dhoi_bench.retarget.adroit import forward_sites, site_ids

    if len(tip_sites):
        err = 1e3 * np.linalg.norm(forward_sites(model, ik_qpos, site_ids(model, tip_sites)) - tip_targets, axis=-1)
    else:
        err = np.full(1, np.nan)
    ho = hand_object_model(parts) if ho is None else ho
    m, d = ho.model, mujoco.MjData(ho.model)
    if distance is None:
        distance = hand_object_distance(ho, robot_qpos, object_pose)
    deepest = min(0.0, float(np.min(distance)))
    _pose_object(m, d, ho.mocap_id, robot_qpos[grasp], object_pose[grasp])
    fromto = np.empty(6)
    n_tips = 0
    for name in ("C_thdistal", "C_ffdistal", "C_mfdistal", "C_rfdistal", "C_lfdistal"):
        g = m.geom(name).id
        dist = min(mujoco.mj_geomDistance(m, d, g, int(o), 0.05, fromto) for o in ho.object_geom_ids)
        n_tips += int(dist <= CONTACT_TOLERANCE)
    coupling = float(np.abs(Coupling.from_model(model).violation(robot_qpos)).max())
    return Realizability(tip_error_median_mm=float(np.median(err)), tip_error_max_mm=float(err.max()),
                         penetration_max_mm=max(0.0, -1e3 * deepest), coupling_violation_rad=coupling,
                         tips_in_contact=n_tips)
