"""Hand dynamics against MuJoCo (mj_inverse, mj_fullM, mj_jacSite), autograd and hand-computed cases."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dhoi_bench.core.physics.dynamics import MANO_PARENTS, HandDynamics
from dhoi_bench.core.physics.mass_properties import mesh_part_mass_properties, part_surfaces
from dhoi_bench.core.errors import NotAvailableError, ShapeError, ValidationError
from dhoi_bench.core.physics.kinematics import finite_differences, generalized_coordinates, trajectory_state
from dhoi_bench.core.rotations import euler_zxy_to_matrix

GRAVITY = (0.4, -1.3, -9.7)  # deliberately not axis-aligned
RANDOM_TREE = (-1, 0, 0, 1, 2, 2, 0, 3, 6, 4, 1, 9, 5, 5, 8, 7)  # exercises every gather/scatter case


def synthetic_model(parents=MANO_PARENTS, seed: int = 0) -> HandDynamics:
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(16, 3)) * 0.03
    mass = rng.uniform(0.005, 0.05, 16)
    com = J + rng.normal(size=(16, 3)) * 0.01
    inertia = []
    for j in range(16):
        d = rng.uniform(0.01, 0.04, 3)
        R = Rotation.random(random_state=seed * 100 + j).as_matrix()
        box = mass[j] / 12 * np.diag([d[1] ** 2 + d[2] ** 2, d[0] ** 2 + d[2] ** 2, d[0] ** 2 + d[1] ** 2])
        inertia.append(R @ box @ R.T)
    hd = HandDynamics.from_arrays(parents, J, mass, com, np.stack(inertia), gravity=GRAVITY)
    if tuple(parents) != MANO_PARENTS:
        hd.anchor_link_ids = [15, 11, 13, 14, 12, 0]
        hd.anchor_offsets = rng.normal(size=(6, 3)) * 0.02
    return hd


def mj_pair(hd: HandDynamics):
    m = mujoco.MjModel.from_xml_string(hd.to_mjcf())
    return m, mujoco.MjData(m), hd.mjcf_dof_ids(m)


def random_states(n: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 51, generator=g, dtype=torch.float64) * 1.5
    return q, torch.randn(n, 51, generator=g, dtype=torch.float64) * 3, torch.randn(n, 51, generator=g,
                                                                                   dtype=torch.float64) * 10


@pytest.fixture(scope="module", params=[MANO_PARENTS, RANDOM_TREE], ids=["mano_tree", "random_tree"])
def model(request):
    return synthetic_model(request.param)


def test_inverse_dynamics_matches_mj_inverse(model):
    m, d, ids = mj_pair(model)
    q, qd, qdd = random_states(12)
    tau = model.inverse_dynamics(q, qd, qdd).numpy()
    for i in range(len(q)):
        d.qpos[ids], d.qvel[ids], d.qacc[ids] = q[i].numpy(), qd[i].numpy(), qdd[i].numpy()
        mujoco.mj_inverse(m, d)
        ref = d.qfrc_inverse[ids]
        assert np.abs(tau[i] - ref).max() <= 1e-8 * np.abs(ref).max()


def test_mass_matrix_matches_mj_fullM(model):
    m, d, ids = mj_pair(model)
    q, _, _ = random_states(4, seed=2)
    M = model.mass_matrix(q).numpy()
    for i in range(len(q)):
        d.qpos[ids] = q[i].numpy()
        mujoco.mj_forward(m, d)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        ref = full[np.ix_(ids, ids)]
        assert np.abs(M[i] - ref).max() <= 1e-10 * np.abs(ref).max()
        np.testing.assert_allclose(M[i], M[i].T, atol=1e-14)


def test_point_jacobian_matches_mj_jac_and_autograd(model):
    m, d, ids = mj_pair(model)
    q, _, _ = random_states(3, seed=3)
    link_ids, offsets = model.anchor_link_ids, model.anchor_offsets
    jac = model.point_jacobian(q, link_ids, offsets).numpy()  # (3, 18, 51)
    pos = model.point_positions(q, link_ids, offsets).numpy()
    assert jac.shape == (3, 18, 51)
    for i in range(len(q)):
        d.qpos[ids] = q[i].numpy()
        mujoco.mj_forward(m, d)
        for k in range(6):
            sid = m.site(f"anchor{k}").id
            jp = np.zeros((3, m.nv))
            mujoco.mj_jacSite(m, d, jp, None, sid)
            np.testing.assert_allclose(jac[i, 3 * k:3 * k + 3], jp[:, ids], atol=1e-12)
            np.testing.assert_allclose(pos[i, k], d.site_xpos[sid], atol=1e-12)
    auto = torch.autograd.functional.jacobian(
        lambda x: model.point_positions(x, link_ids, offsets).reshape(-1), q[0])
    np.testing.assert_allclose(jac[0], auto.numpy(), atol=1e-12)


def test_static_hand_needs_its_weight():
    hd = synthetic_model()
    q, _, _ = random_states(5, seed=4)
    g = torch.tensor(GRAVITY, dtype=torch.float64)
    tau = hd.gravity_torque(q)
    torch.testing.assert_close(tau[:, :3], (-hd.total_mass * g).expand(5, 3), rtol=1e-12, atol=1e-12)
    assert hd.total_mass == pytest.approx(float(hd.link_mass.sum()), rel=1e-15)
    # hand-computed: a single heavy link 0 (others ~0) at the root, offset com r: torque = r x (-m g)
    light = HandDynamics.from_arrays(MANO_PARENTS, hd.joints_rest, [2.0] + [1e-9] * 15,
                                     hd.joints_rest + torch.tensor([0.01, 0.02, -0.03], dtype=torch.float64),
                                     torch.eye(3, dtype=torch.float64).expand(16, 3, 3) * 1e-6, gravity=(0, 0, -10))
    t0 = light.gravity_torque(torch.zeros(51, dtype=torch.float64))
    # root hinges at q = 0 are world z, x, y; torque = r x f, f = (0, 0, 20)
    r, f = np.array([0.01, 0.02, -0.03]), np.array([0.0, 0.0, 20.0])
    tq = np.cross(r, f)
    np.testing.assert_allclose(t0[3:6].numpy(), [tq[2], tq[0], tq[1]], atol=1e-9)


def test_float32_agrees_with_float64_and_batch_dims():
    hd = synthetic_model()
    q, qd, qdd = random_states(20, seed=5)
    t64 = hd.inverse_dynamics(q, qd, qdd)
    t32 = hd.inverse_dynamics(q.float(), qd.float(), qdd.float())
    assert t32.dtype == torch.float32
    assert (t32.double() - t64).abs().max() <= 1e-5 * t64.abs().max()
    tbt = hd.inverse_dynamics(q.reshape(4, 5, 51), qd.reshape(4, 5, 51), qdd.reshape(4, 5, 51))
    assert tbt.shape == (4, 5, 51)
    torch.testing.assert_close(tbt.reshape(20, 51), t64, rtol=0, atol=0)
    with pytest.raises(ShapeError):
        hd.inverse_dynamics(q[:, :50], qd[:, :50], qdd[:, :50])


def test_gradcheck_inverse_dynamics():
    hd = synthetic_model(RANDOM_TREE)
    q, qd, qdd = (x[:2].clone().requires_grad_() for x in random_states(2, seed=6))
    assert torch.autograd.gradcheck(hd.inverse_dynamics, (q, qd, qdd), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_invalid_models_raise():
    hd = synthetic_model()
    with pytest.raises(ValidationError):
        HandDynamics.from_arrays([0] * 16, hd.joints_rest, hd.link_mass, hd.link_com, hd.link_inertia)
    with pytest.raises(ValidationError):
        HandDynamics.from_arrays(MANO_PARENTS, hd.joints_rest, -hd.link_mass, hd.link_com, hd.link_inertia)
    other = HandDynamics.from_arrays(RANDOM_TREE, hd.joints_rest, hd.link_mass, hd.link_com, hd.link_inertia)
    with pytest.raises(NotAvailableError):
        other.anchor_link_ids


def _kernel_args(hd: HandDynamics, schedule: str, dtype=torch.float64):
    """(schedule, params, order, inv_order) of `rnea_forward`/`rnea_vjp` for the per-depth or per-link walk."""
    from dhoi_bench.core.physics.rnea import depth_schedule

    p, g, o, io = hd._params(dtype, torch.device("cpu"))
    if schedule == "depth":
        return depth_schedule(hd._levels, g), p, o, io
    return hd._link_schedule, hd._link_params(dtype, torch.device("cpu")), None, None


@pytest.mark.parametrize("schedule", ["depth", "link"])
def test_adjoint_kernel_equals_autograd(model, schedule):
    """The hand-written backward (`rnea_vjp`) = autograd through the forward kernel, for all three inputs, on both
    walks of the tree; also with per-frame inertial parameters and gravity (as the batched physics loss uses)."""
    from dhoi_bench.core.physics.rnea import rnea_forward, rnea_vjp

    sch, p, o, io = _kernel_args(model, schedule)
    q, qd, qdd = random_states(9, seed=11)
    g = torch.Generator().manual_seed(12)
    lam = torch.randn(9, 51, generator=g, dtype=torch.float64)
    per_frame = tuple(x * (1.0 + 0.1 * torch.rand(16, 9, generator=g, dtype=torch.float64)) for x in p)
    grav_frames = model.gravity[:, None] + torch.randn(3, 9, generator=g, dtype=torch.float64)
    for params, grav in ((p, model.gravity), (per_frame, grav_frames)):
        xs = [x.clone().requires_grad_() for x in (q, qd, qdd)]
        tau_t = rnea_forward(sch, *(x.t() for x in xs), grav, params, o, io)
        ref = torch.autograd.grad((tau_t * lam.t()).sum(), xs)
        got = rnea_vjp(sch, q.t(), qd.t(), qdd.t(), grav, params, lam.t(), o, io)
        for a, b in zip(got, ref):
            assert (a.t() - b).abs().max() <= 1e-12 * b.abs().max()
    # both walks give the same forward values
    tau = rnea_forward(sch, q.t(), qd.t(), qdd.t(), model.gravity, p, o, io).t()
    torch.testing.assert_close(tau, model.inverse_dynamics(q, qd, qdd), rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("schedule", ["depth", "link"])
def test_gradcheck_adjoint_function(schedule):
    """float64 gradcheck of `RneaFunction` (the compiled path's autograd node) with the eager kernels bound."""
    from dhoi_bench.core.physics.rnea import RneaFunction, rnea_forward, rnea_vjp, transpose_copy

    hd = synthetic_model(RANDOM_TREE)
    sch, p, o, io = _kernel_args(hd, schedule)
    fwd = lambda q, qd, qdd: rnea_forward(sch, q, qd, qdd, hd.gravity, p, o, io)  # noqa: E731
    vjp = lambda q, qd, qdd, tb: rnea_vjp(sch, q, qd, qdd, hd.gravity, p, tb, o, io)  # noqa: E731
    q, qd, qdd = (x[:2].clone().requires_grad_() for x in random_states(2, seed=13))
    apply = lambda *x: RneaFunction.apply(fwd, vjp, transpose_copy, *x)  # noqa: E731
    assert torch.autograd.gradcheck(apply, (q, qd, qdd), eps=1e-6, atol=1e-6, rtol=1e-5)
    tau = apply(q, qd, qdd)
    torch.testing.assert_close(tau, hd.inverse_dynamics(q, qd, qdd), rtol=1e-13, atol=1e-13)


STAR_TREE = (-1,) + (0,) * 15  # two depths: the smallest per-depth RNEA graph (the kernel is unrolled per group)


def test_compiled_kernels_match_eager():
    """Inductor's compiled `rnea_forward` and `rnea_vjp` (torch.compile, the options `enable_compile` uses) = the
    eager kernels.

    Sized for CI: inference graphs of the per-depth walk of a two-depth tree (two groups; `enable_compile` compiles
    the same two functions over the 16 groups of `link_schedule`, whose eager values are checked against autograd
    and MuJoCo above), float64, static shapes (`dynamic=False`), compiled in-process (`compile_threads=1`).
    Tolerance 1e-12: both evaluate the same float64 expressions, inductor only fuses and reorders them. Cold inductor
    cache: 81 s wall (72 s CPU) on the 2 shared cores. The MANO tree's per-link kernels through `enable_compile`
    (dynamic shapes, float32) take 390-470 s cold (leaderboards/perf_dynamics.md).
    """
    from torch._inductor import config as inductor_config
    from torch._inductor.cpp_builder import get_cpp_compiler

    try:
        get_cpp_compiler()
    except Exception as exc:  # noqa: BLE001 - InvalidCxxCompiler and its kin
        pytest.skip(f"torch.compile's inductor backend needs a C++ compiler (g++ or clang++): {exc}")
    from dhoi_bench.core.physics.rnea import rnea_forward, rnea_vjp

    hd = synthetic_model(STAR_TREE)
    sch, p, o, io = _kernel_args(hd, "depth")
    q, qd, qdd = random_states(8, seed=7)
    lam = torch.randn(51, 8, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    args = (sch, q.t().contiguous(), qd.t().contiguous(), qdd.t().contiguous(), hd.gravity, p)
    opts = {"max_fusion_size": 1_000_000}
    try:
        with inductor_config.patch(compile_threads=1):
            tau_c = torch.compile(rnea_forward, dynamic=False, options=opts)(*args, o, io)
            grads_c = torch.compile(rnea_vjp, dynamic=False, options=opts)(*args, lam, o, io)
    finally:
        torch._dynamo.reset()
    tau_e, grads_e = rnea_forward(*args, o, io), rnea_vjp(*args, lam, o, io)
    torch.testing.assert_close(tau_c, tau_e, rtol=1e-12, atol=1e-12)
    for a, b in zip(grads_c, grads_e):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(tau_e.t(), hd.inverse_dynamics(q, qd, qdd), rtol=0, atol=0)


def test_enable_compile_routes_through_the_compiled_kernels_and_falls_back():
    """`enable_compile` swaps in torch.compile's forward and adjoint kernels (inference without grad, the
    `RneaFunction` node with grad) and keeps eager, with a warning, when compilation or a compiled call fails.

    Backend: dynamo's graph run as is (inductor's code is checked above), over the per-depth walk (small graphs:
    seconds to trace; the per-link walk's graphs take minutes); float32 as the warm-up, so that each graph is traced
    once."""
    runs = []

    def counting_backend(gm, example_inputs):
        def run(*args):
            runs.append(len(args))
            return gm.forward(*args)
        return run

    q, qd, qdd = (x.float() for x in random_states(16, seed=3))
    eager = synthetic_model(STAR_TREE)
    ref = eager.inverse_dynamics(q, qd, qdd)
    qg = q.clone().requires_grad_()
    eager.inverse_dynamics(qg, qd, qdd).square().sum().backward()
    ref_grad = qg.grad.clone()
    try:
        hd = synthetic_model(STAR_TREE)
        assert hd.enable_compile(walk="depth", backend=counting_backend) and hd.compiled
        assert len(runs) == 4  # the warm-ups: forward, adjoint, the two transposes
        assert hd.compile_seconds is not None and hd.compile_seconds > 0
        torch.testing.assert_close(hd.inverse_dynamics(q, qd, qdd), ref, rtol=1e-5, atol=1e-5)
        assert len(runs) == 4 + 4  # 3 transposes and the forward (another batch size, dynamic shapes: no retrace)
        qg.grad = None
        hd.inverse_dynamics(qg, qd, qdd).square().sum().backward()
        # transposes in (3) and of q's gradient (1), forward and adjoint; tau_bar = 2 tau has tau's layout, (N, 51)
        # with (Q, N) storage, and goes in without a copy
        assert len(runs) == 8 + 6
        torch.testing.assert_close(qg.grad, ref_grad, rtol=1e-4, atol=1e-4 * float(ref_grad.abs().max()))
        bad = synthetic_model(STAR_TREE)
        with pytest.raises(ValidationError):
            bad.enable_compile(walk="breadth")
        with pytest.warns(UserWarning, match="torch.compile of the RNEA kernel failed.*no_such_backend"):
            assert not bad.enable_compile(walk="depth", backend="no_such_backend")  # as an unavailable backend fails
        assert not bad.compiled
        torch.testing.assert_close(bad.inverse_dynamics(q, qd, qdd), ref, rtol=0, atol=0)

        def broken(*args):
            raise RuntimeError("compiled kernel crashed")
        hd._compiled = (broken, broken, broken)
        with pytest.warns(UserWarning, match="crashed.*falling back to eager"):
            torch.testing.assert_close(hd.inverse_dynamics(q, qd, qdd), ref, rtol=0, atol=0)
        assert not hd.compiled
    finally:
        torch._dynamo.reset()


# ---------------------------------------------------------------- mesh mass properties
def test_mesh_parts_add_up_to_trimesh_whole():
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.02)
    mesh.apply_scale([1.0, 0.7, 4.0])  # a finger-like solid along z
    mesh.apply_translation([0.01, -0.02, 0.03])
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    z = v[:, 2]
    sector = np.floor((z - z.min()) / (np.ptp(z) + 1e-9) * 16).clip(0, 15).astype(int)  # 16 slabs along z
    weights = np.eye(16)[sector] * 0.9 + 0.1 / 16
    J = np.stack([v[sector == j].mean(0) for j in range(16)])
    hd = HandDynamics.from_mesh(v, f, weights, J, density=1000.0)
    mesh.density = 1000.0
    assert hd.total_mass == pytest.approx(mesh.mass, rel=1e-12)
    com = (hd.link_mass[:, None] * hd.link_com).sum(0).numpy() / hd.total_mass
    np.testing.assert_allclose(com, mesh.center_mass, atol=1e-12)
    d = hd.link_com.numpy() - com
    I = (hd.link_inertia.numpy() + hd.link_mass.numpy()[:, None, None] * (
        np.einsum("pi,pi->p", d, d)[:, None, None] * np.eye(3) - np.einsum("pi,pj->pij", d, d))).sum(0)
    np.testing.assert_allclose(I, mesh.moment_inertia, rtol=1e-9, atol=1e-12)
    # each capped part is a closed solid: its properties do not depend on the reference point
    part = np.where(np.eye(16)[sector][f].sum(1).max(1) >= 2, np.eye(16)[sector][f].sum(1).argmax(1),
                    sector[f[:, 0]])
    tris, tp = part_surfaces(v, f, part)
    a = mesh_part_mass_properties(tris, tp, 16, 1000.0, reference=np.zeros(3))
    b = mesh_part_mass_properties(tris, tp, 16, 1000.0, reference=np.array([1.0, -2.0, 0.5]))
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-7, atol=1e-12)


# ---------------------------------------------------------------- generalized coordinates, finite differences
def test_finite_differences_exact_on_quadratics():
    rng = np.random.default_rng(8)
    fps, T = 30.0, 9
    t = np.arange(T)[:, None] / fps
    a, b, c = rng.normal(size=(3, 1, 5))
    q = a + b * t + c * t ** 2
    qd, qdd = finite_differences(q, fps)
    np.testing.assert_allclose(qd, b + 2 * c * t, atol=1e-9)
    np.testing.assert_allclose(qdd, np.broadcast_to(2 * c, qdd.shape), atol=1e-7)
    qd_t, qdd_t = finite_differences(torch.tensor(q).expand(2, T, 5), fps)
    np.testing.assert_allclose(qd_t[1].numpy(), qd, atol=1e-12)
    np.testing.assert_allclose(qdd_t[0].numpy(), qdd, atol=1e-9)
    with pytest.raises(ShapeError):
        finite_differences(q[:3], fps)


def test_generalized_coordinates_continuous_across_wrap():
    T = 40
    e = torch.zeros(T, 16, 3, dtype=torch.float64)
    e[:, 0, 0] = torch.linspace(2.8, 3.6, T)  # root yaw crosses +pi
    e[:, 3, 2] = torch.linspace(-2.9, -3.5, T)  # a finger's c crosses -pi
    e[:, 5, 1] = 0.3
    trans = torch.linspace(0, 0.1, T, dtype=torch.float64)[:, None] * torch.tensor([1.0, -2.0, 0.5])
    q = generalized_coordinates(euler_zxy_to_matrix(e), trans)
    assert q.shape == (T, 51)
    assert (q[1:] - q[:-1]).abs().max() < 0.1
    torch.testing.assert_close(q[:, 3:].reshape(T, 16, 3) - q[:1, 3:].reshape(1, 16, 3), e - e[:1])
    torch.testing.assert_close(q[:, :3], trans)


def test_trajectory_state_from_hoi_trajectory():
    from dhoi_bench.core.trajectory import HOITrajectory
    T, fps = 12, 30.0
    t = torch.arange(T, dtype=torch.float64) / fps
    e = torch.zeros(T, 16, 3, dtype=torch.float64)
    e[:, 2, 1] = 0.2 + 0.5 * t ** 2
    trans = torch.stack([t, t ** 2, 0 * t], -1)
    traj = HOITrajectory(hand_rotmats=euler_zxy_to_matrix(e).numpy(), hand_trans=trans.numpy(), betas=np.zeros(10),
                         side="right", obj_rotmat=np.tile(np.eye(3), (T, 1, 1)), obj_trans=np.zeros((T, 3)),
                         object_name="025_mug", fps=fps)
    q, qd, qdd = trajectory_state(traj)
    assert q.shape == qd.shape == qdd.shape == (T, 51)
    torch.testing.assert_close(qdd[:, 3 + 3 * 2 + 1], torch.full((T,), 1.0, dtype=torch.float64))
    torch.testing.assert_close(qd[:, 1], 2 * t)


# ---------------------------------------------------------------- the MANO hand
def _mano_layer():
    try:
        from dhoi_bench.core.hand.mano import ManoLayer, load_mano
        return ManoLayer(load_mano())
    except (ImportError, Exception) as exc:  # noqa: BLE001 - any failure means the hand is not there yet
        pytest.skip(f"bundled MANO hand not available: {type(exc).__name__}: {exc}")


def test_mano_hand_mass_and_mujoco():
    layer = _mano_layer()
    hd = HandDynamics.from_mano(layer, torch.zeros(10))
    volume = hd.total_mass / 1100.0
    trimesh = pytest.importorskip("trimesh")
    whole = trimesh.Trimesh(layer.model.v_template, layer.model.faces, process=False)
    assert volume == pytest.approx(abs(whole.volume), rel=1e-9)
    # An adult hand weighs 0.3-0.6 kg; the bundled hand has ~350 cm^3, 0.38 kg at 1100 kg/m^3.
    assert 0.3 < hd.total_mass < 0.6
    assert torch.all(hd.link_mass > 0)
    m, d, ids = mj_pair(hd)
    q, qd, qdd = random_states(4, seed=9)
    tau = hd.inverse_dynamics(q, qd, qdd).numpy()
    for i in range(len(q)):
        d.qpos[ids], d.qvel[ids], d.qacc[ids] = q[i].numpy(), qd[i].numpy(), qdd[i].numpy()
        mujoco.mj_inverse(m, d)
        assert np.abs(tau[i] - d.qfrc_inverse[ids]).max() <= 1e-8 * np.abs(d.qfrc_inverse[ids]).max()
