"""Disturbances (sim/disturbances.py): wind + Dryden turbulence, payload, weak motor, noisy odometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sim.controller import load_gains
from sim.disturbances import DISTURBANCES, Disturbance, DrydenScales, DrydenTurbulence, load_disturbance
from sim.fly import QuadrotorBatch, fly, random_min_jerk
from sim.sensors import OdometryNoise
from sim.vehicle import GRAVITY, load_vehicle
from torch_mppi.trajectory import min_jerk_coefficients

P, G = load_vehicle(), load_gains()
HOVER = np.array([0.0, 0.0, 1.0])


def _hover(disturbance, B=2, seconds=6.0, noise=None, seed=0, site_motors=False):
    sim = QuadrotorBatch(B, noise=noise, seed=seed, disturbance=disturbance, site_motors=site_motors)
    sim.reset(np.tile(HOVER, (B, 1)))
    return sim, sim.advance(seconds)


def _yaw(q):
    return np.arctan2(2 * (q[..., 0] * q[..., 3] + q[..., 1] * q[..., 2]), 1 - 2 * (q[..., 2] ** 2 + q[..., 3] ** 2))


def test_the_shipped_table_has_the_issue_disturbances():
    assert set(DISTURBANCES) == {"wind-light", "wind-moderate", "payload", "weak-motor", "noisy-odometry"}
    assert load_disturbance("payload").mass_scale == pytest.approx(1.2)
    assert min(load_disturbance("weak-motor").motor_scale) == pytest.approx(0.85)
    assert load_disturbance("noisy-odometry").odometry_noise_scale == 2.0
    light, moderate = load_disturbance("wind-light"), load_disturbance("wind-moderate")
    assert (light.turbulence, moderate.turbulence) == ("light", "moderate")
    assert moderate.dryden().sigma[2] == pytest.approx(2 * light.dryden().sigma[2])


def test_no_disturbance_is_bit_identical():
    c = random_min_jerk(3, 1.5, seed=4)
    base = fly(c, 2.5, noise=OdometryNoise(), seed=7)
    for d in (None, Disturbance("nothing")):
        other = fly(c, 2.5, noise=OdometryNoise(), seed=7, disturbance=d)
        assert np.array_equal(base.flown_pos, other.flown_pos)
        assert np.array_equal(base.flown_vel, other.flown_vel)
    assert not np.array_equal(
        base.flown_pos, fly(c, 2.5, noise=OdometryNoise(), seed=7, disturbance="noisy-odometry").flown_pos
    )


def test_steady_wind_pushes_the_hover_downwind_by_drag_over_kx():
    wind = np.array([1.0, -0.6, 0.0])
    sim, rec = _hover(Disturbance("steady", wind_mean=tuple(wind)), seconds=8.0)
    offset = rec.pos[:, -100:].mean(1) - HOVER  # (B, 3)
    expected = np.asarray(P.drag) * wind / np.asarray(G.kx)  # F = drag (w - v) = kx e at rest
    assert expected[0] > 0.03 and expected[1] < -0.02
    np.testing.assert_allclose(offset[:, :2], np.tile(expected[:2], (2, 1)), rtol=0.03)
    assert np.abs(offset[:, 2]).max() < 2e-3
    np.testing.assert_allclose(sim.wind_velocity, np.tile(wind, (2, 1)))


def test_dryden_scales_follow_mil_f_8785c():
    at_clamp = DrydenScales.mil_f_8785c(2.0, altitude=1.0, airspeed=0.2)
    assert at_clamp.altitude == pytest.approx(3.048) and at_clamp.airspeed == 1.0
    assert at_clamp.sigma[2] == pytest.approx(0.2)
    assert at_clamp.sigma[0] / at_clamp.sigma[2] == pytest.approx(1.0 / 0.18523**0.4, rel=1e-4)
    assert at_clamp.length[2] == pytest.approx(3.048)
    assert at_clamp.length[0] == pytest.approx(10.0 / 0.18523**1.2 * 0.3048, rel=1e-4)
    high = DrydenScales.mil_f_8785c(2.0, altitude=30.48, airspeed=5.0)  # 100 ft: hand-computed
    assert high.length[0] == pytest.approx(100 / 0.2593**1.2 * 0.3048, rel=1e-3)
    assert high.tau[0] == pytest.approx(high.length[0] / 5.0) and high.tau[2] == pytest.approx(30.48 / 5.0)
    assert high.sigma[0] / high.sigma[2] == pytest.approx(1 / 0.2593**0.4, rel=1e-3)


def test_dryden_turbulence_variance_and_correlation_time():
    scales = DrydenScales((0.3, 0.3, 0.1), (20.0, 20.0, 3.0), (20.0, 20.0, 3.0), 3.0, 1.0)
    dt, lag = 0.1, 30  # lag = tau_w
    turb = DrydenTurbulence(scales, B=3000, dt=dt, seed=3)
    x0 = turb.velocity.copy()
    for _ in range(lag):
        turb.step()
    x1 = turb.velocity
    sigma = np.asarray(scales.sigma)
    np.testing.assert_allclose(x0.std(1), sigma, rtol=0.05)
    np.testing.assert_allclose(x1.std(1), sigma, rtol=0.05)  # stays stationary
    corr = (x0 * x1).mean(1) / (x0.std(1) * x1.std(1))
    np.testing.assert_allclose(corr, np.exp(-lag * dt / np.asarray(scales.tau)), atol=0.04)
    # one long sample of one vehicle: time variance and correlation at lag tau
    one = DrydenTurbulence(scales, B=1, dt=dt, seed=5)
    w = np.array([one.step()[2, 0] for _ in range(60000)])  # 2000 tau_w
    assert w.std() == pytest.approx(0.1, rel=0.08)
    rho = np.corrcoef(w[:-lag], w[lag:])[0, 1]
    assert rho == pytest.approx(math.exp(-1.0), abs=0.06)


def test_turbulence_is_seeded_per_vehicle():
    scales = load_disturbance("wind-moderate").dryden()
    a, b, c = (DrydenTurbulence(scales, B, 0.002, seed=s) for B, s in ((3, 1), (5, 1), (3, 2)))
    for _ in range(10):
        va, vb, vc = a.step(), b.step(), c.step()
    assert np.array_equal(va, vb[:, :3]) and not np.allclose(va, vc)
    c0 = random_min_jerk(2, 1.0, seed=1)
    runs = [fly(c0, 2.5, seed=s, disturbance="wind-moderate").flown_pos for s in (4, 4, 5)]
    assert np.array_equal(runs[0], runs[1]) and np.abs(runs[0] - runs[2]).max() > 1e-3


def test_payload_sags_without_integral_action_and_needs_more_thrust():
    d = load_disturbance("payload")
    sim, rec = _hover(d)
    M = P.mass * d.mass_scale
    assert sim.model.body_mass[1] == pytest.approx(M)
    np.testing.assert_allclose(sim.model.body_ipos[1], d.com_offset, atol=1e-12)
    sag = rec.pos[:, -100:, 2].mean() - HOVER[2]
    assert sag < 0  # the nominal-mass controller leaves a steady altitude error ...
    assert sag == pytest.approx(-(M - P.mass) * GRAVITY / G.kx[2], rel=0.05)  # ... of (M - m) g / kx
    assert sim._command_cm.sum(0).mean() == pytest.approx(M * GRAVITY, rel=0.02)  # > nominal hover thrust
    assert sim._command_cm.sum(0).mean() > 1.15 * P.hover_thrust
    assert rec.pos[:, -100:, 0].mean() > 0.01  # the forward centre of mass tilts it forward
    assert not sim.diverged.any()


def test_payload_inertia_is_the_parallel_axis_sum():
    d = Disturbance("p", mass_scale=1.5, com_offset=(0.002, -0.001, -0.004))
    M, com, J = d.inertial(P)
    m_p, c = M - P.mass, np.asarray(com)
    r = c * M / m_p
    # second moment about the total com of the vehicle (at the origin) plus the point mass
    pts, ms = np.stack([np.zeros(3), r]) - c, np.array([P.mass, m_p])
    J_ref = np.diag(P.inertia) + sum(m * (p @ p * np.eye(3) - np.outer(p, p)) for m, p in zip(ms, pts))
    np.testing.assert_allclose(J, J_ref, rtol=1e-12, atol=1e-15)
    assert Disturbance("none").inertial(P) is None


def test_weak_motor_hovers_tilted_and_yawed():
    sim, rec = _hover("weak-motor", seconds=5.0)
    assert not sim.diverged.any()
    end = rec.pos[:, -100:].mean(1) - HOVER
    # motor 0 (front-right, reaction torque -z) is weak: the vehicle leans and drifts toward
    # front-right (+x, -y), loses height, and yaws positive (less -z reaction torque)
    assert (end[:, 0] > 0.02).all() and (end[:, 1] < -0.02).all() and (end[:, 2] < -0.01).all()
    assert (_yaw(rec.quat[:, -1]) > 0.01).all()
    assert np.abs(rec.pos).max() < 1.5  # a bounded steady state, not a divergence
    assert np.abs(rec.vel[:, -50:]).max() < 0.05


def test_site_motor_reference_agrees_under_payload_and_weak_motor():
    d = Disturbance("both", mass_scale=1.1, com_offset=(0.0005, 0.0, -0.002), motor_scale=(0.9, 1.0, 1.05, 1.0))
    z = torch.zeros(1, 3, dtype=torch.float64)
    c = min_jerk_coefficients(
        torch.tensor([[0, 0, 1.0]]), z, z, torch.tensor([[[1.0, 0.5, 1.3], [2.0, -0.5, 1.0]]]), 1.0
    ).numpy()
    recs = []
    for site in (False, True):
        sim = QuadrotorBatch(1, site_motors=site, disturbance=d)
        sim.reset([[0, 0, 1.0]])
        sim.set_reference(c, 1.0)
        recs.append(sim.advance(2.0))
    assert np.abs(recs[0].pos - recs[1].pos).max() < 1e-8
    assert np.abs(recs[0].quat - recs[1].quat).max() < 1e-8


def test_noisy_odometry_doubles_the_measured_noise():
    stds = []
    for d in (None, "noisy-odometry"):
        sim = QuadrotorBatch(200, noise=OdometryNoise(), seed=2, disturbance=d)
        err = []
        for _ in range(15):  # every reset publishes a fresh noisy measurement
            sim.reset(np.tile(HOVER, (200, 1)))
            err.append(np.concatenate([sim.odometry.pos - sim.state.pos, sim.odometry.omega - sim.state.omega], 1))
        stds.append(np.concatenate(err).std(0))
    np.testing.assert_allclose(stds[0][:3], 0.005, rtol=0.05)
    np.testing.assert_allclose(stds[1] / stds[0], 2.0, rtol=0.06)
    assert load_disturbance("noisy-odometry").scaled_noise(None) is None


def test_bad_names_and_values_raise_value_error(tmp_path):
    with pytest.raises(ValueError, match="disturbance must be one of wind-light, wind-moderate, payload"):
        load_disturbance("gale")
    with pytest.raises(ValueError, match="disturbance must be one of"):
        QuadrotorBatch(1, disturbance="gale")
    with pytest.raises(ValueError, match="Disturbance.turbulence"):
        Disturbance("x", turbulence="severe")
    with pytest.raises(ValueError, match="Disturbance.mass_scale"):
        Disturbance("x", mass_scale=0.5)
    with pytest.raises(ValueError, match=r"Disturbance.motor_scale\[0\]"):
        Disturbance("x", motor_scale=(-0.1, 1, 1, 1))
    with pytest.raises(ValueError, match="Disturbance.wind_mean"):
        Disturbance("x", wind_mean=(1.0, 2.0))
    bad = tmp_path / "d.toml"
    bad.write_text("[gusty]\nwind_mean = [1.0, 0.0, 0.0]\ngust = 3.0\n")
    with pytest.raises(ValueError, match=r"d.toml.*'gusty.gust': unknown key"):
        load_disturbance("gusty", bad)
    bad.write_text('[gusty]\nmass_scale = "heavy"\n')
    with pytest.raises(ValueError, match=r"d.toml: \[gusty\]: Disturbance.mass_scale"):
        load_disturbance("gusty", bad)
