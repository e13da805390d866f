"""The default encoder's second stage: 2D hand keypoints from a full-resolution crop around the hand.

Glossary: N images, H x W image size [px], S = `CROP` px square crop, s = S / 2 the stride-2 map side, Kh = 21 hand
keypoints (the common 21-joint order of `joints_2d`).

The stride-8 `DefaultEncoderNet` sees a 40 px hand as about 5 x 5 cells, too coarse to place finger joints that
lie 4-10 px apart. Like the hand-crop stage of monocular hand estimators, this stage crops an S x S window of
the original pixels (no resampling) centred on the first stage's hand (the mean of its 21 decoded hand keypoints),
and `HandKeypointNet`, a small U-Net (stride 8 for context, back to stride 2 with skip connections), predicts one
heatmap per keypoint on the stride-2 grid of the crop. `decode_soft_argmax` reads each keypoint as the
softmax-weighted mean of the cell centres (integral regression), which is trained directly on the pixel error.
Trained by `scripts/train_hand_keypoints.py`, weights `core/assets/hand_keypoints.pt`.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError
from dhoi_bench.core.inputs.features import IMAGENET_MEAN, IMAGENET_STD, _load_weights, _strict_check, state_dict_hash

__all__ = ["CROP", "HAND_KEYPOINTS_PATH", "HandKeypointNet", "HandKeypointStage", "crop_windows",
           "decode_soft_argmax"]

CROP = 96  # [px] crop side, in original image pixels
MAP_STRIDE = 2
HAND_KEYPOINTS_PATH = Path(__file__).resolve().parents[1] / "assets" / "hand_keypoints.pt"


def crop_windows(images: np.ndarray, centres: np.ndarray, size: int = CROP) -> tuple[np.ndarray, np.ndarray]:
    """uint8 images (N, H, W, 3), centres (N, 2) [px] -> crops (N, size, size, 3), origins (N, 2) [px].

    The crop's top-left pixel is round(centre - size / 2); pixels outside the image repeat the nearest edge
    pixel. A point p [px] of the image is at p - origin in its crop."""
    images, centres = np.asarray(images), np.asarray(centres, dtype=np.float64)
    if images.ndim != 4 or images.shape[-1] != 3 or centres.shape != (images.shape[0], 2):
        raise ShapeError(f"crop_windows: images {images.shape} and centres {centres.shape}; expected (N, H, W, 3) "
                         "and (N, 2)")
    N, H, W, _ = images.shape
    origins = np.round(centres - size / 2).astype(np.int64)
    ys = np.clip(origins[:, 1, None] + np.arange(size), 0, H - 1)  # (N, size)
    xs = np.clip(origins[:, 0, None] + np.arange(size), 0, W - 1)
    crops = images[np.arange(N)[:, None, None], ys[:, :, None], xs[:, None, :]]
    return crops, origins.astype(np.float32)


def decode_soft_argmax(logits: torch.Tensor) -> torch.Tensor:
    """heatmap logits (N, K, s, s) on the stride-2 grid -> (N, K, 2) [px] in the crop: the softmax-weighted
    mean of the cell centres (cell (i, j) covers pixels 2 j .. 2 j + 1, so its centre is at 2 j + 0.5)."""
    N, K, h, w = logits.shape
    p = logits.flatten(2).softmax(-1).view(N, K, h, w)
    ys = torch.arange(h, dtype=logits.dtype) * MAP_STRIDE + (MAP_STRIDE - 1) / 2
    xs = torch.arange(w, dtype=logits.dtype) * MAP_STRIDE + (MAP_STRIDE - 1) / 2
    return torch.stack([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], -1)


def _conv(c_in: int, c_out: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=stride, padding=dilation, dilation=dilation),
                         nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class HandKeypointNet(nn.Module):
    """crop (N, 3, S, S) in [0, 1] -> heatmap logits (N, 21, S / 2, S / 2).

    Down: stride 1 (24 ch), 2 (32), 4 (64), 8 (128, dilations 1, 2, 4: receptive field about 150 px, the whole
    crop); up: bilinear x2 with the stride-4 skip (64 ch), x2 with the stride-2 skip (48 ch), 1x1 heatmap head."""

    def __init__(self, keypoints: int = 21) -> None:
        super().__init__()
        self.s1 = _conv(3, 24)
        self.s2 = nn.Sequential(_conv(24, 32, 2), _conv(32, 32))
        self.s4 = nn.Sequential(_conv(32, 64, 2), _conv(64, 64))
        self.s8 = nn.Sequential(_conv(64, 128, 2), _conv(128, 128), _conv(128, 128, dilation=2),
                                _conv(128, 128, dilation=4))
        self.up4 = _conv(128 + 64, 64)
        self.up2 = _conv(64 + 32, 48)
        self.head = nn.Conv2d(48, keypoints, 1)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f2 = self.s2(self.s1((x - self.mean) / self.std))
        f4 = self.s4(f2)
        f8 = self.s8(f4)
        u4 = self.up4(torch.cat([F.interpolate(f8, size=f4.shape[-2:], mode="bilinear", align_corners=False),
                                 f4], 1))
        u2 = self.up2(torch.cat([F.interpolate(u4, size=f2.shape[-2:], mode="bilinear", align_corners=False),
                                 f2], 1))
        return self.head(u2)


class HandKeypointStage:
    """The shipped `HandKeypointNet` weights (or `path`, or an in-memory `net`), frozen, in eval mode.

    `keypoints(images, centres)` -> (N, 21, 2) [px, image coordinates] from crops centred at `centres`."""

    def __init__(self, path: str | os.PathLike | None = None, net: HandKeypointNet | None = None,
                 batch_size: int = 32) -> None:
        if net is None:
            path = Path(path) if path is not None else HAND_KEYPOINTS_PATH
            if not path.is_file():
                raise MissingFileError(f"hand keypoint weights not found: {path}; rebuild them with "
                                       "`python scripts/train_hand_keypoints.py` (see its docstring)")
            ckpt = _load_weights(path, "hand-keypoint checkpoint")
            if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
                raise FormatError(f"{path}: expected a dict with 'state_dict' (and 'meta')")
            net = HandKeypointNet()
            net.load_state_dict(_strict_check(net, ckpt["state_dict"], str(path)))
            self.meta = dict(ckpt.get("meta", {}))
        else:
            self.meta = {}
        self.net = net.eval()
        self.net.requires_grad_(False)
        self.batch_size = int(batch_size)
        self.weights_hash = state_dict_hash(self.net.state_dict())

    @torch.no_grad()
    def keypoints(self, images: np.ndarray, centres: np.ndarray) -> torch.Tensor:
        crops, origins = crop_windows(images, centres)
        x = torch.from_numpy(crops).permute(0, 3, 1, 2).float().div_(255.0)
        out = [decode_soft_argmax(self.net(x[i:i + self.batch_size])) for i in range(0, len(x), self.batch_size)]
        if not out:
            return torch.zeros(0, 21, 2)
        return torch.cat(out) + torch.from_numpy(origins)[:, None]


# ------------------------------------------------------------------------------------------------ cache
KEYPOINT_DIR = "hand_keypoints"  # sub-directory of a feature cache directory


def hand_centres_from_features(encoder, features: np.ndarray | torch.Tensor) -> np.ndarray:
    """The first stage's hand centres (F, 2) [px]: `DefaultEncoder` features (F, C, h, w) (cached float16 or
    fresh) through its linear heatmap and offset heads, decoded, the 21 hand keypoints averaged."""
    from dhoi_bench.core.inputs.default_encoder import NUM_HAND_KEYPOINTS, decode_keypoints

    f = torch.as_tensor(np.asarray(features) if not isinstance(features, torch.Tensor) else features).float()
    with torch.no_grad():
        kp = decode_keypoints(encoder.net.heatmap_head(f), encoder.net.offset_head(f))
    return kp[:, :NUM_HAND_KEYPOINTS].mean(1).numpy()


def keypoint_cache_path(cache_dir: str | os.PathLike, clip_id: str, stage: HandKeypointStage) -> Path:
    from dhoi_bench.core.inputs.features import _UNSAFE
    return Path(cache_dir) / KEYPOINT_DIR / f"{_UNSAFE.sub('_', clip_id)}__{stage.weights_hash[:12]}.npz"


def cache_hand_keypoints(clip, features_path: str | os.PathLike, encoder, stage: HandKeypointStage,
                         cache_dir: str | os.PathLike, batch_size: int = 64) -> Path:
    """The two-stage hand keypoints (F, 21, 2) float32 [px] of every frame of `clip`, stored next to its cached
    `DefaultEncoder` features at `cache_dir/hand_keypoints/<clip_id>__<hash12>.npz` (written atomically;
    an existing file for the same clip and stage weights is reused). The crops are centred on the first stage's
    hand decoded from the cached features (`hand_centres_from_features`)."""
    from dhoi_bench.core.inputs.features import load_features

    path = keypoint_cache_path(cache_dir, clip.clip_id, stage)
    if path.is_file():
        try:
            kp, meta = load_hand_keypoints(path)
            if meta["stage_hash"] == stage.weights_hash and len(kp) == clip.num_frames:
                return path
        except FormatError:
            pass  # unreadable: recompute
    feats, meta = load_features(features_path)
    if meta["encoder_id"] != encoder.encoder_id or meta["weights_hash"] != encoder.weights_hash:
        raise FormatError(f"{features_path}: features of {meta['encoder_id']} {meta['weights_hash'][:12]}, but the "
                          f"hand stage is centred by {encoder.encoder_id} {encoder.weights_hash[:12]}; recompute them "
                          "with `dhoi-bench data features`")
    centres = hand_centres_from_features(encoder, feats)
    out = []
    for s in range(0, clip.num_frames, batch_size):
        ids = range(s, min(s + batch_size, clip.num_frames))
        out.append(stage.keypoints(np.stack([clip.frame(i) for i in ids]), centres[s:s + len(ids)]).numpy())
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
    np.savez(tmp, keypoints=np.concatenate(out).astype(np.float32), clip_id=np.array(clip.clip_id),
             stage_hash=np.array(stage.weights_hash), encoder_hash=np.array(encoder.weights_hash))
    os.replace(tmp, path)
    return path


def load_hand_keypoints(path: str | os.PathLike) -> tuple[np.ndarray, dict]:
    """(keypoints (F, 21, 2) float32 [px], meta {clip_id, stage_hash, encoder_hash})."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"hand keypoint cache file not found: {path}; compute it with "
                               "`dhoi-bench data features`")
    try:
        with np.load(path, allow_pickle=False) as z:
            kp = z["keypoints"]
            meta = {k: z[k].item() for k in ("clip_id", "stage_hash", "encoder_hash")}
    except Exception as exc:  # noqa: BLE001
        raise FormatError(f"{path}: not a readable hand keypoint cache ({type(exc).__name__}: {exc})") from exc
    if kp.ndim != 3 or kp.shape[1:] != (21, 2):
        raise FormatError(f"{path}: keypoints {kp.shape}, expected (F, 21, 2)")
    return kp, meta


def find_hand_keypoints(cache_dir: str | os.PathLike, clip_id: str) -> Path:
    """The hand keypoint cache file of `clip_id` under `cache_dir/hand_keypoints` (one stage version per
    directory)."""
    from dhoi_bench.core.errors import ValidationError
    from dhoi_bench.core.inputs.features import _UNSAFE

    d = Path(cache_dir) / KEYPOINT_DIR
    hits = sorted(p for p in d.glob(f"{_UNSAFE.sub('_', clip_id)}__*.npz") if ".tmp" not in p.name)
    if not hits:
        raise MissingFileError(f"no cached hand keypoints for clip {clip_id} in {d}; compute them with "
                               "`dhoi-bench data features`")
    if len(hits) > 1:
        raise ValidationError(f"several hand keypoint caches for clip {clip_id} in {d}: {[p.name for p in hits]}; "
                              "keep one stage version per directory")
    return hits[0]
