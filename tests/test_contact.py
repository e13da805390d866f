"""Contact gating, grasp map, contact-force inference and actuation against hand computations."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dhoi_bench.core.physics.contact import (
    active_actuation, anchor_surface_query, contact_gate, grasp_map, infer_contact_forces, pose_points,
)
from dhoi_bench.core.errors import ShapeError, ValidationError

RADIUS = 0.04


def _sphere_grasp(B: int, seed: int = 0):
    """B frames of 6 anchors on a sphere of radius 4 cm around a random com; outward normals."""
    g = torch.Generator().manual_seed(seed)
    com = torch.randn(B, 3, generator=g, dtype=torch.float64) * 0.1
    dirs = torch.randn(B, 6, 3, generator=g, dtype=torch.float64)
    normals = dirs / dirs.norm(dim=-1, keepdim=True)
    anchors = com[:, None, :] + RADIUS * normals
    return g, com, anchors, normals


def test_grasp_map_matches_sum_of_forces_and_moments():
    g, com, anchors, _ = _sphere_grasp(4)
    f = torch.randn(4, 18, generator=g, dtype=torch.float64)
    G = grasp_map(anchors, com)
    assert G.shape == (4, 6, 18)
    fk = f.reshape(4, 6, 3)
    r = anchors - com[:, None]
    expected = torch.cat([fk.sum(1), torch.linalg.cross(r, fk, dim=-1).sum(1)], dim=-1)
    torch.testing.assert_close(G @ f[..., None], expected[..., None])


def test_feasible_wrench_is_reproduced_and_ungated_anchors_get_zero():
    g, com, anchors, _ = _sphere_grasp(16)
    gate = torch.tensor([1, 0, 1, 1, 0, 1], dtype=torch.float64).expand(16, 6)
    f_true = torch.randn(16, 6, 3, generator=g, dtype=torch.float64) * gate[..., None]
    G = grasp_map(anchors, com)
    w = (G @ f_true.reshape(16, 18, 1))[..., 0]
    f = infer_contact_forces(G, w, gate)
    assert (f.reshape(16, 6, 3)[:, [1, 4]] == 0).all()
    torch.testing.assert_close((G @ f[..., None])[..., 0], w, atol=1e-6, rtol=0)
    # minimum-norm: never larger than the force that generated the wrench
    assert (f.norm(dim=-1) <= f_true.reshape(16, 18).norm(dim=-1) + 1e-9).all()


def test_no_gated_anchor_gives_zero_and_single_anchor_fits_force_part():
    _, com, anchors, _ = _sphere_grasp(3)
    G = grasp_map(anchors, com)
    w = torch.tensor([[0.0, 0.0, 4.0, 0.01, 0.0, 0.0]], dtype=torch.float64).expand(3, 6)
    f0 = infer_contact_forces(G, w, torch.zeros(3, 6, dtype=torch.float64))
    assert (f0 == 0).all()
    gate1 = torch.zeros(3, 6, dtype=torch.float64)
    gate1[:, 2] = 1
    # rank-deficient: the result is the least-squares fit of the row-scaled system (torque rows / |r|)
    r = (anchors[:, 2] - com).numpy()
    for dtype, tol in ((torch.float64, 1e-7), (torch.float32, 1e-3)):
        f1 = infer_contact_forces(G.to(dtype), w.to(dtype), gate1.to(dtype))
        assert torch.isfinite(f1).all()
        assert (f1.reshape(3, 6, 3)[:, [0, 1, 3, 4, 5]] == 0).all()
        for b in range(3):
            S = np.diag([1, 1, 1] + [1 / np.linalg.norm(r[b])] * 3)
            ref = np.linalg.lstsq(S @ G[b, :, 6:9].numpy(), S @ w[b].numpy(), rcond=None)[0]
            np.testing.assert_allclose(f1[b, 6:9].double().numpy(), ref, atol=tol * np.abs(ref).max())


def test_pushing_only_with_normals():
    g, com, anchors, normals = _sphere_grasp(32, seed=3)
    gate = torch.ones(32, 6, dtype=torch.float64)
    # a feasible pushing grasp: inward normal forces plus small tangential parts
    push = 1.0 + torch.rand(32, 6, 1, generator=g, dtype=torch.float64)
    tang = torch.randn(32, 6, 3, generator=g, dtype=torch.float64) * 0.2
    tang = tang - (tang * normals).sum(-1, keepdim=True) * normals
    f_true = -push * normals + tang
    G = grasp_map(anchors, com)
    w = (G @ f_true.reshape(32, 18, 1))[..., 0] + torch.tensor([0, 0, 3.0, 0, 0, 0], dtype=torch.float64)
    f_free = infer_contact_forces(G, w, gate)
    assert ((f_free.reshape(32, 6, 3) * normals).sum(-1) > 1e-3).any()  # unconstrained min-norm does pull
    f = infer_contact_forces(G, w, gate, normals=normals)
    fn = (f.reshape(32, 6, 3) * normals).sum(-1)
    assert (fn <= 1e-12).all()
    resid = ((G @ f[..., None])[..., 0] - w).norm(dim=-1) / w.norm(dim=-1)
    assert resid.median() < 1e-6  # the active set finds an exact pushing solution in most frames
    assert resid.max() < 0.2


def test_infer_contact_forces_gradcheck():
    _, com, anchors, normals = _sphere_grasp(1, seed=5)
    gate = torch.tensor([[1, 1, 1, 0, 1, 1]], dtype=torch.float64)
    anchors = anchors.clone().requires_grad_(True)
    w = torch.tensor([[0.1, -0.2, 3.0, 0.01, -0.02, 0.005]], dtype=torch.float64, requires_grad=True)
    for nrm in (None, normals):
        def fn(p_, w_):
            return infer_contact_forces(grasp_map(p_, com), w_, gate, normals=nrm, damping=1e-6)
        assert torch.autograd.gradcheck(fn, (anchors, w))


def test_surface_query_and_gate():
    g = torch.Generator().manual_seed(1)
    d = torch.randn(500, 3, generator=g, dtype=torch.float64)
    pts_body = RADIUS * d / d.norm(dim=-1, keepdim=True)
    R = torch.linalg.qr(torch.randn(2, 3, 3, generator=g, dtype=torch.float64))[0]
    t = torch.randn(2, 3, generator=g, dtype=torch.float64) * 0.1
    pts = pose_points(pts_body, R, t)
    nrm = pose_points(pts_body / RADIUS, R, torch.zeros_like(t))
    anchors = t[:, None, :] + torch.tensor([[0.0, 0, 0.02], [0.0, 0.05, 0], [0.2, 0, 0]], dtype=torch.float64)
    q = anchor_surface_query(anchors, pts)
    brute = np.array([[np.min(np.linalg.norm(pts[b].numpy() - anchors[b, k].numpy(), axis=-1)) for k in range(3)]
                      for b in range(2)])
    np.testing.assert_allclose(q.distance.numpy(), brute, rtol=1e-12)
    qs = anchor_surface_query(anchors, pts, nrm)
    assert (qs.distance[:, 0] < 0).all() and (qs.distance[:, 1:] > 0).all()  # inside is negative
    gate = contact_gate(qs.distance, 0.015)
    assert gate.tolist() == [[1.0, 1.0, 0.0]] * 2
    with pytest.raises(ValidationError):
        contact_gate(qs.distance, -1.0)


def test_active_actuation_sign_and_virtual_work():
    g = torch.Generator().manual_seed(2)
    J = torch.randn(5, 18, 51, generator=g, dtype=torch.float64)
    f = torch.randn(5, 18, generator=g, dtype=torch.float64)
    tau = torch.randn(5, 51, generator=g, dtype=torch.float64)
    a = active_actuation(tau, J, f)
    dq = torch.randn(5, 51, generator=g, dtype=torch.float64)
    # virtual work: (a - tau) . dq = f . (J dq)
    torch.testing.assert_close(((a - tau) * dq).sum(-1), (f * (J @ dq[..., None])[..., 0]).sum(-1))
    # hand computation: a point-mass "hand" q = its position (J = I) pushing the object up with 2 N needs +2 N
    a1 = active_actuation(torch.tensor([0.0, 0.0, 4.9]), torch.eye(3), torch.tensor([0.0, 0.0, 2.0]))
    torch.testing.assert_close(a1, torch.tensor([0.0, 0.0, 6.9]))
    with pytest.raises(ShapeError):
        active_actuation(tau, J, f[..., :12])
