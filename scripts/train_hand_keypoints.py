"""Train the default encoder's hand-crop keypoint stage (`dhoi_bench.core.inputs.hand_keypoints`) on the built-in renders.

Reproduce the shipped weights `core/assets/hand_keypoints.pt` (held-out numbers in the checkpoint's `meta` and in
`leaderboards/encoder_keypoints_synth.md`) with:

    .venv/bin/python scripts/train_hand_keypoints.py --dataset data/synth --out core/assets/hand_keypoints.pt

Data: `DexYCB(dataset, "s0", "train")` clips (evenly spaced `--clips`, `--frames-per-clip` evenly spaced frames
each). Each frame keeps a (CROP + 2 `JITTER_MAX`) px window around the centroid of its 21 labelled 2D joints; a
training sample is the CROP x CROP sub-window whose centre is that centroid moved by a clipped Gaussian of
`--jitter` px per axis (the first stage's hand-centre error, measured in the report, is what it stands in for),
with brightness / contrast jitter. Loss per keypoint: the L1 pixel error of `decode_soft_argmax` plus 0.5 x the
cross-entropy of the softmax against a Gaussian (sigma 2 px) around the label. Adam, cosine learning rate.

Held-out evaluation on frames of `DexYCB(dataset, "s0", "test")` (subjects never seen in training): the crop is
centred on the first stage's hand (mean of the shipped `DefaultEncoder`'s 21 decoded hand keypoints), so the
measured error is the whole image-only pipeline's; beside it the first stage alone and the reprojection of the
simulated `dexycb` estimates of the same frames.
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from train_default_encoder import load_frames  # noqa: E402 - sibling script

from dhoi_bench.core.data.dexycb import DexYCB  # noqa: E402
from dhoi_bench.core.inputs.default_encoder import NUM_HAND_KEYPOINTS, DefaultEncoder  # noqa: E402
from dhoi_bench.core.inputs.features import state_dict_hash  # noqa: E402
from dhoi_bench.core.inputs.hand_keypoints import (CROP, MAP_STRIDE, HandKeypointNet, HandKeypointStage,  # noqa: E402
                                                   crop_windows, decode_soft_argmax)
from dhoi_bench.core.trajectory import atomic_write_bytes  # noqa: E402

JITTER_MAX = 24  # [px]
TARGET_SIGMA_PX = 2.0


def hand_windows(imgs: np.ndarray, kps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Full frames (N, H, W, 3), hand labels (N, 21, 2) -> windows (N, CROP + 2 JITTER_MAX, same, 3) around
    the label centroid, labels in window pixels (N, 21, 2)."""
    crops, origins = crop_windows(imgs, kps.mean(1), CROP + 2 * JITTER_MAX)
    return crops, (kps - origins[:, None]).astype(np.float32)


def sample_batch(rng: np.random.Generator, wins: np.ndarray, kps: np.ndarray, batch: int, jitter: float):
    """-> crops (B, 3, CROP, CROP) in [0, 1], labels in crop pixels (B, 21, 2)."""
    bi = rng.integers(0, len(wins), batch)
    d = np.clip(np.round(rng.normal(0, jitter, (batch, 2))), -JITTER_MAX, JITTER_MAX).astype(np.int64)
    o = JITTER_MAX + d  # (B, 2) x, y origin of the crop in the window
    ys = o[:, 1, None] + np.arange(CROP)
    xs = o[:, 0, None] + np.arange(CROP)
    x = wins[bi[:, None, None], ys[:, :, None], xs[:, None, :]]
    x = torch.from_numpy(x).permute(0, 3, 1, 2).float() / 255.0
    gain = torch.from_numpy(rng.uniform(0.8, 1.2, (batch, 1, 1, 1))).float()
    bias = torch.from_numpy(rng.uniform(-0.08, 0.08, (batch, 1, 1, 1))).float()
    x = (x * gain + bias).clamp(0, 1)
    return x, torch.from_numpy(kps[bi] - o[:, None].astype(np.float32))


def loss_terms(logits: torch.Tensor, kp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """logits (B, K, s, s), labels (B, K, 2) [crop px] -> (mean L1 px error, mean cross-entropy against the
    normalised Gaussian target)."""
    B, K, h, w = logits.shape
    l1 = (decode_soft_argmax(logits) - kp).abs().sum(-1).mean()
    ys = torch.arange(h, dtype=torch.float32) * MAP_STRIDE + (MAP_STRIDE - 1) / 2
    xs = torch.arange(w, dtype=torch.float32) * MAP_STRIDE + (MAP_STRIDE - 1) / 2
    d2 = (kp[..., 0, None, None] - xs) ** 2 + (kp[..., 1, None, None] - ys[:, None]) ** 2
    target = torch.softmax((-d2 / (2 * TARGET_SIGMA_PX ** 2)).flatten(2), -1)
    ce = -(target * F.log_softmax(logits.flatten(2), -1)).sum(-1).mean()
    return l1, ce


def evaluate(stage: HandKeypointStage, imgs: np.ndarray, kps: np.ndarray, est: np.ndarray) -> dict[str, float]:
    """Held-out hand keypoint errors [px]: the two-stage pipeline, the first stage alone, the estimate."""
    first = DefaultEncoder().keypoints(imgs).numpy()[:, :NUM_HAND_KEYPOINTS]
    second = stage.keypoints(imgs, first.mean(1)).numpy()
    gt = kps[:, :NUM_HAND_KEYPOINTS]
    out = {"first_stage_centre_px_mean": float(np.linalg.norm(first.mean(1) - gt.mean(1), axis=-1).mean())}
    for who, p in (("encoder", second), ("first_stage", first), ("estimate", est[:, :NUM_HAND_KEYPOINTS])):
        e = np.linalg.norm(p - gt, axis=-1)
        out[f"{who}_hand_px_mean"] = float(e.mean())
        out[f"{who}_hand_px_median"] = float(np.median(e))
    return out


def write_table(path: Path, meta: dict) -> None:
    rows = ["| hand keypoints (21) | mean [px] | median [px] |", "|---|---:|---:|"]
    for who, name in (("encoder", "default encoder, both stages (the shipped pipeline)"),
                      ("first_stage", "first stage alone (stride-8 `DefaultEncoderNet`)"),
                      ("estimate", "simulated `dexycb` estimate, reprojected (WiLoR-calibrated)")):
        rows.append(f"| {name} | {meta[f'{who}_hand_px_mean']:.2f} | {meta[f'{who}_hand_px_median']:.2f} |")
    text = "\n".join([
        "# Default encoder's hand keypoints on held-out clips (built-in data)", "",
        f"Generated by `{meta['command']}` (the table rewritten by `--evaluate-only`). {meta['heldout_frames']} "
        "frames of the s0 test split (subjects neither stage saw in training), 320 x 240 px. The hand-crop stage "
        f"reads a {CROP} px crop centred on the first stage's hand (mean of its 21 decoded keypoints, "
        f"{meta['first_stage_centre_px_mean']:.2f} px off on average). Errors in image pixels against the GT labels.",
        "", *rows, "",
        f"Training {meta['train_seconds']:.0f} s on {meta['train_frames']} frames (2 CPU threads).", ""])
    atomic_write_bytes(path, lambda f: f.write(text.encode()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", type=Path, default=Path("data/synth"))
    p.add_argument("--out", type=Path, default=Path("core/assets/hand_keypoints.pt"))
    p.add_argument("--table", type=Path, default=Path("leaderboards/hand_keypoints_synth.md"))
    p.add_argument("--clips", type=int, default=240)
    p.add_argument("--frames-per-clip", type=int, default=12)
    p.add_argument("--eval-clips", type=int, default=16)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--jitter", type=float, default=4.0, help="crop-centre jitter [px per axis]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--evaluate-only", action="store_true",
                   help="re-run the held-out evaluation of the weights at --out (no training); rewrite --table")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    t0 = time.time()
    if a.evaluate_only:
        stage = HandKeypointStage(a.out)
        ev_imgs, _, ev_kps, ev_est = load_frames(DexYCB(a.dataset, "s0", "test"), a.eval_clips, 6, estimates=True)
        write_table(a.table, {**stage.meta, **evaluate(stage, ev_imgs, ev_kps, ev_est)})
        print(f"wrote {a.table}")
        return 0
    imgs, _, kps = load_frames(DexYCB(a.dataset, "s0", "train"), a.clips, a.frames_per_clip)
    wins, wkps = hand_windows(imgs, kps[:, :NUM_HAND_KEYPOINTS])
    del imgs
    ev_imgs, _, ev_kps, ev_est = load_frames(DexYCB(a.dataset, "s0", "test"), a.eval_clips, 6, estimates=True)
    print(f"loaded {len(wins)} train / {len(ev_imgs)} held-out frames in {time.time() - t0:.0f} s", flush=True)

    net = HandKeypointNet()
    opt = torch.optim.Adam(net.parameters(), lr=a.lr)
    t1 = time.time()
    for step in range(a.steps):
        lr = a.lr * 0.5 * (1 + math.cos(math.pi * step / a.steps)) * min(1.0, (step + 1) / 100)
        for g in opt.param_groups:
            g["lr"] = lr
        x, k = sample_batch(rng, wins, wkps, a.batch, a.jitter)
        l1, ce = loss_terms(net(x), k)
        loss = l1 + 0.5 * ce
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 200 == 0 or step == a.steps - 1:
            print(f"step {step:5d} L1 {l1.item():.3f} px, CE {ce.item():.3f}, {time.time() - t1:.0f} s", flush=True)
    train_s = time.time() - t1
    report = evaluate(HandKeypointStage(net=net), ev_imgs, ev_kps, ev_est)
    print("held-out: " + ", ".join(f"{k} {v:.3f}" for k, v in report.items()) + f"; training {train_s:.0f} s",
          flush=True)
    state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    meta = {"command": " ".join(["python scripts/train_hand_keypoints.py"]
                                + (argv if argv is not None else sys.argv[1:])),
            "train_frames": int(len(wins)), "heldout_frames": int(len(ev_imgs)), "train_seconds": float(train_s),
            "weights_hash": state_dict_hash(state), **report}
    atomic_write_bytes(a.out, lambda f: torch.save({"state_dict": state, "meta": meta}, f))
    print(f"wrote {a.out} ({a.out.stat().st_size / 1e6:.2f} MB)")
    if a.table:
        write_table(a.table, meta)
        print(f"wrote {a.table}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
