"""The closed loop: the layer between the simulator and the experiments, the one :mod:`train`
may import.

Below it is the rest of :mod:`sim` (vehicle, controller, sensors, disturbances, ``fly``,
courses); above it, :mod:`sim.experiments` (evaluate, suites, reports, figures, replays, the
viewer). Nothing here imports an experiment:

* :mod:`~sim.loop.closed_loop` -- ``run_closed_loop``: receding-horizon laps of one planner on one
  course, with ``ClosedLoopConfig`` and the one home of the timing rules (``check_timing``);
* :mod:`~sim.loop.laps` -- the lap record, its metrics, the per-segment tracking record;
* :mod:`~sim.loop.latency` -- planning latency in the loop (none, measured, fixed);
* :mod:`~sim.loop.collisions` -- contact events folded into collisions;
* :mod:`~sim.loop.recalibration` -- in-flight recalibration of the bound;
* :mod:`~sim.loop.reasons` -- why a plan was refused (the stall reasons);
* :mod:`~sim.loop.planners` -- the planners by name (``risk``, ``no-risk``, ...), the presets,
  the shipped checkpoints, ``make_planner``;
* :mod:`~sim.loop.backends` -- where runs execute (local processes, Ray) and ``fan_out``;
* :mod:`~sim.loop.stats` -- intervals (Wilson, bootstrap, rate ratios) and a suite's aggregate.

Until 0.5 the former paths ``sim.experiments.<module>`` of these modules are deprecated aliases
(importing one warns and gives the module here).
"""
