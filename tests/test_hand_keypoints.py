"""The default encoder's hand-crop keypoint stage (dhoi_bench.core.inputs.hand_keypoints) and its cache."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dhoi_bench.core.errors import FormatError, MissingFileError, ShapeError
from dhoi_bench.core.inputs.default_encoder import DEFAULT_ENCODER_PATH, DefaultEncoder
from dhoi_bench.core.inputs.hand_keypoints import (CROP, HAND_KEYPOINTS_PATH, HandKeypointNet, HandKeypointStage,
                                                   cache_hand_keypoints, crop_windows, decode_soft_argmax,
                                                   find_hand_keypoints, hand_centres_from_features,
                                                   load_hand_keypoints)


def test_crop_windows_maps_points_and_repeats_edges():
    img = np.arange(6 * 8 * 3, dtype=np.uint8).reshape(1, 6, 8, 3)
    crops, origins = crop_windows(img, np.array([[1.0, 1.0]]), size=4)
    np.testing.assert_array_equal(origins, [[-1, -1]])
    # crop pixel (r, c) is image pixel (r - 1, c - 1), clamped to the image
    np.testing.assert_array_equal(crops[0, 2, 3], img[0, 1, 2])
    np.testing.assert_array_equal(crops[0, 0, 0], img[0, 0, 0])
    np.testing.assert_array_equal(crops[0, 0, 2], img[0, 0, 1])
    with pytest.raises(ShapeError, match="centres"):
        crop_windows(img, np.zeros((2, 2)))


def test_soft_argmax_reads_cell_centres_and_midpoints():
    logits = torch.full((1, 2, 4, 5), -1e4)
    logits[0, 0, 2, 3] = 0.0  # one cell: its centre (2 * 3 + 0.5, 2 * 2 + 0.5)
    logits[0, 1, 1, 0] = logits[0, 1, 1, 1] = 0.0  # two equal cells: their midpoint
    torch.testing.assert_close(decode_soft_argmax(logits)[0], torch.tensor([[6.5, 4.5], [1.5, 2.5]]))


def test_net_shape_and_stage_offsets_by_the_crop_origin():
    torch.manual_seed(0)
    net = HandKeypointNet()
    assert net(torch.rand(2, 3, CROP, CROP)).shape == (2, 21, CROP // 2, CROP // 2)
    stage = HandKeypointStage(net=net)
    img = np.random.default_rng(0).integers(0, 256, (1, 240, 320, 3), dtype=np.uint8)
    a = stage.keypoints(img, np.array([[100.0, 120.0]]))
    # the same crop content at another place of a larger image decodes to points moved by the same offset
    big = np.zeros((1, 240 + 40, 320 + 30, 3), np.uint8)
    big[:, 40:, 30:] = img
    b = stage.keypoints(big, np.array([[130.0, 160.0]]))
    torch.testing.assert_close(b - a, torch.tensor([30.0, 40.0]).expand_as(a), atol=1e-4, rtol=0)


@pytest.fixture(scope="module")
def shipped():
    if not (HAND_KEYPOINTS_PATH.is_file() and DEFAULT_ENCODER_PATH.is_file()):
        pytest.skip("shipped encoder weights not built (scripts/train_default_encoder.py, train_hand_keypoints.py)")
    return DefaultEncoder(), HandKeypointStage()


def test_hand_keypoints_beat_the_estimate_on_held_out_frames(shipped, tiny_synth, repo_script):
    """The issue's test: on frames of subjects no shipped weights saw (seed 123), the two-stage hand keypoints
    are closer to the labels than the simulated `dexycb` estimate's reprojection. Measured on this fixture (16
    frames): both stages 3.37 px mean (median 1.66), first stage alone 6.97, the estimate 3.96; on the built-in
    test split (`leaderboards/hand_keypoints_synth.md`) 1.73 / 4.50 / 2.14 px."""
    from dhoi_bench.core.data.dexycb import DexYCB

    encoder, stage = shipped
    with repo_script("scripts/train_hand_keypoints.py") as script:
        imgs, _, kps, est = script.load_frames(DexYCB(tiny_synth, "s0", "all"), 4, 8, estimates=True)
        report = script.evaluate(stage, imgs, kps, est)
    assert report["encoder_hand_px_mean"] < report["estimate_hand_px_mean"], report
    assert report["encoder_hand_px_mean"] < 0.6 * report["first_stage_hand_px_mean"], report


def test_cache_round_trip_reuse_and_mismatch(shipped, tiny_synth, tmp_path):
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.inputs.features import cache_features

    encoder, stage = shipped
    clip = DexYCB(tiny_synth, "s0", "all")[0]
    fpath = cache_features(clip, encoder, tmp_path, progress=False)
    path = cache_hand_keypoints(clip, fpath, encoder, stage, tmp_path)
    kp, meta = load_hand_keypoints(path)
    assert kp.shape == (clip.num_frames, 21, 2) and kp.dtype == np.float32
    assert meta == {"clip_id": clip.clip_id, "stage_hash": stage.weights_hash, "encoder_hash": encoder.weights_hash}
    assert find_hand_keypoints(tmp_path, clip.clip_id) == path
    # centres from the cached float16 features equal those of a fresh encoder pass to a fraction of a pixel
    imgs = np.stack([clip.frame(i) for i in range(4)])
    from dhoi_bench.core.inputs.features import load_features
    c16 = hand_centres_from_features(encoder, load_features(fpath)[0][:4])
    c32 = hand_centres_from_features(encoder, encoder.encode(imgs))
    assert np.abs(c16 - c32).max() < 0.25
    mtime = path.stat().st_mtime_ns
    assert cache_hand_keypoints(clip, fpath, encoder, stage, tmp_path) == path and path.stat().st_mtime_ns == mtime
    other = DefaultEncoder()
    other.weights_hash = "0" * 64
    path.unlink()
    with pytest.raises(FormatError, match="recompute them"):
        cache_hand_keypoints(clip, fpath, other, stage, tmp_path)
    with pytest.raises(MissingFileError, match="data features"):
        find_hand_keypoints(tmp_path, clip.clip_id)
