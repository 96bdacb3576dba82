"""Vehicle parameters, MJCF builders, and the applied-force vs site-motor equivalence."""

import mujoco
import numpy as np
import pytest
import torch

from sim.fly import QuadrotorBatch
from sim.vehicle import PARAMS_DIR, build_mjcf, build_site_motor_mjcf, load_vehicle
from torch_mppi.trajectory import min_jerk_coefficients
from torch_mppi.world import Box, Cylinder, Sphere, World


def test_crazyflie_parameters():
    p = load_vehicle("crazyflie2")
    assert p.mass == pytest.approx(0.027)
    assert p.inertia == pytest.approx((1.4e-5, 1.4e-5, 2.17e-5))
    assert p.moment_ratio == pytest.approx(0.0251)
    assert 4 * p.max_motor_thrust / (p.mass * 9.81) == pytest.approx(2.25)
    assert p.physics_rate >= 500
    # X layout: every motor at arm_length from the centre, 45 deg off the axes
    r = p.motor_positions
    assert np.linalg.norm(r, axis=1) == pytest.approx([p.arm_length] * 4)
    assert np.abs(r[:, 0]) == pytest.approx(np.abs(r[:, 1]))
    # allocation: equal motor thrusts give pure thrust, no torque
    assert p.allocation @ np.full(4, 0.1) == pytest.approx([0.4, 0, 0, 0], abs=1e-15)


def _write(tmp_path, text, name="myquad.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_second_vehicle_by_data_alone(tmp_path):
    base = (PARAMS_DIR / "crazyflie2.toml").read_text().replace("[crazyflie2]", "[myquad]")
    base = base.replace("mass = 0.027", "mass = 0.030").replace('layout = "x"', 'layout = "+"')
    p = load_vehicle(_write(tmp_path, base))
    assert p.name == "myquad" and p.mass == 0.030 and p.layout == "+"
    assert np.allclose(p.motor_positions[0], [p.arm_length, 0, 0])


def test_bad_vehicle_files_name_file_and_key(tmp_path):
    base = (PARAMS_DIR / "crazyflie2.toml").read_text().replace("[crazyflie2]", "[myquad]")
    with pytest.raises(ValueError, match="wingspan"):
        load_vehicle(_write(tmp_path, base + "wingspan = 3\n"))
    with pytest.raises(ValueError, match=r"myquad\.toml.*mass"):
        load_vehicle(_write(tmp_path, base.replace("mass = 0.027", "")))
    with pytest.raises(ValueError, match="thrust_to_weight"):
        load_vehicle(_write(tmp_path, base.replace("thrust_to_weight = 2.25", "thrust_to_weight = 0.9")))
    with pytest.raises(ValueError, match="no parameter file"):
        load_vehicle("no_such_vehicle")


def test_mjcf_with_world_names_geoms_and_no_vehicle_vehicle_contacts():
    p = load_vehicle()
    world = World(
        [Box((1, 0, 0.5), (0.2, 0.2, 1.0), name="pillar"), Cylinder((2, 1, 0.5), 0.1, 1.0), Sphere((0, 2, 1), 0.2)],
        bounds=((-1, -1, 0), (3, 3, 2)),
    )
    m = mujoco.MjModel.from_xml_string(build_mjcf(p, np.zeros((3, 3)) + [0, 0, 1], world, physical=True))
    names = {m.geom(i).name for i in range(m.ngeom)}
    assert set(world.names) <= names and "bounds_zmin" in names
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)  # three vehicles on top of each other: no contact between them
    assert d.ncon == 0
    d.qpos[0:3] = [1, 0, 0.5]  # vehicle 0 inside the pillar: contacts with it only
    mujoco.mj_forward(m, d)
    assert d.ncon > 0
    assert {m.geom(c.geom1).name for c in d.contact[: d.ncon]} | {
        m.geom(c.geom2).name for c in d.contact[: d.ncon]
    } >= {"pillar", "q0_sphere"}
    ghost = mujoco.MjModel.from_xml_string(build_mjcf(p, np.zeros((1, 3)) + [1, 0, 0.5], world, physical=False))
    dg = mujoco.MjData(ghost)
    mujoco.mj_forward(ghost, dg)
    assert dg.ncon == 0


def test_site_motor_reference_agrees_with_applied_forces():
    """Four MuJoCo site actuators (filterexact lag, ctrlrange, gear yaw torque) vs the numpy
    motor model + qfrc_applied: the same flight of an aggressive trajectory to ~1e-9."""
    xml = build_site_motor_mjcf(load_vehicle())
    assert xml.count("<general") == 4 and "filterexact" in xml
    z = torch.zeros(1, 3, dtype=torch.float64)
    c = min_jerk_coefficients(
        torch.tensor([[0, 0, 1.0]]), z, z, torch.tensor([[[1.0, 0.5, 1.3], [2.0, -0.5, 1.0]]]), 1.0
    )
    flown = []
    for site in (False, True):
        sim = QuadrotorBatch(1, site_motors=site)
        sim.reset([[0, 0, 1.0]], yaw=[0.3])
        sim.set_reference(c, 1.0)
        flown.append(sim.advance(2.0))
    err = np.abs(flown[0].pos - flown[0].commanded_pos).max()
    assert err > 0.01  # aggressive enough to exercise motors
    assert np.abs(flown[0].pos - flown[1].pos).max() < 1e-8
    assert np.abs(flown[0].quat - flown[1].quat).max() < 1e-8


def test_max_acceleration_and_gravity_have_one_home():
    import sim.vehicle
    import torch_mppi.trajectory

    assert sim.vehicle.GRAVITY is torch_mppi.trajectory.GRAVITY
    p = load_vehicle()
    assert p.max_acceleration == pytest.approx(2.25 * 9.81)
    assert p.max_acceleration == pytest.approx(4 * p.max_motor_thrust / p.mass)


def test_bad_values_use_the_validator_message_format(tmp_path):
    base = (PARAMS_DIR / "crazyflie2.toml").read_text().replace("[crazyflie2]", "[myquad]")
    with pytest.raises(ValueError, match=r"myquad\.toml: \[myquad\]\.mass must be > 0, got -1"):
        load_vehicle(_write(tmp_path, base.replace("mass = 0.027", "mass = -1")))
    with pytest.raises(ValueError, match=r"\[myquad\]\.inertia must be a sequence of 3 numbers"):
        load_vehicle(_write(tmp_path, base.replace("inertia = [", "inertia = [1.0, ")))
    with pytest.raises(ValueError, match=r"\[myquad\]\.layout must be one of 'x', '\+', got 'h'"):
        load_vehicle(_write(tmp_path, base.replace('layout = "x"', 'layout = "h"')))
    with pytest.raises(ValueError, match=r"myquad\.toml: .*TOML"):
        load_vehicle(_write(tmp_path, base + "mass = \n"))
