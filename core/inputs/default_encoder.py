"""The offline default visual encoder: a small CNN trained on the built-in renders that localises keypoints.

Glossary: N images, H x W image size [px], C = 64 feature channels, h = ceil(H / 8), w = ceil(W / 8) the feature
map (stride 8; cell (i, j) centred at pixel (8 j + 3.5, 8 i + 3.5)), Kh = 21 hand keypoints (the common 21-joint
order of `joints_2d`), Ko = 9 object keypoints (`dhoi_bench.core.world.objects.keypoints`: the 8 corners of the
mesh's bounding box and its centre, the network's object anchors), K = Kh + Ko.

`DefaultEncoderNet`: 7 conv3x3 + ReLU layers (receptive field 135 px) and a linear 1x1 projection to the C
features, then three 1x1 (linear) heads on those features:
- `heatmap_head` (K channels): per-keypoint heatmap logits (a Gaussian of sigma 6 px around the keypoint);
- `offset_head` (2 K channels, (dx_k, dy_k) interleaved): the vector from the cell centre to keypoint k, divided
  by `OFFSET_RADIUS` px (trained where the keypoint is within about 2 cells);
- `mask_head` (3 channels): background / hand / object logits (`MASK_CLASSES`).
Because every head is linear in the features, the features the grounding step samples at a projected anchor carry
where the true keypoint lies relative to it, not only whether one is near. `keypoints(images)` decodes (N, K, 2)
pixel positions: the heatmap's arg-max cell, refined by the heatmap-weighted mean of the offset votes of its 3 x 3
neighbourhood. Trained by `scripts/train_default_encoder.py`, weights `core/assets/default_encoder.pt`.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from dhoi_bench.core.errors import FormatError, MissingFileError
from dhoi_bench.core.inputs.features import (IMAGENET_MEAN, IMAGENET_STD, _load_weights, _strict_check,
                                             check_images, state_dict_hash)

__all__ = ["DefaultEncoder", "DefaultEncoderNet", "DEFAULT_ENCODER_PATH", "MASK_CLASSES", "NUM_HAND_KEYPOINTS",
           "NUM_OBJECT_KEYPOINTS", "NUM_KEYPOINTS", "OFFSET_RADIUS", "STRIDE", "cell_centres", "decode_keypoints"]

DEFAULT_ENCODER_PATH = Path(__file__).resolve().parents[1] / "assets" / "default_encoder.pt"
MASK_CLASSES = ("background", "hand", "object")
NUM_HAND_KEYPOINTS = 21
NUM_OBJECT_KEYPOINTS = 9
NUM_KEYPOINTS = NUM_HAND_KEYPOINTS + NUM_OBJECT_KEYPOINTS
OFFSET_RADIUS = 16.0  # [px] offset-head unit
STRIDE = 8


def cell_centres(h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel centres of the stride-8 grid: (ys (h,), xs (w,)) [px], pixel-centre-at-integer convention."""
    return (torch.arange(h, dtype=torch.float32) * STRIDE + (STRIDE - 1) / 2,
            torch.arange(w, dtype=torch.float32) * STRIDE + (STRIDE - 1) / 2)


def decode_keypoints(heatmaps: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """heatmap logits (N, K, h, w), offsets (N, 2 K, h, w) -> keypoints (N, K, 2) [px].

    Arg-max cell of each heatmap, then the sigmoid(heatmap)-weighted mean of the votes centre + R offset of the
    3 x 3 cells around it (cells outside the map get weight 0)."""
    N, K, h, w = heatmaps.shape
    ys, xs = cell_centres(h, w)
    peak = heatmaps.flatten(2).argmax(-1)  # (N, K)
    pi, pj = peak // w, peak % w
    d = torch.arange(-1, 2)
    ii = (pi[..., None, None] + d[:, None]).expand(N, K, 3, 3)
    jj = (pj[..., None, None] + d[None, :]).expand(N, K, 3, 3)
    inside = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w)
    ii, jj = ii.clamp(0, h - 1), jj.clamp(0, w - 1)
    n = torch.arange(N)[:, None, None, None]
    k = torch.arange(K)[None, :, None, None]
    off = offsets.view(N, K, 2, h, w)
    vote_x = xs[jj] + OFFSET_RADIUS * off[n, k, 0, ii, jj]
    vote_y = ys[ii] + OFFSET_RADIUS * off[n, k, 1, ii, jj]
    wgt = torch.sigmoid(heatmaps[n, k, ii, jj]) * inside
    wgt = wgt / wgt.sum((-1, -2), keepdim=True).clamp(min=1e-12)
    return torch.stack([(wgt * vote_x).sum((-1, -2)), (wgt * vote_y).sum((-1, -2))], -1)


class DefaultEncoderNet(nn.Module):
    """Backbone conv3x3 layers (channels, stride, dilation) with ReLU, a linear 1x1 projection to C features, and
    the three 1x1 heads of the module docstring."""

    LAYERS = ((24, 2, 1), (48, 2, 1), (48, 1, 1), (96, 2, 1), (96, 1, 1), (96, 1, 2), (96, 1, 4))

    def __init__(self, dim: int = 64) -> None:
        super().__init__()
        layers, c_in = [], 3
        for c, s, d in self.LAYERS:
            layers += [nn.Conv2d(c_in, c, 3, stride=s, padding=d, dilation=d), nn.ReLU(inplace=True)]
            c_in = c
        self.backbone = nn.Sequential(*layers)
        self.proj = nn.Conv2d(c_in, dim, 1)
        self.heatmap_head = nn.Conv2d(dim, NUM_KEYPOINTS, 1)
        self.offset_head = nn.Conv2d(dim, 2 * NUM_KEYPOINTS, 1)
        self.mask_head = nn.Conv2d(dim, len(MASK_CLASSES), 1)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, 3, H, W) in [0, 1] -> (N, C, ceil(H / 8), ceil(W / 8))."""
        return self.proj(self.backbone((x - self.mean) / self.std))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> features (N, C, h, w), heatmap logits (N, K, h, w), offsets (N, 2 K, h, w), mask logits (N, 3, h, w)."""
        f = self.features(x)
        return f, self.heatmap_head(f), self.offset_head(f), self.mask_head(f)


class DefaultEncoder:
    """`VisualEncoder` over the shipped `DefaultEncoderNet` weights (or `path`, or an in-memory `net`).
    `predict(images)` returns all four outputs of the net; `keypoints(images)` the decoded (N, K, 2) [px]."""

    encoder_id = "default_cnn_v2"
    patch = STRIDE

    def __init__(self, path: str | os.PathLike | None = None, device: str | torch.device = "cpu",
                 batch_size: int = 16, net: DefaultEncoderNet | None = None) -> None:
        if net is None:
            path = Path(path) if path is not None else DEFAULT_ENCODER_PATH
            if not path.is_file():
                raise MissingFileError(f"default encoder weights not found: {path}; rebuild them with "
                                       "`python scripts/train_default_encoder.py` (see its docstring)")
            ckpt = _load_weights(path, "default-encoder checkpoint")
            if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
                raise FormatError(f"{path}: expected a dict with 'state_dict' (and 'dim', 'meta')")
            net = DefaultEncoderNet(int(ckpt.get("dim", 64)))
            net.load_state_dict(_strict_check(net, ckpt["state_dict"], str(path)))
            self.meta = dict(ckpt.get("meta", {}))
        else:
            self.meta = {}
        self.net = net.eval().to(device)
        self.net.requires_grad_(False)
        self.dim = self.net.proj.out_channels
        self.device, self.batch_size = torch.device(device), int(batch_size)
        self.weights_hash = state_dict_hash(self.net.state_dict())

    def feature_size(self, height: int, width: int) -> tuple[int, int]:
        h, w = height, width
        for _, s, _ in DefaultEncoderNet.LAYERS:
            h, w = (h - 1) // s + 1, (w - 1) // s + 1
        return h, w

    @torch.no_grad()
    def predict(self, images: np.ndarray | torch.Tensor) -> tuple[torch.Tensor, ...]:
        """uint8 (N, H, W, 3) -> (features, heatmap logits, offsets, mask logits), shapes as `forward`."""
        x = check_images(images)
        outs = [self.net(x[i:i + self.batch_size].to(self.device)) for i in range(0, x.shape[0], self.batch_size)]
        if not outs:
            h, w = self.feature_size(*x.shape[2:])
            return tuple(torch.zeros(0, c, h, w) for c in (self.dim, NUM_KEYPOINTS, 2 * NUM_KEYPOINTS,
                                                           len(MASK_CLASSES)))
        return tuple(torch.cat([o[k].float().cpu() for o in outs]) for k in range(4))

    def encode(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        return self.predict(images)[0]

    def keypoints(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """uint8 (N, H, W, 3) -> (N, K, 2) [px]: 21 hand keypoints, then the 9 object keypoints."""
        _, hm, off, _ = self.predict(images)
        return decode_keypoints(hm, off)
