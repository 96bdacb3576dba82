"""The experiment harness: closed-loop runs of named planners, suites, reports, figures.

It stands on :mod:`sim.loop` (the closed loop, laps, planners by name, backends, statistics),
which stands on the simulator (the rest of :mod:`sim`); nothing below imports it:

* :mod:`~sim.experiments.spec` -- ``RunSpec``: everything that makes a run, built once;
* :mod:`~sim.experiments.outdir` -- output folders: the write check, the run key, the series
  files, the one resume scheme;
* :mod:`~sim.experiments.evaluate` -- the paired multi-planner experiment on one course;
* :mod:`~sim.experiments.suite` -- the experiment over a generated suite of courses;
* :mod:`~sim.experiments.report` -- the tables and the Markdown;
* :mod:`~sim.experiments.plots` -- every figure (matplotlib);
* :mod:`~sim.experiments.replay` -- the replay files a run keeps for ``render``;
* :mod:`~sim.experiments.render` -- ``risk-mppi render``: a run filmed in MuJoCo;
* :mod:`~sim.experiments.view` -- ``risk-mppi view``: the closed loop live in a browser (viser).

Deprecated aliases, removed in 0.5 (importing one warns): ``sim.evaluate``, ``sim.suite``,
``sim.stats``, ``sim.plots``, ``sim.backends``, ``sim.closed_loop`` re-export names from here and
from :mod:`sim.loop`; ``sim.experiments.closed_loop``, ``.laps``, ``.latency``, ``.collisions``,
``.recalibration``, ``.reasons``, ``.planners``, ``.backends`` and ``.stats`` are the modules of
:mod:`sim.loop` under their former paths.
"""
