"""`dhoi-bench data features`: cache per-frame visual feature maps of every clip of a dataset.

For each (sequence, camera) clip of `cfg.split`/`cfg.subset` of a DexYCB-layout root (or, with `--dataset hot3d`,
each (clip, hand, object) of a HOT3D-Clips directory: the clips `reconstruct --dataset hot3d` scores) it writes `<out>/<clip_id>__<encoder_id>__<hash12>.npz`
(`features` (F, C, h, w) float16, see `dhoi_bench.core.inputs.features.cache_features`) and, for the default
encoder, `<out>/hand_keypoints/<clip_id>__<hash12>.npz` (its hand-crop stage's 2D hand keypoints (F, 21, 2) [px],
`dhoi_bench.core.inputs.hand_keypoints`; `--no-hand-keypoints` skips them); clips already cached with the
same encoder weights are skipped, so an interrupted run resumes. `--encoder dinov2` needs `--checkpoint` (the
ViT-S/14 state dict or a torch hub directory holding `dinov2_vits14_pretrain.pth`).
"""
from __future__ import annotations

from pathlib import Path

from dhoi_bench.configs import DataFeaturesConfig


def make_encoder(name: str, checkpoint: Path | None = None, device: str = "cpu"):
    """The `VisualEncoder` named by `--encoder`: "default" (checkpoint = other weights for the CNN, optional) or
    "dinov2" (checkpoint required)."""
    from dhoi_bench.core.errors import ValidationError

    if name == "default":
        from dhoi_bench.core.inputs.default_encoder import DefaultEncoder
        return DefaultEncoder(checkpoint, device=device)
    if name == "dinov2":
        from dhoi_bench.core.inputs.features import DINOV2_HUB_FILE, Dinov2Encoder
        if checkpoint is None:
            raise ValidationError("encoder 'dinov2' needs --checkpoint: the ViT-S/14 weights "
                                  f"({DINOV2_HUB_FILE}) or the torch hub directory holding them; they cannot be "
                                  "downloaded by dhoi-bench")
        return Dinov2Encoder.from_checkpoint(checkpoint, device=device)
    raise ValidationError(f"encoder: got {name!r}, expected 'default' or 'dinov2'")


def run(cfg: DataFeaturesConfig) -> int:
    from tqdm import tqdm

    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.inputs.features import cache_features

    if cfg.dataset == "hot3d":
        from dhoi_bench.core.data.hot3d import HOT3D

        ds, which = list(HOT3D(cfg.root)), "HOT3D-Clips"
    else:
        ds, which = DexYCB(cfg.root, cfg.split, cfg.subset), f"{cfg.split}/{cfg.subset}"
    encoder = make_encoder(cfg.encoder, cfg.checkpoint, device=cfg.device)
    out = Path(cfg.out) if cfg.out is not None else Path(cfg.root) / "features"
    stage = None
    if cfg.hand_keypoints and cfg.encoder == "default":
        from dhoi_bench.core.inputs.hand_keypoints import HandKeypointStage, cache_hand_keypoints
        stage = HandKeypointStage()
    print(f"{len(ds)} clips of {cfg.root} ({which}) -> {out} "
          f"[{encoder.encoder_id}, C = {encoder.dim}, weights {encoder.weights_hash[:12]}"
          + ("" if stage is None else f"; hand keypoints {stage.weights_hash[:12]}") + "]")
    for clip in tqdm(ds, total=len(ds), desc="clips", unit="clip"):
        path = cache_features(clip, encoder, out)
        if stage is not None:
            cache_hand_keypoints(clip, path, encoder, stage, out)
    return 0
