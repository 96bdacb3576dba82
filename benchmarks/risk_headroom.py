"""Distance of the shipped risk bounds to the limit (the oracle), and their coverage under shift.

    nice -n 10 .venv/bin/python benchmarks/risk_headroom.py [--trajectories 256] [--draws 32]
        [--seed 1000] [--batch 512] [--disturbance-trajectories 256]
        [--checkpoints checkpoints] [--vehicle crazyflie2] [--label auto|window|paper]
        [--out benchmarks/results/risk_headroom.json]

**Headroom.** ``--trajectories`` commanded trajectories are sampled exactly as the training
collection does (:func:`train.sampling.sample_batch`, groups of up to 512; ``--seed`` is not a
training-collection seed, so these are fresh trajectories from the training distribution) and
each one is flown ``--draws`` times with independent odometry noise (default noise, the
collection's initial hand-over state and record rate, as :func:`train.collect.simulate_batch`;
several draws of one trajectory share a ``fly`` batch as different vehicles, whose noise is
independent). Labels are the ones the checkpoints were trained on (``--label auto``, from the
MLP checkpoint's ``metadata["label"]``: the shipped v0.3 models name none and are the paper's
symmetric polyline Hausdorff distance, :func:`risk_models.hausdorff.polyline_hausdorff`; a model
of the window label is measured on the directed distance flown -> commanded,
:func:`~risk_models.hausdorff.directed_polyline_distance`), or ``--label window|paper``.

* **Oracle**: per trajectory, the 95 % quantile of its draws -- the tightest bound any model of
  the commanded trajectory could give (the flight is random only through the noise). Reported
  with numpy's ``linear`` (type 7) and ``median_unbiased`` (type 8) quantile estimators, their
  in-sample coverage, and an honest split-half variant (quantile from the even draws, coverage
  on the odd ones).
* **Models**: the shipped calibrated checkpoints (``risk_models.load``) evaluated on the
  commanded trajectories through the planner's path (``TrajectoryBatch`` at
  ``PlannerConfig.paper()`` sample times, :func:`risk_models.features.over_stored`, as
  ``train.risk`` does). Per model: mean bound, ``ratio_to_oracle`` = mean bound / mean oracle,
  ``coverage`` = fraction of all draws with ``d_H <= bound``, and ``ratio_at_0.95_coverage``: the
  ratio after shifting the bound by the constant that makes its coverage on these draws exactly
  0.95 (what the model's shape allows at the oracle's coverage).

**Shift** (open loop). The first ``--disturbance-trajectories`` of the same commanded
trajectories are flown once more under each disturbance of ``sim/params/disturbances.toml``
(and ``none``), with fresh noise seeds; reported: coverage of the shipped MLP (and VmaxLinear)
bound, mean label, diverged count.

**Closed-loop oracle** (issue 19). The windows the closed loop executes, not whole plans from an
exact start: ``--closed-loop-batches`` chain batches of ``--closed-loop-vehicles`` vehicles each
fly ``--closed-loop-plans`` chained random plans exactly as ``risk-mppi collect --closed-loop``
does (:func:`train.closed_loop.chain_shard`, with its draws of replan period in 0.05–1 s and
latency in 0–100 ms; seed ``--seed``). Every executed window after the first plan of a flight
is then **re-flown** ``--closed-loop-draws`` times from the same true takeover state (position,
velocity, attitude, body rates, motor thrusts, the controller's heading and the clock's phase;
:func:`train.closed_loop.refly_windows`, which with perfect odometry repeats the original window
to 1e-9 m; not carried over: the odometry's pending delayed measurements, 10 ms of them by
default) with the same plan for the same executed time, each draw with independent odometry
noise. The label of every draw is the loop's: the directed distance from the flown window
(the takeover point, the record samples, the end point) to the window's commanded path (the
reference taken over from plus the plan). The oracle is the 95 % quantile of a window's draws;
the models are evaluated on the window's plan with its plan-time inputs (the odometry estimate
minus the reference at plan time, the window length) -- exactly what the planner is given.
``original_within_oracle``: the share of original windows (flown in the chain) that the oracle
covers -- near 0.95 when re-flying reproduces the loop's conditions.

**A limit the model could reach** (issue 28, ``--parts local --data DATA.npz [...]``). The
closed-loop oracle conditions on the full true state at takeover, which no model of plan-time
odometry can see. This limit conditions only on what the planner knows: the plan-time inputs
(odometry minus reference at plan time, in the trajectory's heading frame, and the window length)
and the commanded trajectory's summaries (top speed, acceleration, jerk, centripetal acceleration,
speed and acceleration at takeover), the last 13 of the MLP's features. It is a large-sample
local quantile: for every held-out window, the 0.95 quantile of the window label over its ``k``
nearest training windows (standardised inputs; ``k`` chosen on the calibration windows), a
constant tube, then split-conformal calibrated on the calibration windows as every model. The
split is ``risk-mppi train``'s (60/20/20 by flight, seed 0; calibration and test on the planner's
flights). Reported: each model's mean tube width on the test windows at exactly equal coverage
(0.95 of them inside), and its ratio to this limit's. The re-flight estimate of the same limit
(true states drawn to agree with the delayed, noisy odometry) is not implemented.

``--parts`` picks the sections (default the first three). JSON (strict) to ``--out``; the seeds make
the run reproducible.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

import risk_models
from risk_models.features import over_stored
from risk_models.files import write_json_atomic
from risk_models.fit import predict
from risk_models.hausdorff import checkpoint_label, directed_polyline_distance, polyline_hausdorff
from sim.disturbances import DISTURBANCES, load_disturbance
from sim.fly import VehicleState, fly
from sim.sensors import OdometryNoise
from torch_mppi import tune_allocator
from torch_mppi.planner import PlannerConfig
from train.collect import RECORD_RATE
from train.sampling import T, sample_batch

ROOT = Path(__file__).resolve().parents[1]

GROUP = 512  # trajectories per sampled group (the collection's batch size)


def sample(seed: int, n: int) -> dict:
    """``n`` commanded trajectories (with their hand-over initial states) from groups of GROUP."""
    parts = [sample_batch(seed, g, min(GROUP, n - g * GROUP)) for g in range(math.ceil(n / GROUP))]
    return {k: np.concatenate([p[k] for p in parts]) for k in ("coefficients", "v_max", "p0", "v0", "quat")}


#: a label name (:data:`risk_models.hausdorff.LABELS`) -> its distance of (commanded, flown) paths
LABEL_FUNCTIONS = {
    "paper_symmetric": lambda cmd, flown: polyline_hausdorff(cmd, flown),
    "window_directed": lambda cmd, flown: directed_polyline_distance(flown, cmd),
}


def fly_labels(
    smp: dict, idx: np.ndarray, seed_key: tuple, batch: int, disturbance=None, label: str = "paper_symmetric"
) -> tuple[np.ndarray, int]:
    """Fly the trajectories ``idx (n,)`` (repeats allowed: independent draws) in batches of
    ``batch`` vehicles -> the ``label`` distances ``(n,)`` (NaN where diverged), diverged count."""
    out, diverged = np.empty(len(idx)), 0
    for k, s in enumerate(range(0, len(idx), batch)):
        i = idx[s : s + batch]
        seed = int(np.random.SeedSequence([*seed_key, k]).generate_state(1, np.uint32)[0])
        state = VehicleState(smp["p0"][i], smp["v0"][i], smp["quat"][i], np.zeros((len(i), 3)))
        res = fly(
            smp["coefficients"][i],
            T,
            initial_state=state,
            noise=OdometryNoise(),
            seed=seed,
            record_rate=RECORD_RATE,
            disturbance=disturbance,
        )
        d = LABEL_FUNCTIONS[label](res.commanded_pos, res.flown_pos)
        d[res.diverged] = np.nan
        diverged += int(res.diverged.sum())
        out[s : s + batch] = d
    return out, diverged


def bounds(checkpoints: Path, vehicle: str, coefficients: np.ndarray) -> dict:
    """Calibrated bounds ``(n,)`` [m] of the shipped models on the commanded trajectories (a
    tube's largest value over the horizon: these labels are one number per trajectory)."""
    cfg = PlannerConfig.paper()
    t = torch.linspace(0.0, cfg.horizon, cfg.K)
    out = {}
    for name in ("mlp", "vmax_linear"):
        est = risk_models.load(checkpoints / f"{vehicle}_{name}")
        b = over_stored(est, coefficients, T, t).double().numpy()
        out[name] = b.max(-1) if b.ndim == 2 else b
    return out


def model_report(b: np.ndarray, D: np.ndarray, oracle_mean: float) -> dict:
    """``b (n,)`` against the draws ``D (n, R)`` (NaN = diverged, ignored)."""
    ok = np.isfinite(D)
    excess = (D - b[:, None])[ok]
    shift = float(np.quantile(excess, 0.95, method="higher"))  # coverage exactly >= 0.95 after
    cov_traj = np.array([np.mean(D[i][ok[i]] <= b[i]) for i in range(len(b))])
    return {
        "mean_bound_m": float(b.mean()),
        "ratio_to_oracle": float(b.mean() / oracle_mean),
        "coverage": float(np.mean(excess <= 0.0)),
        "per_trajectory_coverage": {
            "mean": float(cov_traj.mean()),
            "p10": float(np.quantile(cov_traj, 0.1)),
            "min": float(cov_traj.min()),
            "fraction_ge_0.95": float(np.mean(cov_traj >= 0.95)),
        },
        "shift_to_0.95_coverage_m": shift,
        "ratio_at_0.95_coverage": float(np.maximum(b + shift, 0.0).mean() / oracle_mean),
    }


def headroom(smp: dict, draws: int, seed: int, batch: int, B: dict, label: str = "paper_symmetric") -> dict:
    n = len(smp["v_max"])
    idx = np.repeat(np.arange(n), draws)  # draws of one trajectory side by side
    t0 = time.perf_counter()
    labels, diverged = fly_labels(smp, idx, (seed, 1), batch, label=label)
    D = labels.reshape(n, draws)
    wall = time.perf_counter() - t0
    D_ok = np.where(np.isfinite(D), D, np.nan)
    oracle = {}
    for method in ("linear", "median_unbiased"):
        q = np.nanquantile(D_ok, 0.95, axis=1, method=method)
        oracle[method] = {"mean_m": float(q.mean()), "coverage_in_sample": float(np.nanmean(D_ok <= q[:, None]))}
    q_even = np.nanquantile(D_ok[:, 0::2], 0.95, axis=1)
    oracle["split_half"] = {
        "mean_m": float(q_even.mean()),
        "coverage_on_other_half": float(np.nanmean(D_ok[:, 1::2] <= q_even[:, None])),
    }
    q = np.nanquantile(D_ok, 0.95, axis=1)
    om = float(q.mean())
    return {
        "n_trajectories": n,
        "draws": draws,
        "n_flights": int(D.size),
        "diverged": diverged,
        "flight_wall_s": wall,
        "mean_d_h_m": float(np.nanmean(D_ok)),
        "oracle": oracle,
        "oracle_mean_m": om,
        "models": {name: model_report(b, D_ok, om) for name, b in B.items()},
        "mlp_target_ratio_1.03_met": bool(model_report(B["mlp"], D_ok, om)["ratio_to_oracle"] <= 1.03),
    }


def shift(smp: dict, n: int, seed: int, batch: int, B: dict, label: str = "paper_symmetric") -> dict:
    out = {}
    for j, name in enumerate(("none",) + DISTURBANCES):
        d = None if name == "none" else load_disturbance(name)
        t0 = time.perf_counter()
        labels, diverged = fly_labels(smp, np.arange(n), (seed, 2, j), batch, disturbance=d, label=label)
        ok = np.isfinite(labels)
        row = {
            "n": int(ok.sum()),
            "diverged": diverged,
            "mean_d_h_m": float(labels[ok].mean()),
            "p95_d_h_m": float(np.quantile(labels[ok], 0.95)),
            "wall_s": time.perf_counter() - t0,
        }
        for model, b in B.items():
            row[f"{model}_coverage"] = float(np.mean(labels[ok] <= b[:n][ok]))
            row[f"{model}_mean_bound_m"] = float(b[:n].mean())
        if d is not None:
            row["description"] = d.description
        out[name] = row
        print(
            f"  {name:15s} MLP coverage {row['mlp_coverage']:.3f}  line {row['vmax_linear_coverage']:.3f}  "
            f"mean d_H {row['mean_d_h_m'] * 100:.2f} cm  diverged {diverged}",
            flush=True,
        )
    return out


def closed_loop_oracle(
    checkpoints: Path, vehicle: str, seed: int, n_batches: int, B: int, n_plans: int, draws: int, batch: int
) -> dict:
    """The closed-loop oracle of the module doc: chained windows re-flown from their takeover state."""
    from train.closed_loop import chain_shard, refly_windows, window_rows

    cfg = PlannerConfig.paper()
    t_plan = torch.linspace(0.0, cfg.horizon, cfg.K)
    t_rows = np.linspace(0.0, cfg.horizon, 251)
    ests = {
        name: risk_models.load(checkpoints / f"{vehicle}_{name}") for name in ("mlp", "vmax_linear", "mlp_rescaled")
    }
    Ds, originals, Bs, periods, windows, t0 = [], [], {k: [] for k in ests}, [], [], time.perf_counter()
    for k in range(n_batches):
        recs = chain_shard(seed, k, B, n_plans, vehicle, OdometryNoise(), k * B, keep_states=True)
        recs = [r for r in recs if r["plan"] >= 1 and r["executed_s"] > 0]  # not the take-off from hover
        if not recs:
            continue
        rows = window_rows(recs, t_rows, T)
        for name, est in ests.items():
            b = predict(est, rows["coefficients"], T, t_plan, inputs=rows["plan_inputs"])
            Bs[name].append(b.max(-1) if b.ndim == 2 else b)  # a tube: its largest value (one label per window)
        L = max(len(r["path"]) for r in recs)
        paths = np.stack([np.concatenate([r["path"], np.repeat(r["path"][-1:], L - len(r["path"]), 0)]) for r in recs])
        n = len(recs)
        D = np.empty((n, draws))
        for s0 in range(0, n * draws, batch):
            idx = np.arange(s0, min(s0 + batch, n * draws)) // draws  # draws of one window side by side
            sub_seed = int(np.random.SeedSequence([seed, 3, k, s0]).generate_state(1, np.uint32)[0])
            flown, diverged = refly_windows([recs[i] for i in idx], vehicle, OdometryNoise(), sub_seed)
            d = directed_polyline_distance(flown, paths[idx])
            d[diverged] = np.nan
            D.reshape(-1)[s0 : s0 + len(idx)] = d
        Ds.append(D)
        originals.append(rows["d_window_directed"])
        periods.append(np.full(n, recs[0]["replan_period"]))
        windows.append(rows["window_s"])
        print(
            f"  closed-loop batch {k}: {n} windows x {draws} draws, period {recs[0]['replan_period']:.2f} s", flush=True
        )
    D = np.concatenate(Ds)
    orig = np.concatenate(originals)
    q = np.nanquantile(D, 0.95, axis=1)
    om = float(q.mean())
    B_all = {name: np.concatenate(v) for name, v in Bs.items()}
    models = {name: model_report(b, D, om) for name, b in B_all.items()}
    return {
        "windows": int(len(q)),
        "draws": draws,
        "chain_batches": n_batches,
        "vehicles_per_batch": B,
        "plans_per_flight": n_plans,
        "replan_periods_s": sorted({float(p) for p in np.concatenate(periods)}),
        "mean_window_s": float(np.concatenate(windows).mean()),
        "diverged": int(np.isnan(D).sum()),
        "mean_label_m": float(np.nanmean(D)),
        "oracle_mean_m": om,
        "original_within_oracle": float(np.mean(orig <= q)),
        "models": models,
        "mlp_within_1.05_of_oracle": bool(models["mlp"]["ratio_to_oracle"] <= 1.05),
        "wall_s": time.perf_counter() - t0,
    }


def local_limit(data_paths: list, checkpoints: Path, vehicle: str, seed: int = 0, ks=(30, 100, 300)) -> dict:
    """The plan-time limit of the module doc (``--parts local``)."""
    from risk_models.fit import split_by_group
    from risk_models.tube_fit import calibrated_scores, tube_on_grid, window_scores
    from train.risk import concatenate, load_dataset, planner_features
    from train.tube import trimmed_points

    data = concatenate([load_dataset(p) for p in data_paths], data_paths)
    cfg = PlannerConfig.paper()
    spec = risk_models.FeatureSpec(horizon=cfg.horizon, plan_inputs=True)
    X, _ = planner_features(data, data_paths[0], spec, cfg)
    tr, cal, te = split_by_group(data["group"], (0.6, 0.2, 0.2), seed)
    planner = data["source"] == 1
    cal, te = cal[planner[cal]], te[planner[te]]
    t_fl, d_fl = trimmed_points(data)
    label = np.asarray(data["d_window_directed"], dtype=np.float64)
    Z = X[:, -13:].double()
    Z = (Z - Z[tr].mean(0)) / Z[tr].std(0).clamp_min(1e-9)

    def knn_quantile(idx, k):
        out = np.empty(len(idx))
        ref = Z[tr]
        for i in range(0, len(idx), 512):
            d = torch.cdist(Z[idx[i : i + 512]], ref)
            nn = d.topk(k, largest=False).indices.numpy()
            out[i : i + 512] = np.quantile(label[tr][nn], 0.95, axis=1)
        return out

    def grid_of(b):
        return np.repeat(np.asarray(b, dtype=np.float64)[:, None], cfg.K, 1)

    def equal_width(g, idx):
        e, _ = window_scores(t_fl[idx], d_fl[idx], g, cfg.horizon)
        q = float(np.quantile(e, 0.95, method="higher"))
        e2, w = calibrated_scores(g, q, t_fl[idx], d_fl[idx], cfg.horizon)
        return float(w.mean()), float((e2 <= 0).mean())

    # k on the calibration windows: the narrowest at equal coverage there
    by_k = {k: equal_width(grid_of(knn_quantile(cal, k)), cal)[0] for k in ks}
    k = min(by_k, key=by_k.get)
    limit_w, limit_cov = equal_width(grid_of(knn_quantile(te, k)), te)
    models = {}
    for name in ("mlp", "mlp_scalar", "speed_tube", "vmax_linear", "mlp_rescaled"):
        path = checkpoints / f"{vehicle}_{name}"
        if not path.with_suffix(".json").exists():
            continue
        est = risk_models.load(path).estimator
        g = tube_on_grid(est, data["coefficients"][te], float(data["T"]), cfg.horizon, cfg.K, data["plan_inputs"][te])
        w, cov = equal_width(g, te)
        models[name] = {"mean_width_at_equal_coverage_m": w, "coverage": cov, "ratio_to_limit": w / limit_w}
    return {
        "datasets": [str(p) for p in data_paths],
        "n_train": int(len(tr)),
        "n_calibration": int(len(cal)),
        "n_test": int(len(te)),
        "inputs": "the MLP's last 13 features: 6 trajectory summaries + 7 plan-time inputs, standardised",
        "k_by_calibration_width_m": {str(kk): v for kk, v in by_k.items()},
        "k": int(k),
        "limit_mean_width_at_equal_coverage_m": limit_w,
        "limit_coverage": limit_cov,
        "models": models,
    }


def _models_line(models: dict, scale: float, unit: str, digits: int) -> str:
    """One line of every model's mean bound, ratio to the oracle and coverage."""
    return "; ".join(
        f"{k} {m['mean_bound_m'] * scale:.{digits}f} {unit} ({m['ratio_to_oracle']:.3f}x, coverage "
        f"{m['coverage']:.3f}, {m['ratio_at_0.95_coverage']:.3f}x at 0.95)"
        for k, m in models.items()
    )


def main(argv=None) -> int:
    tune_allocator()  # the CLI's process setting: time what its users get (TORCH_MPPI_KEEP_HEAP=0: off)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trajectories", type=int, default=256)
    ap.add_argument("--draws", type=int, default=32)
    ap.add_argument("--seed", type=int, default=1000, help="sampling seed (not a training-collection seed)")
    ap.add_argument("--batch", type=int, default=512, help="vehicles per fly call")
    ap.add_argument("--disturbance-trajectories", type=int, default=256)
    ap.add_argument("--checkpoints", default=str(ROOT / "checkpoints"))
    ap.add_argument("--vehicle", default="crazyflie2")
    ap.add_argument(
        "--label",
        choices=("auto", "window", "paper"),
        default="auto",
        help="the distance the bounds are measured against (auto: the one the MLP checkpoint was trained on)",
    )
    ap.add_argument("--closed-loop-batches", type=int, default=16)
    ap.add_argument("--closed-loop-vehicles", type=int, default=8)
    ap.add_argument("--closed-loop-plans", type=int, default=12)
    ap.add_argument("--closed-loop-draws", type=int, default=32)
    ap.add_argument(
        "--parts",
        default="headroom,shift,closed_loop",
        help="comma-separated sections (headroom, shift, closed_loop, local)",
    )
    ap.add_argument("--data", nargs="+", default=None, help="(local) closed-loop collections, as risk-mppi train")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/risk_headroom.json"))
    args = ap.parse_args(argv)
    parts = set(args.parts.split(","))
    if not parts or parts - {"headroom", "shift", "closed_loop", "local"}:
        ap.error(f"--parts: comma-separated from headroom, shift, closed_loop, local, got {args.parts!r}")
    if "local" in parts and not args.data:
        ap.error("--parts local needs --data (closed-loop collections)")
    if (
        min(args.closed_loop_batches, args.closed_loop_vehicles, args.closed_loop_plans) < 1
        or args.closed_loop_draws < 2
    ):
        ap.error("need --closed-loop-batches/-vehicles/-plans >= 1 and --closed-loop-draws >= 2")
    if args.trajectories < 1 or args.draws < 2 or args.batch < 1 or args.disturbance_trajectories < 0:
        ap.error("need --trajectories >= 1, --draws >= 2, --batch >= 1, --disturbance-trajectories >= 0")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    smp, B = None, {}
    if parts & {"headroom", "shift"}:
        smp = sample(args.seed, args.trajectories)
        B = bounds(Path(args.checkpoints), args.vehicle, smp["coefficients"])
    label = {"window": "window_directed", "paper": "paper_symmetric"}.get(args.label) or checkpoint_label(
        risk_models.read_metadata(Path(args.checkpoints) / f"{args.vehicle}_mlp")
    )
    head, sh, cl, local = {}, {}, {}, {}
    if "local" in parts:
        print("plan-time limit: local quantile of the window label ...", flush=True)
        local = local_limit(args.data, Path(args.checkpoints), args.vehicle)
        print(
            f"  limit {local['limit_mean_width_at_equal_coverage_m'] * 1e3:.2f} mm (k = {local['k']}); "
            + ", ".join(f"{n} {m['ratio_to_limit']:.2f}x" for n, m in local["models"].items()),
            flush=True,
        )
    if "headroom" in parts:
        print(f"headroom ({label}): {args.trajectories} trajectories x {args.draws} draws ...", flush=True)
        head = headroom(smp, args.draws, args.seed, args.batch, B, label)
        print(
            f"  oracle {head['oracle_mean_m'] * 100:.3f} cm; " + _models_line(head["models"], 100, "cm", 3), flush=True
        )
    n_shift = min(args.disturbance_trajectories, args.trajectories)
    if "shift" in parts and n_shift:
        print(f"shift: {n_shift} trajectories per disturbance ...", flush=True)
        sh = shift(smp, n_shift, args.seed, args.batch, B, label)
    if "closed_loop" in parts:
        print("closed-loop oracle: executed windows re-flown from their takeover state ...", flush=True)
        cl = closed_loop_oracle(
            Path(args.checkpoints),
            args.vehicle,
            args.seed,
            args.closed_loop_batches,
            args.closed_loop_vehicles,
            args.closed_loop_plans,
            args.closed_loop_draws,
            args.batch,
        )
        print(
            f"  oracle {cl['oracle_mean_m'] * 1e3:.2f} mm "
            f"(original windows covered {cl['original_within_oracle']:.3f}); "
            + _models_line(cl["models"], 1e3, "mm", 2),
            flush=True,
        )
    cmd = (
        f"nice -n 10 .venv/bin/python benchmarks/risk_headroom.py --trajectories {args.trajectories} "
        f"--draws {args.draws} --seed {args.seed} --batch {args.batch} "
        f"--disturbance-trajectories {args.disturbance_trajectories} --label {args.label} "
        f"--closed-loop-batches {args.closed_loop_batches} --closed-loop-vehicles {args.closed_loop_vehicles} "
        f"--closed-loop-plans {args.closed_loop_plans} --closed-loop-draws {args.closed_loop_draws} "
        f"--parts {args.parts}" + (f" --data {' '.join(args.data)}" if args.data else "")
    )
    result = {
        "command": cmd,
        "seed": args.seed,
        "checkpoints": {k: f"{args.checkpoints}/{args.vehicle}_{k}" for k in B},
        "label": label,
        "label_definition": {
            "paper_symmetric": "symmetric polyline Hausdorff over [0, P*T] at the collection's record rate",
            "window_directed": "directed polyline distance flown -> commanded over [0, P*T] at the record rate",
        }[label],
        "record_rate_hz": RECORD_RATE,
        "noise": "OdometryNoise() (default)",
        "headroom": head,
        "shift_open_loop": sh,
        "closed_loop_oracle": cl,
        "plan_time_limit": local,
        "wall_s": time.perf_counter() - t0,
        "platform": platform.platform(),
        "load_average_1min": os.getloadavg()[0],
    }
    write_json_atomic(Path(args.out), result)
    print(f"wrote {args.out} ({result['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
