"""Train the offline default visual encoder (`dhoi_bench.core.inputs.default_encoder.DefaultEncoder`) on the built-in renders.

Reproduce the shipped weights `core/assets/default_encoder.pt` (the held-out numbers are in the checkpoint's
`meta` and in `leaderboards/encoder_keypoints_synth.md`; 20 min of training on 2 cores shared with a PPO run)
with:

    .venv/bin/python scripts/train_default_encoder.py --dataset data/synth --out core/assets/default_encoder.pt \
        --clips 96 --frames-per-clip 16 --steps 9000 --batch 16 --crop 128 --seed 0 --threads 2

(the shipped file was written to runs/encoder/ and copied, as its `meta["command"]` says). Measured on the
held-out frames: 3000 steps gave hand keypoints 5.1 px mean, 9000 steps 4.5 px; the previous encoder (heatmaps
only, no offset head, C = 32) was 23 px off.

Data: `DexYCB(dataset, "s0", "train")` clips (evenly spaced `--clips` of them, `--frames-per-clip` evenly spaced
frames each). Targets on the stride-8 grid (`default_encoder.cell_centres`):
- mask: per-cell class fractions of background / hand (seg 255) / object (any other non-zero label), soft-target
  cross-entropy with class weights (1, 4, 2);
- heatmaps: one Gaussian (sigma 6 px) per keypoint (21 `joints_2d`, then the 9 object keypoints projected from
  the GT object pose), binary cross-entropy with positive weight 20;
- offsets: (keypoint - cell centre) / OFFSET_RADIUS, smooth-L1 weighted by a Gaussian of sigma 12 px around the
  keypoint (the cells whose votes `decode_keypoints` reads and where projected estimates land).
Random crops of `--crop` px (offsets multiples of 8; 3 in 4 centred near the hand or the object), brightness /
contrast jitter, Adam with a cosine learning rate.

Held-out evaluation on frames of `DexYCB(dataset, "s0", "test")` (other subjects): mask IoU, and the 2D keypoint
error [px, in the image] of the decoded keypoints against the labels, beside the reprojection error of the
simulated `dexycb` estimates of the same frames (`SimulatedEstimator("dexycb", seed=0)`, the estimates
`reconstruct` refines): hand = its 21 joints projected, object = its 9 keypoints posed by the estimated pose and
projected. Written to the checkpoint's `meta` and to `--table` (markdown).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from dhoi_bench.core.data.dexycb import DexYCB
from dhoi_bench.core.inputs.default_encoder import (MASK_CLASSES, NUM_HAND_KEYPOINTS, NUM_KEYPOINTS, OFFSET_RADIUS,
                                                    STRIDE, DefaultEncoder, DefaultEncoderNet, cell_centres,
                                                    decode_keypoints)
from dhoi_bench.core.inputs.features import state_dict_hash
from dhoi_bench.core.trajectory import atomic_write_bytes

SIGMA_PX = 6.0
OFFSET_SIGMA_PX = 12.0
CLASS_WEIGHTS = (1.0, 4.0, 2.0)


def seg_classes(seg: np.ndarray) -> np.ndarray:
    """(H, W) seg (0 background, 255 hand, ycb id object) -> (H, W) int64 class of `MASK_CLASSES`."""
    return np.where(seg == 255, 1, np.where(seg > 0, 2, 0)).astype(np.int64)


def project(K: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) [m] -> pixels (..., 2) through intrinsics K (3, 3)."""
    q = p @ K.T
    return q[..., :2] / q[..., 2:]


def object_keypoints_2d(traj) -> np.ndarray:
    """(F, 9, 2) [px]: the object keypoints of a camera-frame trajectory projected through its K."""
    from dhoi_bench.core.world.objects import keypoints, load_object
    kp = keypoints(load_object(traj.object_name))
    return project(traj.K, np.einsum("fij,kj->fki", traj.obj_rotmat, kp) + traj.obj_trans[:, None])


def hand_joints(traj) -> np.ndarray:
    """(F, 21, 3) [m] camera-frame joints of a trajectory's hand (bundled MANO layer)."""
    from dhoi_bench.core.hand.mano import ManoLayer, load_mano
    layer = ManoLayer(load_mano(None, side=traj.side)).double()
    with torch.no_grad():
        out = layer.forward_rotmats(torch.as_tensor(traj.hand_rotmats), torch.as_tensor(traj.betas),
                                    torch.as_tensor(traj.hand_trans))
    return out.joints.double().numpy()


def load_frames(ds: DexYCB, clips: int, frames_per_clip: int, estimates: bool = False):
    """images (N, H, W, 3) uint8, classes (N, H, W) int64, keypoints (N, 30, 2) [px]; with `estimates` also the
    simulated estimate's projected keypoints (N, 30, 2)."""
    from dhoi_bench.core.inputs.estimators import SimulatedEstimator
    est = SimulatedEstimator("dexycb", seed=0) if estimates else None
    ids = np.unique(np.linspace(0, len(ds) - 1, min(clips, len(ds))).round().astype(int))
    imgs, cls, kps, ests = [], [], [], []
    for ci in ids:
        clip = ds[int(ci)]
        okp = object_keypoints_2d(clip.trajectory)
        if est is not None:
            e = est.estimate(clip)
            e_kp = np.concatenate([project(clip.trajectory.K, hand_joints(e)), object_keypoints_2d(e)], 1)
        for f in np.unique(np.linspace(0, clip.num_frames - 1, frames_per_clip).round().astype(int)):
            imgs.append(clip.frame(int(f)))
            cls.append(seg_classes(clip.seg(int(f))))
            kps.append(np.concatenate([clip.joints_2d[f], okp[f]]))
            if est is not None:
                ests.append(e_kp[f])
    out = (np.stack(imgs), np.stack(cls), np.stack(kps).astype(np.float32))
    return out + (np.stack(ests).astype(np.float32),) if estimates else out


def targets(cls: torch.Tensor, kp: torch.Tensor, h: int, w: int):
    """cls (B, 8h, 8w), kp (B, K, 2) px in the crop -> mask fractions (B, 3, h, w), heatmaps (B, K, h, w),
    offsets (B, 2K, h, w), offset weights (B, K, h, w)."""
    onehot = F.one_hot(cls, len(MASK_CLASSES)).permute(0, 3, 1, 2).float()
    frac = F.avg_pool2d(onehot, STRIDE)
    ys, xs = cell_centres(h, w)
    dx = kp[..., 0, None, None] - xs[None, None, None, :]  # (B, K, 1, w)
    dy = kp[..., 1, None, None] - ys[None, None, :, None]  # (B, K, h, 1)
    d2 = dx ** 2 + dy ** 2
    hm = torch.exp(-d2 / (2 * SIGMA_PX ** 2))
    off = torch.stack([dx.expand_as(d2), dy.expand_as(d2)], 2).flatten(1, 2) / OFFSET_RADIUS
    return frac, hm, off, torch.exp(-d2 / (2 * OFFSET_SIGMA_PX ** 2))


def sample_batch(rng: np.random.Generator, imgs, cls, kps, batch: int, crop: int):
    N, H, W = cls.shape
    bi = rng.integers(0, N, batch)
    x, c, k = [], [], []
    for b in bi:
        r = rng.random()
        target = 1 if r < 0.5 else 2 if r < 0.75 else 0
        if target and (cls[b] == target).any():
            yy, xx = np.nonzero(cls[b] == target)
            cy, cx = yy.mean() + rng.normal(0, crop / 6), xx.mean() + rng.normal(0, crop / 6)
        else:
            cy, cx = rng.uniform(0, H), rng.uniform(0, W)
        y0 = int(np.clip(cy - crop / 2, 0, H - crop)) // STRIDE * STRIDE
        x0 = int(np.clip(cx - crop / 2, 0, W - crop)) // STRIDE * STRIDE
        x.append(imgs[b, y0:y0 + crop, x0:x0 + crop])
        c.append(cls[b, y0:y0 + crop, x0:x0 + crop])
        k.append(kps[b] - np.array([x0, y0], dtype=np.float32))
    x = torch.from_numpy(np.stack(x)).permute(0, 3, 1, 2).float() / 255.0
    if rng.random() < 0.5:  # brightness / contrast jitter
        x = (x * float(rng.uniform(0.8, 1.2)) + float(rng.uniform(-0.08, 0.08))).clamp(0, 1)
    return x, torch.from_numpy(np.stack(c)), torch.from_numpy(np.stack(k))


def mask_iou(logits: torch.Tensor, cls: np.ndarray) -> dict[str, float]:
    """Pooled IoU per class (hand, object) of the upsampled mask-head argmax against the full-res classes."""
    H, W = cls.shape[1:]
    pred = F.interpolate(logits, scale_factor=STRIDE, mode="bilinear", align_corners=False)[..., :H, :W]
    pred = pred.argmax(1).numpy()
    out = {}
    for k, name in ((1, "hand"), (2, "object")):
        inter = np.logical_and(pred == k, cls == k).sum()
        union = np.logical_or(pred == k, cls == k).sum()
        out[f"{name}_iou"] = float(inter / max(union, 1))
    return out


PARTS = (("hand", slice(0, NUM_HAND_KEYPOINTS)), ("object centre", slice(NUM_KEYPOINTS - 1, None)),
         ("object box corners", slice(NUM_HAND_KEYPOINTS, NUM_KEYPOINTS - 1)))


def keypoint_report(pred: np.ndarray, est: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Mean / median 2D error [px] of the encoder's and the estimate's keypoints, per part of `PARTS`: the 21
    hand keypoints, the object's centre, and its 8 bounding-box corners (which no image fixes for a rotationally
    symmetric object: a turn about its axis moves the corners and leaves the image unchanged)."""
    out = {}
    for who, p in (("encoder", pred), ("estimate", est)):
        e = np.linalg.norm(p - gt, axis=-1)
        for part, sl in PARTS:
            key = part.replace(" ", "_")
            out[f"{who}_{key}_px_mean"] = float(e[:, sl].mean())
            out[f"{who}_{key}_px_median"] = float(np.median(e[:, sl]))
    return out


def write_table(path: Path, meta: dict) -> None:
    rows = ["| keypoints | encoder mean / median [px] | estimate reprojection mean / median [px] |",
            "|---|---|---|"]
    for part, _ in PARTS:
        k = part.replace(" ", "_")
        rows.append(f"| {part} | {meta[f'encoder_{k}_px_mean']:.2f} / {meta[f'encoder_{k}_px_median']:.2f} | "
                    f"{meta[f'estimate_{k}_px_mean']:.2f} / {meta[f'estimate_{k}_px_median']:.2f} |")
    text = "\n".join([
        "# Default encoder: 2D keypoints on held-out clips (built-in data)", "",
        f"Generated by `{meta['command']}`. {meta['heldout_frames']} frames of the s0 test split (subjects the "
        f"encoder never saw), {meta['image_size']} px images. Encoder: `decode_keypoints` of the shipped "
        "`default_encoder.pt`; estimate: the simulated `dexycb` estimates (seed 0) that `reconstruct` refines, "
        "their 21 joints and 9 object keypoints projected. Errors in image pixels against the GT labels. The "
        "object's box corners are not image features: for the rotationally symmetric objects (cans, bowl, mug "
        "body) a turn about the axis moves them without changing the image, so only the centre is comparable.",
        "", *rows, "",
        f"Mask IoU: hand {meta['hand_iou']:.3f}, object {meta['object_iou']:.3f}. Training {meta['train_seconds']:.0f} s "
        f"on {meta['train_frames']} frames.", ""])
    atomic_write_bytes(path, lambda f: f.write(text.encode()))


def evaluate(enc: DefaultEncoder, imgs: np.ndarray, cls: np.ndarray, kps: np.ndarray, est: np.ndarray) -> dict:
    """Held-out mask IoU and keypoint report of `enc` (module docstring)."""
    _, hm, off, mask_logit = enc.predict(imgs)
    return {**mask_iou(mask_logit, cls), **keypoint_report(decode_keypoints(hm, off).numpy(), est, kps)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", type=Path, default=Path("data/synth"))
    p.add_argument("--out", type=Path, default=Path("core/assets/default_encoder.pt"))
    p.add_argument("--table", type=Path, default=Path("leaderboards/encoder_keypoints_synth.md"))
    p.add_argument("--clips", type=int, default=96)
    p.add_argument("--frames-per-clip", type=int, default=16)
    p.add_argument("--eval-clips", type=int, default=16)
    p.add_argument("--steps", type=int, default=9000)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--crop", type=int, default=128)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--dim", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--evaluate-only", action="store_true",
                   help="re-run the held-out evaluation of the weights at --out (no training) and rewrite their "
                        "meta and --table")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    t0 = time.time()
    if a.evaluate_only:
        return reevaluate(a)
    imgs, cls, kps = load_frames(DexYCB(a.dataset, "s0", "train"), a.clips, a.frames_per_clip)
    ev_imgs, ev_cls, ev_kps, ev_est = load_frames(DexYCB(a.dataset, "s0", "test"), a.eval_clips, 6, estimates=True)
    print(f"loaded {len(imgs)} train / {len(ev_imgs)} held-out frames in {time.time() - t0:.0f} s", flush=True)

    net = DefaultEncoderNet(a.dim)
    opt = torch.optim.Adam(net.parameters(), lr=a.lr)
    weights = torch.tensor(CLASS_WEIGHTS)
    t1 = time.time()
    for step in range(a.steps):
        lr = a.lr * 0.5 * (1 + math.cos(math.pi * step / a.steps)) * min(1.0, (step + 1) / 100)
        for g in opt.param_groups:
            g["lr"] = lr
        x, c, k = sample_batch(rng, imgs, cls, kps, a.batch, a.crop)
        _, hm_logit, off, mask_logit = net(x)
        frac, hm, off_t, off_w = targets(c, k, *mask_logit.shape[-2:])
        ce = -(frac * F.log_softmax(mask_logit, 1) * weights.view(1, -1, 1, 1)).sum(1).mean()
        bce = F.binary_cross_entropy_with_logits(hm_logit, hm, pos_weight=torch.tensor(20.0))
        ow = off_w.repeat_interleave(2, 1)
        l1 = (F.smooth_l1_loss(off, off_t, reduction="none", beta=0.1) * ow).sum() / ow.sum().clamp(min=1e-6)
        loss = ce + bce + l1
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 200 == 0 or step == a.steps - 1:
            print(f"step {step:5d} loss {loss.item():.4f} (mask {ce.item():.4f}, heatmap {bce.item():.4f}, "
                  f"offset {l1.item():.4f}) {time.time() - t1:.0f} s", flush=True)
    train_s = time.time() - t1
    report = evaluate(DefaultEncoder(net=net), ev_imgs, ev_cls, ev_kps, ev_est)
    print("held-out: " + ", ".join(f"{k} {v:.3f}" for k, v in report.items()) + f"; training {train_s:.0f} s",
          flush=True)
    state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    meta = {"command": " ".join(["python scripts/train_default_encoder.py"]
                                + (argv if argv is not None else sys.argv[1:])),
            "train_frames": int(len(imgs)), "heldout_frames": int(len(ev_imgs)), "train_seconds": float(train_s),
            "image_size": f"{ev_imgs.shape[2]} x {ev_imgs.shape[1]}", "weights_hash": state_dict_hash(state),
            **report}
    atomic_write_bytes(a.out, lambda f: torch.save({"state_dict": state, "dim": a.dim, "meta": meta}, f))
    print(f"wrote {a.out} ({a.out.stat().st_size / 1e6:.2f} MB)")
    if a.table:
        write_table(a.table, meta)
        print(f"wrote {a.table}")
    return 0


def reevaluate(a: argparse.Namespace) -> int:
    """`--evaluate-only`: the held-out report of the weights at `a.out`, written into their meta and `a.table`."""
    enc = DefaultEncoder(a.out)
    ckpt = torch.load(a.out, map_location="cpu", weights_only=True)
    kept = {k: v for k, v in ckpt["meta"].items() if not k.startswith(("encoder_", "estimate_"))}
    meta = {**kept, **evaluate(enc, *load_frames(DexYCB(a.dataset, "s0", "test"), a.eval_clips, 6,
                                                         estimates=True)[0:4])}
    atomic_write_bytes(a.out, lambda f: torch.save({**ckpt, "meta": meta}, f))
    print("held-out: " + ", ".join(f"{k} {v:.3f}" for k, v in meta.items() if isinstance(v, float)))
    if a.table:
        write_table(a.table, meta)
        print(f"wrote {a.table}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
