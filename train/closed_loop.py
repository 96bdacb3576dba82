"""Closed-loop tracking-error data: chained receding-horizon segments, flown as the loop flies them.

    risk-mppi collect --closed-loop --out data/closed_loop.npz --seed 0 \
        [--chain-flights 64 --chain-batch 32 --chain-plans 24] [--planner-flights 48 --laps 1] \
        [--checkpoint-mlp checkpoints/crazyflie2_mlp] [--workers 2 | --ray [ADDRESS]]

Why (issue 19): the bound the planner is given must cover what the closed loop executes. In the
loop every plan takes over from the *true* state at takeover (the vehicle lags its reference),
is flown for one window (the replan period; in real time from ``latency`` after the plan was
started) and is measured against the commanded path it left (the reference taken over from plus
the plan). :mod:`train.collect` flies whole 5 s plans from an exact start instead. Here both
sources fly chained segments exactly as :func:`sim.loop.closed_loop.run_closed_loop` does:

* **chain** flights: ``--chain-batch`` vehicles at a time (one ``QuadrotorBatch``, open space)
  each fly ``--chain-plans`` chained random min-jerk plans
  (:func:`train.sampling.chain_waypoints`): at every replan the state estimate (odometry) is
  read, the current plan is flown for the latency, and the next plan starts from the commanded
  state at takeover while the vehicle carries on from its true state; the loop's own steps.
* **planner** flights: :func:`~sim.loop.closed_loop.run_closed_loop` itself, the
  ``risk`` planner (``--planner-config``, default ``fast``, with the MLP checkpoint
  ``--checkpoint-mlp``) on the ``dev`` suite's courses (flight ``j`` flies course ``j mod n``):
  the planner that collects is the one that uses the data.

Each flight draws its replan period from ``U[0.05, 1] s`` (rounded to 0.01 s) and its latency from
``U[0, 0.1] s`` (rounded to control periods; 0 is the paused loop). A flight is the unit of
splitting (``group``): segments of one flight are not exchangeable.

Dataset (``np.load(path, allow_pickle=False)``, schema 4, ``metadata["source"] ==
"closed_loop"``), M executed segments (a plan cut by a lap boundary is one segment), K = 251
plan samples at 50 Hz over the 5 s horizon:

    t (K,) f8                       coefficients (M, P, 6, 3) f8 (from the stored start, waypoints)
    T () f8                         commanded_pos, commanded_vel (M, K, 3) f4: the plan over [0, 5 s]
    flown_pos (M, K, 3) f4          the flown window's points (the exact takeover states at its ends and
                                    the record samples between), NaN after the window's end
    flown_t (M, K) f4               each flown point's time after the plan's takeover [s], NaN after the end
    d_window_t (M, K) f4            the per-time label d(t): each flown point's distance to the commanded
                                    path (its maximum is d_window_directed), NaN after the end
    v_max (M,) f8                   d_window_directed (M,) f8: the label (directed, flown window ->
                                    commanded path); d_flown (M,) f8: v0.3's symmetric window distance
    d_hausdorff (M,) f8             NaN: the paper's full-horizon label is not defined for a window
    group (M,) i8 flight            index (M,) i8 plan index in its flight      source (M,) i8: 0 chain, 1 planner
    start (M, 3, 3) f8              the plan's commanded start (p0, v0, a0)
    estimate_pos, estimate_vel (M, 3) f8        odometry at plan time
    commanded_pos_at_plan, commanded_vel_at_plan (M, 3) f8   the reference at plan time
    true_pos, true_vel (M, 3) f8    the true state at takeover
    window_s (M,) f8                replan period + latency (the estimator's input)
    executed_s (M,) f8              how long the plan was actually flown (longer after a stall)
    replan_period, latency_s (M,) f8            the flight's draws
    plan_inputs (M, 7) f8           what the estimator is told (:class:`risk_models.PlanInputs`):
                                    estimate - commanded at plan time (position, velocity), window
    d_hat (M,) f8                   the collecting planner's bound (NaN for chain flights)
    metadata () unicode JSON        checksum () unicode

Storage, resuming, sharding (one shard per flight or chain batch), integrity checks and
``--ray`` are :mod:`train.collect`'s.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np

from torch_mppi import validate

__all__ = [
    "collect_closed_loop",
    "chain_shard",
    "planner_shard",
    "flight_draws",
    "CLOSED_LOOP_SCHEMA",
    "PERIOD_RANGE",
    "LATENCY_RANGE",
]

CLOSED_LOOP_SCHEMA = 4  # 4: the per-time label d_window_t (issue 28)
PERIOD_RANGE = (0.05, 1.0)  # [s] replan period of a flight, uniform, rounded to PERIOD_STEP
PERIOD_STEP = 0.01
LATENCY_RANGE = (0.0, 0.1)  # [s] latency of a flight, uniform, rounded to control periods
RECORD_RATE = 50.0
CHAIN_SOURCE, PLANNER_SOURCE = 0, 1
#: per-segment arrays of a shard and the dataset (in this order)
ROW_ARRAYS = (
    "coefficients",
    "commanded_pos",
    "commanded_vel",
    "flown_pos",
    "flown_t",
    "d_window_t",
    "v_max",
    "d_window_directed",
    "d_flown",
    "d_hausdorff",
    "group",
    "index",
    "source",
    "start",
    "estimate_pos",
    "estimate_vel",
    "commanded_pos_at_plan",
    "commanded_vel_at_plan",
    "true_pos",
    "true_vel",
    "window_s",
    "executed_s",
    "replan_period",
    "latency_s",
    "plan_inputs",
    "d_hat",
)


def flight_draws(seed: int, kind: int, k: int, dt: float) -> tuple[np.random.Generator, int, float, float]:
    """The generator, noise seed, replan period [s] and latency [s] of flight (or chain batch)
    ``k`` of source ``kind``: one ``SeedSequence(seed, spawn_key=(kind, k))``, so a flight's
    content depends only on (configuration, seed, kind, k)."""
    ss_draw, ss_noise = np.random.SeedSequence(int(seed), spawn_key=(int(kind), int(k))).spawn(2)
    rng = np.random.default_rng(ss_draw)
    period = round(rng.uniform(*PERIOD_RANGE) / PERIOD_STEP) * PERIOD_STEP
    latency = round(rng.uniform(*LATENCY_RANGE) / dt) * dt
    return rng, int(ss_noise.generate_state(1, np.uint32)[0]), float(period), float(latency)


def _plan_samples(coefficients: np.ndarray, T: float, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Commanded position and velocity ``(n, K, 3)`` of plans ``(n, P, 6, 3)`` at ``t (K,)``."""
    import torch

    from torch_mppi.trajectory import evaluate

    p, v = evaluate(torch.from_numpy(coefficients), T, torch.from_numpy(t), 1)
    return p.numpy(), v.numpy()


def _padded(points: list[np.ndarray], K: int, dim: int | None = 3) -> np.ndarray:
    """``(n, K, dim)`` (``dim=None``: ``(n, K)``) float32 rows of ``points``, NaN after each one's end."""
    out = np.full((len(points), K) + (() if dim is None else (dim,)), np.nan, dtype=np.float32)
    for i, p in enumerate(points):
        n = min(len(p), K)
        out[i, :n] = p[:n]
    return out


def window_rows(records: list[dict], t: np.ndarray, T: float) -> dict:
    """The shard arrays of per-segment ``records`` (dicts with the row fields and ``flown``)."""
    import torch

    from torch_mppi.trajectory import min_jerk_coefficients

    n = len(records)
    start = np.array([r["start"] for r in records], dtype=np.float64).reshape(n, 3, 3)
    wp = np.array([r["waypoints"] for r in records], dtype=np.float64).reshape(n, -1, 3)
    coeffs = min_jerk_coefficients(*(torch.from_numpy(start[:, i]) for i in range(3)), torch.from_numpy(wp), T).numpy()
    cmd_p, cmd_v = _plan_samples(coeffs, T, t)
    vec = lambda key: np.array([r[key] for r in records], dtype=np.float64).reshape(n, 3)  # noqa: E731
    num = lambda key: np.array([np.nan if r[key] is None else r[key] for r in records], dtype=np.float64)  # noqa: E731
    est_p, est_v = vec("estimate_pos"), vec("estimate_vel")
    ref_p, ref_v = vec("commanded_pos_at_plan"), vec("commanded_vel_at_plan")
    window = num("window_s")
    return {
        "coefficients": coeffs,
        "commanded_pos": cmd_p.astype(np.float32),
        "commanded_vel": cmd_v.astype(np.float32),
        "flown_pos": _padded([r["flown"] for r in records], len(t)),
        "flown_t": _padded([r["flown_t"] for r in records], len(t), None),
        "d_window_t": _padded([r["d_window_t"] for r in records], len(t), None),
        "v_max": np.linalg.norm(cmd_v, axis=-1).max(-1),
        "d_window_directed": num("d_window_directed"),
        "d_flown": num("d_flown"),
        "d_hausdorff": np.full(n, np.nan),
        "group": np.array([r["group"] for r in records], dtype=np.int64),
        "index": np.array([r["plan"] for r in records], dtype=np.int64),
        "source": np.array([r["source"] for r in records], dtype=np.int64),
        "start": start,
        "estimate_pos": est_p,
        "estimate_vel": est_v,
        "commanded_pos_at_plan": ref_p,
        "commanded_vel_at_plan": ref_v,
        "true_pos": vec("true_pos"),
        "true_vel": vec("true_vel"),
        "window_s": window,
        "executed_s": num("executed_s"),
        "replan_period": num("replan_period"),
        "latency_s": num("latency_s"),
        "plan_inputs": np.concatenate([est_p - ref_p, est_v - ref_v, window[:, None]], axis=1),
        "d_hat": num("d_hat"),
    }


def _empty_rows(K: int, P: int) -> dict:
    shapes = {"coefficients": (0, P, 6, 3), "start": (0, 3, 3), "plan_inputs": (0, 7)}
    out = {}
    for k in ROW_ARRAYS:
        if k in ("commanded_pos", "commanded_vel", "flown_pos"):
            out[k] = np.zeros((0, K, 3), np.float32)
        elif k in ("flown_t", "d_window_t"):
            out[k] = np.zeros((0, K), np.float32)
        elif k in ("group", "index", "source"):
            out[k] = np.zeros(0, np.int64)
        elif k.endswith(("_pos", "_vel", "_at_plan")):
            out[k] = np.zeros((0, 3))
        else:
            out[k] = np.zeros(shapes.get(k, (0,)))
    return out


# ---------------------------------------------------------------------------- chain flights
def _chain_info(
    b: int, group: int, ref, wp, estimate, at_plan, state, period: float, latency: float, now: float
) -> dict:
    """The record fields of chain vehicle ``b``'s new segment, fixed when it takes over at time
    ``now``: its start, waypoints, the estimate and the references it planned from, the true
    state, and the window (``period`` plus the executed ``latency`` [s])."""
    return {
        "group": group,
        "source": CHAIN_SOURCE,
        "start": [ref.pos[b].tolist(), ref.vel[b].tolist(), ref.acc[b].tolist()],
        "waypoints": wp[b].tolist(),
        "estimate_pos": estimate.pos[b].tolist(),
        "estimate_vel": estimate.vel[b].tolist(),
        "commanded_pos_at_plan": at_plan.pos[b].tolist(),
        "commanded_vel_at_plan": at_plan.vel[b].tolist(),
        "true_pos": state.pos[b].tolist(),
        "true_vel": state.vel[b].tolist(),
        "window_s": period + latency,
        "replan_period": period,
        "latency_s": latency,
        "d_hat": None,
        "t_takeover": now,
    }


def _takeover_state(b: int, state, thrust, ref, c) -> dict:
    """What re-flying vehicle ``b``'s window needs (``chain_shard(..., keep_states=True)``): the
    rest of its true state at takeover, the commanded heading and the plan's coefficients."""
    return {
        "true_quat": state.quat[b].copy(),
        "true_omega": state.omega[b].copy(),
        "true_thrust": thrust[b].copy(),
        "heading": float(ref.yaw[b]),
        "plan_coefficients": c[b].numpy(),
    }


def chain_shard(
    seed: int, k: int, B: int, n_plans: int, vehicle: str, noise, flight0: int, keep_states: bool = False
) -> list[dict]:
    """Chain batch ``k``: ``B`` vehicles (flights ``flight0 .. flight0 + B - 1``) each fly
    ``n_plans`` chained random plans with the batch's period and latency (module doc). Returns
    the segment records (a diverged vehicle's flight is dropped whole).

    ``keep_states``: each record also carries what re-flying its window needs (the closed-loop
    oracle of ``benchmarks/risk_headroom.py``): ``true_quat (4,)``, ``true_omega (3,)``, ``true_thrust (4,)``
    (the rest of the true state at takeover: attitude, body rates, the motors' lagged thrusts),
    ``heading`` (the controller's commanded yaw [rad]), ``plan_coefficients (P, 6, 3)`` and
    ``path (L, 3)``, the commanded path its label is measured against."""
    import torch

    from sim.fly import QuadrotorBatch
    from sim.loop.closed_loop import PATH_DT
    from sim.loop.laps import Segment
    from sim.vehicle import load_vehicle
    from torch_mppi.trajectory import min_jerk_coefficients
    from train.sampling import P, T, chain_waypoints

    rng, noise_seed, period, latency = flight_draws(seed, CHAIN_SOURCE, k, 1.0 / load_vehicle(vehicle).control_rate)
    sim = QuadrotorBatch(B, vehicle=vehicle, noise=noise, seed=noise_seed, world=None, record_rate=RECORD_RATE)
    sim.reset(np.tile([0.0, 0.0, 1.0], (B, 1)))
    lead = int(round(latency / sim.dt))
    rest = int(round(period / sim.dt)) - lead
    path_t = torch.linspace(0.0, P * T, int(math.ceil(P * T / PATH_DT)) + 1, dtype=torch.float64)
    open_: list[Segment | None] = [None] * B
    records: list[dict] = []

    def add(rec):
        for b in range(B):
            if open_[b] is not None and len(rec.t):
                open_[b].add(rec.commanded_pos[b], rec.pos[b], rec.t)

    def close(ref, state, t_end):
        for b in range(B):
            seg = open_[b]
            if seg is not None:
                end = (ref.pos[b], state.pos[b])
                r = seg.record(t_end, end)
                r["flown_t"], r["flown"], r["d_window_t"] = seg.points(t_end, end)
                r["executed_s"] = t_end - seg.t0
                if keep_states:
                    r["path"] = seg.path
                records.append(r)

    for plan in range(n_plans + 1):
        estimate, at_plan = sim.measurement, sim.reference
        if lead:
            add(sim.advance(lead * sim.dt))
        ref, state, now = sim.reference, sim.state, sim.time
        thrust = sim.motor_thrust if keep_states else None
        close(ref, state, now)
        if plan == n_plans:
            break
        wp = chain_waypoints(rng, ref.pos, ref.vel, ref.acc)
        c = min_jerk_coefficients(*(torch.from_numpy(x) for x in (ref.pos, ref.vel, ref.acc, wp)), T)
        paths = _plan_samples(c.numpy(), T, path_t.numpy())[0]  # (B, L, 3)
        for b in range(B):
            taken = (open_[b].cmd if open_[b] is not None else []) + [ref.pos[b][None]]
            info = _chain_info(b, flight0 + b, ref, wp, estimate, at_plan, state, period, lead * sim.dt, now)
            if keep_states:
                info.update(_takeover_state(b, state, thrust, ref, c))
            open_[b] = Segment(plan, now, info, np.concatenate(taken + [paths[b]]))
        sim.set_reference(c.numpy(), T)
        after = sim.reference
        for b in range(B):
            open_[b].add(after.pos[b], state.pos[b], now)
        if rest:
            add(sim.advance(rest * sim.dt))
    keep = set(range(flight0, flight0 + B)) - {flight0 + b for b in np.flatnonzero(sim.diverged)}
    return [r for r in records if r["group"] in keep]


def refly_windows(records: list[dict], vehicle: str, noise, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Fly the executed windows of ``records`` (kept with ``chain_shard(..., keep_states=True)``)
    again, each from its exact true takeover state (pose, velocities, motor thrusts, commanded heading) and clock
    (``t_start``: the record grid's phase) under its own plan, with a fresh odometry-noise stream
    drawn from ``seed``. Windows that start at the same instant fly side by side in one batch;
    those must have one length ``executed_s`` (as a chain batch's do). Returns ``flown (n, M, 3)``
    in the order of ``records`` (the takeover point, the recorded samples and the end point, like
    a record's ``flown``; a window with fewer samples, from its record grid's phase, repeats its
    end point, which leaves its directed distance unchanged) and ``diverged (n,)``. With
    ``noise=None`` it repeats the original flight: the check that every piece of state the
    simulator carries is carried over (tests/test_closed_loop_collect.py)."""
    from sim.fly import QuadrotorBatch, VehicleState
    from train.sampling import T

    if not records:
        raise ValueError("records must hold at least one segment, got none")
    needed = ("true_quat", "true_omega", "true_thrust", "heading", "plan_coefficients")
    missing = [k for k in needed if k not in records[0]]
    if missing:
        raise ValueError(f"records lack {missing}: collect them with chain_shard(..., keep_states=True)")
    groups: dict[float, list[int]] = {}
    for i, r in enumerate(records):
        groups.setdefault(round(float(r["t_start"]), 9), []).append(i)
    flown: list = [None] * len(records)
    diverged = np.zeros(len(records), bool)
    for g, (t0, idx) in enumerate(sorted(groups.items())):
        rs = [records[i] for i in idx]
        executed = {round(float(r["executed_s"]), 9) for r in rs}
        if len(executed) != 1:
            raise ValueError(f"records starting at t_start={t0:g} s must share executed_s, got {sorted(executed)}")
        sim = QuadrotorBatch(
            len(rs),
            vehicle=vehicle,
            noise=noise,
            seed=int(np.random.SeedSequence([seed, g]).generate_state(1)[0]),
            record_rate=RECORD_RATE,
        )
        keys = ("true_pos", "true_vel", "true_quat", "true_omega")
        state = VehicleState(*(np.array([r[k] for r in rs], dtype=float) for k in keys))
        thrust = np.array([r["true_thrust"] for r in rs])
        sim.set_state(state, motor_thrust=thrust, time=t0, heading=np.array([r["heading"] for r in rs]))
        sim.set_reference(np.stack([r["plan_coefficients"] for r in rs]), T)
        start = sim.state.pos
        rec = sim.advance(executed.pop())
        out = np.concatenate([start[:, None], rec.pos, sim.state.pos[:, None]], axis=1)
        for j, i in enumerate(idx):
            flown[i] = out[j]
            diverged[i] = sim.diverged[j]
    M = max(f.shape[0] for f in flown)
    return np.stack([np.concatenate([f, np.repeat(f[-1:], M - len(f), 0)]) for f in flown]), diverged


# ---------------------------------------------------------------------------- planner flights
def planner_shard(
    seed: int, j: int, course: tuple, laps: int, preset: str, checkpoint: str | None, vehicle: str, noise, flight: int
) -> list[dict]:
    """Planner flight ``j``: :func:`~sim.loop.closed_loop.run_closed_loop` of the ``risk``
    planner on the generated ``course`` ``(family, seed, difficulty)``, with the flight's period
    and latency. Returns one record per executed plan (pieces cut by a lap boundary merged)."""
    from sim.courses.generate import generate_course
    from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
    from sim.loop.planners import make_planner
    from sim.vehicle import load_vehicle
    from torch_mppi.planner import PlannerConfig

    params = load_vehicle(vehicle)
    _, noise_seed, period, latency = flight_draws(seed, PLANNER_SOURCE, j, 1.0 / params.control_rate)
    c = generate_course(*course)
    config = getattr(PlannerConfig, preset)()
    planner = make_planner("risk", c, config, {"mlp": checkpoint} if checkpoint else None, vehicle=params)
    loop = ClosedLoopConfig(
        laps=laps,
        replan_period=period,
        noise=noise,
        vehicle=params,
        realtime=latency > 0,
        latency_s=latency if latency > 0 else None,
        keep_windows=True,
    )
    result = run_closed_loop(c, planner, loop, seed=noise_seed % (2**31))
    merged: dict[int, dict] = {}
    for s in result.segments:
        wt, wpos, wd = s.pop("window_points")
        r = merged.get(s["plan"])
        if r is None:
            merged[s["plan"]] = r = {
                **s,
                "group": flight,
                "source": PLANNER_SOURCE,
                "flown": [],
                "flown_t": [],
                "d_window_t": [],
                "executed_s": 0.0,
                "replan_period": period,
                "latency_s": latency,
            }
        else:
            r["d_window_directed"] = max(r["d_window_directed"], s["d_window_directed"])
            r["d_flown"] = max(r["d_flown"], s["d_flown"])
            if "tube_excess" in s:
                r["tube_excess"] = max(r.get("tube_excess", -math.inf), s["tube_excess"])
        r["flown"].append(wpos)
        r["flown_t"].append(wt)
        r["d_window_t"].append(wd)
        r["executed_s"] += s["t_end"] - s["t_start"]
    out = []
    for r in merged.values():
        for k in ("flown", "flown_t", "d_window_t"):
            r[k] = np.concatenate(r[k])
        out.append(r)
    return out


# ---------------------------------------------------------------------------- shards
def _shard_task(kind: int, args: tuple, shard: int, config_hash: str, t: np.ndarray) -> dict:
    """One shard (a :mod:`sim.backends` task): the records of one chain batch or planner flight
    as arrays, with the shard's index, configuration hash and checksum. Writes nothing."""
    from train.sampling import P, T
    from train.shards import content_hash

    records = chain_shard(*args) if kind == CHAIN_SOURCE else planner_shard(*args)
    arrays = window_rows(records, t, T) if records else _empty_rows(len(t), P)
    arrays.update({"t": t, "config_hash": np.array(config_hash), "shard": np.array(shard)})
    arrays["checksum"] = np.array(content_hash(arrays))
    return arrays


def _config(seed, chain_flights, chain_batch, chain_plans, planner_flights, laps, preset, checkpoint, vehicle, noise):
    import dataclasses

    from risk_models.checkpoint import checkpoint_paths
    from sim.courses.generate import suite_courses
    from sim.loop.planners import DEFAULT_CHECKPOINTS
    from sim.vehicle import load_vehicle
    from train.sampling import P, T
    from train.shards import code_fingerprint

    ck = None
    if planner_flights:
        st, js = checkpoint_paths(checkpoint or DEFAULT_CHECKPOINTS["mlp"])
        if not st.is_file():
            raise ValueError(f"--checkpoint-mlp {checkpoint!r}: no {st.name}")
        ck = {
            "path": str(checkpoint or DEFAULT_CHECKPOINTS["mlp"]),
            "sha256": hashlib.sha256(st.read_bytes() + js.read_bytes()).hexdigest(),
        }
    return {
        "schema_version": CLOSED_LOOP_SCHEMA,
        "source": "closed_loop",
        "seed": seed,
        "chain": {"flights": chain_flights, "batch": chain_batch, "plans": chain_plans},
        "planner": {
            "flights": planner_flights,
            "laps": laps,
            "preset": preset,
            "checkpoint": ck,
            "courses": [list(c) for c in suite_courses("dev", 5)],
        },
        "period_range_s": list(PERIOD_RANGE),
        "period_step_s": PERIOD_STEP,
        "latency_range_s": list(LATENCY_RANGE),
        "record_rate_hz": RECORD_RATE,
        "vehicle": dataclasses.asdict(load_vehicle(vehicle)),
        "noise": dataclasses.asdict(noise),
        "trajectory": {"P": P, "T": T, "horizon_s": P * T},
        "code_fingerprint": code_fingerprint(),
    }


def collect_closed_loop(
    out,
    seed: int,
    chain_flights: int = 64,
    chain_batch: int = 32,
    chain_plans: int = 24,
    planner_flights: int = 48,
    laps: int = 1,
    preset: str = "fast",
    checkpoint: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    vehicle: str = "crazyflie2",
    noise=None,
    force: bool = False,
    backend=None,
) -> Path:
    """Fly the closed-loop collection into ``out`` (.npz; shards in ``out.shards/``); module doc.

    Args:
        chain_flights: chain flights (vehicles), in batches of ``chain_batch`` (must divide it);
            ``chain_plans`` plans each. planner_flights: flights of the risk planner, ``laps``
            laps each, planner preset ``preset`` (``fast``, ``default``, ``paper``) with the MLP
            checkpoint ``checkpoint`` (default: the shipped one).
        Other arguments as :func:`train.collect.collect`.
    """
    from sim.courses.generate import suite_courses
    from sim.sensors import OdometryNoise
    from sim.vehicle import load_vehicle
    from train import shards as shards_mod
    from train.sampling import T

    path = shards_mod.check_npz_out(out)
    seed = validate.integer(seed, "seed", min=0)
    chain_flights = validate.integer(chain_flights, "chain_flights", min=0, max=10**6)
    chain_batch = validate.integer(chain_batch, "chain_batch", min=1, max=4096)
    chain_plans = validate.integer(chain_plans, "chain_plans", min=1, max=10**4)
    planner_flights = validate.integer(planner_flights, "planner_flights", min=0, max=10**5)
    laps = validate.integer(laps, "laps", min=1, max=100)
    preset = validate.one_of(preset, "preset", ("fast", "default", "paper"))
    if chain_flights % chain_batch:
        raise ValueError(
            f"chain_batch {chain_batch} must divide chain_flights {chain_flights} "
            f"(--chain-batch, --chain-flights: e.g. --chain-batch {math.gcd(chain_batch, chain_flights)})"
        )
    if chain_flights + planner_flights == 0:
        raise ValueError("nothing to fly: chain_flights and planner_flights are both 0")
    noise = OdometryNoise() if noise is None else noise
    workers = 2 if workers is None else validate.integer(workers, "workers", min=1)
    force = validate.boolean(force, "force")
    load_vehicle(vehicle)
    config = json.loads(
        json.dumps(
            _config(
                seed, chain_flights, chain_batch, chain_plans, planner_flights, laps, preset, checkpoint, vehicle, noise
            )
        )
    )
    config_hash = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()
    shards = shards_mod.shard_folder(path, force)
    shards_mod.prepare_shards_dir(shards, config)
    t = np.linspace(0.0, 2 * T, int(round(2 * T * RECORD_RATE)) + 1)
    courses = suite_courses("dev", 5)
    jobs = []
    n_chain = chain_flights // chain_batch
    for k in range(n_chain):
        jobs.append(
            (CHAIN_SOURCE, (seed, k, chain_batch, chain_plans, vehicle, noise, k * chain_batch), k, config_hash, t)
        )
    for j in range(planner_flights):
        args = (seed, j, courses[j % len(courses)], laps, preset, checkpoint, vehicle, noise, chain_flights + j)
        jobs.append((PLANNER_SOURCE, args, n_chain + j, config_hash, t))
    todo = [job for job in jobs if _shard_bad(shards, job[2], config_hash)]
    _fly(shards, todo, len(jobs), workers, progress, backend)
    _merge(path, shards, len(jobs), config, t)
    return path


def _shard_bad(shards: Path, k: int, config_hash: str) -> bool:
    """Whether shard ``k`` must be flown (missing, or damaged: warned about by name)."""
    import warnings

    from train.shards import shard_name, shard_problem

    f = shards / shard_name(k)
    if not f.exists():
        return True
    problem = shard_problem(f, config_hash, None, k)
    if problem:
        warnings.warn(f"{f}: bad shard, {problem}; flying shard {k} again", RuntimeWarning, stacklevel=3)
    return bool(problem)


def _fly(shards: Path, jobs: list, total: int, workers: int, progress: bool, backend) -> None:
    import sys

    from tqdm import tqdm

    from train.shards import fan_out_shards

    bar = tqdm(total=total, initial=total - len(jobs), unit="flight", desc="collect --closed-loop",
               disable=not progress, dynamic_ncols=True, file=sys.stderr)  # fmt: skip
    try:
        if jobs:
            fan_out_shards(shards, jobs, workers, lambda _: bar.update(1), _shard_task, backend)
    finally:
        bar.close()


def _merge(path: Path, shards: Path, n_shards: int, config: dict, t: np.ndarray) -> None:
    from train.sampling import T
    from train.shards import code_version, content_hash, save_npz, shard_name

    parts = {k: [] for k in ROW_ARRAYS}
    for k in range(n_shards):
        with np.load(shards / shard_name(k), allow_pickle=False) as z:
            for key in ROW_ARRAYS:
                parts[key].append(z[key])
    arrays = {"t": t, "T": np.array(T)}
    for key in ROW_ARRAYS:
        arrays[key] = np.concatenate(parts[key])
    M = len(arrays["group"])
    meta = {
        **config,
        "n_segments": int(M),
        "n_flights": int(len(np.unique(arrays["group"]))),
        "n_chain_segments": int((arrays["source"] == CHAIN_SOURCE).sum()),
        "n_planner_segments": int((arrays["source"] == PLANNER_SOURCE).sum()),
        "code_version": code_version(),
        "label": "d_window_directed: directed polyline distance from the flown window to the commanded path "
        "(the reference taken over from + the plan's whole path), label window_directed",
        "units": {"t": "s", "positions": "m", "velocities": "m/s", "window_s": "s", "d_window_directed": "m"},
        "coefficients": "paper convention tau(s) = sum_j c_j s^j / j!, per segment (torch_mppi.trajectory)",
    }
    arrays["metadata"] = np.array(json.dumps(meta, sort_keys=True))
    arrays["checksum"] = np.array(content_hash(arrays))
    try:
        save_npz(path, arrays)
    except OSError as e:
        raise ValueError(f"cannot write {str(path)!r}: {e.strerror or e}") from None
