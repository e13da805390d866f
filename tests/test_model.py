"""The refinement network (core/model/network.py): shapes, residual form, ablation switches, sparse MANO, grounding."""
from __future__ import annotations

import pytest
import torch

from dhoi_bench.core.hand.mano import ManoLayer, load_mano
from dhoi_bench.core.model.network import (ModelConfig, RefineCond, RefinementNet, SparseMano, farthest_point_ids,
                                   project_points, savgol_matrix)
from dhoi_bench.core.rotations import axis_angle_to_matrix, matrix_to_rot6d
from dhoi_bench.core.state import STATE_DIM

SMALL = dict(width=32, layers=1, heads=2, hand_verts=16, feature_dim=8)


def _inputs(B=2, T=6, seed=0, features=True):
    g = torch.Generator().manual_seed(seed)
    R = axis_angle_to_matrix(0.3 * torch.randn(B, T, 17, 3, generator=g))
    y = torch.cat([matrix_to_rot6d(R[..., :16, :, :]).flatten(-2), 0.05 * torch.randn(B, T, 3, generator=g)
                   + torch.tensor([0.0, 0.0, 0.6]), matrix_to_rot6d(R[..., 16, :, :]),
                   0.05 * torch.randn(B, T, 3, generator=g) + torch.tensor([0.0, 0.0, 0.7])], dim=-1)
    z = y + 0.02 * torch.randn(y.shape, generator=g)
    K = torch.tensor([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]]).expand(B, 3, 3)
    cond = RefineCond(0.5 * torch.randn(B, 10, generator=g), 0.05 * torch.randn(B, 9, 3, generator=g),
                      torch.tensor([False, True][:B]), K,
                      torch.randn(B, T, 8, 6, 8, generator=g) if features else None,
                      torch.tensor([320.0, 240.0]).expand(B, 2))
    return z, y, torch.tensor([1, 4][:B]), cond


def test_output_shape_and_residual_form():
    torch.manual_seed(0)
    net = RefinementNet(ModelConfig(**SMALL))
    z, y, n, cond = _inputs()
    out = net(z, y, n, cond)
    assert out.shape == y.shape == (2, 6, STATE_DIM)
    assert torch.equal(out, y)  # zero-initialised heads: an untrained network returns y exactly
    for head in (net.head_h, net.head_o):
        torch.nn.init.normal_(head[-1].weight, std=0.1)
    out = net(z, y, n, cond)
    assert not torch.allclose(out, y)
    for head in (net.head_h, net.head_o):
        torch.nn.init.zeros_(head[-1].weight)
        torch.nn.init.zeros_(head[-1].bias)
    assert torch.equal(net(z, y, n, cond), y)


@pytest.mark.parametrize("T, window", [(32, 11), (9, 11), (6, 11), (2, 5)])
def test_savgol_matrix_matches_scipy(T, window):
    import numpy as np
    from scipy.signal import savgol_filter

    x = np.random.default_rng(T).normal(size=(T, 4))
    w = min(window, T if T % 2 else T - 1)
    want = x if w <= 2 else savgol_filter(x, w, 2, axis=0, mode="interp")
    np.testing.assert_allclose(savgol_matrix(T, window).numpy() @ x, want, atol=1e-12)


def test_output_filter_smooths_the_residual_sum():
    torch.manual_seed(0)
    net = RefinementNet(ModelConfig(**SMALL, smooth_window=5))
    z, y, n, cond = _inputs()
    S = savgol_matrix(6, 5).float()
    torch.testing.assert_close(net(z, y, n, cond), torch.einsum("ts,bsd->btd", S, y))  # untrained: S y
    for head in (net.head_h, net.head_o):
        torch.nn.init.normal_(head[-1].weight, std=0.1)
    plain = RefinementNet(ModelConfig(**SMALL))
    plain.load_state_dict(net.state_dict())
    torch.testing.assert_close(net(z, y, n, cond), torch.einsum("ts,bsd->btd", S, plain(z, y, n, cond)))
    with pytest.raises(Exception, match="smooth_window"):
        ModelConfig(smooth_window=4)


@pytest.mark.parametrize("switch", [{}, {"grounding_tokens": "mean"}, {"geometric": False}, {"grounding": False},
                                    {"interaction": False},
                                    {"geometric": False, "grounding": False, "interaction": False}])
def test_ablation_switches_run_and_train(switch):
    torch.manual_seed(0)
    net = RefinementNet(ModelConfig(**SMALL, **switch))
    for head in (net.head_h, net.head_o):
        torch.nn.init.normal_(head[-1].weight, std=0.05)
    z, y, n, cond = _inputs()
    out = net(z, y, n, cond)
    assert out.shape == y.shape and torch.isfinite(out).all()
    out.square().mean().backward()
    grads = {name: p.grad for name, p in net.named_parameters()}
    assert grads["hand_enc.0.weight"] is not None and grads["hand_enc.0.weight"].abs().sum() > 0
    if switch.get("grounding", True):
        key = "phi_h.1.weight" if switch.get("grounding_tokens") == "mean" else "token_h.1.weight"
        assert grads[key].abs().sum() > 0  # features reach the hand tokens
    else:
        assert not any(k.startswith(("phi_", "token_")) for k in grads)
    if not switch.get("interaction", True):
        assert not any(k.startswith("interaction") for k in grads)
    # without features grounding is skipped and the network still runs
    cond.features = None
    assert net(z, y, n, cond).shape == y.shape


def test_sparse_mano_matches_mano_layer():
    for side in ("right", "left"):
        model = load_mano(None, side)
        ids = farthest_point_ids(model.v_template, 20)
        assert len(set(ids.tolist())) == 20
        sparse = SparseMano(model, ids)
        layer = ManoLayer(model)
        g = torch.Generator().manual_seed(1)
        R = axis_angle_to_matrix(0.5 * torch.randn(5, 16, 3, generator=g, dtype=torch.float64))
        betas = torch.randn(5, 10, generator=g, dtype=torch.float64)
        trans = 0.1 * torch.randn(5, 3, generator=g, dtype=torch.float64)
        ref = layer.forward_rotmats(R, betas, trans)
        v, j = sparse(R, betas, trans)
        torch.testing.assert_close(v, ref.verts[:, ids], atol=1e-6, rtol=0)  # buffers are float32
        torch.testing.assert_close(j, ref.joints, atol=1e-6, rtol=0)


def _u_map_and_anchors():
    """A 100 x 80 image whose feature map is the pixel's u coordinate (sampling at a pixel centre returns u), and
    4 anchors: two visible (u = 60, 50), one behind the camera, one outside the image."""
    K = torch.tensor([[[100.0, 0, 50], [0, 100, 40], [0, 0, 1]]])
    W, H = 100, 80
    feats = torch.arange(W, dtype=torch.float32).expand(H, W).expand(1, 1, 1, H, W)
    anchors = torch.tensor([[[[0.1, 0.2, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, -1.0], [10.0, 0.0, 1.0]]]])
    return feats, anchors, K, torch.tensor([[W, H]])


def test_projection_and_grounding_average_visible_anchors():
    K = torch.tensor([[[100.0, 0, 50], [0, 100, 40], [0, 0, 1]]])
    p = torch.tensor([[[[0.1, 0.2, 1.0], [0.0, 0.0, 2.0]]]])
    uv, depth = project_points(p, K)
    torch.testing.assert_close(uv, torch.tensor([[[[60.0, 60.0], [50.0, 40.0]]]]))
    feats, anchors, K, size = _u_map_and_anchors()
    sampled, vis, uv = RefinementNet._sample(feats, anchors, K, size)
    torch.testing.assert_close(uv[0, 0, :2], torch.tensor([[60.0, 60.0], [50.0, 40.0]]))
    assert vis.tolist() == [[[True, True, False, False]]]
    torch.testing.assert_close(sampled[vis], torch.tensor([[60.0], [50.0]]))
    net = RefinementNet(ModelConfig(**{**SMALL, "feature_dim": 1}, grounding_tokens="mean"))
    net.phi_h = torch.nn.Identity()  # read the pooled features themselves
    zeta = net._ground(feats, anchors, K, size, "h")
    torch.testing.assert_close(zeta, torch.tensor([[[55.0]]]))  # mean of 60 and 50; behind / outside ignored


def test_anchor_tokens_keep_each_anchor_apart():
    """Per-anchor grounding: swapping the features of two visible anchors changes the token (the pooled mean
    cannot tell), and an invisible anchor contributes only its zero flag."""
    torch.manual_seed(0)
    net = RefinementNet(ModelConfig(**{**SMALL, "feature_dim": 2, "num_keypoints": 4}))
    feats, anchors, K, size = _u_map_and_anchors()
    feats = torch.cat([feats, feats.flip(-1)], dim=2)  # 2 channels: u and W - 1 - u
    swapped = anchors[:, :, [1, 0, 2, 3]]
    a = net._ground(feats, anchors, K, size, "o")
    b = net._ground(feats, swapped, K, size, "o")
    assert a.shape == (1, 1, SMALL["width"]) and not torch.allclose(a, b)
    moved = anchors.clone()
    moved[..., 2, 2] = -3.0  # still behind the camera: the output must not change
    torch.testing.assert_close(net._ground(feats, moved, K, size, "o"), a)
    with pytest.raises(Exception, match="grounding_tokens"):
        ModelConfig(grounding_tokens="max")


def test_hand_keypoint_tokens_carry_the_detection_relative_to_the_anchor():
    """With `hand_keypoint_tokens`, each hand token ends in (keypoint - projected anchor) / KEYPOINT_SCALE_PX,
    clipped, zero for an invisible anchor or a missing (NaN) keypoint; a model without it ignores keypoints."""
    from dhoi_bench.core.model.network import KEYPOINT_CLIP, KEYPOINT_SCALE_PX

    torch.manual_seed(0)
    cfg = ModelConfig(**{**SMALL, "feature_dim": 1}, hand_keypoint_tokens=True)
    net = RefinementNet(cfg)
    d = cfg.anchor_dim
    assert net.phi_h.in_features == 21 * (d + 3)
    net.phi_h = torch.nn.Identity()
    feats, anchors, K, size = _u_map_and_anchors()  # anchor 0 at (60, 60), 1 at (50, 40), 2 behind, 3 outside
    kp = torch.tensor([[[[62.0, 56.0], [50.0 + 100.0, 40.0], [0.0, 0.0], [float("nan"), 0.0]]]])
    out = net._ground(feats, anchors, K, size, "h", kp).view(1, 1, 4, d + 3)[..., -2:]
    want = torch.tensor([[2.0 / KEYPOINT_SCALE_PX, -4.0 / KEYPOINT_SCALE_PX], [KEYPOINT_CLIP, 0.0], [0, 0], [0, 0]])
    torch.testing.assert_close(out[0, 0], want)
    full = RefinementNet(ModelConfig(**{**SMALL}, hand_keypoint_tokens=True))
    z, y, n, cond = _inputs()
    with pytest.raises(Exception, match="hand_keypoints"):
        full(z, y, n, cond)
    cond.hand_keypoints = torch.full((2, 6, 21, 2), 100.0)
    for head in (full.head_h, full.head_o):
        torch.nn.init.normal_(head[-1].weight, std=0.1)
    a = full(z, y, n, cond)
    cond.hand_keypoints = cond.hand_keypoints + 3.0
    assert not torch.allclose(a, full(z, y, n, cond))
    with pytest.raises(Exception, match="hand_keypoint_tokens needs"):
        ModelConfig(grounding_tokens="mean", hand_keypoint_tokens=True)


def test_network_hand_joints_are_in_the_joints_2d_order(tiny_synth):
    """The hand anchors the keypoint tokens pair with `joints_2d` columns: the network's decoded GT joints,
    projected, land on the dataset's 2D labels."""
    from dhoi_bench.core.data.dexycb import DexYCB
    from dhoi_bench.core.state import trajectory_to_state

    clip = DexYCB(tiny_synth, "s0", "all")[0]
    traj = clip.trajectory
    net = RefinementNet(ModelConfig(**SMALL))
    x = trajectory_to_state(traj, as_tensor=True).float()[None]
    _, joints = net.decode_hand(x, torch.as_tensor(traj.betas, dtype=torch.float32)[None],
                                torch.tensor([traj.side == "left"]))
    uv, _ = project_points(joints, torch.as_tensor(traj.K, dtype=torch.float32)[None])
    err = (uv[0] - torch.as_tensor(clip.joints_2d, dtype=torch.float32)).norm(dim=-1)
    assert err.max() < 0.5, err.max()


def test_parameter_count_of_default_model():
    n = sum(p.numel() for p in RefinementNet().parameters())
    assert 2e5 < n < 1.2e6
