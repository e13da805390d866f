"""Frozen visual encoders and the feature cache (dhoi_bench.core.inputs.features, dhoi_bench.commands.features)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError, ValidationError
from dhoi_bench.core.inputs.default_encoder import (DEFAULT_ENCODER_PATH, NUM_HAND_KEYPOINTS, OFFSET_RADIUS,
                                                    DefaultEncoder, decode_keypoints)
from dhoi_bench.core.inputs.features import (DINOV2_HUB_FILE, Dinov2Encoder, Dinov2ViT, VisualEncoder, cache_features,
                                             load_features)
from dhoi_bench.core.inputs.features import _Attention  # noqa: PLC2701 - checked against torch's own attention



@pytest.fixture(scope="module")
def dino() -> Dinov2Encoder:
    torch.manual_seed(0)
    return Dinov2Encoder(Dinov2ViT())


def _images(n: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


# ------------------------------------------------------------------------------------------------ DINOv2
@pytest.mark.parametrize("hw, expected", [((224, 224), (16, 16)), ((240, 320), (17, 23))])
def test_dinov2_output_shape(dino, hw, expected):
    out = dino.encode(_images(2, *hw))
    assert isinstance(dino, VisualEncoder) and dino.dim == 384 and dino.patch == 14
    assert out.shape == (2, 384, *expected) and out.dtype == torch.float32
    assert dino.feature_size(*hw) == expected
    assert torch.isfinite(out).all()
    # final LayerNorm with unit gamma / zero beta at init: every token is standardised over the channels
    assert torch.allclose(out.mean(1), torch.zeros(()), atol=1e-4)


def test_dinov2_param_count_and_names(dino):
    sd = dino.model.state_dict()
    assert sum(v.numel() for v in sd.values()) == 22_056_576  # ViT-S/14 incl. mask_token, 37x37 pos grid
    for k in ("patch_embed.proj.weight", "blocks.11.attn.qkv.weight", "blocks.0.ls1.gamma", "blocks.0.mlp.fc2.bias",
              "norm.weight", "pos_embed", "cls_token"):
        assert k in sd
    assert sd["pos_embed"].shape == (1, 1 + 37 * 37, 384)


def test_dinov2_attention_matches_torch_multihead():
    torch.manual_seed(1)
    att = _Attention(384, 6)
    ref = torch.nn.MultiheadAttention(384, 6, batch_first=True)
    with torch.no_grad():
        ref.in_proj_weight.copy_(att.qkv.weight)
        ref.in_proj_bias.copy_(att.qkv.bias)
        ref.out_proj.weight.copy_(att.proj.weight)
        ref.out_proj.bias.copy_(att.proj.bias)
    x = torch.randn(2, 7, 384)
    torch.testing.assert_close(att(x), ref(x, x, x, need_weights=False)[0], atol=1e-5, rtol=1e-5)


def test_dinov2_no_interpolation_at_pretrain_size(dino):
    assert dino.model.interpolate_pos_embed(37, 37) is dino.model.pos_embed
    pe = dino.model.interpolate_pos_embed(17, 23)
    assert pe.shape == (1, 1 + 17 * 23, 384)
    torch.testing.assert_close(pe[:, 0], dino.model.pos_embed[:, 0])


def test_dinov2_checkpoint_roundtrip_and_strict(dino, tmp_path):
    imgs = _images(1, 224, 224, seed=3)
    ref = dino.encode(imgs)
    sd = dino.model.state_dict()
    torch.save(sd, tmp_path / "w.pth")
    hub = tmp_path / "hub" / "checkpoints"
    hub.mkdir(parents=True)
    (hub / DINOV2_HUB_FILE).symlink_to(tmp_path / "w.pth")
    for src in (tmp_path / "w.pth", tmp_path / "hub"):
        enc = Dinov2Encoder.from_checkpoint(src)
        torch.testing.assert_close(enc.encode(imgs), ref)
        assert enc.weights_hash == dino.weights_hash
    no_mask = {k: v for k, v in sd.items() if k != "mask_token"}  # training-only, may be absent
    torch.testing.assert_close(Dinov2Encoder.from_state_dict(no_mask).encode(imgs), ref)

    missing = {k: v for k, v in sd.items() if k != "blocks.5.ls2.gamma"}
    with pytest.raises(FormatError, match=r"missing keys \[blocks\.5\.ls2\.gamma\]"):
        Dinov2Encoder.from_state_dict(missing)
    with pytest.raises(FormatError, match=r"unexpected keys \[register_tokens\]"):
        Dinov2Encoder.from_state_dict({**sd, "register_tokens": torch.zeros(1, 4, 384)})
    with pytest.raises(FormatError, match=r"wrong shapes \[norm\.weight"):
        Dinov2Encoder.from_state_dict({**sd, "norm.weight": torch.ones(768)})
    (tmp_path / "bad.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(FormatError, match="bad.pth"):
        Dinov2Encoder.from_checkpoint(tmp_path / "bad.pth")
    with pytest.raises(MissingFileError, match=DINOV2_HUB_FILE):
        Dinov2Encoder.from_checkpoint(tmp_path / "hub" / "checkpoints" / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(MissingFileError, match=DINOV2_HUB_FILE):
        Dinov2Encoder.from_checkpoint(tmp_path / "empty")  # a directory without the weights


def test_encoder_input_checks(dino):
    with pytest.raises(ShapeError, match=r"\(N, H, W, 3\)"):
        dino.encode(np.zeros((2, 224, 224), np.uint8))
    with pytest.raises(ValidationError, match="uint8"):
        dino.encode(np.zeros((1, 224, 224, 3), np.float32))
    with pytest.raises(ValidationError, match="multiples of 14"):
        Dinov2Encoder(dino.model, input_size=(224, 230))


# ------------------------------------------------------------------------------------------------ default CNN
@pytest.fixture(scope="module")
def default_encoder() -> DefaultEncoder:
    if not DEFAULT_ENCODER_PATH.is_file():
        pytest.skip("core/assets/default_encoder.pt not built (scripts/train_default_encoder.py)")
    return DefaultEncoder()


def test_default_encoder_deterministic_shape(default_encoder):
    imgs = _images(3, 240, 320, seed=5)
    a = default_encoder.encode(imgs)
    b = DefaultEncoder().encode(imgs[::-1].copy()).flip(0)  # fresh instance, other batch order
    assert a.shape == (3, default_encoder.dim, 30, 40) and a.dtype == torch.float32
    assert default_encoder.feature_size(240, 320) == (30, 40) and default_encoder.feature_size(225, 300) == (29, 38)
    assert default_encoder.encode(_images(1, 225, 300)).shape[-2:] == (29, 38)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    assert torch.equal(a, default_encoder.encode(imgs))


def test_decode_keypoints_reads_the_offset_votes_around_the_peak():
    """A heatmap peaked at one cell whose 3 x 3 neighbourhood all vote for the same point decodes to that point,
    sub-cell; at the image corner the cells outside the map are ignored."""
    h, w, K = 6, 8, 2
    hm = torch.full((1, K, h, w), -20.0)
    off = torch.zeros(1, 2 * K, h, w)
    ys, xs = torch.arange(h) * 8 + 3.5, torch.arange(w) * 8 + 3.5
    targets = torch.tensor([[21.3, 17.8], [1.0, 2.0]])  # keypoint 0 near cell (2, 2), keypoint 1 at the corner
    for k, (u, v) in enumerate(targets.tolist()):
        i, j = int(v // 8), int(u // 8)
        hm[0, k, max(i - 1, 0):i + 2, max(j - 1, 0):j + 2] = 2.0
        hm[0, k, i, j] = 5.0
        off[0, 2 * k] = (u - xs[None, :]) / OFFSET_RADIUS
        off[0, 2 * k + 1] = (v - ys[:, None]) / OFFSET_RADIUS
    torch.testing.assert_close(decode_keypoints(hm, off)[0], targets, atol=1e-4, rtol=0)


def _heldout_frames(root):
    """Frames of held-out sequences (a dataset generated with another seed than the encoder's training data)."""
    from dhoi_bench.core.data.dexycb import DexYCB

    ds = DexYCB(root, "s0", "all")
    imgs, segs, j2d = [], [], []
    for ci in np.linspace(0, len(ds) - 1, min(4, len(ds))).round().astype(int):
        clip = ds[int(ci)]
        for f in (10, clip.num_frames // 2, clip.num_frames - 10):
            imgs.append(clip.frame(f))
            segs.append(clip.seg(f))
            j2d.append(clip.joints_2d[f])
    return np.stack(imgs), np.stack(segs), np.stack(j2d)


def test_default_encoder_carries_hand_information(default_encoder, tiny_synth):
    imgs, segs, j2d = _heldout_frames(tiny_synth)
    feats, heatmaps, _, mask_logits = default_encoder.predict(imgs)
    H, W = segs.shape[1:]
    pred = F.interpolate(mask_logits, scale_factor=8, mode="bilinear", align_corners=False)[..., :H, :W].argmax(1)
    hand = torch.from_numpy(segs == 255)
    iou = (hand & (pred == 1)).sum().item() / max((hand | (pred == 1)).sum().item(), 1)
    assert iou > 0.5, f"held-out hand IoU {iou:.3f}"
    # the mask head is a 1x1 (linear) readout of the C features, so the features themselves locate the hand;
    # the peak of the summed keypoint heatmaps lands near the centroid of the labelled 2D joints (a uniformly
    # random guess is ~120 px off on these 320 x 240 frames)
    w = feats.shape[-1]
    peak = torch.sigmoid(heatmaps[:, :NUM_HAND_KEYPOINTS]).sum(1).flatten(1).argmax(1)
    uv = torch.stack([(peak % w) * 8 + 3.5, (peak // w) * 8 + 3.5], -1).numpy()
    err = np.linalg.norm(uv - j2d.mean(1), axis=-1)
    assert np.median(err) < 40.0, f"median keypoint-centroid error {np.median(err):.1f} px"


def test_default_encoder_localises_keypoints_on_held_out_frames(default_encoder, tiny_synth):
    """Decoded keypoints of held-out frames (seed 123) against the labels, beside the simulated `dexycb`
    estimate's reprojection of the same frames (`scripts/train_default_encoder.py` computes both).

    Measured on this fixture (16 frames): encoder hand 6.97 px mean, object centre 1.69 px; the estimate 3.96 and
    0.73 px. On the 96 held-out frames of the built-in test split (`leaderboards/encoder_keypoints_synth.md`) the
    encoder's object centre is better on average (3.67 vs 4.65 px: the estimate's errors are heavy-tailed) and its
    hand worse (4.50 vs 2.14 px; the hand-crop stage brings the hand below the estimate, tests/test_hand_keypoints.py).
    The bounds below are the measured values with margin, so that a regression of the localisation fails."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("train_default_encoder", Path(__file__).resolve().parents[1]
                                                  / "scripts" / "train_default_encoder.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    from dhoi_bench.core.data.dexycb import DexYCB

    imgs, _, kps, est = script.load_frames(DexYCB(tiny_synth, "s0", "all"), 4, 8, estimates=True)
    report = script.keypoint_report(default_encoder.keypoints(imgs).numpy(), est, kps)
    assert report["encoder_hand_px_mean"] < 9.0, report
    assert report["encoder_object_centre_px_mean"] < 3.0, report
    assert report["estimate_hand_px_mean"] < 6.0, report  # the WiLoR-calibrated estimate (4.7 px at 615 px focal)


# ------------------------------------------------------------------------------------------------ cache
@dataclass
class _FakeClip:
    clip_id: str
    num_frames: int = 5
    width: int = 64
    height: int = 48
    reads: int = 0

    def frame(self, i: int) -> np.ndarray:
        self.reads += 1
        return _images(1, self.height, self.width, seed=i)[0]


class _CountingEncoder:
    encoder_id, dim, patch = "counting", 4, 8

    def __init__(self, weights_hash: str = "ab" * 32) -> None:
        self.weights_hash, self.calls, self.frames = weights_hash, 0, 0

    def encode(self, images):
        self.calls += 1
        self.frames += len(images)
        x = torch.as_tensor(images).float().permute(0, 3, 1, 2)
        return F.avg_pool2d(x, 8).repeat(1, 2, 1, 1)[:, :4] / 3.0  # (N, 4, h, w), not representable in fp16


def test_cache_writes_once_and_reuses(tmp_path):
    clip, enc = _FakeClip("subj/seq 01:cam"), _CountingEncoder()
    path = cache_features(clip, enc, tmp_path / "cache", batch_size=2, progress=False)
    assert path.is_file() and enc.frames == 5 and enc.calls == 3 and clip.reads == 5
    assert path.parent == tmp_path / "cache" and path.name.startswith("subj_seq_01_cam__counting__abababababab")
    mtime = path.stat().st_mtime_ns
    assert cache_features(clip, enc, tmp_path / "cache", progress=False) == path
    assert enc.frames == 5 and clip.reads == 5 and path.stat().st_mtime_ns == mtime  # reused, not recomputed
    feats, meta = load_features(path)
    assert feats.dtype == np.float16 and feats.shape == (5, 4, 6, 8)
    with np.load(path) as z:
        assert z["features"].dtype == np.float16
    ref = _CountingEncoder().encode(np.stack([clip.frame(i) for i in range(5)])).numpy()
    np.testing.assert_allclose(feats, ref, rtol=1e-3, atol=1e-3)
    assert meta == {"clip_id": clip.clip_id, "encoder_id": "counting", "weights_hash": enc.weights_hash,
                    "image_size": [64, 48], "dim": 4, "patch": 8}
    other = _CountingEncoder(weights_hash="cd" * 32)  # other weights -> other file
    assert cache_features(clip, other, tmp_path / "cache", progress=False) != path and other.frames == 5
    path.write_bytes(b"truncated")  # a broken cache file is recomputed
    assert cache_features(clip, enc, tmp_path / "cache", progress=False) == path and enc.frames == 10
    assert not list((tmp_path / "cache").glob("*.tmp*"))


def test_features_command_on_one_sequence(tmp_path, default_encoder, tiny_synth):
    from dhoi_bench.commands.features import run
    from dhoi_bench.configs import DataFeaturesConfig
    from dhoi_bench.core.data.dexycb import DexYCB

    root = tiny_synth
    clips = DexYCB(root, "s0", "all")
    cfg = DataFeaturesConfig(root=root, encoder="default", out=tmp_path / "feat")
    assert run(cfg) == 0
    files = sorted((tmp_path / "feat").glob("*.npz"))
    assert len(files) == len(clips)
    feats, meta = load_features(files[0])
    assert feats.shape == (clips[0].num_frames, default_encoder.dim, 30, 40)
    assert meta["encoder_id"] == DefaultEncoder.encoder_id and meta["weights_hash"] == default_encoder.weights_hash
    with pytest.raises(ValidationError, match="--checkpoint"):
        run(DataFeaturesConfig(root=root, encoder="dinov2", out=tmp_path / "feat"))
