"""Flights in lockstep (issue 31): one simulator batch for many flights, results bit for bit the
serial loop's (sim.lanes, sim.loop.lockstep)."""

from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from sim.courses import load
from sim.fly import QuadrotorBatch, random_min_jerk
from sim.lanes import LaneBatch
from sim.loop.closed_loop import MAX_RUN_SEED, ClosedLoopConfig, run_closed_loop
from sim.loop.lockstep import lockstep_refusal, run_flights
from sim.sensors import OdometryNoise
from torch_mppi.planner import MPPIPlanner, PlannerConfig

SMALL_COURSE = Path(__file__).parent / "data" / "small_loop.toml"
TIMING = ("planner_latency_ms", "plan_latency_ms")  # wall-clock fields: never reproducible
WALL_CLOCK = (*TIMING, "wall_time_s", "cpu_time_s", "latencies_ms", "latency_ms")  # and in a flight state


@pytest.fixture(scope="module")
def course():
    return load(SMALL_COURSE)


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _three_lanes(course, disturbance, trajectories: int, window: int):
    """Three lanes (seeds 5, 17, 99; noise on) at the course start, lane b commanded random
    trajectory b from step 0 in a window of ``window`` steps: ``(seeds, simulator kwargs,
    trajectories, start, lanes)``."""
    seeds = [5, 17, 99]
    kw = dict(noise=OdometryNoise(), world=course.world, record_rate=50.0, disturbance=disturbance)
    coef = random_min_jerk(trajectories, 1.0, T=1.0, P=3, seed=1, start=course.start.position)
    start = np.asarray(course.start.position, float)
    lanes = LaneBatch(seeds, **kw)
    lanes.reset(np.tile(start, (3, 1)))
    for b in range(3):
        lanes.set_lane_reference(b, coef[b : b + 1], 1.0)
        lanes.set_window(b, 0, window)
    return seeds, kw, coef, start, lanes


@pytest.mark.parametrize("disturbance", [None, "wind-moderate"])
def test_each_lane_flies_as_a_simulator_of_one(course, disturbance):
    """Noise on (and turbulence: each lane its one-vehicle stream), lanes taking new references at
    different times, batch advances cut across the lanes' chunks: every lane's recording, state,
    measurement and events are a one-vehicle simulator's, bit for bit."""
    seeds, kw, coef, start, lanes = _three_lanes(course, disturbance, trajectories=6, window=250)
    recs = [lanes.advance(0.3), lanes.advance(0.2)]
    lanes.set_lane_reference(1, coef[4:5], 1.0)  # lane 1 replans at 0.5 s, the others fly on
    for b in range(3):
        lanes.set_window(b, 250, 750)
    recs += [lanes.advance(0.7), lanes.advance(0.8)]
    for b in range(3):
        one = QuadrotorBatch(1, seed=seeds[b], **kw)
        one.reset(start[None])
        one.set_reference(coef[b : b + 1], 1.0)
        alone = [one.advance(0.5)]
        if b == 1:
            one.set_reference(coef[4:5], 1.0)
        alone.append(one.advance(1.5))
        for f in ("pos", "vel", "quat", "commanded_pos", "commanded_vel", "distance"):
            got = np.concatenate([getattr(r, f)[b] for r in recs])
            assert np.array_equal(got, np.concatenate([getattr(r, f)[0] for r in alone])), (b, f)
        assert np.array_equal(one.measurement.pos[0], lanes.measurement.pos[b])
        assert np.array_equal(one.state.quat[0], lanes.state.quat[b])
        mine = [replace(e, vehicle=0) for e in lanes.events if e.vehicle == b]
        assert mine == one.events
        # one lane's reference (what a flight reads at every plan) is the simulator of one's
        ref, full = lanes.lane_reference(b), lanes.reference
        for f in ("pos", "vel", "acc", "jerk", "snap", "yaw"):
            assert np.array_equal(getattr(ref, f), getattr(one.reference, f)), (b, f)
            assert np.array_equal(getattr(ref, f), getattr(full, f)[b : b + 1]), (b, f)
    assert any(lanes.events)  # the check saw a collision


def test_lanes_refuse_what_they_cannot_keep_apart(course):
    with pytest.raises(ValueError, match="physical"):
        LaneBatch([0, 1], world=course.world, physical=True)
    with pytest.raises(ValueError, match="seeds"):
        LaneBatch([])
    assert "physical" in lockstep_refusal(ClosedLoopConfig(physical=True))
    assert lockstep_refusal(ClosedLoopConfig()) is None


def test_a_lane_is_named_by_an_index_in_range(course):
    """A negative lane named another lane (``lane_reference(-1)``: the last lane's position with
    an empty yaw; ``set_lane_reference(-1)`` commanded the last lane) and one past the end read no
    events: every lane method refuses them, and seeds that are not a sequence are named."""
    lanes = LaneBatch([0, 1], world=course.world, disturbance="wind-moderate")
    coef = np.zeros((1, 3, 6, 3))
    calls = {
        "lane_reference": lambda b: lanes.lane_reference(b),
        "lane_events": lambda b: lanes.lane_events(b),
        "lane_noise_state": lambda b: lanes.lane_noise_state(b),
        "lane_wind_state": lambda b: lanes.lane_wind_state(b),
        "lane_state_dict": lambda b: lanes.lane_state_dict(b),
        "set_lane_reference": lambda b: lanes.set_lane_reference(b, coef, 1.0),
        "set_window": lambda b: lanes.set_window(b, 0, 10),
    }
    for call in calls.values():
        for b, message in ((-1, "lane must be an integer >= 0, got -1"), (2, "lane must be an integer <= 1, got 2")):
            with pytest.raises(ValueError, match=message):
                call(b)
        with pytest.raises(ValueError, match="lane must be an integer, got 1.0"):
            call(1.0)
    with pytest.raises(ValueError, match="n must be an integer >= 0, got -10"):
        lanes.set_window(0, 0, -10)
    for seeds in (5, "01"):
        with pytest.raises(ValueError, match="seeds must be a sequence of integers >= 0"):
            LaneBatch(seeds)


def _same(serial, lockstep):
    """Every lap record, series, event and commanded plan identical (wall-clock fields aside)."""
    assert len(serial) == len(lockstep)
    for a, b in zip(serial, lockstep):
        la, lb = ([{k: v for k, v in asdict(l).items() if k not in TIMING} for l in r.laps] for r in (a, b))
        assert repr(la) == repr(lb)
        assert a.series.keys() == b.series.keys()
        for k in a.series:
            assert np.array_equal(a.series[k], b.series[k]), k
        assert a.events == b.events
        assert len(a.plans) == len(b.plans)
        for pa, pb in zip(a.plans, b.plans):
            assert np.array_equal(pa["coefficients"], pb["coefficients"]) and pa["t"] == pb["t"]


def _flights(course, loop, iters, seeds):
    planners = lambda: [MPPIPlanner(course.world, PlannerConfig.paper(n_iter=n, w_risk=0.0)) for n in iters]  # noqa: E731
    serial = [run_closed_loop(course, p, loop, seed=s) for p, s in zip(planners(), seeds)]
    laps: list = []
    together = run_flights(course, planners(), loop, seeds, on_lap=lambda i, m: laps.append((i, m.lap)))
    assert sorted(laps) == sorted((i, l) for i, r in enumerate(serial) for l in range(len(r.laps)))
    return serial, together


@pytest.mark.slow
def test_lockstep_flights_equal_serial_ones_through_timeouts_and_resets(course):
    """Three flights (two planners, three seeds) whose laps time out: each reset moves the flight
    out of the batch, the others fly on undisturbed."""
    loop = ClosedLoopConfig(laps=2, lap_timeout=4.0, replan_period=0.5)
    serial, together = _flights(course, loop, [20, 30, 20], [0, 1, 2])
    assert all(not l.completed for r in serial for l in r.laps)  # every lap timed out: resets flown
    _same(serial, together)


@pytest.mark.slow
def test_lockstep_flights_equal_serial_ones_in_real_time_with_latency(course):
    """Real time at 30 ms latency (each flight takes over at its own time), full laps that end at
    different times: a finished flight stays in the batch, unread."""
    loop = ClosedLoopConfig(laps=1, lap_timeout=20.0, replan_period=0.5, realtime=True, latency_s=0.03)
    serial, together = _flights(course, loop, [20, 25], [3, 3])
    assert all(l.completed for r in serial for l in r.laps)
    assert serial[0].laps[0].lap_time_s != serial[1].laps[0].lap_time_s
    _same(serial, together)


def test_run_flights_checks_its_arguments(course):
    planner = MPPIPlanner(course.world, PlannerConfig.paper(n_iter=5, w_risk=0.0))
    with pytest.raises(ValueError, match="seeds"):
        run_flights(course, [planner, planner], ClosedLoopConfig(), [0, 1, 2])
    with pytest.raises(ValueError, match="seed must be an integer >= 0, got -1"):
        run_flights(course, [planner, planner], ClosedLoopConfig(disturbance="wind-moderate"), [2, -1])
    with pytest.raises(ValueError, match="seed must be an integer >= 0, got -1"):
        LaneBatch([2, -1], world=course.world, disturbance="wind-moderate")
    with pytest.raises(ValueError, match="planners"):
        run_flights(course, [], ClosedLoopConfig())
    with pytest.raises(ValueError, match="config"):
        run_flights(course, [planner], "fast")
    with pytest.raises(ValueError, match="on_lap"):
        run_flights(course, [planner], ClosedLoopConfig(), on_lap=3)


def test_run_flights_names_what_is_wrong_before_a_batch_is_built(course, monkeypatch):
    """Not an iterable, a string, a float seed, a course name, a planner name: one line naming the
    argument, never a TypeError or AttributeError from inside (and no batch built for them)."""
    import sim.loop.lockstep as lockstep

    built = []
    monkeypatch.setattr(lockstep, "LaneBatch", lambda *a, **k: built.append(a))
    planner = MPPIPlanner(course.world, PlannerConfig.paper(n_iter=5, w_risk=0.0))
    two = [planner, planner]
    for kwargs, message in [
        (dict(planners=None), "planners must be a sequence of MPPIPlanner, got 'NoneType'"),
        (dict(planners="risk"), "planners must be a sequence of MPPIPlanner, got 'str'"),
        (dict(planners=[planner, "risk"]), r"planners\[1\] must be an MPPIPlanner, got 'str'"),
        (dict(seeds=1.0), "seeds must be an integer >= 0 or 2 of them, got 1.0"),
        (dict(seeds=None), "seeds must be an integer >= 0 or 2 of them, got None"),
        (dict(seeds="01"), "seeds must be an integer >= 0 or 2 of them, got '01'"),
        (dict(seeds=True), "seeds must be an integer >= 0 or 2 of them, got True"),
        (dict(resume=3), r"resume must be None or 2 flight states or None \(one per planner\), got 'int'"),
        (dict(resume={"laps": []}), "resume must be None or 2 .*, got 'dict'"),
        (dict(course="small_loop"), "course must be a sim.courses.Course, got 'str'"),
        # plan i's planner seed, seed * 100003 + i, overflowed torch's 64-bit seeds at the first plan
        (dict(seeds=[0, 2**70]), f"seed must be an integer <= {MAX_RUN_SEED}, got {2**70}"),
    ]:
        call = {"course": course, "planners": two, "config": ClosedLoopConfig(laps=1), "seeds": [0, 1], **kwargs}
        with pytest.raises(ValueError, match=message):
            run_flights(**call)
    assert built == []
    with pytest.raises(ValueError, match=f"seed must be an integer <= {MAX_RUN_SEED}, got {MAX_RUN_SEED + 1}"):
        run_closed_loop(course, planner, ClosedLoopConfig(laps=1), seed=MAX_RUN_SEED + 1)


@pytest.mark.slow
def test_turbulent_flights_fly_in_the_batch_equal_to_serial_ones_through_resets(course):
    """Moderate turbulence flies in lockstep (each lane its own stream), laps that time out: the
    reset flight leaves the batch with its turbulence stream, the others fly on undisturbed."""
    loop = ClosedLoopConfig(laps=2, lap_timeout=3.0, replan_period=0.5, disturbance="wind-moderate")
    assert lockstep_refusal(loop) is None and lockstep_refusal(ClosedLoopConfig(disturbance="payload")) is None
    serial, together = _flights(course, loop, [15, 20], [4, 5])
    assert any(not r.laps[0].completed for r in serial)  # a failed first lap: a reset, then a lap alone
    _same(serial, together)


def _equal_trees(a, b, path="state"):
    """Two state trees equal value for value (arrays by shape and bits)."""
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b), path
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert np.shape(a) == np.shape(b) and np.array_equal(a, b), path
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            if k not in WALL_CLOCK:
                _equal_trees(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _equal_trees(x, y, f"{path}[{i}]")
    else:
        assert a == b, path


def _comparable(state: dict) -> dict:
    """A simulator state without the last step's motor command: it is recomputed before it is
    used (so it never steers a continued flight), and the batch's elementwise controller can
    round it 1 ulp apart from a one-vehicle one's."""
    return {**state, "clock": {k: v for k, v in state["clock"].items() if k != "command_cm"}}


@pytest.mark.parametrize("disturbance", [None, "wind-moderate"])
def test_a_lane_state_is_its_one_vehicle_simulators_state(course, disturbance):
    """Mid-flight, after collisions, cut across the lanes' chunks (in turbulence too): each lane's
    state is the one-vehicle simulator's state_dict, and a one-vehicle simulator loaded with it
    flies on exactly as the original."""
    seeds, kw, coef, start, lanes = _three_lanes(course, disturbance, trajectories=3, window=2650)
    lanes.advance(0.3)
    lanes.advance(2.35)
    lanes.measurement  # noqa: B018 - the lazy measured attitude resolved, as one.measurement below
    assert any(lanes.events)
    for b in range(3):
        one = QuadrotorBatch(1, seed=seeds[b], **kw)
        one.reset(start[None])
        one.set_reference(coef[b : b + 1], 1.0)
        one.advance(2.65)
        one.measurement  # noqa: B018
        state = lanes.lane_state_dict(b)
        _equal_trees(_comparable(state), _comparable(one.state_dict()), f"lane {b}")
        again = QuadrotorBatch(1, seed=1234, **kw)
        again.load_state_dict(state)
        a, c = one.advance(1.0), again.advance(1.0)
        assert np.array_equal(a.pos, c.pos) and np.array_equal(a.distance, c.distance) and a.events == c.events
    with pytest.raises(ValueError, match="lane"):
        lanes.lane_state_dict(3)


@pytest.mark.slow
def test_lockstep_flight_states_resume_in_either_mode(course):
    """Per-lap flight states saved in lockstep are the serial loop's (the simulator's as a
    one-vehicle simulator's); resumed from lap 1 -- serially, in lockstep, or mixed with a fresh
    flight -- every flight ends as the uninterrupted one."""
    loop = ClosedLoopConfig(laps=2, lap_timeout=20.0, replan_period=0.5)
    planners = lambda: [MPPIPlanner(course.world, PlannerConfig.paper(n_iter=n, w_risk=0.0)) for n in (20, 25)]  # noqa: E731
    saved: dict = {}
    together = run_flights(
        course, planners(), loop, [4, 4], on_checkpoint=lambda i, s: saved.setdefault(i, []).append(s)
    )
    serial_states = []
    serial = [
        run_closed_loop(course, p, loop, seed=4, on_checkpoint=serial_states.append if i == 0 else None)
        for i, p in enumerate(planners())
    ]
    _same(serial, together)
    first = {i: next(s for s in saved[i] if len(s["laps"]) == 1) for i in saved}
    mine, theirs = first[0], next(s for s in serial_states if len(s["laps"]) == 1)
    _equal_trees(_comparable(mine["simulator"]), _comparable(theirs["simulator"]))
    _equal_trees(
        {k: v for k, v in mine.items() if k != "simulator"}, {k: v for k, v in theirs.items() if k != "simulator"}
    )
    resumed_serially = [run_closed_loop(course, p, loop, seed=4, resume=first[i]) for i, p in enumerate(planners())]
    _same(serial, resumed_serially)
    results: dict = {}
    mixed = run_flights(course, planners(), loop, 4, resume=[first[0], None], on_result=results.__setitem__)
    _same(serial, mixed)
    assert sorted(results) == [0, 1] and results[1] is mixed[1]


def test_ctrl_c_ends_a_flight_that_left_the_batch_at_its_next_step(course):
    """A flight whose lap failed flies on alone and never waits for the batch again: a Ctrl-C
    while it flies ends it at its next step (it did fly on, for the abort's 60 s timeout, with the
    caller gone), and no flight thread is left running."""
    import signal
    import threading
    import time

    loop = ClosedLoopConfig(laps=500, lap_timeout=0.3, replan_period=0.1)  # every lap times out
    planners = [MPPIPlanner(course.world, PlannerConfig.paper(n_iter=2, w_risk=0.0)) for _ in range(2)]
    laps, sent = [], []
    main = threading.main_thread().ident

    def on_lap(i, m):
        laps.append((i, m.lap))
        if m.lap == 2 and not sent:  # flight i flies alone since its first lap failed
            sent.append(time.perf_counter())
            signal.pthread_kill(main, signal.SIGINT)

    running = set(threading.enumerate())
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # whatever the test run inherited
    try:
        with pytest.raises(KeyboardInterrupt):
            run_flights(course, planners, loop, [0, 1], on_lap=on_lap)
    finally:
        signal.signal(signal.SIGINT, before)
    assert sent and time.perf_counter() - sent[0] < 5.0
    after, flights = len(laps), [t for t in threading.enumerate() if t not in running]
    for t in flights:
        t.join(5.0)
    assert not any(t.is_alive() for t in flights)
    assert len(laps) == after < 10  # nothing flew on after the interrupt


def test_a_second_ctrl_c_while_the_flights_are_ended_still_ends_every_flight(course):
    """The first Ctrl-C lets the flight holding the baton go on to its next request; a second one
    during that wait used to leave every flight thread waiting forever (a notebook kept them and
    their batch): now each ends, and the interrupt reaches the caller."""
    import signal
    import threading
    import time

    loop = ClosedLoopConfig(laps=50, lap_timeout=60.0, replan_period=0.5)
    planners = [MPPIPlanner(course.world, PlannerConfig.paper(n_iter=2, w_risk=0.0)) for _ in range(3)]
    main, sent = threading.main_thread().ident, []

    def on_lap(i, m):
        if not sent:  # the flight holds the baton here: the coordinator waits for it in its abort
            sent.append(m.completed)  # a lap flown in the batch (a failed one would leave it)
            signal.pthread_kill(main, signal.SIGINT)
            time.sleep(0.5)
            signal.pthread_kill(main, signal.SIGINT)
            time.sleep(0.2)

    running = set(threading.enumerate())
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # whatever the test run inherited
    try:
        with pytest.raises(KeyboardInterrupt):
            run_flights(course, planners, loop, [0, 1, 2], on_lap=on_lap)
    finally:
        signal.signal(signal.SIGINT, before)
    flights = [t for t in threading.enumerate() if t not in running]
    for t in flights:
        t.join(5.0)
    assert sent == [True] and not any(t.is_alive() for t in flights)
