"""What the simulated `dexycb` hand error leaves for a refiner to find: root-relative MPJPE of the input estimates
after oracle corrections, on the built-in test split.

    .venv/bin/python benchmarks/recon_information_bound.py --root data/synth [--seeds 0 1 ...]

Each row replaces one part of the estimate by what an oracle (or the image) could supply and scores the rest the
way `core/eval/calibration.py` does (MPJPE root-relative at the wrist, PA-MPJPE; joints of the bundled MANO hand):
- oracle global orientation / articulation / both / shape: the estimate with GT `hand_rotmats[:, 0]` / `[:, 1:]`
  / all rotations / betas (DynamicHOI's state holds the rotations and translations, not betas: "both" is the
  most a perfect refiner of that state could reach);
- betas shrunk to the population prior: `shrink_betas` with the prior fitted on the train split's subjects, a
  correction that needs no image (see its docstring for why it pays on simulated estimates);
- ideal temporal smoothing: the root-relative joint error low-passed by a centred Hann window of `--smooth`
  frames (about 1 s), i.e. only its slow part kept: what a perfect smoother could not remove;
- 2D fit, sigma px: per frame, a rotation of the estimated hand about its wrist and a wrist translation (6
  parameters, Levenberg-Marquardt from the estimate) fitted to the GT 2D joints (the clip's intrinsics) plus
  N(0, sigma^2) pixel noise; sigma 0 (perfect keypoints), the estimate's own reprojection level and the default
  encoder's (`leaderboards/encoder_keypoints_synth.md`). Sigma 0 bounds what per-frame 2D hand evidence can give
  the global orientation (the rotations are what DynamicHOI refines); the noisy rows are an unregularised fit that
  chases the keypoint noise (a fusion with the estimate as its prior would lie between them and the input);
- 2D fit of all 16 rotations + wrist (`fit_2d_pose`): the same with the articulation free too, the correction
  penalised by reg |w|^2; at sigma 0 reg is tiny (the pose closest to the estimate among those that fit the 2D
  joints), with noise reg = (sigma / pose_prior)^2, the MAP fusion of the noisy keypoints with the estimate whose
  rotation error the `dexycb` profile bounds by `pose_prior` rad per axis;
- the same MAP fit to the default encoder's own hand keypoints (both stages, read from the `dhoi-bench data
  features` cache, `--keypoints`), with sigma its measured mean error (`leaderboards/hand_keypoints_synth.md`):
  what per-frame fusion of the shipped image evidence gives, with its real (heavy-tailed, image-dependent)
  errors instead of Gaussian noise; also Huber-reweighted (`fit_2d_pose_robust`) against its outliers. Skipped
  when the cache is missing;
- temporal fusion (rows "+ correction low-passed"): the fit's per-frame correction (fitted joints minus the
  estimate's) low-passed by the `--smooth` Hann window before it is added back: a refiner that sees a window can
  average keypoint noise that is independent across frames, while the estimate's error is mostly slow.
The issue's 15 % MPJPE target was set from such a fit under the earlier error model (isotropic 3D orientation
error: 11.59 -> 8.76 mm with 2 px keypoints); the table shows what the fits find under the current,
WiLoR-calibrated one (small reprojection error, out-of-plane rotation larger than in-plane). The full-pose fits
cost about 5 min per estimate seed; the committed table uses seed 0, the estimates every ablation run uses.
Writes leaderboards/recon_information_bound_synth.md.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

OUT = Path(__file__).resolve().parents[1] / "leaderboards" / "recon_information_bound_synth.md"
ENCODER_PX, ESTIMATE_PX = 4.50, 2.14  # mean hand keypoint errors [px], leaderboards/encoder_keypoints_synth.md
HAND_STAGE_PX = 1.73  # the two-stage encoder's mean hand keypoint error [px], leaderboards/hand_keypoints_synth.md


def joints(layer, rotmats: np.ndarray, betas: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """(T, 21, 3) [m] joints of the bundled MANO hand."""
    with torch.no_grad():
        out = layer.forward_rotmats(torch.as_tensor(rotmats), torch.as_tensor(betas).expand(len(rotmats), 10),
                                    torch.as_tensor(trans))
    return out.joints.double().numpy()


def lowpass(x: np.ndarray, window: int) -> np.ndarray:
    """Centred Hann-window moving average along axis 0 of x (T, ...), renormalised at the clip ends."""
    w = np.hanning(window + 2)[1:-1]
    T = len(x)
    flat = x.reshape(T, -1)
    num = np.stack([np.convolve(c, w, mode="same") for c in flat.T], 1)
    den = np.convolve(np.ones(T), w, mode="same")[:, None]
    return (num / den).reshape(x.shape)


def levenberg_marquardt(res, jac, p: torch.Tensor, iters: int) -> torch.Tensor:
    """Batched Levenberg-Marquardt: res(p (F, P)) -> residuals (F, M), jac(p) -> (F, M, P); `iters` damped
    Gauss-Newton steps per row from p, each kept only where it lowers that row's cost. -> p (F, P)."""
    lam = torch.full((len(p), 1, 1), 1e-3, dtype=p.dtype)
    cost = res(p).pow(2).sum(-1)
    for _ in range(iters):
        r, A = res(p), jac(p)
        H = A.transpose(1, 2) @ A
        g = A.transpose(1, 2) @ r[..., None]
        step = -torch.linalg.solve(H + lam * torch.diag_embed(H.diagonal(dim1=1, dim2=2) + 1e-12), g)[..., 0]
        new = res(p + step).pow(2).sum(-1)
        better = new < cost
        p = torch.where(better[:, None], p + step, p)
        cost = torch.where(better, new, cost)
        lam = torch.where(better[:, None, None], lam / 3, lam * 5)
    return p


def _project_px(x_cam: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    proj = x_cam @ K.T
    return proj[..., :2] / proj[..., 2:]


def fit_2d(j_cam: np.ndarray, uv: np.ndarray, K: np.ndarray, iters: int = 15) -> np.ndarray:
    """Per-frame rotation about the wrist and wrist shift of j_cam (F, 21, 3) [m, camera frame] that best
    reproject onto uv (F, 21, 2) [px] through K (3, 3); Levenberg-Marquardt, batched over frames. -> (F, 21, 3)."""
    from dhoi_bench.core.rotations import axis_angle_to_matrix

    J = torch.as_tensor(j_cam)
    wrist, rel = J[:, :1], J - J[:, :1]
    target = torch.as_tensor(uv)
    Kt = torch.as_tensor(K)

    def residual(p: torch.Tensor, rel1: torch.Tensor, wr1: torch.Tensor, uv1: torch.Tensor) -> torch.Tensor:
        x = wr1 + p[3:] + rel1 @ axis_angle_to_matrix(p[:3]).T
        return _project_px(x, Kt).sub(uv1).reshape(-1)

    p = levenberg_marquardt(lambda q: torch.func.vmap(residual)(q, rel, wrist, target),
                            lambda q: torch.func.vmap(torch.func.jacfwd(residual))(q, rel, wrist, target),
                            torch.zeros(len(J), 6, dtype=J.dtype), iters)
    R = axis_angle_to_matrix(p[:, :3])
    return (wrist + p[:, None, 3:] + rel @ R.transpose(1, 2)).numpy()


def fit_2d_pose(layer, rotmats: np.ndarray, betas: np.ndarray, trans: np.ndarray, R_cam: np.ndarray,
                centre: np.ndarray, uv: np.ndarray, K: np.ndarray, reg: float = 1.0, iters: int = 8,
                eps: float = 1e-6, weights: np.ndarray | None = None) -> np.ndarray:
    """Per frame, corrections of all 16 rotations (axis-angle w (16, 3) [rad], R_j <- exp(w_j) R_j) and of the
    MANO translation (3,) [m] that best reproject the hand's joints onto uv (F, 21, 2) [px], with a Tikhonov term
    reg |w|^2 [px^2 / rad^2] (small: among the poses that fit the 2D joints, the one closest to the estimate).
    rotmats (F, 16, 3, 3), betas (10,), trans (F, 3) [m] in the trajectory frame; p_cam = R_cam (p - centre);
    K (3, 3); `weights` (F, 21) scale each keypoint's squared pixel residual (None: 1). Levenberg-Marquardt with
    forward-difference Jacobians (float64). -> joints (F, 21, 3) [m], trajectory frame."""
    from dhoi_bench.core.rotations import axis_angle_to_matrix

    rot, tr = torch.as_tensor(rotmats), torch.as_tensor(trans)
    b = torch.as_tensor(betas, dtype=rot.dtype)
    Rc, cc, Kt, target = (torch.as_tensor(a, dtype=rot.dtype) for a in (R_cam, centre, K, uv))
    frames = torch.arange(len(rot))
    sw = torch.ones(uv.shape[:2], dtype=rot.dtype) if weights is None else torch.as_tensor(weights, dtype=rot.dtype)
    sw = sw.sqrt()[..., None]

    def joints_of(p: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        rm = axis_angle_to_matrix(p[:, :48].reshape(-1, 16, 3)) @ rot[idx]
        with torch.no_grad():
            return layer.forward_rotmats(rm, b.expand(len(idx), 10), tr[idx] + p[:, 48:]).joints

    def res_of(p: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        px = (_project_px((joints_of(p, idx) - cc) @ Rc.T, Kt) - target[idx]) * sw[idx]
        return torch.cat([px.reshape(len(idx), -1), reg ** 0.5 * p[:, :48]], -1)

    def jac(p: torch.Tensor) -> torch.Tensor:
        P = p.shape[1]
        shifted = (p[None] + eps * torch.eye(P, dtype=p.dtype)[:, None]).reshape(-1, P)  # (P * F, P)
        r1 = res_of(shifted, frames.repeat(P)).reshape(P, len(p), -1)
        return ((r1 - res_of(p, frames)[None]) / eps).permute(1, 2, 0)

    p = levenberg_marquardt(lambda q: res_of(q, frames), jac, torch.zeros(len(rot), 51, dtype=rot.dtype), iters)
    return joints_of(p, frames).numpy()


def fit_2d_pose_robust(layer, rotmats: np.ndarray, betas: np.ndarray, trans: np.ndarray, R_cam: np.ndarray,
                       centre: np.ndarray, uv: np.ndarray, K: np.ndarray, reg: float, delta: float = 2.0,
                       rounds: int = 1) -> np.ndarray:
    """`fit_2d_pose` made robust to outlying keypoints by iteratively reweighted least squares with Huber
    weights min(1, delta / r) [r, delta px] on each keypoint's residual at the previous fit, each round refitted
    from the estimate. -> joints (F, 21, 3) [m], trajectory frame."""
    j = fit_2d_pose(layer, rotmats, betas, trans, R_cam, centre, uv, K, reg=reg)
    for _ in range(rounds):
        q = ((j - centre) @ R_cam.T) @ K.T
        r = np.linalg.norm(q[..., :2] / q[..., 2:] - uv, axis=-1)
        j = fit_2d_pose(layer, rotmats, betas, trans, R_cam, centre, uv, K, reg=reg,
                        weights=np.minimum(1.0, delta / np.maximum(r, 1e-9)))
    return j


def shrink_betas(betas: np.ndarray, mean: np.ndarray, var: float, u: np.ndarray, size_std: float,
                 betas_std: float) -> np.ndarray:
    """Posterior mean of the true betas (10,) given the estimate `betas` (10,), under a Gaussian population prior
    (mean (10,), isotropic variance var) and the `dexycb` profile's shape error (size_std along the unit size
    direction u (10,), betas_std isotropic): betas - mean shrinks by var / (var + size_std^2 + betas_std^2) along
    u and by var / (var + betas_std^2) across it. What a learner sees in training data; it pays only because the
    simulated error is drawn independently of the true shape, so the estimate is more spread than the population
    (a regressor's posterior mean would not be)."""
    d = betas - mean
    along = (d @ u) * u
    return (mean + var / (var + size_std ** 2 + betas_std ** 2) * along
            + var / (var + betas_std ** 2) * (d - along))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, default=Path("data/synth"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--smooth", type=int, default=31, help="Hann window of the ideal smoother [frames]")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--max-clips", type=int, default=None, help="only the first N test clips (a quick check)")
    ap.add_argument("--keypoints", type=Path, default=None,
                    help="feature cache holding hand_keypoints/ (default ROOT/features)")
    args = ap.parse_args()
    kp_dir = args.keypoints if args.keypoints is not None else args.root / "features"

    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.eval import metrics as M
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    from dhoi_bench.core.inputs.estimator_profiles import get_profile
    from dhoi_bench.core.inputs.estimators import SimulatedEstimator
    from dhoi_bench.core.inputs.image_evidence import camera_of

    t0 = time.perf_counter()
    layers = {s: ManoLayer(load_mano(None, side=s)).double() for s in ("right", "left")}
    clips = list(DexYCB(args.root, "s0", "test", hand_models=layers))[:args.max_clips]
    sigmas = (0.0, ESTIMATE_PX, ENCODER_PX)
    pose_sigmas = (0.0, 0.5, 1.0, HAND_STAGE_PX, ESTIMATE_PX)
    rows = ["input estimates", "oracle global orientation", "oracle articulation",
            "oracle orientation + articulation (the state the network refines; only the shape error left)",
            "oracle shape (betas)", "betas shrunk to the population prior (Bayes; prior from the train subjects)",
            f"ideal temporal smoothing (error's part slower than a {args.smooth}-frame Hann window kept)"]
    rows += [f"2D fit of orientation + wrist, sigma {s:g} px" for s in sigmas]
    pose_rows = ["2D fit of all 16 rotations + wrist, sigma 0 px (the pose closest to the estimate)"]
    pose_rows += [f"2D fit of all 16 rotations + wrist, sigma {s:g} px (MAP with the estimate as prior)"
                  for s in pose_sigmas[1:]]
    rows += pose_rows
    from dhoi_bench.core.inputs.hand_keypoints import KEYPOINT_DIR, find_hand_keypoints, load_hand_keypoints
    use_kp = (kp_dir / KEYPOINT_DIR).is_dir()
    lp = f" + correction low-passed over {args.smooth} frames"
    rows += [pose_rows[-1] + lp]
    kp_rows = [f"2D fit of all 16 rotations + wrist to the default encoder's hand keypoints (MAP, sigma "
               f"{HAND_STAGE_PX:g} px)", "same, robust (Huber weights at 2 px, one reweighting)"]
    kp_rows += [kp_rows[0] + lp, "same, robust" + lp]
    if use_kp:
        rows += kp_rows
    acc = {r: {"err": [], "pa": []} for r in rows}
    subjects = {c.trajectory.clip_id.split("_")[0]: c.trajectory.betas
                for c in DexYCB(args.root, "s0", "train", hand_models=layers)}
    pop = np.stack(list(subjects.values()))
    pop_mean, pop_var = pop.mean(0), float(pop.var(0, ddof=1).mean())
    hand = get_profile("dexycb").hand
    sizer = SimulatedEstimator("dexycb", 0, layers)
    rng = np.random.default_rng(12345)
    for seed in args.seeds:
        est_src = SimulatedEstimator("dexycb", seed, layers)
        for clip in clips:
            gt, est = clip.trajectory, est_src.estimate(clip)
            ok = np.ones(gt.num_frames, bool) if gt.valid is None else gt.valid
            layer = layers[gt.side]
            jg = joints(layer, gt.hand_rotmats, gt.betas, gt.hand_trans)
            je = joints(layer, est.hand_rotmats, est.betas, est.hand_trans)
            variants = {rows[0]: je}
            rm = est.hand_rotmats.copy()
            rm[:, 0] = gt.hand_rotmats[:, 0]
            variants[rows[1]] = joints(layer, rm, est.betas, est.hand_trans)
            rm = est.hand_rotmats.copy()
            rm[:, 1:] = gt.hand_rotmats[:, 1:]
            variants[rows[2]] = joints(layer, rm, est.betas, est.hand_trans)
            variants[rows[3]] = joints(layer, gt.hand_rotmats, est.betas, est.hand_trans)
            variants[rows[4]] = joints(layer, est.hand_rotmats, gt.betas, est.hand_trans)
            shrunk = shrink_betas(est.betas, pop_mean, pop_var, sizer.size_direction(gt.side), hand.size_std,
                                  hand.betas_std)
            variants[rows[5]] = joints(layer, est.hand_rotmats, shrunk, est.hand_trans)
            rel_e, rel_g = je - je[:, :1], jg - jg[:, :1]
            variants[rows[6]] = rel_g + lowpass(rel_e - rel_g, args.smooth)
            R, c = camera_of(gt)
            je_cam, jg_cam = (je - c) @ R.T, (jg - c) @ R.T
            uv_gt = jg_cam @ gt.K.T
            uv_gt = uv_gt[..., :2] / uv_gt[..., 2:]
            for s, name in zip(sigmas, rows[7:]):
                fitted = fit_2d(je_cam[ok], uv_gt[ok] + rng.normal(0.0, s, uv_gt[ok].shape), gt.K)
                full = je_cam.copy()
                full[ok] = fitted
                variants[name] = full @ R + c  # back to the trajectory frame (rotation-invariant metrics anyway)
            for s, name in zip(pose_sigmas, pose_rows):
                full = je.copy()
                reg = (s / hand.pose_prior) ** 2 if s else 1.0  # [px^2 / rad^2]
                full[ok] = fit_2d_pose(layer, est.hand_rotmats[ok], est.betas, est.hand_trans[ok], R, c,
                                       uv_gt[ok] + rng.normal(0.0, s, uv_gt[ok].shape), gt.K, reg=reg)
                variants[name] = full
            if use_kp:
                kp = load_hand_keypoints(find_hand_keypoints(kp_dir, gt.clip_id))[0].astype(np.float64)
                full = je.copy()
                args_kp = (layer, est.hand_rotmats[ok], est.betas, est.hand_trans[ok], R, c, kp[ok], gt.K)
                full[ok] = fit_2d_pose(*args_kp, reg=(HAND_STAGE_PX / hand.pose_prior) ** 2)
                variants[kp_rows[0]] = full
                full = je.copy()
                full[ok] = fit_2d_pose_robust(*args_kp, reg=(HAND_STAGE_PX / hand.pose_prior) ** 2)
                variants[kp_rows[1]] = full
            for name in ([pose_rows[-1]] + kp_rows[:2] if use_kp else [pose_rows[-1]]):
                full = je.copy()
                full[ok] = je[ok] + lowpass(variants[name][ok] - je[ok], args.smooth)
                variants[name + lp if name != kp_rows[1] else "same, robust" + lp] = full
            for name, jj in variants.items():
                acc[name]["err"].append(M.mpjpe_per_frame(jj[ok], jg[ok], 0))
                acc[name]["pa"].append(M.pa_mpjpe_per_frame(jj[ok], jg[ok]))
    base = 1e3 * np.concatenate(acc[rows[0]]["err"]).mean()
    lines = ["# What the simulated hand error leaves for a refiner (built-in test split)", "",
             f"Generated by `benchmarks/recon_information_bound.py --root {args.root} --seeds "
             f"{' '.join(map(str, args.seeds))} --smooth {args.smooth}`: {len(clips)} test clips, simulated `dexycb` "
             f"estimates (seeds {args.seeds}), frames pooled. Each row corrects one part of the estimate with an "
             "oracle (script docstring); MPJPE root-relative at the wrist, joints of the bundled MANO hand.", "",
             "| estimate | MPJPE [mm] | vs input | PA-MPJPE [mm] |", "|---|---:|---:|---:|"]
    for name in rows:
        e = 1e3 * np.concatenate(acc[name]["err"]).mean()
        pa = 1e3 * np.concatenate(acc[name]["pa"]).mean()
        lines.append(f"| {name} | {e:.2f} | {100 * (e / base - 1):+.1f} % | {pa:.2f} |")
    lines += ["", f"2D fit sigmas: {ESTIMATE_PX} px is the simulated estimate's own mean reprojection error, "
              f"{ENCODER_PX} px the default encoder's first stage (`leaderboards/encoder_keypoints_synth.md`), "
              f"{HAND_STAGE_PX} px both stages' (`leaderboards/hand_keypoints_synth.md`), all three mean 2D errors; "
              "a sigma is the per-axis std of the Gaussian noise, whose mean 2D error is 1.25 sigma (so the "
              "encoder's 1.73 px mean matches sigma 1.38). Shrinkage: "
              f"{len(pop)} train subjects, prior variance {pop_var:.2f} per dim. Run time "
              f"{time.perf_counter() - t0:.0f} s."]
    text = "\n".join(lines) + "\n"
    print(text)
    from dhoi_bench.core.files import atomic_write_bytes
    atomic_write_bytes(args.out, lambda f: f.write(text.encode()))


if __name__ == "__main__":
    main()
