"""Frozen visual encoders (paper Sec. 3.2.1, visual grounding) and the per-clip feature cache.

Glossary: N images, H x W image size [px], C feature channels, h x w feature map size, L = 1 + h w tokens,
P patch size [px] (the feature map's stride).

Every encoder follows `VisualEncoder`: `encode(images uint8 (N, H, W, 3) RGB) -> (N, C, h, w) float32` whose map
covers the WHOLE image (cell (i, j) is centred at pixel ((j + 0.5) W / w - 0.5, (i + 0.5) H / h - 0.5) in the
pixel-centre-at-integer convention of `dhoi_bench.core.model.network`, so `grid_sample(align_corners=False)` with
grid = 2 (uv + 0.5) / (W, H) - 1 reads the feature under pixel uv).

Backends:
- `Dinov2Encoder`: DINOv2 ViT-S/14 (patch 14, C = 384, 12 blocks, 6 heads, LayerScale, CLS token, no registers)
  in plain torch, loaded strictly from a state dict in the official naming (`Dinov2Encoder.from_checkpoint`).
  Images are ImageNet-normalised and bilinearly RESIZED (not padded, so the map still covers the whole image) to
  (round(H / 14) 14, round(W / 14) 14) [or `input_size`]: 224 x 224 -> 16 x 16, 240 x 320 -> 238 x 322 ->
  17 x 23. The position embedding (a 37 x 37 grid for the 518 px pre-training size) is bicubically interpolated
  to the token grid with DINOv2's +0.1 scale-factor offset. Output: the last block's patch tokens after the final
  LayerNorm (DINOv2's `x_norm_patchtokens`) as (N, 384, h, w).
- `DefaultEncoder` (`dhoi_bench.core.inputs.default_encoder`): the offline default shipped with the package, a
  stride-8 CNN trained on the built-in renders to localise the hand and object keypoints (C = 64).

Cache: `cache_features(clip, encoder, cache_dir)` writes `<clip_id>__<encoder_id>__<hash12>.npz` holding
`features` (F, C, h, w) float16 plus its metadata; a later call with the same clip, encoder and weights returns
the file without running the encoder.
"""
from __future__ import annotations

import hashlib
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError, ValidationError

__all__ = ["VisualEncoder", "Dinov2Encoder", "Dinov2Config", "DINOV2_HUB_FILE", "IMAGENET_MEAN", "IMAGENET_STD", "cache_features",
           "load_features", "state_dict_hash", "check_images"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DINOV2_HUB_FILE = "dinov2_vits14_pretrain.pth"  # torch.hub's file name of the ViT-S/14 backbone weights


@runtime_checkable
class VisualEncoder(Protocol):
    """A frozen image encoder giving one patch feature map per frame.

    Attributes: dim = C; patch = stride of the map [px] (nominal for resized inputs); encoder_id names the
    architecture; weights_hash identifies the weights (both key the feature cache).
    """

    dim: int
    patch: int
    encoder_id: str
    weights_hash: str

    def encode(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """images uint8 (N, H, W, 3) RGB -> (N, C, h, w) float32 (CPU)."""
        ...


def check_images(images: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 (N, H, W, 3) (numpy or torch) -> float32 (N, 3, H, W) in [0, 1]; ShapeError / ValidationError else."""
    t = torch.as_tensor(np.asarray(images)) if not isinstance(images, torch.Tensor) else images
    if t.ndim != 4 or t.shape[-1] != 3:
        raise ShapeError(f"encoder images: got shape {tuple(t.shape)}, expected (N, H, W, 3) RGB")
    if t.dtype != torch.uint8:
        raise ValidationError(f"encoder images: got dtype {t.dtype}, expected uint8 in [0, 255]")
    return t.permute(0, 3, 1, 2).float().div_(255.0)


def state_dict_hash(state: dict[str, torch.Tensor]) -> str:
    """sha256 (hex) over the sorted keys, shapes, dtypes and values of a state dict."""
    h = hashlib.sha256()
    for k in sorted(state):
        v = state[k].detach().cpu().contiguous()
        h.update(f"{k}:{tuple(v.shape)}:{v.dtype};".encode())
        h.update(v.reshape(-1).view(torch.uint8).numpy().tobytes() if v.numel() else b"")
    return h.hexdigest()


def _load_weights(path: Path, what: str) -> object:
    """torch.load(path, weights_only=True): tensors and plain containers only, so a pickle that would call
    anything else is refused before it runs; FormatError naming the file and what it was meant to be."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is a format problem
        text = " ".join(str(exc).split())
        if "Weights only load failed" in text:  # torch's advice to allow the global is dropped on purpose
            refused = re.findall(r"GLOBAL ([\w.]+)", text)
            text = (f"refused to load {', '.join(refused) or 'an object outside the weights-only allow-list'}; "
                    f"nothing in it was run")
        raise FormatError(f"{path}: not a readable {what} ({type(exc).__name__}: {text[:300]})") from exc


def _strict_check(model: nn.Module, state: dict, source: str, optional: tuple[str, ...] = ()) -> dict:
    """Compare `state` with `model.state_dict()`: FormatError listing missing / unexpected / mis-shaped keys."""
    if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
        raise FormatError(f"{source}: expected a state dict (str -> tensor), got {type(state).__name__}")
    own = model.state_dict()
    state = {k: v for k, v in state.items() if k in own or k not in optional}
    missing = [k for k in own if k not in state and k not in optional]
    unexpected = [k for k in state if k not in own]
    shapes = [f"{k}: got {tuple(state[k].shape)}, expected {tuple(own[k].shape)}" for k in own
              if k in state and (not isinstance(state[k], torch.Tensor) or state[k].shape != own[k].shape)]
    if missing or unexpected or shapes:
        def few(xs):
            return ", ".join(xs[:8]) + (f", ... ({len(xs)} in all)" if len(xs) > 8 else "")
        parts = [f"missing keys [{few(missing)}]" if missing else "",
                 f"unexpected keys [{few(unexpected)}]" if unexpected else "",
                 f"wrong shapes [{few(shapes)}]" if shapes else ""]
        msg = f"{source}: state dict does not match {type(model).__name__}: " + "; ".join(p for p in parts if p)
        if isinstance(model, Dinov2ViT):
            msg += (". Expected the official DINOv2 ViT-S/14 naming (patch_embed.proj.weight, "
                    "blocks.N.attn.qkv.weight, blocks.N.ls1.gamma, norm.weight, pos_embed, cls_token)")
        raise FormatError(msg)
    return state


# ------------------------------------------------------------------------------------------------ DINOv2
@dataclass(frozen=True)
class Dinov2Config:
    """ViT-S/14 by default; pretrain_size 518 px gives the 37 x 37 position-embedding grid of the checkpoint."""

    patch: int = 14
    dim: int = 384
    depth: int = 12
    heads: int = 6
    mlp_ratio: float = 4.0
    pretrain_size: int = 518
    interpolate_offset: float = 0.1
    eps: float = 1e-6

    def __post_init__(self) -> None:
        if self.dim % self.heads:
            raise ValidationError(f"Dinov2Config: dim {self.dim} is not divisible by heads {self.heads}")


class _LayerScale(nn.Module):
    def __init__(self, dim: int, init: float = 1.0) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _Attention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (N, L, dim)
        n, L, d = x.shape
        q, k, v = self.qkv(x).reshape(n, L, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v)  # (N, heads, L, d / heads), scale 1 / sqrt(d / heads)
        return self.proj(y.transpose(1, 2).reshape(n, L, d))


class _Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _Block(nn.Module):
    """Pre-norm transformer block with LayerScale: x += ls1(attn(norm1 x)); x += ls2(mlp(norm2 x))."""

    def __init__(self, cfg: Dinov2Config) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.dim, eps=cfg.eps)
        self.attn = _Attention(cfg.dim, cfg.heads)
        self.ls1 = _LayerScale(cfg.dim)
        self.norm2 = nn.LayerNorm(cfg.dim, eps=cfg.eps)
        self.mlp = _Mlp(cfg.dim, int(cfg.dim * cfg.mlp_ratio))
        self.ls2 = _LayerScale(cfg.dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _PatchEmbed(nn.Module):
    def __init__(self, cfg: Dinov2Config) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, cfg.dim, kernel_size=cfg.patch, stride=cfg.patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x)  # (N, dim, h, w)


class Dinov2ViT(nn.Module):
    """The DINOv2 backbone; parameter names follow the official checkpoints (`mask_token` is training-only and
    may be absent). `forward(x (N, 3, 14 h, 14 w) normalised) -> (N, dim, h, w)` last-layer patch tokens."""

    def __init__(self, cfg: Dinov2Config = Dinov2Config()) -> None:
        super().__init__()
        self.cfg = cfg
        grid = cfg.pretrain_size // cfg.patch
        self.patch_embed = _PatchEmbed(cfg)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, cfg.dim))
        self.mask_token = nn.Parameter(torch.zeros(1, cfg.dim))
        self.blocks = nn.ModuleList(_Block(cfg) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.dim, eps=cfg.eps)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)

    def interpolate_pos_embed(self, h: int, w: int) -> torch.Tensor:
        """(1, 1 + h w, dim): CLS embedding + the patch grid bicubically resized from M x M to h x w."""
        pe = self.pos_embed
        M = math.isqrt(pe.shape[1] - 1)
        if h == w == M:
            return pe
        grid = pe[:, 1:].reshape(1, M, M, -1).permute(0, 3, 1, 2)
        off = self.cfg.interpolate_offset
        grid = F.interpolate(grid.float(), scale_factor=((h + off) / M, (w + off) / M), mode="bicubic",
                             align_corners=False)
        if grid.shape[-2:] != (h, w):  # pragma: no cover - guards the floor of the scale factor
            grid = F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=False)
        return torch.cat([pe[:, :1], grid.to(pe.dtype).flatten(2).transpose(1, 2)], dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, H, W = x.shape
        P = self.cfg.patch
        if H % P or W % P:
            raise ShapeError(f"Dinov2ViT: input {H}x{W} is not a multiple of the patch size {P}")
        h, w = H // P, W // P
        tok = self.patch_embed(x).flatten(2).transpose(1, 2)                       # (N, h w, dim)
        tok = torch.cat([self.cls_token.expand(n, -1, -1), tok], dim=1)            # (N, L, dim)
        tok = tok + self.interpolate_pos_embed(h, w)
        for blk in self.blocks:
            tok = blk(tok)
        tok = self.norm(tok)
        return tok[:, 1:].transpose(1, 2).reshape(n, -1, h, w)


def _resolve_dinov2_path(path: Path) -> Path:
    if path.is_file():
        return path
    if path.is_dir():
        cands = [path / DINOV2_HUB_FILE, path / "checkpoints" / DINOV2_HUB_FILE,
                 path / "hub" / "checkpoints" / DINOV2_HUB_FILE]
        for c in cands:
            if c.is_file():
                return c
        raise MissingFileError(f"DINOv2 weights: {path} is a directory without {DINOV2_HUB_FILE} (looked for "
                               f"{', '.join(str(c) for c in cands)}); pass the checkpoint file itself or a torch "
                               "hub directory holding it")
    raise MissingFileError(f"DINOv2 weights not found: {path} (a state-dict file such as {DINOV2_HUB_FILE} or "
                           "the torch hub directory holding checkpoints/ with it)")


class Dinov2Encoder:
    """`VisualEncoder` over `Dinov2ViT`. Args: model (weights as given; set to eval, no grad); input_size (H, W)
    multiples of 14 to resize every image to, None = (round(H / 14) 14, round(W / 14) 14); device; batch_size
    images per forward."""

    encoder_id = "dinov2_vits14"

    def __init__(self, model: Dinov2ViT | None = None, input_size: tuple[int, int] | None = None,
                 device: str | torch.device = "cpu", batch_size: int = 8) -> None:
        self.model = (model if model is not None else Dinov2ViT()).eval().to(device)
        self.model.requires_grad_(False)
        self.dim, self.patch = self.model.cfg.dim, self.model.cfg.patch
        if input_size is not None and (len(input_size) != 2 or any(s <= 0 or s % self.patch for s in input_size)):
            raise ValidationError(f"Dinov2Encoder input_size: got {input_size}, expected (H, W) positive "
                                  f"multiples of {self.patch}")
        self.input_size = None if input_size is None else (int(input_size[0]), int(input_size[1]))
        self.device, self.batch_size = torch.device(device), int(batch_size)
        self.weights_hash = state_dict_hash(self.model.state_dict())
        self._mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, **kw) -> "Dinov2Encoder":
        """Load a ViT-S/14 state dict (official naming) from a file or a torch hub directory, strictly."""
        file = _resolve_dinov2_path(Path(path))
        state = _load_weights(file, "torch state dict")
        model = Dinov2ViT()
        state = _strict_check(model, state, str(file), optional=("mask_token",))
        model.load_state_dict(state, strict="mask_token" in state)
        return cls(model, **kw)

    @classmethod
    def from_state_dict(cls, state: dict, **kw) -> "Dinov2Encoder":
        model = Dinov2ViT()
        state = _strict_check(model, state, "Dinov2Encoder.from_state_dict", optional=("mask_token",))
        model.load_state_dict(state, strict="mask_token" in state)
        return cls(model, **kw)

    def network_size(self, height: int, width: int) -> tuple[int, int]:
        """(H', W') the images are resized to."""
        if self.input_size is not None:
            return self.input_size
        P = self.patch
        return max(1, round(height / P)) * P, max(1, round(width / P)) * P

    def feature_size(self, height: int, width: int) -> tuple[int, int]:
        Hn, Wn = self.network_size(height, width)
        return Hn // self.patch, Wn // self.patch

    @torch.no_grad()
    def encode(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        x = check_images(images)
        size = self.network_size(x.shape[2], x.shape[3])
        out = []
        for i in range(0, x.shape[0], self.batch_size):
            xb = x[i:i + self.batch_size]
            if tuple(xb.shape[2:]) != size:
                xb = F.interpolate(xb, size=size, mode="bilinear", align_corners=False, antialias=True)
            xb = ((xb - self._mean) / self._std).to(self.device)
            out.append(self.model(xb).float().cpu())
        return torch.cat(out) if out else torch.zeros(0, self.dim, *self.feature_size(*x.shape[2:]))


# ------------------------------------------------------------------------------------------------ cache
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
_META_KEYS = ("clip_id", "encoder_id", "weights_hash", "image_size", "dim", "patch")


def _cache_path(clip_id: str, encoder: VisualEncoder, cache_dir: Path) -> Path:
    return cache_dir / f"{_UNSAFE.sub('_', clip_id)}__{encoder.encoder_id}__{encoder.weights_hash[:12]}.npz"


def load_features(path: str | os.PathLike) -> tuple[np.ndarray, dict]:
    """(features (F, C, h, w) float16, meta {clip_id, encoder_id, weights_hash, image_size (W, H), dim, patch})."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"feature cache file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("features",) + _META_KEYS if k not in z.files]
            if missing:
                raise FormatError(f"{path}: feature cache lacks keys {missing}")
            feats = z["features"]
            meta = {k: z[k].item() if z[k].ndim == 0 else z[k].tolist() for k in _META_KEYS}
    except FormatError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise FormatError(f"{path}: not a readable feature cache ({type(exc).__name__}: {exc})") from exc
    if feats.ndim != 4 or feats.dtype != np.float16:
        raise FormatError(f"{path}: features {feats.shape} {feats.dtype}, expected (F, C, h, w) float16")
    return feats, meta


def cache_features(clip, encoder: VisualEncoder, cache_dir: str | os.PathLike, batch_size: int = 16,
                   progress: bool = True) -> Path:
    """Encode every frame of `clip` (an `HOIClip`: clip_id, num_frames, width, height, frame(i)) once and store
    (F, C, h, w) float16; returns the path, reusing an existing valid file for the same clip / encoder /
    weights. Written atomically (temporary file then rename), so an interrupted run leaves no partial cache."""
    from tqdm import tqdm

    cache_dir = Path(cache_dir)
    path = _cache_path(clip.clip_id, encoder, cache_dir)
    if path.is_file():
        try:
            feats, meta = load_features(path)
            if (meta["weights_hash"] == encoder.weights_hash and meta["clip_id"] == clip.clip_id
                    and feats.shape[0] == clip.num_frames):
                return path
        except FormatError:
            pass  # unreadable or stale: recompute
    cache_dir.mkdir(parents=True, exist_ok=True)
    chunks = []
    with tqdm(total=clip.num_frames, desc=f"features {clip.clip_id}", unit="frame", disable=not progress,
              leave=False) as bar:
        for start in range(0, clip.num_frames, batch_size):
            ids = range(start, min(start + batch_size, clip.num_frames))
            imgs = np.stack([clip.frame(i) for i in ids])
            chunks.append(encoder.encode(imgs).numpy().astype(np.float16))
            bar.update(len(ids))
    feats = np.concatenate(chunks)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
    np.savez(tmp, features=feats, clip_id=np.array(clip.clip_id), encoder_id=np.array(encoder.encoder_id),
             weights_hash=np.array(encoder.weights_hash), image_size=np.array([clip.width, clip.height]),
             dim=np.array(encoder.dim), patch=np.array(encoder.patch))
    os.replace(tmp, path)
    return path


def find_features(cache_dir: str | os.PathLike, clip_id: str, encoder_id: str | None = None) -> Path:
    """The cache file of `clip_id` in `cache_dir` (written by `cache_features` / `dhoi-bench data features`).

    `encoder_id` (e.g. "default_cnn_v1", "dinov2_vits14") narrows the search when several encoders were cached.
    Raises MissingFileError when there is none and ValidationError when the choice is ambiguous."""
    cache_dir = Path(cache_dir)
    pattern = f"{_UNSAFE.sub('_', clip_id)}__{encoder_id or '*'}__*.npz"
    hits = sorted(p for p in cache_dir.glob(pattern) if ".tmp" not in p.name)
    if not hits:
        raise MissingFileError(f"no cached features for clip {clip_id} in {cache_dir} (pattern {pattern}); compute "
                               "them with `dhoi-bench data features --dataset ROOT [--out DIR]`")
    if len(hits) > 1:
        raise ValidationError(f"several feature caches for clip {clip_id} in {cache_dir}: "
                              f"{[p.name for p in hits]}; keep one encoder / weights version per directory")
    return hits[0]
