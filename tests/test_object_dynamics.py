"""Object Newton-Euler wrench against MuJoCo's inverse dynamics of a free body, and the finite-difference scheme."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from dhoi_bench.core.errors import ShapeError, ValidationError
from dhoi_bench.core.physics.object_dynamics import mass_properties, newton_euler_wrench, object_kinematics, object_wrench

MASS = 0.37
COM_BODY = np.array([0.03, -0.02, 0.05])
GRAVITY = np.array([0.3, -9.7, 1.1])  # deliberately not along an axis


def _inertia_body() -> np.ndarray:
    Q = Rotation.from_rotvec([0.4, -0.3, 0.8]).as_matrix()
    return Q @ np.diag([2e-3, 3e-3, 4.5e-3]) @ Q.T  # non-diagonal in the mesh frame


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.stack([np.stack([c, -s, 0 * a], -1), np.stack([s, c, 0 * a], -1),
                     np.stack([0 * a, 0 * a, 1 + 0 * a], -1)], -2)


def _ry(b):
    c, s = np.cos(b), np.sin(b)
    return np.stack([np.stack([c, 0 * b, s], -1), np.stack([0 * b, 1 + 0 * b, 0 * b], -1),
                     np.stack([-s, 0 * b, c], -1)], -2)


def _analytic(s: np.ndarray):
    """Smooth trajectory R = Rz(alpha) Ry(beta), mesh origin p(s); exact w, wdot (world) and com acceleration."""
    al, ald, aldd = 1.3 * s + 0.4 * np.sin(2 * s), 1.3 + 0.8 * np.cos(2 * s), -1.6 * np.sin(2 * s)
    be, bed, bedd = 0.7 * np.sin(1.5 * s) + 0.2, 1.05 * np.cos(1.5 * s), -1.575 * np.sin(1.5 * s)
    R = _rz(al) @ _ry(be)
    ez = np.array([0.0, 0.0, 1.0])
    ey_w = _rz(al) @ np.array([0.0, 1.0, 0.0])
    w = ald[:, None] * ez + bed[:, None] * ey_w
    wd = aldd[:, None] * ez + bedd[:, None] * ey_w + (bed * ald)[:, None] * np.cross(ez, ey_w)
    p = np.stack([0.1 * np.sin(s), 0.2 * np.cos(0.5 * s), 0.05 * s ** 2], -1)
    pdd = np.stack([-0.1 * np.sin(s), -0.05 * np.cos(0.5 * s), 0.1 + 0 * s], -1)
    rc = R @ COM_BODY
    com_acc = pdd + np.cross(wd, rc) + np.cross(w, np.cross(w, rc))
    return R, p, w, wd, pdd, com_acc


def _mujoco_free_body(inertia: np.ndarray) -> tuple[mujoco.MjModel, mujoco.MjData]:
    I = inertia
    xml = f"""<mujoco><option gravity="{GRAVITY[0]} {GRAVITY[1]} {GRAVITY[2]}"/>
    <worldbody><body name="obj"><freejoint name="free"/>
    <inertial pos="{COM_BODY[0]} {COM_BODY[1]} {COM_BODY[2]}" mass="{MASS}"
      fullinertia="{I[0,0]} {I[1,1]} {I[2,2]} {I[0,1]} {I[0,2]} {I[1,2]}"/>
    </body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    return model, mujoco.MjData(model)


def _mujoco_to_com_wrench(qfrc: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Free-joint generalized force [world force; body-frame torque about the origin] -> world wrench at the com."""
    f = qfrc[:3]
    tau_origin_world = R @ qfrc[3:]
    tau_com = tau_origin_world - np.cross(R @ COM_BODY, f)
    return np.concatenate([f, tau_com])


def test_newton_euler_matches_mujoco_inverse_on_exact_kinematics():
    s = np.linspace(0.0, 3.0, 25)
    R, p, w, wd, pdd, com_acc = _analytic(s)
    inertia = _inertia_body()
    model, data = _mujoco_free_body(inertia)
    ours = newton_euler_wrench(torch.tensor(R), torch.tensor(w), torch.tensor(wd), torch.tensor(com_acc),
                               MASS, inertia, GRAVITY).numpy()
    for i in range(len(s)):
        quat = Rotation.from_matrix(R[i]).as_quat(scalar_first=True)
        data.qpos[:] = np.concatenate([p[i], quat])
        pd = np.array([0.1 * np.cos(s[i]), -0.1 * np.sin(0.5 * s[i]), 0.1 * s[i]])  # d p / ds
        data.qvel[:] = np.concatenate([pd, R[i].T @ w[i]])  # free joint: world linear, body-frame angular
        data.qacc[:] = np.concatenate([pdd[i], R[i].T @ wd[i]])  # body-frame wdot (w x w = 0)
        mujoco.mj_inverse(model, data)
        ref = _mujoco_to_com_wrench(data.qfrc_inverse.copy(), R[i])
        np.testing.assert_allclose(ours[i], ref, rtol=1e-9, atol=1e-10)
    assert np.abs(ours[:, 3:]).max() > 1e-3  # the torques are not trivially zero


def test_finite_difference_wrench_converges_second_order():
    inertia = _inertia_body()
    errs = []
    for fps in (100.0, 200.0, 400.0):
        s = np.arange(0.0, 2.0 + 1e-9, 1.0 / fps)
        R, p, w, wd, _, com_acc = _analytic(s)
        ref = newton_euler_wrench(torch.tensor(R), torch.tensor(w), torch.tensor(wd), torch.tensor(com_acc),
                                  MASS, inertia, GRAVITY).numpy()
        kin = object_kinematics(torch.tensor(R), torch.tensor(p), COM_BODY, fps)
        np.testing.assert_allclose(kin.ang_vel[1:-1].numpy(), w[1:-1], atol=5e-3 * (100 / fps) ** 2)
        est = object_wrench(torch.tensor(R), torch.tensor(p), MASS, inertia, COM_BODY, fps, GRAVITY).numpy()
        errs.append(np.abs(est[1:-1] - ref[1:-1]).max())
        # one-sided ends are first order but still close
        assert np.abs(est[[0, -1]] - ref[[0, -1]]).max() < 0.05 * (100 / fps)
    assert errs[0] < 1e-3
    for a, b in zip(errs, errs[1:]):
        assert 3.5 < a / b < 4.5, errs  # O(dt^2)


def test_constant_spin_about_principal_axis_gives_zero_torque():
    Q = Rotation.from_rotvec([0.4, -0.3, 0.8]).as_matrix()
    inertia = _inertia_body()
    R0 = Rotation.from_rotvec([1.0, 0.5, -0.2]).as_matrix()
    fps, T = 30.0, 12
    s = np.arange(T) / fps
    for axis, expect_zero in ((Q[:, 1], True), (Q[:, 1] + 0.5 * Q[:, 2], False)):
        w_body = 7.0 * axis  # ~ 0.23 rad per frame
        R = R0 @ Rotation.from_rotvec(s[:, None] * w_body).as_matrix()
        t = np.tile([0.1, 0.2, 0.3], (T, 1)) - R @ COM_BODY  # com at rest
        wrench = object_wrench(torch.tensor(R), torch.tensor(t), MASS, inertia, COM_BODY, fps, GRAVITY).numpy()
        np.testing.assert_allclose(wrench[:, :3], np.tile(-MASS * GRAVITY, (T, 1)), atol=1e-9)
        kin = object_kinematics(torch.tensor(R), torch.tensor(t), COM_BODY, fps)
        np.testing.assert_allclose(kin.ang_vel.numpy(), np.tile(R0 @ w_body, (T, 1)), atol=1e-9)
        if expect_zero:
            assert np.abs(wrench[:, 3:]).max() < 1e-10
        else:  # gyroscopic torque w x I w, non-zero off a principal axis
            assert np.abs(wrench[:, 3:]).max() > 1e-3


def test_object_wrench_float32_batched_and_differentiable():
    s = np.linspace(0, 1, 31)
    R, p, *_ = _analytic(s)
    inertia = _inertia_body()
    R64, p64 = torch.tensor(R), torch.tensor(p)
    ref = object_wrench(R64, p64, MASS, inertia, COM_BODY, 30.0, GRAVITY)
    batch = object_wrench(torch.stack([R64, R64]).float(), torch.stack([p64, p64]).float(),
                          MASS, inertia, COM_BODY, 30.0, GRAVITY)
    assert batch.shape == (2, 31, 6) and batch.dtype == torch.float32
    np.testing.assert_allclose(batch[1].double().numpy(), ref.numpy(), rtol=1e-3, atol=1e-3)

    ps = p64[:5].clone().requires_grad_(True)
    aa = torch.tensor(Rotation.from_matrix(R[:5]).as_rotvec(), requires_grad=True)
    mass = torch.tensor(MASS, dtype=torch.float64, requires_grad=True)
    from dhoi_bench.core.rotations import so3_exp

    def fn(aa_, p_, m_):
        return object_wrench(so3_exp(aa_), p_, m_, inertia, COM_BODY, 30.0, GRAVITY)

    assert torch.autograd.gradcheck(fn, (aa, ps, mass))


def test_shape_and_value_errors():
    R = torch.eye(3).expand(2, 3, 3)
    with pytest.raises(ShapeError, match="at least 3 frames"):
        object_wrench(R, torch.zeros(2, 3), 1.0, np.eye(3), np.zeros(3), 30.0, GRAVITY)
    with pytest.raises(ShapeError):
        object_wrench(torch.eye(3).expand(4, 3, 3), torch.zeros(5, 3), 1.0, np.eye(3), np.zeros(3), 30.0, GRAVITY)
    with pytest.raises(ValidationError, match="fps"):
        object_wrench(torch.eye(3).expand(4, 3, 3), torch.zeros(4, 3), 1.0, np.eye(3), np.zeros(3), 0.0, GRAVITY)


def test_mass_properties_box_matches_analytic_and_trimesh():
    ext = np.array([0.06, 0.10, 0.20])
    box = trimesh.creation.box(extents=ext)
    box.apply_translation([0.01, -0.03, 0.07])
    mass = 0.5
    com, inertia = mass_properties(box, mass)
    np.testing.assert_allclose(com, [0.01, -0.03, 0.07], atol=1e-12)
    a, b, c = ext
    expected = mass / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])
    np.testing.assert_allclose(inertia, expected, rtol=1e-10, atol=1e-14)
    ref = box.copy()
    ref.density = mass / box.volume
    np.testing.assert_allclose(inertia, ref.moment_inertia, rtol=1e-10)
    np.testing.assert_allclose(ref.mass, mass)


def test_mass_properties_rejects_open_mesh_and_bad_mass():
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    open_mesh = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)
    with pytest.raises(ValidationError, match="watertight"):
        mass_properties(open_mesh, 1.0)
    with pytest.raises(ValidationError, match="mass"):
        mass_properties(box, -1.0)
