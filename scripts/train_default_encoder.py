"""Train the offline default visual encoder (`dhoi_bench.core.inputs.features.DefaultEncoder`) on the built-in renders.

Reproduce the shipped weights `core/assets/default_encoder.pt` (about 2 min of training + 20 s of loading on 2 shared CPU cores; held-out hand IoU 0.80,
object IoU 0.83, on the data of the opposed-thumb grasps) with:

    .venv/bin/python scripts/train_default_encoder.py --dataset data/synth --out core/assets/default_encoder.pt \
        --clips 48 --frames-per-clip 12 --steps 600 --batch 16 --crop 80 --seed 0 --threads 2

Data: `DexYCB(dataset, "s0", "train")` clips (evenly spaced `--clips` of them, `--frames-per-clip` evenly spaced
frames each). Targets on the stride-8 grid (cell (i, j) centred at pixel (8 j + 3.5, 8 i + 3.5)):
- mask: per-cell class fractions of background / hand (seg 255) / object (any other non-zero label), trained
  with soft-target cross-entropy, class weights (1, 4, 2);
- heatmaps: one Gaussian (sigma = 6 px) per `joints_2d` keypoint, trained with binary cross-entropy.
Training uses random crops of `--crop` px (offsets multiples of 8, half of them centred near the hand), Adam with
a cosine learning rate. Evaluation: hand / object IoU of the mask head (argmax of the bilinearly upsampled
logits) against the full-resolution seg on frames of `DexYCB(dataset, "s0", "test")` (held-out sequences),
stored in the checkpoint's `meta`.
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
from dhoi_bench.core.inputs.features import DefaultEncoder, DefaultEncoderNet, MASK_CLASSES, state_dict_hash

STRIDE = 8
SIGMA_PX = 6.0
CLASS_WEIGHTS = (1.0, 4.0, 2.0)


def seg_classes(seg: np.ndarray) -> np.ndarray:
    """(H, W) seg (0 background, 255 hand, ycb id object) -> (H, W) int64 class of `MASK_CLASSES`."""
    return np.where(seg == 255, 1, np.where(seg > 0, 2, 0)).astype(np.int64)


def load_frames(ds: DexYCB, clips: int, frames_per_clip: int):
    """(images (N, H, W, 3) uint8, classes (N, H, W) int64, joints_2d (N, 21, 2) [px])."""
    ids = np.unique(np.linspace(0, len(ds) - 1, min(clips, len(ds))).round().astype(int))
    imgs, cls, j2d = [], [], []
    for ci in ids:
        clip = ds[int(ci)]
        for f in np.unique(np.linspace(0, clip.num_frames - 1, frames_per_clip).round().astype(int)):
            imgs.append(clip.frame(int(f)))
            cls.append(seg_classes(clip.seg(int(f))))
            j2d.append(clip.joints_2d[f])
    return np.stack(imgs), np.stack(cls), np.stack(j2d).astype(np.float32)


def targets(cls: torch.Tensor, j2d: torch.Tensor, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """cls (B, 8h, 8w), j2d (B, 21, 2) px in the crop -> (mask fractions (B, 3, h, w), heatmaps (B, 21, h, w))."""
    onehot = F.one_hot(cls, len(MASK_CLASSES)).permute(0, 3, 1, 2).float()
    frac = F.avg_pool2d(onehot, STRIDE)
    ys = torch.arange(h, dtype=torch.float32) * STRIDE + (STRIDE - 1) / 2
    xs = torch.arange(w, dtype=torch.float32) * STRIDE + (STRIDE - 1) / 2
    dx = xs[None, None, None, :] - j2d[..., 0, None, None]
    dy = ys[None, None, :, None] - j2d[..., 1, None, None]
    hm = torch.exp(-(dx ** 2 + dy ** 2) / (2 * SIGMA_PX ** 2))
    return frac, hm


def sample_batch(rng: np.random.Generator, imgs, cls, j2d, batch: int, crop: int):
    N, H, W = cls.shape
    bi = rng.integers(0, N, batch)
    x, c, k = [], [], []
    for b in bi:
        if rng.random() < 0.5 and (cls[b] == 1).any():
            yy, xx = np.nonzero(cls[b] == 1)
            cy, cx = yy.mean() + rng.normal(0, crop / 4), xx.mean() + rng.normal(0, crop / 4)
        else:
            cy, cx = rng.uniform(0, H), rng.uniform(0, W)
        y0 = int(np.clip(cy - crop / 2, 0, H - crop)) // STRIDE * STRIDE
        x0 = int(np.clip(cx - crop / 2, 0, W - crop)) // STRIDE * STRIDE
        x.append(imgs[b, y0:y0 + crop, x0:x0 + crop])
        c.append(cls[b, y0:y0 + crop, x0:x0 + crop])
        k.append(j2d[b] - np.array([x0, y0], dtype=np.float32))
    x = torch.from_numpy(np.stack(x)).permute(0, 3, 1, 2).float() / 255.0
    if rng.random() < 0.5:  # brightness / contrast jitter
        x = (x * float(rng.uniform(0.8, 1.2)) + float(rng.uniform(-0.08, 0.08))).clamp(0, 1)
    return x, torch.from_numpy(np.stack(c)), torch.from_numpy(np.stack(k))


def mask_iou(encoder: DefaultEncoder, imgs: np.ndarray, cls: np.ndarray) -> dict[str, float]:
    """Pooled IoU per class (hand, object) of the upsampled mask-head argmax against the full-res classes."""
    _, _, logits = encoder.predict(imgs)
    H, W = cls.shape[1:]
    up = F.interpolate(logits, scale_factor=STRIDE, mode="bilinear", align_corners=False)[..., :H, :W]
    pred = up.argmax(1).numpy()
    out = {}
    for k, name in ((1, "hand"), (2, "object")):
        inter = np.logical_and(pred == k, cls == k).sum()
        union = np.logical_or(pred == k, cls == k).sum()
        out[f"{name}_iou"] = float(inter / max(union, 1))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", type=Path, default=Path("data/synth"))
    p.add_argument("--out", type=Path, default=Path("core/assets/default_encoder.pt"))
    p.add_argument("--clips", type=int, default=48)
    p.add_argument("--frames-per-clip", type=int, default=12)
    p.add_argument("--eval-clips", type=int, default=12)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--crop", type=int, default=80)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--dim", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    t0 = time.time()
    imgs, cls, j2d = load_frames(DexYCB(a.dataset, "s0", "train"), a.clips, a.frames_per_clip)
    ev_imgs, ev_cls, _ = load_frames(DexYCB(a.dataset, "s0", "test"), a.eval_clips, 4)
    print(f"loaded {len(imgs)} train / {len(ev_imgs)} held-out frames in {time.time() - t0:.0f} s", flush=True)

    net = DefaultEncoderNet(a.dim)
    opt = torch.optim.Adam(net.parameters(), lr=a.lr)
    weights = torch.tensor(CLASS_WEIGHTS)
    t1 = time.time()
    for step in range(a.steps):
        lr = a.lr * 0.5 * (1 + math.cos(math.pi * step / a.steps)) * min(1.0, (step + 1) / 50)
        for g in opt.param_groups:
            g["lr"] = lr
        x, c, k = sample_batch(rng, imgs, cls, j2d, a.batch, a.crop)
        _, hm_logit, mask_logit = net(x)
        frac, hm = targets(c, k, *mask_logit.shape[-2:])
        ce = -(frac * F.log_softmax(mask_logit, 1) * weights.view(1, -1, 1, 1)).sum(1).mean()
        bce = F.binary_cross_entropy_with_logits(hm_logit, hm, pos_weight=torch.tensor(20.0))
        loss = ce + bce
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 100 == 0 or step == a.steps - 1:
            print(f"step {step:4d} loss {loss.item():.4f} (mask {ce.item():.4f}, heatmap {bce.item():.4f}) "
                  f"{time.time() - t1:.0f} s", flush=True)
    train_s = time.time() - t1
    enc = DefaultEncoder(net=net)
    ious = mask_iou(enc, ev_imgs, ev_cls)
    print(f"held-out mask IoU: {ious}; training {train_s:.0f} s", flush=True)
    state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    meta = {"command": " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])),
            "train_frames": int(len(imgs)), "heldout_frames": int(len(ev_imgs)), "train_seconds": float(train_s),
            "weights_hash": state_dict_hash(state), **ious}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": state, "dim": a.dim, "meta": meta}, a.out)
    print(f"wrote {a.out} ({a.out.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
