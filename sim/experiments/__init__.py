"""The experiment harness: closed-loop runs of named planners, suites, statistics, reports, figures.

The simulator itself (vehicle, controller, sensors, disturbances, ``fly``, courses) is the rest
of :mod:`sim`; this package flies planners on it and writes up what happened:

* :mod:`~sim.experiments.planners` -- the planners by name (``risk``, ``no-risk``, ...), the
  presets, the shipped checkpoints, ``make_planner``;
* :mod:`~sim.experiments.spec` -- ``RunSpec``: everything that makes a run, built once;
* :mod:`~sim.experiments.outdir` -- output folders: the write check, the run key, the series
  files, the one resume scheme;
* :mod:`~sim.experiments.backends` -- where runs execute (local processes, Ray) and ``fan_out``;
* :mod:`~sim.experiments.evaluate` -- the paired multi-planner experiment on one course;
* :mod:`~sim.experiments.suite` -- the experiment over a generated suite of courses;
* :mod:`~sim.experiments.stats` -- intervals and a suite's aggregate;
* :mod:`~sim.experiments.report` -- the tables and the Markdown;
* :mod:`~sim.experiments.plots` -- every figure (matplotlib);
* :mod:`~sim.experiments.view` -- ``risk-mppi view``: the closed loop live in a browser (viser).

The former module paths (``sim.evaluate``, ``sim.suite``, ``sim.stats``, ``sim.plots``,
``sim.backends``, ``sim.closed_loop``) remain until 0.5 as deprecated aliases that re-export these
names (importing one warns).
"""
