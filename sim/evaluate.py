"""Closed-loop evaluation: the paper's experiments (Sec. V, VI) as one function.

:func:`evaluate` flies each planner on the same course with the same noise seed (paired runs),
N laps each, and returns / writes the per-planner metrics (``results.json``), the time series
(``series_<planner>.npz``) and the paper-like figures (:mod:`sim.plots`).

Planners (``PLANNERS``):

* ``risk`` -- the shipped MLP risk checkpoint in the cost (the paper's full approach, with our
  learned, calibrated bound);
* ``no-risk`` -- the same planner with ``w_rho = 0`` (the paper's baseline);
* ``vmax-linear`` -- the paper's own risk model: a 95th-percentile line in ``v_max``;
* ``inflate`` -- risk-agnostic, obstacles inflated by a constant margin equal to the tracking
  error bound at top speed (the conservative baseline).
"""
from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from risk_models import files  # atomic writes: one implementation (not re-exported here)
from torch_mppi import validate
from torch_mppi.planner import MPPIPlanner, PlannerConfig
from torch_mppi.trajectory import GRAVITY, TrajectoryBatch

from .closed_loop import ClosedLoopConfig, ClosedLoopResult, run_closed_loop
from .courses import Course
from .vehicle import load_vehicle

__all__ = ["PLANNERS", "DEFAULT_CHECKPOINTS", "THRUST_AUTHORITY", "make_planner", "vehicle_planner_config",
           "top_speed_bound", "evaluate", "format_table", "save_series", "region_speeds"]

PLANNERS = ("risk", "no-risk", "vmax-linear", "inflate")
_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CHECKPOINTS = {"mlp": _ROOT / "checkpoints" / "crazyflie2_mlp",
                       "vmax_linear": _ROOT / "checkpoints" / "crazyflie2_vmax_linear"}

#: share of the vehicle's full thrust the planner may use (``PlannerConfig.thrust_max``): leave
#: the controller 20 % authority to correct tracking errors.
THRUST_AUTHORITY = 0.8


def vehicle_planner_config(config: PlannerConfig, vehicle="crazyflie2") -> PlannerConfig:
    """``config`` with the vehicle's facts from its TOML (:func:`sim.vehicle.load_vehicle`):
    ``vehicle_radius = collision_radius`` and ``thrust_max = THRUST_AUTHORITY *
    thrust_to_weight * GRAVITY`` (17.66 m/s^2 for the Crazyflie 2)."""
    params = load_vehicle(vehicle)
    full = getattr(params, "max_acceleration", None)
    full = params.thrust_to_weight * GRAVITY if full is None else full
    return replace(config, vehicle_radius=params.collision_radius, thrust_max=THRUST_AUTHORITY * full)


def top_speed_bound(estimator, config: PlannerConfig) -> float:
    """The estimator's bound [m] for a straight, level flight at the planner's speed limit
    ``config.v_max`` (constant velocity over the whole horizon): the margin of ``inflate``."""
    K = config.K
    t = torch.linspace(0.0, config.horizon, K)
    v = torch.tensor([config.v_max, 0.0, 0.0])
    pos = (t[:, None] * v)[None]
    vel = v.expand(1, K, 3).clone()
    zeros = torch.zeros(1, K, 3)
    with torch.inference_mode():
        return float(estimator(TrajectoryBatch(pos=pos, vel=vel, acc=zeros, jerk=zeros, t=t))[0])


def _load_checkpoint(kind: str, checkpoints: dict):
    import risk_models  # sim -> risk_models is an allowed dependency

    path = Path(checkpoints[kind])
    return risk_models.load(path)


def make_planner(name: str, course: Course, config: PlannerConfig | None = None,
                 checkpoints: dict | None = None, vehicle="crazyflie2") -> MPPIPlanner:
    """Build one of :data:`PLANNERS` for ``course`` (weights from ``config``, default
    :meth:`PlannerConfig.paper`), for ``vehicle`` (a name or path for
    :func:`sim.vehicle.load_vehicle`): the vehicle's collision radius and thrust limit replace
    ``config.vehicle_radius`` and ``config.thrust_max`` (:func:`vehicle_planner_config`)."""
    validate.one_of(name, "planner", PLANNERS)
    if config is not None and not isinstance(config, PlannerConfig):
        validate.fail("config", "a PlannerConfig or None", type(config).__name__)
    config = vehicle_planner_config(PlannerConfig.paper() if config is None else config, vehicle)
    checkpoints = {**DEFAULT_CHECKPOINTS, **(checkpoints or {})}
    if name == "no-risk":
        return MPPIPlanner(course.world, replace(config, w_risk=0.0))
    if name == "risk":
        return MPPIPlanner(course.world, config, risk=_load_checkpoint("mlp", checkpoints))
    linear = _load_checkpoint("vmax_linear", checkpoints)
    if name == "vmax-linear":
        return MPPIPlanner(course.world, config, risk=linear)
    margin = top_speed_bound(linear, config)
    return MPPIPlanner(course.world, replace(config, w_risk=0.0, obstacle_margin=margin))


def save_series(path: Path, result: ClosedLoopResult) -> None:
    """The run's time series and collision events (``events (E, 4)``: time, position) as
    ``.npz`` (atomic, :func:`risk_models.files.save_npz_atomic`)."""
    ev = np.array([[e.time, *e.position] for e in result.events], dtype=float).reshape(-1, 4)
    files.save_npz_atomic(path, {"events": ev, **result.series})


def _worker(course: Course, name: str, config, checkpoints, loop: ClosedLoopConfig, seed: int):
    """Worker-process entry point: build one planner and fly it (single-threaded torch)."""
    torch.set_num_threads(1)
    planner = make_planner(name, course, config, checkpoints, vehicle=loop.vehicle)
    return name, run_closed_loop(course, planner, loop, seed=seed), planner.config.obstacle_margin


def evaluate(course: Course, laps: int, planners: Sequence[str] = ("risk", "no-risk"), seed: int = 0,
             replan_period: float = 1.0, out: str | os.PathLike | None = None,
             config: PlannerConfig | None = None, loop: ClosedLoopConfig | None = None,
             checkpoints: dict | None = None, figures: bool = True, workers: int = 1,
             on_lap: Callable[[str, object], None] | None = None,
             on_run: Callable[[str, ClosedLoopResult], None] | None = None) -> dict:
    """Fly every planner ``laps`` laps on ``course`` with the same noise ``seed`` (paired runs).

    Returns ``{"course", "seed", "laps", "replan_period", "planners": {name: summary}}`` (the
    ``results.json`` schema; see :meth:`ClosedLoopResult.summary`). With ``out`` it also writes
    ``results.json``, ``series_<planner>.npz`` and the figures there; the JSON is rewritten
    after every planner, so an interrupted run keeps what it finished. ``workers > 1`` flies
    the planners in parallel processes (same results: every run is seeded); ``on_lap`` is then
    not called, ``on_run`` is called per finished planner in both cases.
    """
    names = list(dict.fromkeys(planners))
    for n in names:
        if n not in PLANNERS:
            raise ValueError(f"unknown planner {n!r}; choose from {', '.join(PLANNERS)}")
    if not names:
        raise ValueError("planners must name at least one planner")
    workers = validate.integer(workers, "workers", min=1)
    loop = replace(loop or ClosedLoopConfig(), laps=laps, replan_period=replan_period)
    # built here first: a missing or broken checkpoint fails before any flight; the planners
    # are built for the vehicle that is flown
    built = {n: make_planner(n, course, config, checkpoints, vehicle=loop.vehicle) for n in names}
    report = {"course": course.name, "seed": int(seed), "laps": int(laps), "replan_period": float(replan_period),
              "planners": {}}
    results: dict[str, ClosedLoopResult] = {}
    out = Path(out) if out is not None else None

    def finish(name, r, margin):
        results[name] = r
        s = r.summary()
        if name == "inflate":
            s["obstacle_margin_m"] = margin
        s.update(region_speeds(course, r))
        report["planners"][name] = s
        if out is not None:
            save_series(out / f"series_{name}.npz", r)
            files.write_json_atomic(out / "results.json", report)
        if on_run is not None:
            on_run(name, r)

    if workers == 1:
        for n in names:
            cb = (lambda m, n=n: on_lap(n, m)) if on_lap is not None else None
            finish(n, run_closed_loop(course, built[n], loop, seed=seed, on_lap=cb), built[n].config.obstacle_margin)
    else:  # each worker builds its own planner (cheaper than pickling the ESDF across)
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(workers, len(names)), mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(_worker, course, n, config, checkpoints, loop, seed) for n in names]
            for f in futures:
                finish(*f.result())
    report["planners"] = {n: report["planners"][n] for n in names}
    if out is not None and figures:
        from .plots import plot_all

        report["figures"] = [str(p) for p in plot_all(course, {n: results[n] for n in names}, out)]
        files.write_json_atomic(out / "results.json", report)
    return report


def region_speeds(course: Course, r: ClosedLoopResult) -> dict:
    """Mean true speed inside each named region of the course (e.g. corridor C of paper_sim)."""
    out = {}
    for reg in getattr(course, "regions", ()):
        inside = reg.contains(r.series["pos"])
        if inside.any():
            speed = np.linalg.norm(r.series["vel"][inside], axis=1)
            out.setdefault("region_mean_speed", {})[reg.name] = float(speed.mean())
    return out


def format_table(report: dict) -> str:
    """The per-planner table printed by ``risk-mppi evaluate``."""
    head = ("planner", "laps", "coll.", "coll/lap", "lap time s", "mean v", "max v", "min clear. m",
            "lat. med ms", "lat. p95 ms", "infeas.")
    rows = []
    for name, s in report["planners"].items():
        lat = s["planner_latency_ms"]
        f = lambda x, fmt: "-" if x is None else format(x, fmt)
        rows.append((name, f"{s['laps_completed']}/{s['laps_flown']}", str(s["collisions"]),
                     f(s["collisions_per_lap"], ".2f"), f(s["mean_lap_time_s"], ".2f"), f(s["mean_speed"], ".2f"),
                     f(s["max_speed"], ".2f"), f(s["min_clearance_m"], ".3f"), f(lat["median"], ".0f"),
                     f(lat["p95"], ".0f"), str(s["infeasible_plans"])))
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    line = lambda cells: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([line(head), line(["-" * w for w in widths])] + [line(r) for r in rows])
