"""Issue 31, item 4: evaluate and benchmark fly a course's planners in lockstep by default;
``--lockstep off`` flies them one after the other, and results.json is identical either way
(timing fields aside); an interrupted lockstep run resumes to the uninterrupted one."""

import json
from pathlib import Path

import numpy as np
import pytest

import risk_mppi_cli as cli
import sim.experiments.evaluate as ev
import sim.loop.lockstep as lockstep
from sim.courses import load
from sim.experiments import outdir
from sim.experiments.evaluate import groups
from sim.experiments.report import without_timing
from sim.lanes import LaneBatch

SMALL = Path(__file__).parent / "data" / "small_loop.toml"


def args(out, *extra):
    return [
        "evaluate",
        "--course",
        str(SMALL),
        "--laps",
        "2",
        "--planners",
        "no-risk,vmax-linear",
        "--seed",
        "2",
        "--lap-timeout",
        "1.5",
        "--planner-config",
        "fast",
        "--no-progress",
        "--no-figures",
        "--out",
        str(out),
        *extra,
    ]


def results(out):
    return without_timing(json.loads((out / "results.json").read_text()))


def same_series(a, b, names):
    for n in names:
        with np.load(a / f"series_{n}.npz") as x, np.load(b / f"series_{n}.npz") as y:
            assert x.files == y.files and all(np.array_equal(x[k], y[k], equal_nan=True) for k in x.files), n


@pytest.mark.slow
def test_lockstep_on_and_off_write_the_same_results_and_an_interrupted_run_resumes(tmp_path, capsys, monkeypatch):
    batches = []

    class Counted(LaneBatch):
        def __init__(self, seeds, **kw):
            batches.append(len(seeds))
            super().__init__(seeds, **kw)

    monkeypatch.setattr(lockstep, "LaneBatch", Counted)
    assert cli.main(args(tmp_path / "off", "--lockstep", "off")) == 0
    assert batches == []  # one after the other
    assert cli.main(args(tmp_path / "on")) == 0  # the default: on
    assert batches == [2]
    assert results(tmp_path / "on") == results(tmp_path / "off")
    same_series(tmp_path / "on", tmp_path / "off", ["no-risk", "vmax-linear"])

    # interrupted in lockstep at the first lap boundary of vmax-linear (its state saved first)
    real = ev.run_closed_loop

    def ctrl_c(course, planner, loop, seed=0, on_checkpoint=None, resume=None, **kw):
        def checkpoint(state):
            on_checkpoint(state)
            if planner.risk is not None:  # vmax-linear: Ctrl-C right after its state is saved
                raise KeyboardInterrupt

        hook = checkpoint if resume is None and on_checkpoint is not None else on_checkpoint
        return real(course, planner, loop, seed=seed, on_checkpoint=hook, resume=resume, **kw)

    monkeypatch.setattr(ev, "run_closed_loop", ctrl_c)
    cut = tmp_path / "cut"
    capsys.readouterr()
    assert cli.main(args(cut, "--batch", "4")) == 130
    assert outdir.flight_state_path(cut, "vmax-linear").is_file()
    assert json.loads((cut / "results.json").read_text())["complete"] is False
    monkeypatch.setattr(ev, "run_closed_loop", real)
    assert cli.main(args(cut)) == 0  # the same command: resumed
    assert results(cut) == results(tmp_path / "off")
    same_series(cut, tmp_path / "off", ["no-risk", "vmax-linear"])
    assert not outdir.flight_state_path(cut, "vmax-linear").exists()


def test_groups_keep_workers_busy_and_respect_the_batch():
    assert groups("abcde", 16) == [list("abcde")]
    assert groups("abcde", 2) == [list("ab"), list("cd"), list("e")]
    assert groups("abcde", 16, tasks=2) == [list("abc"), list("de")]
    assert groups("ab", 16, tasks=2) == [["a"], ["b"]]
    assert groups([], 4) == []


@pytest.mark.parametrize("slots", [2.5, None, 0])
def test_a_backend_whose_slots_break_the_contract_is_named(slots):
    """``Backend.slots()`` must be an integer >= 1: a float (3 planners over 2.5 slots made a float
    group size, a TypeError from inside ``groups``), None or 0 is refused naming it, nothing flown."""
    from sim.loop.backends import LocalBackend
    from sim.loop.planners import planner_preset

    class Broken(LocalBackend):
        def slots(self):
            return slots

        def imap_unordered(self, fn, tasks, *, max_retries=2):
            raise AssertionError("flown")

    with Broken(workers=1) as backend, pytest.raises(ValueError, match=r"backend\.slots\(\) must be an integer"):
        ev.evaluate(
            load(SMALL),
            1,
            ["no-risk", "inflate", "vmax-linear"],
            config=planner_preset("fast"),
            figures=False,
            backend=backend,
        )


def test_the_flags_are_checked(capsys):
    assert cli.main(["evaluate", "--lockstep", "maybe"]) == 2
    assert "--lockstep: expected on or off, got 'maybe'" in capsys.readouterr().err
    assert cli.main(["benchmark", "--suite", "dev", "--out", "x", "--batch", "0"]) == 2
    assert "--batch" in capsys.readouterr().err
    with pytest.raises(ValueError, match="batch"):
        ev.evaluate_spec(None, batch=0)


@pytest.mark.slow
def test_worker_processes_fly_lockstep_groups_to_the_same_results(tmp_path):
    """Three planners on two worker processes: groups of two and one, each a lockstep batch in
    its worker; results.json as one process flying them one after the other writes it."""
    from sim.courses import load
    from sim.loop.closed_loop import ClosedLoopConfig
    from torch_mppi.planner import PlannerConfig

    kw = dict(
        planners=("no-risk", "vmax-linear", "inflate"),
        seed=1,
        config=PlannerConfig.paper(n_iter=5),
        loop=ClosedLoopConfig(lap_timeout=1.5),
        figures=False,
    )
    ev.evaluate(load(SMALL), 1, out=tmp_path / "serial", lockstep=False, **kw)
    ev.evaluate(load(SMALL), 1, out=tmp_path / "pool", workers=2, **kw)
    assert results(tmp_path / "pool") == results(tmp_path / "serial")
    same_series(tmp_path / "pool", tmp_path / "serial", kw["planners"])
