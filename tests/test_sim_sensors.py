"""Odometry noise: statistics, divisor and delay, seeding."""

import numpy as np
import pytest

from sim.controller import quat_to_rotmat
from sim.sensors import Odometry, OdometryNoise


def _true_state(B):
    q = np.tile([1.0, 0, 0, 0], (B, 1))
    return np.zeros((B, 3)), np.zeros((B, 3)), q, quat_to_rotmat(q), np.zeros((B, 3))


def test_defaults_match_toml_and_validation():
    assert OdometryNoise.from_toml("default") == OdometryNoise()
    with pytest.raises(ValueError, match="position"):
        OdometryNoise(position=-0.01)
    with pytest.raises(ValueError, match="rate"):
        Odometry(OdometryNoise(rate=300.0), 1, 500.0, np.random.default_rng(0))


def test_noise_statistics():
    n = OdometryNoise(position=0.01, velocity=0.03, attitude=0.008, body_rate=0.05, rate=500.0, delay=0.0)
    odo = Odometry(n, 20000, 500.0, np.random.default_rng(1))
    pos, vel, q, R, w = _true_state(20000)
    odo.update(0, pos, vel, q, R, w)
    assert odo.pos.std(0) == pytest.approx([0.01] * 3, rel=0.03)
    assert odo.vel.std(0) == pytest.approx([0.03] * 3, rel=0.03)
    assert odo.omega.std(0) == pytest.approx([0.05] * 3, rel=0.03)
    angle = 2 * odo.quat[:, 1:]  # small-angle rotation vector of the attitude error
    assert angle.std(0) == pytest.approx([0.008] * 3, rel=0.03)
    assert np.linalg.norm(odo.quat, axis=1) == pytest.approx(np.ones(20000))
    assert odo.R == pytest.approx(quat_to_rotmat(odo.quat))


def test_divisor_and_delay():
    """100 Hz position stream at a 500 Hz control rate with 10 ms delay: the controller sees
    the position measured 5 steps (10 ms) ago, refreshed every 5 steps."""
    n = OdometryNoise(position=0.0, velocity=0.0, attitude=0.0, body_rate=0.0, rate=100.0, delay=0.01)
    odo = Odometry(n, 1, 500.0, np.random.default_rng(0))
    _, vel, q, R, w = _true_state(1)
    odo.reset(np.zeros((1, 3)), vel, q, w)
    seen = []
    for k in range(1, 21):
        odo.update(k, np.array([[float(k), 0, 0]]), vel, q, R, w)
        seen.append(odo.pos[0, 0])
    assert seen == [0, 0, 0, 0, 0, 0, 0, 0, 0, 5, 5, 5, 5, 5, 10, 10, 10, 10, 10, 15]


def test_same_seed_same_noise():
    draws = []
    for seed in (3, 3, 4):
        odo = Odometry(OdometryNoise(), 5, 500.0, np.random.default_rng(seed))
        pos, vel, q, R, w = _true_state(5)
        odo.reset(pos, vel, q, w)
        draws.append(np.concatenate([odo.pos, odo.omega]))
    assert np.array_equal(draws[0], draws[1]) and not np.allclose(draws[0], draws[2])


def test_measured_attitude_is_a_consistent_small_rotation_of_the_truth():
    """With rotated true attitudes, the measured quaternion, rotation matrix and the truth agree:
    R_meas = R(q_meas) = R_true R(dq) with a small dq."""
    B, r = 50, np.random.default_rng(2)
    q = r.standard_normal((B, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    odo = Odometry(OdometryNoise(attitude=0.01), B, 500.0, np.random.default_rng(0))
    z = np.zeros((B, 3))
    odo.update(0, z, z, q, quat_to_rotmat(q), z)
    assert np.abs(odo.R - quat_to_rotmat(odo.quat)).max() < 1e-14
    assert np.linalg.norm(odo.quat, axis=1) == pytest.approx(np.ones(B))
    err = np.einsum("bji,bjk->bik", quat_to_rotmat(q), odo.R)  # R_true^T R_meas
    angle = np.arccos(np.clip((np.trace(err, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert 0 < angle.max() < 0.1


def test_noise_validation_and_file_errors(tmp_path):
    with pytest.raises(ValueError, match=r"OdometryNoise\.rate must be > 0, got 0"):
        OdometryNoise(rate=0.0)
    with pytest.raises(ValueError, match=r"OdometryNoise\.delay must be >= 0, got -0\.1"):
        OdometryNoise(delay=-0.1)
    with pytest.raises(ValueError, match=r"OdometryNoise\.velocity must be a number"):
        OdometryNoise(velocity="0.1")
    bad = tmp_path / "n.toml"
    bad.write_text("[x]\nposition = 0.01\njitter = 1\n")
    with pytest.raises(ValueError, match=r"n\.toml: .*jitter.*unknown key"):
        OdometryNoise.from_toml("x", bad)
    with pytest.raises(ValueError, match=r"n\.toml: no table \[y\]"):
        OdometryNoise.from_toml("y", bad)


def test_measurement_is_exposed_component_major():
    odo = Odometry(OdometryNoise(), 4, 500.0, np.random.default_rng(0))
    pos, vel, q, R, w = _true_state(4)
    odo.reset(pos, vel, q, w)
    assert odo.pos_cm.shape == (3, 4) and np.array_equal(odo.pos_cm.T, odo.pos)
    assert np.array_equal(odo.vel_cm.T, odo.vel) and np.array_equal(odo.omega_cm.T, odo.omega)
    assert np.array_equal(np.moveaxis(odo.R_cm, -1, 0), odo.R)
    with pytest.raises(AttributeError):
        odo.pos_cm = np.zeros((3, 4))
