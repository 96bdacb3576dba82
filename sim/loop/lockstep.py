"""Many closed-loop flights of one course in one simulator batch: flights in lockstep (issue 31).

:func:`run_flights` flies F independent flights -- each its own planner and noise seed, e.g. the
planners of a run times its seeds -- with one :class:`sim.lanes.LaneBatch` of F vehicles. Each
flight is :func:`~sim.loop.closed_loop.run_closed_loop` itself (its laps, resets, collisions,
stalls, recalibration and records are its own), flown against a vehicle of the batch instead of
a simulator of its own (``run_closed_loop(simulator=...)``), so every result is **bit for bit**
the serial one for the same planner and seed (``tests/test_lockstep.py``):

* the batch flies each lane as a one-vehicle simulator would (:mod:`sim.lanes`: per-lane noise
  generators, one-column products, per-lane reference chunks);
* each flight runs in a thread of its own, and only one runs at a time (a baton): a flight runs
  until it asks its vehicle to fly ``n`` control steps, then waits; when every flight in the batch
  waits, the batch flies the fewest steps any of them asked for, and the flights whose request is
  complete get their recordings (the pieces joined) and go on. So at each replanning instant the
  flights that replan do so (one after the other, each with its own planner), and in real time
  with latency each flight takes over its plan at its own time;
* a flight that finishes stays in the batch, frozen in effect (its vehicle flies on, nobody reads
  it); a flight whose lap fails (timeout, divergence) is put back at the start by a reset: it then
  leaves the batch and flies on alone in a one-vehicle simulator
  (:func:`~sim.loop.closed_loop.one_vehicle`) that continues its noise stream exactly, the others
  undisturbed.

Not in lockstep (flown one after the other by :func:`run_flights`, same results): real contacts
(``physical``) and turbulence (:class:`sim.lanes.LaneBatch`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from torch_mppi import validate
from torch_mppi.planner import MPPIPlanner

from ..courses import Course
from ..fly import Recording, VehicleState
from ..lanes import LaneBatch, joined
from .closed_loop import ClosedLoopConfig, ClosedLoopResult, LapMetrics, one_vehicle, run_closed_loop

__all__ = ["run_flights", "lockstep_refusal"]

_COORDINATOR = -1


def lockstep_refusal(config: ClosedLoopConfig) -> str | None:
    """Why flights of ``config`` cannot share a batch (None: they can)."""
    if config.physical:
        return "real contacts (physical) are solved for all vehicles of a batch at once"
    d = config.disturbance
    if d is not None and d.has_wind and d.turbulence != "none":
        return "turbulence streams are seeded per batch"
    return None


def _lane(rec: Recording, b: int) -> Recording:
    """Vehicle ``b``'s part of a batch recording (its events are the caller's)."""
    one = lambda a: a[b : b + 1]  # noqa: E731
    return Recording(
        rec.t,
        one(rec.pos),
        one(rec.vel),
        one(rec.quat),
        one(rec.commanded_pos),
        one(rec.commanded_vel),
        one(rec.distance),
        (),
        one(rec.diverged),
    )


class _Vehicle:
    """A flight's vehicle: lane ``b`` of the fleet's batch, with the interface of a one-vehicle
    :class:`~sim.fly.QuadrotorBatch` (what the loop uses of it); after a reset a simulator of
    its own (:meth:`reset`)."""

    def __init__(self, fleet: _Fleet, b: int, course: Course, config: ClosedLoopConfig, seed: int):
        self.fleet, self.b, self.course, self.config, self.seed = fleet, b, course, config, seed
        self.alone = None  # the flight's own simulator once it left the batch
        self.dt = fleet.sim.dt
        self.placed = False

    def _cut(self, s: VehicleState) -> VehicleState:
        b = self.b
        return VehicleState(s.pos[b : b + 1], s.vel[b : b + 1], s.quat[b : b + 1], s.omega[b : b + 1])

    @property
    def time(self) -> float:
        return (self.alone or self.fleet.sim).time

    @property
    def reference(self):
        if self.alone is not None:
            return self.alone.reference
        r, b = self.fleet.sim.reference, self.b
        cut = lambda a: a[b : b + 1]  # noqa: E731
        return replace(
            r, pos=cut(r.pos), vel=cut(r.vel), acc=cut(r.acc), jerk=cut(r.jerk), snap=cut(r.snap), yaw=cut(r.yaw)
        )

    @property
    def state(self) -> VehicleState:
        return self.alone.state if self.alone is not None else self._cut(self.fleet.sim.state)

    @property
    def measurement(self) -> VehicleState:
        return self.alone.measurement if self.alone is not None else self._cut(self.fleet.sim.measurement)

    @property
    def diverged(self) -> np.ndarray:
        return self.alone.diverged if self.alone is not None else self.fleet.sim.diverged[self.b : self.b + 1]

    @property
    def events(self) -> list:
        if self.alone is not None:
            return self.alone.events
        return [replace(e, vehicle=0) for e in self.fleet.sim.events if e.vehicle == self.b]

    def reset(self, position, yaw=None) -> None:
        """The loop's first reset (to the course start) is the batch's own; a later one (a failed
        lap) moves the flight to a simulator of its own, its noise stream carried over."""
        if not self.placed:
            self.placed = True
            start = np.asarray(self.course.start.position, float)[None]
            if self.fleet.sim.time == 0.0 and np.array_equal(np.asarray(position, float), start):
                return
        if self.alone is None:
            self.alone = one_vehicle(self.course, self.config, self.seed)
            self.alone.odometry.load_noise_state(self.fleet.sim.lane_noise_state(self.b))
            self.fleet.leave(self.b)
        self.alone.reset(position, yaw)

    def set_reference(self, coefficients, T: float) -> None:
        if self.alone is not None:
            self.alone.set_reference(coefficients, T)
        else:
            self.fleet.sim.set_lane_reference(self.b, coefficients, T)

    def advance(self, duration: float) -> Recording:
        if self.alone is not None:
            return self.alone.advance(duration)
        return self.fleet.fly(self.b, int(round(duration / self.dt)), len(self.events))

    def state_dict(self) -> dict:
        raise ValueError("a flight in lockstep has no checkpoint: fly it alone (lockstep off) to resume it")


class _Fleet:
    """The batch and the baton (module doc)."""

    def __init__(self, course: Course, config: ClosedLoopConfig, seeds: Sequence[int]):
        F = len(seeds)
        self.sim = LaneBatch(
            seeds,
            vehicle=config.vehicle,
            noise=config.noise,
            world=course.world,
            record_rate=config.record_rate,
            disturbance=config.disturbance,
        )
        self.sim.reset(np.tile(np.asarray(course.start.position, float), (F, 1)), np.full(F, float(course.start.yaw)))
        self.cond = threading.Condition()
        self.turn = _COORDINATOR
        self.status = ["ready"] * F  # ready, waiting (for steps), alone, done
        self.want = [0] * F
        self.got: list[list[Recording]] = [[] for _ in range(F)]

    def leave(self, b: int) -> None:
        self.status[b] = "alone"

    def fly(self, b: int, n: int, e0: int) -> Recording:
        """Flight ``b`` asks for ``n`` control steps (its vehicle had ``e0`` events): it waits
        until the batch has flown them, then gets its recording."""
        self.sim.set_window(b, self.sim.step_count, n)
        with self.cond:
            self.want[b], self.status[b] = n, "waiting"
            self.turn = _COORDINATOR
            self.cond.notify_all()
            self.cond.wait_for(lambda: self.turn == b)
        pieces, self.got[b] = self.got[b], []
        rec = pieces[0] if len(pieces) == 1 else joined(pieces, pieces[-1].events)
        events = [replace(e, vehicle=0) for e in self.sim.events if e.vehicle == b][e0:]
        return replace(rec, events=tuple(events))

    def give_turn(self, b: int) -> None:
        """Let flight ``b`` run until it waits for steps or ends."""
        with self.cond:
            self.turn = b
            self.cond.notify_all()
            self.cond.wait_for(lambda: self.turn == _COORDINATOR)

    def step(self) -> bool:
        """Fly the batch the fewest steps a waiting flight asked for; False when none waits."""
        waiting = [b for b, s in enumerate(self.status) if s == "waiting"]
        if not waiting:
            return False
        m = min(self.want[b] for b in waiting)
        rec = self.sim.advance(m * self.sim.dt)
        for b in waiting:
            self.got[b].append(_lane(rec, b))
            self.want[b] -= m
            if self.want[b] == 0:
                self.status[b] = "ready"
        return True

    def run(self, flights: list[Callable[[], ClosedLoopResult]]) -> list[ClosedLoopResult]:
        results: list = [None] * len(flights)
        errors: list = [None] * len(flights)

        def body(b: int):
            with self.cond:
                self.cond.wait_for(lambda: self.turn == b)
            try:
                results[b] = flights[b]()
            except BaseException as e:  # handed to the caller below
                errors[b] = e
            with self.cond:
                self.status[b], self.turn = "done", _COORDINATOR
                self.cond.notify_all()

        threads = [threading.Thread(target=body, args=(b,), daemon=True) for b in range(len(flights))]
        for t in threads:
            t.start()
        while True:
            for b, s in enumerate(self.status):
                if s in ("ready", "alone"):
                    self.give_turn(b)
            if not self.step() and all(s == "done" for s in self.status):
                break
        for t in threads:
            t.join()
        for e in errors:
            if e is not None:
                raise e
        return results


def run_flights(
    course: Course,
    planners: Sequence[MPPIPlanner],
    config: ClosedLoopConfig | None = None,
    seeds: Sequence[int] | int = 0,
    on_lap: Callable[[int, LapMetrics], None] | None = None,
    lockstep: bool = True,
) -> list[ClosedLoopResult]:
    """Fly flight ``i`` = ``run_closed_loop(course, planners[i], config, seed=seeds[i])`` for
    every ``i``, all in one batch (module doc); returns their results in order, each identical to
    the serial call's. ``seeds``: one per planner, or one for all (paired flights).
    ``on_lap(i, metrics)``: as ``run_closed_loop``'s, with the flight's index. ``lockstep=False``
    (or one flight, or a config :func:`lockstep_refusal` refuses) flies them one after the other."""
    config = ClosedLoopConfig() if config is None else config
    if not isinstance(config, ClosedLoopConfig):
        validate.fail("config", "a ClosedLoopConfig or None", type(config).__name__)
    planners = list(planners)
    if not planners:
        validate.fail("planners", "at least one planner", planners)
    seeds = [seeds] * len(planners) if isinstance(seeds, (int, np.integer)) else list(seeds)
    if len(seeds) != len(planners):
        validate.fail("seeds", f"one seed or {len(planners)} (one per planner)", len(seeds))
    seeds = [validate.integer(s, "seed") for s in seeds]
    if on_lap is not None and not callable(on_lap):
        validate.fail("on_lap", "callable or None", on_lap)
    laps = lambda i: None if on_lap is None else (lambda m: on_lap(i, m))  # noqa: E731
    if not lockstep or len(planners) == 1 or lockstep_refusal(config) is not None:
        return [
            run_closed_loop(course, p, config, seed=s, on_lap=laps(i)) for i, (p, s) in enumerate(zip(planners, seeds))
        ]
    fleet = _Fleet(course, config, seeds)
    vehicles = [_Vehicle(fleet, b, course, config, s) for b, s in enumerate(seeds)]
    flights = [
        (
            lambda i=i, p=p, s=s: run_closed_loop(
                course, p, config, seed=s, on_lap=laps(i), simulator=lambda *_: vehicles[i]
            )
        )
        for i, (p, s) in enumerate(zip(planners, seeds))
    ]
    return fleet.run(flights)
