"""Batched flight: accuracy, reproducibility, batching, divergence, collisions, Hausdorff."""

import numpy as np
import pytest
import torch
from scipy.spatial.distance import directed_hausdorff

from sim.fly import QuadrotorBatch, VehicleState, fly, random_min_jerk, symmetric_hausdorff
from sim.sensors import OdometryNoise
from sim.vehicle import load_vehicle
from torch_mppi.trajectory import min_jerk_coefficients
from torch_mppi.world import Box, World

START = [0.0, 0.0, 1.0]


def _hold(B, target):
    c = np.zeros((B, 1, 6, 3))
    c[:, 0, 0] = target
    return c


def _line(start, end, T):
    s = torch.tensor([start], dtype=torch.float64)
    z = torch.zeros(1, 3, dtype=torch.float64)
    return min_jerk_coefficients(s, z, z, torch.tensor([[end]], dtype=torch.float64), T).numpy()


def test_hover_without_noise_holds_within_1cm():
    sim = QuadrotorBatch(3)
    sim.reset([START, [1, 1, 0.5], [-1, 2, 2]], yaw=[0.0, 1.0, -2.0])
    rec = sim.advance(3.0)
    target = np.array([START, [1, 1, 0.5], [-1, 2, 2]])[:, None]
    assert np.linalg.norm(rec.pos - target, axis=-1).max() < 0.01
    assert rec.t[0] == pytest.approx(0.01) and rec.t[-1] == pytest.approx(3.0) and len(rec.t) == 300


def test_hover_from_a_perturbed_state_recovers():
    sim = QuadrotorBatch(1)
    sim.reset([START])
    st = sim.state
    sim.set_state(type(st)(st.pos + [0.05, 0, 0], st.vel + [0, 0.3, 0], st.quat, st.omega + [1.0, 0, 0]))
    sim.set_reference(_hold(1, START), 1.0)
    rec = sim.advance(4.0)
    assert np.linalg.norm(rec.pos[0, -1] - START) < 0.005


def test_step_response():
    """A 0.5 m step in x: settles within 2 cm in 3 s, overshoot below 20 %, stays level in y/z."""
    sim = QuadrotorBatch(1)
    sim.reset([START])
    target = np.array(START) + [0.5, 0, 0]
    sim.set_reference(_hold(1, target), 1.0)
    rec = sim.advance(4.0)
    x = rec.pos[0, :, 0]
    assert x.max() - 0.5 < 0.1
    assert np.abs(rec.pos[0, rec.t >= 3.0] - target).max() < 0.02
    assert np.abs(rec.pos[0, :, 1]).max() < 1e-6 and np.abs(rec.pos[0, :, 2] - 1).max() < 0.02


def test_tracking_without_noise_below_3cm_at_half_a_meter_per_second():
    c = random_min_jerk(8, 0.5, seed=11, start=START)
    res = fly(c, 2.5)
    err = np.linalg.norm(res.flown_pos - res.commanded_pos, axis=-1)
    assert err.max() < 0.03
    assert err.max() > 1e-3  # drag is not modelled by the controller: some error must remain
    assert res.t[-1] == pytest.approx(5.0) and res.flown_pos.shape == (8, 501, 3)
    assert not res.diverged.any() and not res.collided.any()


def test_noise_reproducible_under_seed():
    c = random_min_jerk(4, 1.0, seed=2, start=START)
    kw = dict(noise=OdometryNoise(), record_rate=50.0)
    a, b, d = fly(c, 1.0, seed=5, **kw), fly(c, 1.0, seed=5, **kw), fly(c, 1.0, seed=6, **kw)
    assert np.array_equal(a.flown_pos, b.flown_pos)
    assert not np.allclose(a.flown_pos, d.flown_pos, atol=1e-4)


def test_batched_flight_equals_one_by_one():
    c = random_min_jerk(3, 1.5, seed=4, start=START)
    batch = fly(c, 1.0)
    for i in range(3):
        single = fly(c[i : i + 1], 1.0)
        assert np.abs(single.flown_pos[0] - batch.flown_pos[i]).max() < 1e-9
        assert np.abs(single.flown_vel[0] - batch.flown_vel[i]).max() < 1e-9


def test_reference_restarts_and_holds_end_point():
    sim = QuadrotorBatch(1)
    sim.reset([START])
    sim.advance(0.5)
    c = _line(START, [1.0, 0, 1.0], 1.0)
    sim.set_reference(c, 1.0)
    assert sim.reference.pos == pytest.approx(np.array([START]))
    sim.advance(1.5)
    ref = sim.reference
    assert ref.pos == pytest.approx(np.array([[1.0, 0, 1.0]])) and np.abs(ref.vel).max() == 0.0
    assert sim.time == pytest.approx(2.0)


def test_speed_dependence_of_the_tracking_error():
    """The paper's phenomenon with default noise: p95 Hausdorff at 2 m/s >= 2.5x that at 0.5 m/s
    (B = 48 here to stay fast; benchmarks/sim_speed.py --phenomenon measures it with B = 256)."""
    p95 = {}
    for v in (0.5, 2.0):
        res = fly(random_min_jerk(48, v, seed=0, start=START), 2.5, noise=OdometryNoise(), seed=0, record_rate=50.0)
        assert not res.diverged.any()
        p95[v] = np.percentile(res.hausdorff(), 95)
    assert p95[2.0] >= 2.5 * p95[0.5]
    assert 0.003 < p95[0.5] < 0.03


def test_divergence_is_flagged_and_outputs_stay_finite():
    """Vehicle 0 starts tumbling at 60 rad/s (more than its torque can stop within 80 deg of
    tilt); vehicle 1 hovers on, unaffected."""
    c = _hold(2, START)
    q = np.tile([1.0, 0, 0, 0], (2, 1))
    start = VehicleState(np.array([START, START]), np.zeros((2, 3)), q, np.array([[60.0, 0, 0], [0, 0, 0]]))
    res = fly(c, 1.0, initial_state=start)
    assert res.diverged.tolist() == [True, False]
    assert np.isfinite(res.flown_pos).all() and np.isfinite(res.flown_vel).all()
    assert len(res.messages) == 1 and "vehicle 0" in res.messages[0] and "tilt" in res.messages[0]
    assert np.linalg.norm(res.flown_pos[1] - START, axis=-1).max() < 1e-6
    assert np.ptp(res.flown_pos[0, -20:], axis=0).max() == 0.0  # stopped: holds its last state


def _wall_world():
    return World([Box((1.0, 0.0, 1.0), (0.1, 1.0, 1.0), name="wall")], bounds=((-1, -1, 0), (3, 1, 2)))


def test_ghost_obstacle_counts_one_event_and_passes_through():
    c = _line(START, [2.0, 0, 1.0], 3.0)
    res = fly(c, 3.0, world=_wall_world(), hold_time=0.5)
    assert res.collided.tolist() == [True]
    assert len(res.events) == 1
    ev = res.events[0]
    assert ev.obstacle == "wall" and ev.vehicle == 0
    assert ev.position[0] == pytest.approx(1.0 - 0.05 - load_vehicle().collision_radius, abs=0.005)
    assert res.flown_pos[0, -1, 0] == pytest.approx(2.0, abs=0.01)


def test_physical_obstacle_stops_the_vehicle():
    c = _line(START, [2.0, 0, 1.0], 3.0)
    res = fly(c, 3.0, world=_wall_world(), physical=True, hold_time=0.5)
    assert res.collided.tolist() == [True] and res.events[0].obstacle == "wall"
    face = 1.0 - 0.05 - load_vehicle().collision_radius
    assert res.flown_pos[0, :, 0].max() < face + 0.01
    assert np.isfinite(res.flown_pos).all()


def test_leaving_the_flight_volume_is_an_event():
    world = World([], bounds=((-1, -1, 0), (3, 1, 2)))
    res = fly(_line(START, [0, 0, 1.97], 2.0), 2.0, world=world)
    assert [e.obstacle for e in res.events] == ["bounds"]


def test_symmetric_hausdorff_matches_scipy():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(5, 40, 3)), rng.normal(size=(5, 25, 3))
    expected = [max(directed_hausdorff(a[i], b[i])[0], directed_hausdorff(b[i], a[i])[0]) for i in range(5)]
    assert symmetric_hausdorff(a, b) == pytest.approx(expected, rel=1e-12)
    assert symmetric_hausdorff(torch.from_numpy(a), torch.from_numpy(a)) == pytest.approx(np.zeros(5))
    import risk_models.hausdorff
    import sim

    assert symmetric_hausdorff is sim.symmetric_hausdorff is risk_models.hausdorff.symmetric_hausdorff


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: fly(np.zeros((2, 6, 3)), 1.0), "coefficients"),
        (lambda: fly(np.zeros((1, 1, 6, 3)), -1.0), "T"),
        (lambda: fly(np.full((1, 1, 6, 3), np.nan), 1.0), "coefficients"),
        (lambda: QuadrotorBatch(0), "B"),
        (lambda: QuadrotorBatch(1, record_rate=300.0), "record_rate"),
        (lambda: QuadrotorBatch(2, site_motors=True), "site_motors"),
        (lambda: QuadrotorBatch(1).advance(0.0013), "duration"),
        (lambda: QuadrotorBatch(1).reset([[0, 0, np.nan]]), "position"),
        (lambda: QuadrotorBatch(2).reset([[0, 0, 1.0]]), "position"),
        (lambda: QuadrotorBatch(1).set_reference(np.zeros((2, 1, 6, 3)), 1.0), "coefficients"),
        (lambda: symmetric_hausdorff(np.zeros((2, 3, 3)), np.zeros((3, 3, 3))), "b"),
        (lambda: random_min_jerk(2, -1.0), "v_max"),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()


def test_noisy_flight_does_not_depend_on_how_advance_is_split():
    """Odometry noise is drawn in blocks, but per measurement: flying 0.4 s at once or in
    four 0.1 s pieces gives the same flight under the same seed."""
    c = random_min_jerk(3, 1.0, seed=7, start=START)
    runs = []
    for pieces in (1, 4):
        sim = QuadrotorBatch(3, noise=OdometryNoise(), seed=11)
        sim.reset(c[:, 0, 0])
        sim.set_reference(c, 1.0)
        recs = [sim.advance(0.4 / pieces) for _ in range(pieces)]
        runs.append(np.concatenate([r.pos for r in recs], axis=1))
    assert np.array_equal(runs[0], runs[1])


def _contact_depths(t, d, events, release):
    """-min clearance of each event's contact: from its step until clear by more than release."""
    out = []
    for e in events:
        k = int(np.argmin(np.abs(t - e.time)))
        assert d[k] < 0 and (k == 0 or d[k - 1] >= 0)  # the event's step enters contact
        end = k
        while end < len(d) and not d[end] > release:
            end += 1
        out.append(-d[k:end].min())
    return out


@pytest.mark.parametrize("physical", [False, True])
@pytest.mark.slow
def test_recorded_clearance_is_the_exact_minimum_and_event_depth_the_deepest_penetration(physical):
    """Recorded at the control rate, every control step's clearance is seen; at 100 Hz each
    sample is the minimum over its 5 control steps (also across advance calls), so both series
    have the same minimum, negative at a contact; each event's depth is -min over its contact."""
    c = _line(START, [2.0, 0, 1.0], 3.0)
    recs = {}
    for rate, pieces in ((500.0, 1), (100.0, 1), (100.0, 7)):
        sim = QuadrotorBatch(1, world=_wall_world(), physical=physical, record_rate=rate, noise=OdometryNoise(), seed=1)
        sim.reset([START])
        sim.set_reference(c, 3.0)
        steps = [400] * 7 if pieces == 7 else [2800]  # 7 x 0.8 s: 100 Hz intervals span advances
        rs = [sim.advance(n * sim.dt) for n in steps]
        recs[rate, pieces] = (
            np.concatenate([r.t for r in rs]),
            np.concatenate([r.distance for r in rs], axis=1),
            sim.events,
            rs,
        )
    t5, d5, events, _ = recs[500.0, 1]
    _, d1, events1, _ = recs[100.0, 1]
    _, d7, _, rs7 = recs[100.0, 7]
    assert d5.shape == (1, 2800) and d1.shape == (1, 560)
    assert np.array_equal(d1, d5.reshape(1, 560, 5).min(-1))
    assert np.array_equal(d7, d1)
    assert d1.min() == d5.min() < 0
    assert len(events) >= 1 and events == events1
    expected = _contact_depths(t5, d5[0], events, release=0.002)
    assert [e.depth for e in events] == pytest.approx(expected, rel=0, abs=1e-15)
    assert all(e.depth > 0 for e in events)
    if not physical:  # one contact through the whole wall: its depth is the flight's deepest point
        assert len(events) == 1 and events[0].depth == -d5.min()
        assert events[0].depth > load_vehicle().collision_radius
    # the Recording holds the events of its own advance, as they stood at its end
    assert sum(len(r.events) for r in rs7) == len(events)


def test_collision_event_depth_defaults_to_zero():
    from sim.fly import CollisionEvent

    e = CollisionEvent(0, 1.0, (0.0, 0.0, 1.0), "wall")
    assert e.depth == 0.0 and CollisionEvent(0, 1.0, (0.0, 0.0, 1.0), "wall", 0.01).depth == 0.01


def test_clearance_window_carries_unfinished_intervals():
    from sim.fly import ClearanceWindow

    w = ClearanceWindow(2, 3)  # samples at steps 3, 6, 9, ...
    d = np.arange(16.0).reshape(8, 2)[::-1].copy()  # steps 1..8, decreasing
    got = w.take(1, d[:4])  # steps 1..4: the interval ending at 3, step 4 pending
    assert np.array_equal(got, [d[2]])
    got = w.take(5, d[4:])  # steps 5..8: interval 4..6, then 7..8 pending
    assert np.array_equal(got, [d[5]]) and np.array_equal(w.pending, d[7])


def test_set_state_takes_the_motor_thrusts_and_checks_them():
    """``set_state(..., motor_thrust=)`` continues a flight: the lagged thrusts are the given
    ones (read back through ``motor_thrust``); a wrong shape or a negative thrust is refused."""
    sim = QuadrotorBatch(2, noise=None)
    sim.reset(np.tile([0.0, 0.0, 1.0], (2, 1)))
    state = sim.state
    hover = sim.motor_thrust
    assert np.allclose(hover, hover[0, 0])  # reset: all four at hover
    thrust = hover * np.array([[1.1, 0.9, 1.0, 1.2], [1.0, 1.0, 0.8, 1.0]])
    sim.set_state(state, motor_thrust=thrust)
    np.testing.assert_array_equal(sim.motor_thrust, thrust)
    sim.set_state(state)
    np.testing.assert_array_equal(sim.motor_thrust, hover)
    with pytest.raises(ValueError, match="motor_thrust"):
        sim.set_state(state, motor_thrust=np.ones((2, 3)))
    moved = VehicleState(state.pos + 5.0, state.vel, state.quat, state.omega)
    with pytest.raises(ValueError, match="motor_thrust"):
        sim.set_state(moved, motor_thrust=-thrust)
    np.testing.assert_array_equal(sim.state.pos, state.pos)  # refused: nothing changed


def test_set_state_starts_the_clock_and_holds_the_given_heading():
    """``time`` sets the clock (and with it the record grid's phase): a flight continued at
    t = 0.07 s records at the same absolute instants as the original; ``heading`` is the yaw the
    controller holds (default the state's own). Off-grid times and bad shapes are refused."""
    sim = QuadrotorBatch(1, noise=None, record_rate=50.0)
    sim.reset(np.array([[0.0, 0.0, 1.0]]))
    sim.advance(0.07)
    state, ref = sim.state, sim.reference
    other = QuadrotorBatch(1, noise=None, record_rate=50.0)
    other.set_state(state, time=0.07, heading=ref.yaw)
    assert other.time == pytest.approx(0.07)
    np.testing.assert_array_equal(other.reference.yaw, ref.yaw)
    a, b = sim.advance(0.1), other.advance(0.1)
    np.testing.assert_allclose(b.t, a.t)
    np.testing.assert_allclose(b.pos, a.pos, atol=1e-12)
    other.set_state(state, heading=[0.3])
    assert other.time == 0.0 and other.reference.yaw[0] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="time"):
        other.set_state(state, time=0.0005)
    with pytest.raises(ValueError, match="heading"):
        other.set_state(state, heading=[0.1, 0.2])
