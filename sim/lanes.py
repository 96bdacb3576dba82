"""B independent vehicles in one simulator, each flown exactly as a simulator of one would fly it.

:class:`LaneBatch` is a :class:`sim.fly.QuadrotorBatch` whose vehicles ("lanes") are bit for bit
what ``QuadrotorBatch(1, seed=seeds[b])`` flies with the same references: the lockstep runner
(:mod:`sim.loop.lockstep`) flies many closed-loop flights in it.

Why a batch of B is not B batches of one (found by comparing them, ``tests/test_lockstep.py``):
the step loop is elementwise over vehicles and its reductions (``sum(0)`` over components) add in
the same order for any B, but three things are not:

* **matrix products**: the reference (the spline basis times the coefficients,
  :meth:`sim.reference.SplineReference.derivatives_cm`), the controller's mixing
  (:meth:`sim.controller.LeeKernel.mix`) and the motors' wrench
  (:meth:`sim.vehicle.MotorModel.wrench_cm`) are BLAS products whose kernel, and so whose
  rounding (1e-16), depends on B; here each lane's product is the one-vehicle product;
* **one noise generator per batch**: odometry noise is drawn in ``(block, 6, B)`` blocks from one
  generator, so a vehicle's stream depends on B; here each lane draws its own ``(256, 6, 1)``
  blocks (the one-vehicle block) from its own generator (:class:`LaneOdometry`);
* **one reference clock**: a batch's references all start at one control step; here each lane's
  reference starts when it is set (:meth:`LaneBatch.set_lane_reference`).

A lane's whole state is that of its one-vehicle simulator (:meth:`LaneBatch.lane_state_dict`: what
``QuadrotorBatch(1, ...).state_dict()`` of the same flight holds), so a flight flown in a lane can
be saved at any step and continued by a one-vehicle simulator (the lockstep runner's per-lap
flight state, :mod:`sim.loop.flight_state`).

Turbulence: a batch seeds vehicle i's stream from ``(seed, i)``; here lane b's is its one-vehicle
stream, from ``(seeds[b], 0)`` (:class:`~sim.disturbances.DrydenTurbulence` ``streams``).

Not covered (ValueError): real contacts (``physical=True``: MuJoCo solves every vehicle's contacts
in one constraint problem).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from torch_mppi import validate

from .controller import LeeKernel
from .disturbances import Wind
from .fly import QuadrotorBatch, Recording, ReferenceState
from .mjbatch import MjBatch
from .reference import SplineReference
from .sensors import Odometry
from .vehicle import MotorModel

__all__ = ["LaneBatch", "LaneOdometry", "LaneReference", "LANE_BLOCK", "CHUNK", "joined", "lane_of"]

#: noise measurements per block of one lane: what ``Odometry`` draws for one vehicle
LANE_BLOCK = 256
#: control steps per chunk of a one-vehicle simulator's ``advance`` (``sim.fly``'s rule for B = 1)
CHUNK = 500


def _columns(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``M @ X`` computed column by column, each as the one-column product."""
    out = np.empty((M.shape[0], X.shape[1]))
    for b in range(X.shape[1]):
        out[:, b : b + 1] = M @ np.ascontiguousarray(X[:, b : b + 1])
    return out


def lane_of(x, b: int):
    """Vehicle ``b``'s part of a state tree whose arrays have the vehicles on their last axis
    (component-major, as the simulator keeps them): each array ``a[..., b : b + 1]`` (a copy);
    tuples, lists and dicts mapped, other values kept."""
    if isinstance(x, np.ndarray):
        return np.ascontiguousarray(x[..., b : b + 1])
    if isinstance(x, tuple):
        return tuple(lane_of(v, b) for v in x)
    if isinstance(x, list):
        return [lane_of(v, b) for v in x]
    if isinstance(x, dict):
        return {k: lane_of(v, b) for k, v in x.items()}
    return x


def _lane_contacts(state: dict, b: int) -> dict:
    """The contact monitor's :meth:`~sim.fly.ContactMonitor.state_dict` of vehicle ``b`` as one
    vehicle's: its events (renumbered vehicle 0), its flags, its open event's index among them."""
    mine = [i for i, e in enumerate(state["events"]) if e["vehicle"] == b]
    events = [{**state["events"][i], "vehicle": 0} for i in mine]
    open_ = int(state["open"][b])
    flags = {k: np.array(state[k][b : b + 1]) for k in ("collided", "in_contact", "depth")}
    return {"events": events, **flags, "open": np.array([mine.index(open_) if open_ >= 0 else -1])}


def _lane_guard(state: dict, b: int) -> dict:
    """The divergence guard's state of vehicle ``b`` as one vehicle's (its messages say vehicle 0)."""
    mark = f"vehicle {b}: "
    messages = ["vehicle 0: " + m[len(mark) :] for m in state["messages"] if m.startswith(mark)]
    return {"diverged": state["diverged"][b : b + 1].copy(), "messages": messages, "frozen": state["frozen"][b : b + 1]}


def joined(pieces: list[Recording], events) -> Recording:
    """The recording of consecutive advances, as one advance over them all records it
    (``events``: those since the first began, as they stand now)."""
    cat = lambda name, axis: np.concatenate([getattr(r, name) for r in pieces], axis=axis)  # noqa: E731
    return Recording(
        cat("t", 0),
        cat("pos", 1),
        cat("vel", 1),
        cat("quat", 1),
        cat("commanded_pos", 1),
        cat("commanded_vel", 1),
        cat("distance", 1),
        tuple(events),
        pieces[-1].diverged,
    )


class LaneKernel(LeeKernel):
    """:class:`~sim.controller.LeeKernel` whose mixing is each vehicle's one-vehicle product."""

    def mix(self, w: np.ndarray) -> np.ndarray:
        return _columns(self.allocation_inv, w)


class LaneMotors(MotorModel):
    """:class:`~sim.vehicle.MotorModel` whose wrench is each vehicle's one-vehicle product."""

    def wrench_cm(self) -> np.ndarray:
        return _columns(self.allocation, self.thrust_cm)


class LaneOdometry(Odometry):
    """:class:`~sim.sensors.Odometry` with one generator per vehicle (``rngs``), each drawing the
    blocks a one-vehicle odometry draws."""

    def __init__(self, noise, B: int, control_rate: float, rngs: Sequence[np.random.Generator]):
        super().__init__(noise, B, control_rate, rngs[0], block=LANE_BLOCK)
        self.rngs = list(rngs)

    def noise_block(self, n: int) -> np.ndarray:
        return np.concatenate([r.standard_normal((n, 6, 1)) for r in self.rngs], axis=2)

    def lane_noise_state(self, b: int) -> dict:
        """Lane ``b``'s :meth:`~sim.sensors.Odometry.noise_state` as one vehicle's."""
        s = self.noise_state()
        lane = lambda a: None if a is None else np.ascontiguousarray(a[..., b : b + 1])  # noqa: E731
        rbuf = None if s["rbuf"] is None else tuple(lane(a) for a in s["rbuf"])
        return {
            "rng": self.rngs[b].bit_generator.state,
            "tbuf": lane(s["tbuf"]),
            "ti": s["ti"],
            "rbuf": rbuf,
            "ri": s["ri"],
        }


class _Steps:
    """The control steps of a chunk (what :meth:`LaneReference.basis` hands the step loop),
    sliced along the steps as a basis would be."""

    def __init__(self, steps: np.ndarray):
        self.steps = steps

    def __getitem__(self, index) -> _Steps:
        return _Steps(self.steps[index[1]])


class LaneReference:
    """The references of B lanes, one :class:`~sim.reference.SplineReference` of one vehicle each
    (its own coefficients, segment duration and start step); the interface of one of B.

    A one-vehicle simulator evaluates its reference in chunks of :data:`CHUNK` steps from the
    start of each ``advance`` call, one matrix product per chunk, and a product's rounding
    depends on its number of rows. So each lane is told its *window* (:meth:`set_window`: the
    start step and length of the one-vehicle ``advance`` call being flown) and every value is
    taken from the chunk product the one-vehicle simulator computes (cached per lane)."""

    def __init__(self, B: int, dt: float):
        self.B, self.dt = B, dt
        self.lanes = [SplineReference(1, dt) for _ in range(B)]
        self.windows: list[tuple[int, int] | None] = [None] * B
        self._cache: list[dict] = [{} for _ in range(B)]

    def set(self, c: np.ndarray, T: float, start: int) -> None:
        for b in range(self.B):
            self.set_lane(b, c[b : b + 1], T, start)

    def set_lane(self, b: int, c: np.ndarray, T: float, start: int) -> None:
        """Lane ``b``'s trajectory ``c (1, P, 6, 3)``, from control step ``start``."""
        self.lanes[b].set(c, T, start)
        self._cache[b] = {}

    def set_window(self, b: int, start: int, n: int) -> None:
        """Lane ``b`` flies the one-vehicle ``advance`` of ``n`` steps from step ``start``."""
        if self.windows[b] != (start, n):
            self.windows[b], self._cache[b] = (start, n), {}

    def state_dict(self) -> dict:
        return {"lanes": [lane.state_dict() for lane in self.lanes]}

    def load_state_dict(self, state: dict) -> None:
        for b, s in enumerate(state["lanes"]):
            self.lanes[b].load_state_dict(s)
            self._cache[b] = {}

    def basis(self, steps: np.ndarray) -> _Steps:
        return _Steps(np.asarray(steps))

    def _chunk(self, b: int, j: int) -> np.ndarray:
        """Lane ``b``'s reference ``(5, 3, m + 1, 1)`` over chunk ``j`` of its window."""
        got = self._cache[b].get(j)
        if got is None:
            start, n = self.windows[b]
            c0 = start + j * CHUNK
            m = min(CHUNK, start + n - c0)
            lane = self.lanes[b]
            got = self._cache[b][j] = lane.derivatives_cm(lane.basis(np.arange(c0, c0 + m + 1)))
        return got

    def derivatives_cm(self, steps: _Steps) -> np.ndarray:
        """``(5, 3, m + 1, B)`` at the steps ``c0 .. c0 + m`` of a chunk: the values at
        ``c0 .. c0 + m - 1`` (the controller's) and at ``c0 + m`` (the record sample after the
        last step) from the lane's one-vehicle chunk that flies that step."""
        t = steps.steps
        out = np.empty((5, 3, len(t), self.B))
        owner = t.copy()
        owner[-1] = max(t[0], t[-1] - 1)  # the last value belongs to the step before it
        for b in range(self.B):
            start, _ = self.windows[b]
            j = (owner - start) // CHUNK
            for jj in np.unique(j):
                rows = np.flatnonzero(j == jj)
                out[:, :, rows, b] = self._chunk(b, int(jj))[:, :, t[rows] - (start + int(jj) * CHUNK), 0]
        return out

    def at(self, step: int) -> np.ndarray:
        out = np.empty((5, 3, self.B))
        for b, lane in enumerate(self.lanes):
            out[..., b : b + 1] = lane.at(step)
        return out


class LaneBatch(QuadrotorBatch):
    """``len(seeds)`` vehicles, vehicle ``b`` flown as ``QuadrotorBatch(1, seed=seeds[b], ...)``
    flies it (module doc); the other arguments are :class:`~sim.fly.QuadrotorBatch`'s. After
    construction every vehicle is where a new one-vehicle simulator is (hovering at the origin,
    one noise draw made)."""

    def __init__(self, seeds: Sequence[int], **kwargs):
        if isinstance(seeds, (str, bytes)) or not hasattr(seeds, "__iter__"):
            validate.fail("seeds", "a sequence of integers >= 0 (one per vehicle)", seeds)
        seeds = [validate.integer(s, "seed", min=0) for s in seeds]
        if not seeds:
            validate.fail("seeds", "at least one seed", seeds)
        if kwargs.get("physical"):
            validate.fail("physical", "False in lanes (real contacts are solved for all vehicles at once)", True)
        if kwargs.pop("seed", None) is not None or kwargs.pop("B", None) is not None:
            raise TypeError("LaneBatch takes seeds (one per vehicle), not B or seed")
        super().__init__(len(seeds), seed=seeds[0], **kwargs)
        B, p = self.B, self.params
        dist = self.disturbance
        if self.wind is not None:  # each lane's turbulence its one-vehicle stream (drawn again below)
            self.wind = Wind(dist, B, self.dt, seeds[0], streams=seeds)
        motor_scale = dist.motor_scale if dist is not None and dist.has_motor_fault else None
        self._ref = LaneReference(B, self.dt)
        self.kernel = LaneKernel(p, self.gains, B)
        self.motors = LaneMotors(p, B, motor_scale)
        rngs = [np.random.default_rng(s) for s in seeds]
        self.odometry = LaneOdometry(self.odometry.noise, B, p.control_rate, rngs)
        self._one = None  # a one-vehicle MuJoCo model of the same vehicle and world (lane_state_dict)
        self._inertial = dist.inertial(p) if dist is not None else None
        self.reset(np.zeros((B, 3)))

    def _lane(self, b) -> int:
        """A lane index in ``0 .. B - 1`` (a negative one is refused: it would name another lane)."""
        return validate.integer(b, "lane", min=0, max=self.B - 1)

    def set_lane_reference(self, b: int, coefficients, T: float) -> None:
        """Command lane ``b`` a new trajectory ``coefficients (1, P, 6, 3)`` from now (as
        :meth:`~sim.fly.QuadrotorBatch.set_reference` does for all)."""
        b = self._lane(b)
        c = validate.array(coefficients, "coefficients", (1, None, 6, 3))
        self._ref.set_lane(b, c, validate.number(T, "T", positive=True), self.step_count)

    def lane_reference(self, b: int) -> ReferenceState:
        """Lane ``b``'s commanded state now, as the one-vehicle simulator's
        :attr:`~sim.fly.QuadrotorBatch.reference` (that lane of :attr:`reference`, without
        evaluating the other lanes' references: a flight reads it at every plan)."""
        b = self._lane(b)
        r = self._ref.lanes[b].at(self.step_count)  # (5, 3, 1)
        return ReferenceState(*(np.ascontiguousarray(r[i].T) for i in range(5)), yaw=self.yaw[b : b + 1].copy())

    def lane_events(self, b: int) -> list:
        """Lane ``b``'s collision events as the one-vehicle simulator's (vehicle 0)."""
        b = self._lane(b)
        return [dataclasses.replace(e, vehicle=0) for e in self.events if e.vehicle == b]

    def lane_noise_state(self, b: int) -> dict:
        """Lane ``b``'s odometry noise as one vehicle's (:meth:`LaneOdometry.lane_noise_state`)."""
        return self.odometry.lane_noise_state(self._lane(b))

    def lane_state_dict(self, b: int) -> dict:
        """Lane ``b``'s whole state as the :meth:`~sim.fly.QuadrotorBatch.state_dict` of the
        one-vehicle simulator that flew its flight: a ``QuadrotorBatch(1, seed=seeds[b], ...)``
        built with this batch's other arguments continues it bit for bit after
        :meth:`~sim.fly.QuadrotorBatch.load_state_dict` (a flight saved in lockstep resumes in
        either mode)."""
        b = self._lane(b)
        full = self.state_dict()
        odometry = lane_of({k: v for k, v in full["odometry"].items() if k != "rng"}, b)
        odometry["rng"] = self.odometry.rngs[b].bit_generator.state
        state = {
            "mujoco": self._lane_mujoco(b),
            "reference": self._ref.lanes[b].state_dict(),
            "motors": lane_of(full["motors"], b),
            "odometry": odometry,
            "guard": _lane_guard(full["guard"], b),
            "contacts": _lane_contacts(full["contacts"], b),
            "clearance": {"pending": full["clearance"]["pending"][b : b + 1].copy()},
            "clock": lane_of(full["clock"], b),
        }
        if "wind" in full:
            state["wind"] = self.lane_wind_state(b)
        return state

    def lane_wind_state(self, b: int) -> dict | None:
        """Lane ``b``'s wind (mean and turbulence) as one vehicle's
        :meth:`~sim.disturbances.Wind.state_dict` (``None`` without wind)."""
        b = self._lane(b)
        if self.wind is None:
            return None
        full = self.wind.state_dict()
        state = lane_of(full, b)
        if full["turbulence"] is not None:
            state["turbulence"]["rngs"] = [full["turbulence"]["rngs"][b]]
        return state

    def _lane_mujoco(self, b: int) -> dict:
        """Lane ``b``'s MuJoCo state in a one-vehicle model's layout (its integration vector made by
        MuJoCo from the lane's fields: time, the free joint's qpos / qvel / warm start / applied
        forces, the body's applied wrench)."""
        if self._one is None:
            self._one = MjBatch(self.params, 1, self.world, False, False, self._inertial)
        one, mj = self._one, self._mj
        src, dst = mj.data, one.data
        extra = mj.model.nbody - one.model.nbody  # the other lanes' bodies
        if extra != self.B - 1 or one.model.na or one.model.nu or one.model.nmocap or one.model.neq:
            raise ValueError("lane_state_dict: the one-vehicle model does not match the batch's layout")
        dst.time = src.time
        dst.qpos[:], dst.qvel[:] = mj.qpos[b], mj.qvel[b]
        dst.qacc_warmstart[:] = src.qacc_warmstart.reshape(self.B, 6)[b]
        dst.qfrc_applied[:] = mj.qfrc[b]
        dst.xfrc_applied[0] = src.xfrc_applied[0]
        dst.xfrc_applied[1] = src.xfrc_applied[1 + b]
        dst.xfrc_applied[2:] = src.xfrc_applied[1 + self.B :]
        np.copyto(one.qpos_cm, mj.qpos_cm[:, b : b + 1])
        np.copyto(one.qvel_cm, mj.qvel_cm[:, b : b + 1])
        np.copyto(one.R_cm, mj.R_cm[..., b : b + 1])
        return one.state_dict()

    def set_window(self, b: int, start: int, n: int) -> None:
        """Lane ``b`` flies a one-vehicle ``advance`` of ``n`` control steps from step ``start``
        (:class:`LaneReference`); batch advances may cut it anywhere."""
        start, n = validate.integer(start, "start", min=0), validate.integer(n, "n", min=0)
        self._ref.set_window(self._lane(b), start, n)

    def advance(self, duration: float) -> Recording:
        """:meth:`~sim.fly.QuadrotorBatch.advance`, flown in pieces that end at every lane's chunk
        boundaries (a record sample at a boundary and the control step there read different
        chunk products); a lane whose window does not cover these steps flies them as one
        window of its own."""
        n = int(round(validate.number(duration, "duration", nonneg=True) / self.dt))
        s0, e0 = self.step_count, len(self.events)
        cuts = {s0 + n}
        for b, w in enumerate(self._ref.windows):
            if w is None or not w[0] <= s0 or s0 + n > w[0] + w[1]:
                self._ref.set_window(b, s0, n)
                w = (s0, n)
            cuts.update(range(w[0] + CHUNK * ((s0 - w[0]) // CHUNK + 1), s0 + n, CHUNK))
        pieces, at = [], s0
        for cut in sorted(cuts):
            pieces.append(super().advance((cut - at) * self.dt))
            at = cut
        return pieces[0] if len(pieces) == 1 else joined(pieces, self.events[e0:])
