"""Lee controller: rotations, flatness feed-forward, mixing, gains files; the production
kernel (sim.controller.LeeKernel) against the readable reference (tests/reference_lee.py)."""

import numpy as np
import pytest
from reference_lee import lee_control, mix, motor_commands
from scipy.spatial.transform import Rotation

from sim.controller import LeeKernel, flat_feedforward_cm, load_gains, quat_to_rotmat
from sim.vehicle import load_vehicle


def flat_feedforward(acc, jerk, snap, yaw):
    """Row-major (B, 3) wrapper of the component-major production function."""
    cm = lambda a: np.ascontiguousarray(np.asarray(a, dtype=float).T)
    W, dW = flat_feedforward_cm(cm(acc), cm(jerk), cm(snap), np.cos(yaw), np.sin(yaw))
    return W.T, dW.T


def test_quat_to_rotmat_matches_scipy():
    q = np.random.default_rng(0).normal(size=(7, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    expected = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # scipy is (x, y, z, w)
    assert np.abs(quat_to_rotmat(q) - expected).max() < 1e-14


def _frame(acc, yaw):
    """Lee's desired frame built from a + g e3 and yaw (reference construction)."""
    t = acc + [0, 0, 9.81]
    z = t / np.linalg.norm(t)
    y = np.cross(z, [np.cos(yaw), np.sin(yaw), 0])
    y /= np.linalg.norm(y)
    return np.stack([np.cross(y, z), y, z], axis=-1)


def test_flatness_feedforward_matches_finite_differences():
    """W_d from jerk and dW_d from snap equal the derivatives of the desired frame along a
    smooth acceleration profile a(t)."""
    a = lambda t: np.array([2 * np.sin(1.3 * t), 1.5 * np.cos(0.7 * t), 0.8 * np.sin(2.1 * t)])
    j = lambda t: np.array([2.6 * np.cos(1.3 * t), -1.05 * np.sin(0.7 * t), 1.68 * np.cos(2.1 * t)])
    s = lambda t: np.array([-3.38 * np.sin(1.3 * t), -0.735 * np.cos(0.7 * t), -3.528 * np.sin(2.1 * t)])
    yaw, h = 0.4, 1e-5
    ts = np.array([0.1, 0.9, 1.7])
    W, dW = flat_feedforward(
        np.stack([a(t) for t in ts]), np.stack([j(t) for t in ts]), np.stack([s(t) for t in ts]), np.full(3, yaw)
    )

    def omega_fd(t):
        R0, R1, R2 = _frame(a(t - h), yaw), _frame(a(t), yaw), _frame(a(t + h), yaw)
        Wh = R1.T @ (R2 - R0) / (2 * h)
        return np.array([Wh[2, 1], Wh[0, 2], Wh[1, 0]])

    for i, t in enumerate(ts):
        assert W[i] == pytest.approx(omega_fd(t), abs=1e-6)
        assert dW[i] == pytest.approx((omega_fd(t + 1e-4) - omega_fd(t - 1e-4)) / 2e-4, abs=1e-4)
    assert np.abs(W).max() > 0.1  # a non-trivial profile


def test_hover_equilibrium_and_mixing():
    p, g = load_vehicle(), load_gains()
    allocation_inv = np.linalg.inv(p.allocation)
    B = 4
    pos, zero, R = np.zeros((B, 3)), np.zeros((B, 3)), np.tile(np.eye(3), (B, 1, 1))
    b1c = np.tile([1.0, 0, 0], (B, 1))
    f, M = lee_control(g, p.mass, p.inertia, pos, zero, R, zero, pos, zero, zero, b1c, zero, zero)
    assert f == pytest.approx(p.mass * 9.81) and np.abs(M).max() < 1e-15
    cmd = motor_commands(p, g, pos, zero, R, zero, pos, zero, zero, b1c, zero, zero)
    assert cmd == pytest.approx(np.full((B, 4), p.mass * 9.81 / 4))
    # mixing inverts the allocation, then saturates each motor to [0, max]
    w = np.array([[0.3, 1e-4, -2e-4, 3e-5]])
    m = mix(w[:, 0], w[:, 1:], allocation_inv, 1.0)
    assert p.allocation @ m[0] == pytest.approx(w[0])
    sat = mix(np.array([5.0, -1.0]), np.zeros((2, 3)), allocation_inv, p.max_motor_thrust)
    assert sat[0] == pytest.approx([p.max_motor_thrust] * 4) and (sat[1] == 0).all()


def test_position_error_tilts_the_right_way():
    """An error of -x (vehicle behind the reference) commands pitch toward +x: My > 0."""
    p, g = load_vehicle(), load_gains()
    z3 = np.zeros((1, 3))
    f, M = lee_control(
        g,
        p.mass,
        p.inertia,
        np.array([[-0.1, 0, 0]]),
        z3,
        np.eye(3)[None],
        z3,
        z3,
        z3,
        z3,
        np.array([[1.0, 0, 0]]),
        z3,
        z3,
    )
    assert M[0, 1] > 0 and abs(M[0, 0]) < 1e-12


def test_gains_file_and_errors(tmp_path):
    g = load_gains("crazyflie2")
    m = 0.027
    assert g.kx == pytest.approx((9 * m,) * 3) and g.kv == pytest.approx((7 * m,) * 3)
    assert g.kR == pytest.approx((0.0055, 0.0055, 0.01)) and g.kOmega == pytest.approx((0.0013, 0.0013, 0.002))
    bad = tmp_path / "q_lee.toml"
    bad.write_text("[q]\nkx = [1, 1]\nkv = [1, 1, 1]\nkR = [1, 1, 1]\nkOmega = [1, 1, 1]\n")
    with pytest.raises(ValueError, match=r"q_lee\.toml.*kx"):
        load_gains(bad)
    bad.write_text("[q]\nkx = [1, 1, 1]\nkv = [1, 1, 1]\nkR = [1, 1, 1]\nkOmega = [1, 1, 1]\nki = 2\n")
    with pytest.raises(ValueError, match="ki"):
        load_gains(bad)


def test_lee_control_matches_the_matrix_equations():
    """The vectorized reference equals a per-vehicle transcription of Lee et al.'s equations."""
    p, g = load_vehicle(), load_gains()
    rng = np.random.default_rng(3)
    B = 6
    q = rng.normal(size=(B, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quat_to_rotmat(q)
    pos, vel, om, rp, rv, ra, Wd, dWd = (0.3 * rng.normal(size=(B, 3)) for _ in range(8))
    yaw = rng.uniform(-3, 3, B)
    b1c = np.stack([np.cos(yaw), np.sin(yaw), 0 * yaw], 1)
    f, M = lee_control(g, p.mass, p.inertia, pos, vel, R, om, rp, rv, ra, b1c, Wd, dWd)
    J = np.diag(p.inertia)
    hat = lambda v: np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    for i in range(B):
        F = -np.multiply(g.kx, pos[i] - rp[i]) - np.multiply(g.kv, vel[i] - rv[i]) + p.mass * (ra[i] + [0, 0, 9.81])
        b3 = F / np.linalg.norm(F)
        b2 = np.cross(b3, b1c[i])
        b2 /= np.linalg.norm(b2)
        Rd = np.stack([np.cross(b2, b3), b2, b3], axis=1)
        A = Rd.T @ R[i] - R[i].T @ Rd
        eR = 0.5 * np.array([A[2, 1], A[0, 2], A[1, 0]])
        eW = om[i] - R[i].T @ Rd @ Wd[i]
        Mi = (
            -np.multiply(g.kR, eR)
            - np.multiply(g.kOmega, eW)
            + np.cross(om[i], J @ om[i])
            - J @ (hat(om[i]) @ R[i].T @ Rd @ Wd[i] - R[i].T @ Rd @ dWd[i])
        )
        assert f[i] == pytest.approx(F @ R[i][:, 2], rel=1e-12)
        assert M[i] == pytest.approx(Mi, rel=1e-9, abs=1e-15)


def _kernel_vs_reference(p, g):
    """Max |LeeKernel - reference| motor commands over a random batch, and the feed-forward
    the kernel used (its gain switches applied)."""
    B, r = 37, np.random.default_rng(0)
    q = r.standard_normal((B, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quat_to_rotmat(q)
    pos, vel, om, rp, rv, ra, jerk, snap = (0.5 * r.standard_normal((B, 3)) for _ in range(8))
    yaw = r.uniform(-3, 3, B)
    b1c = np.stack([np.cos(yaw), np.sin(yaw), 0 * yaw], 1)
    cm = lambda a: np.ascontiguousarray(a.T)
    kernel = LeeKernel(p, g, B)
    kernel.set_heading(yaw)
    assert np.array_equal(kernel.cos_yaw, np.cos(yaw)) and np.array_equal(kernel.sin_yaw, np.sin(yaw))
    Wc, dWc = kernel.feedforward(cm(ra)[:, None], cm(jerk)[:, None], cm(snap)[:, None])
    Wd, dWd = Wc[:, 0].T, dWc[:, 0].T
    A, Wdd = kernel.prepare(cm(rp)[:, None], cm(rv)[:, None], cm(ra)[:, None], Wc, dWc)
    fast = kernel.commands(cm(pos), cm(vel), np.ascontiguousarray(np.moveaxis(R, 0, -1)), cm(om), A[0], Wdd[0]).T
    ref = motor_commands(p, g, pos, vel, R, om, rp, rv, ra, b1c, Wd, dWd)
    assert np.ptp(ref) > 1e-3  # a non-trivial batch
    return np.abs(fast - ref).max(), Wd, dWd


def test_fast_kernel_equals_the_reference_controller_and_mixing():
    """The simulator's component-major hot path (LeeKernel, its flatness feed-forward) computes
    the same motor commands as the readable reference (lee_control + mix)."""
    p, g = load_vehicle(), load_gains()
    err, Wd, dWd = _kernel_vs_reference(p, g)
    assert err < 1e-14
    assert np.abs(Wd).max() > 0.1 and np.abs(dWd).max() > 0.1  # feed-forward on


def test_kernel_feedforward_switches():
    from dataclasses import replace

    p, g = load_vehicle(), load_gains()
    err, Wd, dWd = _kernel_vs_reference(p, replace(g, feedforward_angular_acceleration=False))
    assert err < 1e-14 and np.abs(Wd).max() > 0.1 and not dWd.any()
    err, Wd, dWd = _kernel_vs_reference(p, replace(g, feedforward_rate=False))
    assert err < 1e-14 and not Wd.any() and np.abs(dWd).max() > 0.1


def test_gains_values_use_the_validator_message_format(tmp_path):
    bad = tmp_path / "q_lee.toml"
    bad.write_text("[q]\nkx = [1, 1, -1]\nkv = [1, 1, 1]\nkR = [1, 1, 1]\nkOmega = [1, 1, 1]\n")
    with pytest.raises(ValueError, match=r"q_lee\.toml: \[q\]\.kx\[2\] must be > 0, got -1"):
        load_gains(bad)
    bad.write_text("[q]\nkx = [1, 1, 1]\nkv = [1, 1, 1]\nkR = [1, 1, 1]\nkOmega = [1, 1, 1]\nfeedforward_rate = 1\n")
    with pytest.raises(ValueError, match=r"\[q\]\.feedforward_rate must be true or false, got 1"):
        load_gains(bad)
    bad.write_text("[q]\nkx = [1, 1, 1]\nkv = [1, 1, 1]\nkR = [1, 1, 1]\n")
    with pytest.raises(ValueError, match=r"q_lee\.toml: .*kOmega.*missing"):
        load_gains(bad)
