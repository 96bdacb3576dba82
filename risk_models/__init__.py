"""Tracking-error bound estimators behind one contract (:class:`torch_mppi.estimator.RiskEstimator`).

``estimator(batch: TrajectoryBatch, inputs=None) -> d_hat_H (N,)`` [m], or ``(N, K)`` for a tube
(estimators with ``takes_plan_inputs`` read ``inputs``, a :class:`PlanInputs`: what the planner
knows at plan time, the estimated tracking error at takeover and the window length):

* :class:`VmaxLinear` -- the paper's 95th-percentile line on the max speed;
* :class:`MLPRisk` -- a small quantile MLP on full trajectory features (:mod:`.features`);
* :class:`Calibrated` -- either one plus a split-conformal offset (:mod:`.conformal`);
* :class:`AdaptiveConformal` -- any of them plus an offset recalibrated online after every
  executed segment (adaptive conformal inference, :mod:`.adaptive`).

``risk_models.load("checkpoints/crazyflie2_mlp")`` returns a calibrated estimator;
training helpers live in :mod:`risk_models.fit`. Names load on first use (:mod:`torch_mppi.lazy`).

What a bound has to cover to keep the vehicle out of obstacles: if every flown point of an
executed window lies within ``d_hat`` of the commanded path (the directed distance,
:func:`risk_models.hausdorff.directed_polyline_distance`) and the planner keeps
``d_obs >= d_hat + radius`` along that path, the window is collision-free
(``tests/test_label.py``). The shipped checkpoints (``crazyflie2_mlp``,
``crazyflie2_vmax_linear``) are trained and calibrated on that label, from closed-loop windows
(``risk-mppi collect --closed-loop``, :mod:`train.closed_loop`), split by flight; v0.3's models,
trained on the paper's symmetric full-horizon Hausdorff label
(:func:`~risk_models.hausdorff.polyline_hausdorff`, a different quantity), are kept as
``crazyflie2_mlp_paper`` and ``crazyflie2_vmax_linear_paper``. A checkpoint's label is
``metadata["label"]`` (:func:`~risk_models.hausdorff.checkpoint_label`).
"""

from __future__ import annotations

from torch_mppi.lazy import lazy_exports

# names load on first use (torch_mppi.lazy): ``import risk_models`` imports no submodule, so
# ``python -m risk_models.checkpoint`` runs its module once (runpy warns about a module the
# package imported before running it as ``__main__``)
_EXPORTS = {
    "RiskEstimator": "torch_mppi.estimator",  # the planner's contract
    "DerivedBound": "torch_mppi.estimator",
    "AdaptiveConformal": ".adaptive",
    "FORMAT_VERSION": ".checkpoint",
    "load": ".checkpoint",
    "read_metadata": ".checkpoint",
    "save": ".checkpoint",
    "Calibrated": ".conformal",
    "conformal_offset": ".conformal",
    "conformal_rank": ".conformal",
    "FeatureExtractor": ".features",
    "FeatureSpec": ".features",
    "PlanInputs": ".features",
    "dataset_features": ".features",
    "feature_names": ".features",
    "max_speed": ".features",
    "trajectory_features": ".features",
    "VmaxLinear": ".linear",
    "MLPRisk": ".mlp",
    "QuantileNet": ".mlp",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

__all__ = [
    "RiskEstimator",
    "DerivedBound",
    "FeatureSpec",
    "FeatureExtractor",
    "PlanInputs",
    "trajectory_features",
    "dataset_features",
    "feature_names",
    "max_speed",
    "VmaxLinear",
    "MLPRisk",
    "QuantileNet",
    "Calibrated",
    "AdaptiveConformal",
    "conformal_offset",
    "conformal_rank",
    "save",
    "load",
    "read_metadata",
    "FORMAT_VERSION",
]
