"""Benchmark: mink retargeting vs a scipy SLSQP baseline (DexMV-style per-frame optimisation).

Both solve, frame by frame, the same weighted keypoint loss on the same targets:
    L(q) = sum_i c_i^2 |p_i(q) - t_i|^2 + c_pos^2 |p_palm(q) - t_palm|^2 + c_ori^2 0.5 |R_palm(q) - R_t|_F^2
           + c_post^2 |q - q_mid|^2
(0.5 |R - R_t|_F^2 = 2 (1 - cos theta) ~ theta^2, the squared rotation error mink's FrameTask uses), subject to
the joint ranges and, from the second frame on, the same per-frame step bound |q_t - q_{t-1}| <= v_max / fps
(SLSQP: as box bounds), warm-started from the previous frame; SLSQP gets the analytic gradient (MuJoCo
Jacobians). Clips are synthetic and exactly reachable (`retarget.synthetic`): smooth random Adroit motions whose
own keypoints are the targets, so the fingertip error is the solver's error alone.

Run: `python benchmarks/bench_retarget.py` (writes leaderboards/perf_retarget.md).
"""
from __future__ import annotations

import argparse
import platform
import time
import warnings
from pathlib import Path

import mujoco
import numpy as np
from scipy.optimize import minimize

warnings.filterwarnings("ignore", message=".*reward functions were updated.*")

from dhoi_bench.retarget import adroit as A  # noqa: E402
from dhoi_bench.retarget import constants as C  # noqa: E402
from dhoi_bench.retarget import ik as I  # noqa: E402
from dhoi_bench.retarget import mapping as M  # noqa: E402
from dhoi_bench.retarget import synthetic as S  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class KeypointLoss:
    """The loss above with its analytic gradient, for one frame's targets."""

    def __init__(self, model: mujoco.MjModel, sites: tuple[str, ...], costs: tuple[float, ...], corr: M.Correspondence, posture_cost: float):
        self.m, self.d = model, mujoco.MjData(model)
        self.sids = A.site_ids(model, sites)
        self.w = np.asarray(costs) ** 2
        self.palm = model.body(C.PALM_BODY).id
        self.w_pos, self.w_ori = corr.palm_position_cost ** 2, corr.palm_orientation_cost ** 2
        self.w_post = posture_cost ** 2
        self.q_mid = A.mid_range_qpos(model)
        self.jacp = np.zeros((3, model.nv))
        self.jacr = np.zeros((3, model.nv))

    def set_targets(self, positions: np.ndarray, palm_pose: np.ndarray) -> None:
        self.t, self.Tp = positions, palm_pose

    def __call__(self, q: np.ndarray) -> tuple[float, np.ndarray]:
        m, d = self.m, self.d
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        f, g = 0.0, np.zeros(m.nv)
        for w, sid, t in zip(self.w, self.sids, self.t):
            e = d.site_xpos[sid] - t
            mujoco.mj_jacSite(m, d, self.jacp, None, sid)
            f += w * e @ e
            g += 2 * w * e @ self.jacp
        mujoco.mj_jacBody(m, d, self.jacp, self.jacr, self.palm)
        e = d.xpos[self.palm] - self.Tp[:3, 3]
        f += self.w_pos * e @ e
        g += 2 * self.w_pos * e @ self.jacp
        Rm, Rt = d.xmat[self.palm].reshape(3, 3), self.Tp[:3, :3]
        f += self.w_ori * 0.5 * np.sum((Rm - Rt) ** 2)
        Mx = Rm @ Rt.T
        v = np.array([Mx[1, 2] - Mx[2, 1], Mx[2, 0] - Mx[0, 2], Mx[0, 1] - Mx[1, 0]])
        g += -self.w_ori * v @ self.jacr
        dq = q - self.q_mid
        f += self.w_post * dq @ dq
        g += 2 * self.w_post * dq
        return f, g


def slsqp_retarget(model, targets: M.IKTargets, fps: float, corr: M.Correspondence, cfg: I.IKConfig,
                   maxiter: int = 50, first_maxiter: int = 300) -> np.ndarray:
    """(T, J) per-frame SLSQP with warm start and the same step bound as the mink IK."""
    loss = KeypointLoss(model, targets.sites, targets.costs, corr, cfg.posture_cost)
    rng = A.joint_ranges(model)
    step = cfg.max_step(fps) if cfg.use_velocity_limit else np.full(C.N_JOINTS, np.inf)
    q = A.mid_range_qpos(model)
    out = np.empty((targets.positions.shape[0], C.N_JOINTS))
    for t in range(len(out)):
        loss.set_targets(targets.positions[t], targets.palm_pose[t])
        if t == 0:
            lo, hi, it = rng[:, 0], rng[:, 1], first_maxiter
        else:
            lo, hi, it = np.maximum(rng[:, 0], q - step), np.minimum(rng[:, 1], q + step), maxiter
        res = minimize(loss, q, jac=True, method="SLSQP", bounds=list(zip(lo, hi)), options={"maxiter": it, "ftol": 1e-12})
        q = np.clip(res.x, lo, hi)
        out[t] = q
    return out


def make_clips(model, n_clips: int, T: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [S.smooth_trajectory(model, T, 5, 0.5, rng) for _ in range(n_clips)]


def run(n_clips: int = 3, T: int = 100, fps: float = 30.0, seed: int = 0, noise_mm: float = 0.0) -> dict[str, dict[str, float]]:
    """Retarget the clips with both methods; fingertip error = distance of the solved tips to their targets.

    noise_mm > 0 adds i.i.d. Gaussian noise (std per axis) to the 21 keypoints, making them unreachable.
    """
    model, _ = A.hand_model()
    corr = M.Correspondence()
    geo = M.RobotHandGeometry.from_model(model, corr)
    cfg = I.IKConfig()
    tip_ids = A.site_ids(model, C.TIP_SITES)
    results: dict[str, dict[str, list]] = {"mink": {"time": [], "err": []}, "slsqp": {"time": [], "err": []}}
    noise = np.random.default_rng(seed + 1)
    for q_true in make_clips(model, n_clips, T, seed):
        kp = A.robot_keypoints21(model, q_true)
        kp = kp + noise.normal(0.0, 1e-3 * noise_mm, kp.shape)
        tg = M.ik_targets(kp, geo, corr, 1.0)
        tips_true = kp[:, list(C.KP_TIPS)]
        for name, fn in (
            ("mink", lambda: I.solve_ik(model, tg, fps, cfg, corr.palm_position_cost, corr.palm_orientation_cost)),
            ("slsqp", lambda: slsqp_retarget(model, tg, fps, corr, cfg)),
        ):
            t0 = time.perf_counter()
            qs = fn()
            results[name]["time"].append(time.perf_counter() - t0)
            results[name]["err"].append(np.linalg.norm(A.forward_sites(model, qs, tip_ids) - tips_true, axis=-1).ravel())
    frames = n_clips * T
    summary = {}
    for name, r in results.items():
        err = np.concatenate(r["err"])
        summary[name] = {"fps": frames / sum(r["time"]), "median_mm": 1e3 * float(np.median(err)),
                         "p95_mm": 1e3 * float(np.percentile(err, 95)), "max_mm": 1e3 * float(err.max())}
    return summary


def write_table(summaries: dict[float, dict[str, dict[str, float]]], path: Path, n_clips: int, T: int) -> str:
    lines = [
        "# Retargeting speed and accuracy: mink IK vs scipy SLSQP",
        "",
        f"Generated by `benchmarks/bench_retarget.py` on {platform.processor() or platform.machine()} "
        f"({n_clips} synthetic clips x {T} frames at 30 fps from smooth random Adroit motions, same keypoint loss, "
        "same per-frame step bound, one process on the shared 2-core machine). Fingertip error = distance of the "
        "solved fingertips to their targets; keypoint noise makes the targets unreachable.",
        "",
        "| keypoint noise [mm] | method | frames/s | median fingertip error [mm] | p95 [mm] | max [mm] |",
        "|---|---|---|---|---|---|",
    ]
    ratios = []
    for noise, summary in summaries.items():
        mk, sq = summary["mink"], summary["slsqp"]
        for name, r in (("mink (daqp, 4 it/frame)", mk), ("SLSQP (analytic grad, warm start)", sq)):
            lines.append(f"| {noise:g} | {name} | {r['fps']:.0f} | {r['median_mm']:.3f} | {r['p95_mm']:.3f} | {r['max_mm']:.3f} |")
        ratios.append(f"noise {noise:g} mm: speed mink / SLSQP **{mk['fps'] / sq['fps']:.1f}x**, "
                      f"median-error mink / SLSQP **{mk['median_mm'] / max(sq['median_mm'], 1e-9):.2f}**")
    lines += ["", "Ratios: " + "; ".join(ratios) + ".", ""]
    text = "\n".join(lines)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return text


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", type=int, default=3)
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--noise-mm", type=float, nargs="+", default=[0.0, 5.0])
    p.add_argument("--out", type=Path, default=ROOT / "leaderboards" / "perf_retarget.md")
    a = p.parse_args()
    summaries = {n: run(a.clips, a.frames, noise_mm=n) for n in a.noise_mm}
    print(write_table(summaries, a.out, a.clips, a.frames))


if __name__ == "__main__":
    main()
