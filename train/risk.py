"""Train and calibrate the risk models; write the checkpoints, a metrics JSON and a figure.

``risk-mppi train --data data/crazyflie2.npz --out checkpoints --seed 0``
(or ``python -m train.risk ...``):

1. loads a dataset written by ``risk-mppi collect`` (``np.load(allow_pickle=False)``);
2. builds features exactly as the planner will see them: each stored trajectory is sampled at
   the planner's cost times (``PlannerConfig.paper()``: K = 51 over 5 s) into a
   ``TrajectoryBatch`` and passed through :func:`risk_models.features.trajectory_features`;
   ``v_max`` for the linear model is the max speed over the same samples (a flight log from
   ``risk-mppi import-log`` has no splines: its stored samples, already at those times, are the
   ``TrajectoryBatch``, see :mod:`train.logs`);
3. splits by seed ``group`` into train / calibration / test (60/20/20, whole groups: for
   closed-loop data a group is a flight, so segments of one flight never straddle two parts;
   there the models are trained on every flight, chain and planner, and calibrated and tested on
   the planner's flights only, the windows the bound is used on; the estimator also reads the
   plan-time inputs, ``FeatureSpec(plan_inputs=True)``);
4. on the label ``--label`` (default ``window``: ``d_window_directed``, the directed distance from
   the flown to the commanded path, what keeps the vehicle out of obstacles; ``paper``:
   ``d_hausdorff``, the paper's symmetric distance, for its Fig. 3b), recorded as
   ``metadata["label"]`` (``window_directed`` / ``paper_symmetric``) in every checkpoint,
   fits :class:`~risk_models.VmaxLinear` (exact 95th-percentile LP, the paper's baseline) and
   :class:`~risk_models.MLPRisk` (pinball loss at tau = 0.95, early stopping on a validation part
   of the training split), calibrates both with one-sided split conformal (alpha = 0.05) on the
   calibration split, and reports held-out test metrics;
5. repeats the calibration/test split ``--resplits`` times (training split fixed) to report the
   spread of the coverage;
6. on a closed-loop collection of schema 4 (the per-time label ``d_window_t``) also fits the two
   tubes, the learned one and ``a + b |v| + c |a|``, and calibrates all four models on the window
   score per window-length bin (:mod:`train.tube`; older collections are refused with the
   command that collects them again);
7. writes ``OUT/<vehicle>_mlp``, ``OUT/<vehicle>_vmax_linear`` (safetensors + JSON),
   ``OUT/<vehicle>_metrics.json`` and ``OUT/<vehicle>_dh_vs_vmax.png`` (the paper's Fig. 3b); with
   the tubes ``OUT/<vehicle>_mlp`` is the learned tube, ``OUT/<vehicle>_mlp_scalar`` the scalar
   MLP and ``OUT/<vehicle>_speed_tube`` the speed tube.
   ``<vehicle>`` (``--vehicle`` or the dataset's) must be a plain name
   (:func:`torch_mppi.validate.name_rule`), so every file stays inside ``OUT``; existing files
   are not overwritten without ``--force`` (checked before any fitting). All or nothing
   (:mod:`train.outputs`): the files are written into a private folder and moved into place
   together once every one is written, the metrics JSON last; a run that fails or is
   interrupted leaves ``OUT`` as it was. Each checkpoint names its run (``train_run``) and is
   loaded only next to that run's metrics JSON.

Several ``--data`` files are trained on together (:func:`concatenate`); a file given twice, two
copies of one file, or two files that share a flight are refused (:mod:`train.sources`).

:func:`train` is these steps as named calls: :func:`load_dataset`, ``planner_features``,
``split_by_group``, ``_fit``, ``_calibrate`` / ``_resplit``, ``_report``, ``_save`` (through
:func:`train.outputs.write_run`).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from risk_models import Calibrated, FeatureSpec, save
from risk_models.features import dataset_features, max_speed, over_stored
from risk_models.files import atomic_write, write_json_atomic
from risk_models.fit import dataset_hash, evaluate_bound, fit_mlp, fit_vmax_linear, split_by_group
from risk_models.hausdorff import LABELS
from torch_mppi import validate
from torch_mppi.planner import PlannerConfig
from train import limits
from train.collect import load_dataset as _load_npz
from train.logs import SAMPLE_ARRAYS, check_real_finite, check_sample_dataset
from train.logs import planner_features as _sample_features
from train.outputs import check_overwrite, command, output_paths, run_id, write_run
from train.sources import check_distinct
from train.tube import train_tubes

__all__ = ["train", "LABEL_CHOICES"]

#: ``--label``: the short names of :data:`risk_models.hausdorff.LABELS`
LABEL_CHOICES = {"window": "window_directed", "paper": "paper_symmetric"}

REQUIRED = ("coefficients", "T", "d_hausdorff", "group")  # a collected dataset (risk-mppi collect)
#: a closed-loop collection (risk-mppi collect --closed-loop, :mod:`train.closed_loop`)
REQUIRED_CLOSED_LOOP = ("coefficients", "T", "d_window_directed", "group", "plan_inputs", "source")
REQUIRED_SAMPLES = SAMPLE_ARRAYS + ("d_hausdorff", "group")
#: the per-time label of a closed-loop collection (schema 4): what the tubes are fitted on
TUBE_ARRAYS = ("flown_t", "d_window_t")  # an imported flight log (risk-mppi import-log)


def label_column(data: dict, path, label: str) -> np.ndarray:
    """The dataset's column of ``label`` (:data:`risk_models.hausdorff.LABELS`), checked: finite,
    >= 0, not all zero; ValueError naming the file, the column and the way out."""
    column = LABELS[label]
    if column not in data:
        raise ValueError(
            f"{path}: no {column} (the {label} label; collected before it existed?): collect the data "
            f"again, or train on the paper's label with --label paper"
        )
    d = np.asarray(data[column])
    check_real_finite(path, column, d)
    if d.shape != data["d_hausdorff"].shape:
        raise ValueError(f"{path}: {column} must have shape {data['d_hausdorff'].shape}, got {d.shape}")
    if (d < 0).any() or not (d > 0).any():
        raise ValueError(f"{path}: {column} must be >= 0 [m] and not all zero")
    return d.astype(np.float64)


def load_dataset(path, min_trajectories: int = 50) -> dict:
    """A training dataset: :func:`train.collect.load_dataset` (arrays + ``metadata`` dict) with
    the arrays this script reads checked: ``coefficients (M, P, 6, 3)``, ``T ()`` > 0,
    ``d_hausdorff (M,)`` >= 0 and not all zero, all finite numbers, ``group (M,)`` integers,
    M >= ``min_trajectories``.
    FileNotFoundError for a missing file, else ValueError naming the file."""
    path = Path(path)
    data = _load_npz(path)
    if "coefficients" not in data and all(k in data for k in SAMPLE_ARRAYS):
        return check_sample_dataset(data, path, min_trajectories)  # samples, no splines: train.logs checks them
    if data["metadata"].get("source") == "closed_loop":
        return _check_closed_loop(data, path, min_trajectories)
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise ValueError(
            f"{path}: missing arrays {missing} (a dataset of `risk-mppi collect` has {list(REQUIRED)}, "
            f"one of `risk-mppi import-log` {list(REQUIRED_SAMPLES)})"
        )
    for k in ("coefficients", "T", "d_hausdorff"):
        check_real_finite(path, k, data[k])
    c, d, g = data["coefficients"], data["d_hausdorff"], data["group"]
    if data["T"].shape != () or not float(data["T"]) > 0:
        raise ValueError(f"{path}: T must be a positive scalar [s], got shape {data['T'].shape}")
    if d.ndim != 1:
        raise ValueError(f"{path}: d_hausdorff must have shape (M,), got {d.shape}")
    M = d.shape[0]
    if c.ndim != 4 or c.shape[0] != M or c.shape[2:] != (6, 3) or c.shape[1] < 1:
        raise ValueError(f"{path}: coefficients must have shape ({M}, P, 6, 3), got {c.shape}")
    if g.shape != (M,) or g.dtype.kind not in "iu":
        raise ValueError(f"{path}: group must be ({M},) integers, got {g.dtype} {g.shape}")
    if M < min_trajectories:
        raise ValueError(f"{path}: too small dataset (M = {M} < {min_trajectories} trajectories)")
    if (d < 0).any():
        raise ValueError(f"{path}: d_hausdorff must be >= 0 [m], got min {float(d.min())!r}")
    if not (d > 0).any():
        raise ValueError(f"{path}: d_hausdorff is 0 for every trajectory: nothing to learn (a broken collection?)")
    return data


def _check_closed_loop(data: dict, path, min_trajectories: int = 50) -> dict:
    """A closed-loop collection's arrays checked (:data:`REQUIRED_CLOSED_LOOP`); ValueError naming
    the file and the array."""
    missing = [k for k in REQUIRED_CLOSED_LOOP if k not in data]
    if missing:
        raise ValueError(f"{path}: a closed-loop dataset without {missing} (collect it again with --closed-loop)")
    from train.closed_loop import CLOSED_LOOP_SCHEMA

    version = data["metadata"].get("schema_version")
    if version != CLOSED_LOOP_SCHEMA or any(k not in data for k in TUBE_ARRAYS):
        raise ValueError(
            f"{path}: closed-loop schema {version!r}, this code trains on schema {CLOSED_LOOP_SCHEMA} (the per-time "
            f"label d_window_t); collect it again: risk-mppi collect --closed-loop --out {path} --force"
        )
    for k in ("coefficients", "T", "d_window_directed", "plan_inputs"):
        check_real_finite(path, k, data[k])
    M = data["d_window_directed"].shape[0]
    if data["coefficients"].shape[0] != M or data["plan_inputs"].shape != (M, 7) or data["group"].shape != (M,):
        raise ValueError(f"{path}: coefficients, plan_inputs (M, 7) and group must have M = {M} rows")
    if M < min_trajectories:
        raise ValueError(f"{path}: too small dataset (M = {M} < {min_trajectories} segments)")
    return data


def concatenate(datasets: list[dict], paths: list) -> dict:
    """One training set from several datasets of one kind (e.g. two rounds of a closed-loop
    collection): rows concatenated, ``group`` offset so that every file's flights stay distinct,
    the first file's metadata plus ``"sources"`` (every file's). ValueError when they differ in
    kind, ``T`` or ``t``, and (:func:`train.sources.check_distinct`) when a file is given twice,
    two files are copies of one another or share a flight."""
    check_distinct(datasets, paths)
    if len(datasets) == 1:
        return datasets[0]
    kinds = {d["metadata"].get("source", "open_loop") for d in datasets}
    if len(kinds) > 1:
        raise ValueError(f"--data: datasets of different kinds ({sorted(kinds)}) cannot be trained on together")
    first = datasets[0]
    for d, p in zip(datasets[1:], paths[1:]):
        for k in ("T", "t"):
            if k in first and (k not in d or not np.array_equal(d[k], first[k])):
                raise ValueError(f"{p}: its {k} differs from {paths[0]}'s")
    rows = [k for k, v in first.items() if isinstance(v, np.ndarray) and v.ndim and v.shape[0] == len(first["group"])]
    out = {k: v for k, v in first.items() if k not in rows}
    offset, groups = 0, []
    for d in datasets:
        groups.append(d["group"] + offset)
        offset = int(groups[-1].max()) + 1
    out.update({k: np.concatenate([d[k] for d in datasets]) for k in rows if all(k in d for d in datasets)})
    out["group"] = np.concatenate(groups)
    out["metadata"] = {**first["metadata"], "sources": [str(p) for p in paths]}
    return out


def _fig(path: Path, v_test, d_test, b_lin, b_mlp, title: str, label: str = "paper_symmetric") -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.2, 4.2), dpi=110, layout="constrained")
    ax = fig.subplots()
    measured = "measured $d_H$" if label == "paper_symmetric" else "measured window distance"
    ax.scatter(v_test, d_test * 100, s=3, c="0.55", alpha=0.5, label=f"{measured} (test split)")
    order = np.argsort(v_test)
    ax.plot(v_test[order], b_lin[order] * 100, color="tab:green", lw=2, label="VmaxLinear bound (calibrated)")
    ax.scatter(v_test, b_mlp * 100, s=3, c="tab:blue", alpha=0.35, label="MLP bound (calibrated)")
    ax.set_xlabel("max commanded speed $v_{max}$ [m/s]")
    ax.set_ylabel("Hausdorff distance [cm]" if label == "paper_symmetric" else "flown to commanded, directed [cm]")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, markerscale=3)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))


def _vehicle_name(meta: dict, vehicle: str | None, data_path=None) -> str:
    """``vehicle``, else the dataset's (its metadata stores the vehicle table or a name); a plain
    name (:func:`torch_mppi.validate.name_rule`: it becomes the checkpoints' file names)."""
    if vehicle is not None:
        return validate.name_rule(vehicle, "--vehicle")
    v = meta.get("vehicle", "crazyflie2")
    v = v.get("name", "crazyflie2") if isinstance(v, dict) else v
    try:
        return validate.name_rule(v, "metadata vehicle")
    except ValueError as e:
        raise ValueError(f"{data_path}: {e} (or pass --vehicle NAME)") from None


def planner_features(data: dict, data_path, spec: FeatureSpec, cfg: PlannerConfig) -> tuple[Tensor, np.ndarray]:
    """Features ``(M, F)`` and ``v_max (M,)`` of the stored trajectories at the planner's sample
    times (step 2 of the module doc); a flight log's from its stored samples (:mod:`train.logs`)."""
    if "coefficients" not in data:
        return _sample_features(data, data_path, spec, cfg)
    T = float(data["T"])
    if abs(T - cfg.T) > 1e-9:
        raise ValueError(f"{data_path}: trajectories have T = {T} s, the planner uses T = {cfg.T} s")
    t = torch.linspace(0.0, cfg.horizon, cfg.K)
    X = dataset_features(data["coefficients"], T, t, spec, inputs=data["plan_inputs"] if spec.plan_inputs else None)
    v = over_stored(max_speed, data["coefficients"], T, t).double().numpy()
    return X, v


def _fit(X, v, d_h, group, tr, spec: FeatureSpec, seed: int, max_epochs: int, patience: int, log):
    """Fit both models on the training split; returns ``({name: model}, {name: raw bounds (M,)},
    MLP training history)``."""
    linear = fit_vmax_linear(v[tr], d_h[tr], tau=0.95)
    log(f"VmaxLinear: d_H = {linear.intercept * 100:.3f} cm + {linear.slope * 100:.3f} cm/(m/s) * v_max")
    mlp, hist = fit_mlp(
        X[tr], d_h[tr], spec=spec, groups=group[tr], seed=seed, max_epochs=max_epochs, patience=patience
    )
    log(f"MLP: best epoch {hist['best_epoch']} of {hist['epochs']}, validation pinball {hist['best_val_loss']:.4f}")
    with torch.no_grad():
        raw_mlp = mlp.predict_features(torch.as_tensor(X, dtype=torch.float32)).double().numpy()
    raw_lin = linear.bound_from_vmax(torch.as_tensor(v)).double().numpy()
    return {"mlp": mlp, "vmax_linear": linear}, {"mlp": raw_mlp, "vmax_linear": raw_lin}, hist


def _calibrate(models: dict, raw: dict, d_h, idx_cal, idx_te, alpha: float) -> dict:
    """``{name: (Calibrated on idx_cal, test metrics on idx_te)}``."""
    out = {}
    for name, est in models.items():
        c = Calibrated.fit(est, raw[name][idx_cal], d_h[idx_cal], alpha)
        out[name] = (c, evaluate_bound(np.maximum(raw[name][idx_te] + c.offset, 0.0), d_h[idx_te]))
    return out


def _resplit(models: dict, raw: dict, d_h, group, held, alpha: float, seed: int, resplits: int) -> dict:
    """Test metrics of ``resplits`` seeded half/half calibration/test resplits of the held-out
    groups ``held`` (step 5): ``{name: [metrics, ...]}``."""
    groups_held = np.unique(group[held])
    spread = {name: [] for name in models}
    for r in range(resplits):
        rng = np.random.default_rng(seed + 1 + r)
        g_cal = set(rng.permutation(groups_held)[: len(groups_held) // 2].tolist())
        in_cal = np.isin(group[held], list(g_cal))
        res = _calibrate(models, raw, d_h, held[in_cal], held[~in_cal], alpha)
        for name in spread:
            spread[name].append(res[name][1])
    return spread


def _report(
    data,
    data_path,
    out,
    seed: int,
    alpha: float,
    vehicle: str,
    spec: FeatureSpec,
    cfg: PlannerConfig,
    split: tuple,
    hist: dict,
    main: dict,
    spread: dict,
) -> dict:
    """The metrics document (``OUT/<vehicle>_metrics.json``, less ``wall_time_s``)."""
    tr, cal, te = split
    hashed = (
        (REQUIRED_CLOSED_LOOP if "plan_inputs" in data else REQUIRED) if "coefficients" in data else REQUIRED_SAMPLES
    )
    hashed += tuple(k for k in TUBE_ARRAYS if k in data and "plan_inputs" in data)
    metrics = {
        "dataset": str(data_path),
        "dataset_hash": dataset_hash({k: data[k] for k in hashed}),
        "n_trajectories": int(len(data["d_hausdorff"])),
        "split": {"train": len(tr), "calibration": len(cal), "test": len(te)},
        "seed": int(seed),
        "alpha": alpha,
        "quantile": 0.95,
        "vehicle": vehicle,
        "feature_spec": spec.to_dict(),
        "planner_sample_times": {"K": cfg.K, "horizon_s": cfg.horizon},
        "mlp_training": {k: hist[k] for k in ("best_epoch", "epochs", "best_val_loss")},
        "models": {},
    }
    for name in ("mlp", "vmax_linear"):
        c, m = main[name]
        covs = [x["coverage"] for x in spread[name]]
        stat = (lambda f, xs: float(f(xs))) if covs else (lambda f, xs: None)  # --resplits 0: no spread
        metrics["models"][name] = {
            **m,
            "conformal_offset_m": c.offset,
            "coverage_resplits": {
                "mean": stat(np.mean, covs),
                "std": stat(np.std, covs),
                "min": stat(np.min, covs),
                "values": covs,
            },
            "mean_bound_resplits": stat(np.mean, [x["mean_bound"] for x in spread[name]]),
        }
    ratio = metrics["models"]["mlp"]["mean_bound"] / metrics["models"]["vmax_linear"]["mean_bound"]
    metrics["mlp_over_linear_mean_bound"] = ratio
    metrics["targets"] = {
        "coverage_ge_0.95": {k: metrics["models"][k]["coverage"] >= 0.95 for k in metrics["models"]},
        "mlp_at_least_25pct_tighter": ratio <= 0.75,
    }
    return metrics


def _common(metrics: dict, vehicle: str, seed: int, meta: dict) -> dict:
    """The metadata every checkpoint of one ``train`` run carries."""
    return {
        "label": metrics["label"],
        "dataset_hash": metrics["dataset_hash"],
        "vehicle": vehicle,
        "seed": int(seed),
        "collection": {k: meta.get(k) for k in ("seed", "schema_version", "code_version") if k in meta},
    }


def _save(paths: dict, common: dict, metrics: dict, main: dict, tube_models: dict, test: tuple) -> None:
    """Every file of a run into ``paths`` (the private folder of :func:`train.outputs.write_run`):
    the checkpoints (``<vehicle>_<model>``, each with ``common`` and its metrics), the figure and
    the metrics JSON. ``test``: ``(v, d_h, te, raw)``, what the figure shows."""
    v, d_h, te, raw = test
    for name in ("mlp", "vmax_linear"):
        save(paths[name], main[name][0], {**common, "metrics": metrics["models"][name]})
    for name, model in tube_models.items():
        save(paths[name], model, {**common, "metrics": metrics["tubes"]["models"][name]})
    bounds = {name: np.maximum(raw[name][te] + main[name][0].offset, 0) for name in ("mlp", "vmax_linear")}
    _fig(
        paths["figure"],
        v[te],
        d_h[te],
        bounds["vmax_linear"],
        bounds["mlp"],
        f"{common['vehicle']}: tracking error vs max speed (test split, n = {len(te)})",
        metrics["label"],
    )
    write_json_atomic(paths["metrics"], metrics)


def _training_data(paths_in: list, label: str) -> tuple[dict, str, bool, np.ndarray]:
    """The datasets ``paths_in`` for :func:`train`: ``(data, the path(s) as one string, whether
    it is closed-loop data, the label column)``."""
    # the size is checked with the other limits (train)
    data = concatenate([load_dataset(p, min_trajectories=1) for p in paths_in], paths_in)
    data_path = paths_in[0] if len(paths_in) == 1 else ",".join(str(p) for p in paths_in)
    closed_loop = data["metadata"].get("source") == "closed_loop"
    if closed_loop and label != "window_directed":
        raise ValueError(
            f"{data_path}: closed-loop data has only the window label (a window is not the paper's full-horizon "
            f"flight): train it with --label window"
        )
    return data, data_path, closed_loop, label_column(data, data_path, label)


def _fit_tubes(data: dict, X, spec, cfg, split: tuple, main: dict, raw: dict, metrics: dict, fit: dict) -> dict:
    """Fit the tubes (:func:`~train.tube.train_tubes`, keyword arguments ``fit``) and recalibrate
    the scalar models in ``main`` per window length (in place, noted in ``metrics``, which gets
    ``tubes``); returns the tube models."""
    scalars = {name: (main[name][0], raw[name]) for name in ("mlp", "vmax_linear")}
    tube_models, metrics["tubes"] = train_tubes(data, X, spec, cfg, split, scalars, **fit)
    for name in scalars:  # the scalar models are saved with the per-window calibration as well
        main[name] = (tube_models.pop(name), main[name][1])
        metrics["models"][name]["saved_calibration"] = "per window length: metrics['tubes']['models']"
    return tube_models


def train(
    data_path,
    out="checkpoints",
    seed: int = 0,
    alpha: float = 0.05,
    resplits: int = 5,
    vehicle: str | None = None,
    max_epochs: int = 300,
    patience: int = 30,
    progress: bool = True,
    force: bool = False,
    label: str = "window_directed",
) -> dict:
    """Fit, calibrate and evaluate both models on ``label`` (:data:`risk_models.hausdorff.LABELS`:
    ``window_directed``, the default, or the paper's ``paper_symmetric``); write checkpoints
    (their metadata records the label), metrics and the figure. Returns the metrics dict (also
    written to ``OUT/<vehicle>_metrics.json``).

    Raises ValueError (before any fitting) for a bad dataset, a vehicle name that is not a plain
    name, or existing output files when ``force`` is false."""
    t0 = time.time()
    log = (lambda *a: print(*a, flush=True)) if progress else (lambda *a: None)
    force = validate.boolean(force, "force")
    label = validate.one_of(label, "label", tuple(LABELS))
    alpha = validate.number(alpha, "alpha", positive=True)
    if alpha >= 1:
        validate.fail("alpha", "in (0, 1)", alpha)
    resplits = validate.integer(resplits, "resplits", min=0, max=1000)
    paths_in = list(data_path) if isinstance(data_path, (list, tuple)) else [data_path]
    data, data_path, closed_loop, d_h = _training_data(paths_in, label)
    meta = data["metadata"]
    name = _vehicle_name(meta, vehicle, data_path)
    tubes = closed_loop and all(k in data for k in TUBE_ARRAYS)
    paths = output_paths(out, name, tubes)
    check_overwrite(paths, force)
    cfg = PlannerConfig.paper()
    # closed-loop data: the estimator also reads what the planner knows at plan time (PlanInputs)
    spec = FeatureSpec(horizon=cfg.horizon, plan_inputs=closed_loop)
    group = data["group"]
    log(f"features for {len(d_h)} trajectories ...")
    X, v = planner_features(data, data_path, spec, cfg)
    found = limits.problems(group, v, alpha, seed, resplits, imported="coefficients" not in data)
    if found:  # every limit at once, before any fitting
        raise ValueError(f"{data_path}: cannot train on this dataset: {'; '.join(found)}")
    tr, cal, te = split_by_group(group, limits.FRACTIONS, seed)
    log(f"split by group: train {len(tr)}, calibration {len(cal)}, test {len(te)}")
    models, raw, hist = _fit(X, v, d_h, group, tr, spec, seed, max_epochs, patience, log)
    if closed_loop and (data["source"][cal] == 1).any() and (data["source"][te] == 1).any():
        # calibrate and test on the planner's own flights: the windows the bound is used on
        cal, te = cal[data["source"][cal] == 1], te[data["source"][te] == 1]
        log(f"calibration / test on the planner flights: {len(cal)} / {len(te)} segments")
    main = _calibrate(models, raw, d_h, cal, te, alpha)
    spread = _resplit(models, raw, d_h, group, np.concatenate([cal, te]), alpha, seed, resplits)
    metrics = _report(data, data_path, out, seed, alpha, name, spec, cfg, (tr, cal, te), hist, main, spread)
    metrics["label"] = label
    if closed_loop:
        metrics["closed_loop"] = _by_source(data, main, raw, d_h, te)
    tube_models = {}
    if tubes:
        fit = dict(seed=seed, alpha=alpha, max_epochs=max_epochs, patience=patience, log=log)
        tube_models = _fit_tubes(data, X, spec, cfg, (tr, cal, te), main, raw, metrics, fit)
    options = {"vehicle": vehicle, "alpha": alpha, "resplits": resplits, "max_epochs": max_epochs}
    metrics["command"] = command(paths_in, out, seed, label, **_non_default(options))
    metrics["wall_time_s"] = time.time() - t0
    metrics["run_id"] = run_id(metrics)
    run = {"id": metrics["run_id"], "metrics": paths["metrics"].name, "command": metrics["command"]}
    common = {**_common(metrics, name, seed, meta), "train_run": run}
    # every file into a private folder, moved into place together once all are written
    write_run(paths, lambda staged: _save(staged, common, metrics, main, tube_models, (v, d_h, te, raw)))
    _log_summary(log, metrics, Path(out), name)
    return metrics


#: the defaults of :func:`train`'s options that the command line also has (left out of its command)
_DEFAULTS = {"vehicle": None, "alpha": 0.05, "resplits": 5, "max_epochs": 300}


def _non_default(options: dict) -> dict:
    return {k: v for k, v in options.items() if v != _DEFAULTS[k]}


def _by_source(data: dict, main: dict, raw: dict, d_h, te) -> dict:
    """Test-split coverage and mean bound of both models per closed-loop source (chain flights,
    planner flights), split by flight as everything else."""
    from train.closed_loop import CHAIN_SOURCE, PLANNER_SOURCE

    out = {}
    for name, code in (("chain", CHAIN_SOURCE), ("planner", PLANNER_SOURCE)):
        idx = te[data["source"][te] == code]
        if not len(idx):
            continue
        out[name] = {"n": int(len(idx)), "flights": int(len(np.unique(data["group"][idx])))}
        for model in ("mlp", "vmax_linear"):
            b = np.maximum(raw[model][idx] + main[model][0].offset, 0.0)
            out[name][model] = {"coverage": float(np.mean(d_h[idx] <= b)), "mean_bound": float(b.mean())}
    return out


def _log_summary(log, metrics: dict, out: Path, vehicle: str) -> None:
    for name in ("mlp", "vmax_linear"):
        m = metrics["models"][name]
        rs = m["coverage_resplits"]
        spread = f"resplits {rs['mean']:.3f} ± {rs['std']:.3f}" if rs["values"] else "no resplits"
        log(
            f"{name:12s} test coverage {m['coverage']:.3f} ({spread}), mean bound {m['mean_bound'] * 100:.2f} cm, "
            f"bound/d_H {m['tightness']:.2f}, false-safe {m['false_safe_rate']:.3f}"
        )
    log(
        f"MLP mean bound = {metrics['mlp_over_linear_mean_bound']:.2f} x VmaxLinear's; wrote "
        f"{out}/{vehicle}_{{mlp,vmax_linear}}.* and metrics"
    )


if __name__ == "__main__":  # the command line lives in risk_mppi_cli
    from risk_mppi_cli.train import main

    sys.exit(main())
