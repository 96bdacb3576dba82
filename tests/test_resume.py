"""sim.experiments.evaluate resumes an interrupted run from the results.json and series files on disk: the
finished planners are not flown again, the final file equals an uninterrupted run's (timing
aside), and a folder made with other arguments is refused unless overwrite/--force."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

import risk_mppi_cli as cli
import sim.experiments.evaluate as ev
from sim.courses import load
from sim.experiments.outdir import key_differences, run_key
from sim.experiments.report import without_timing
from sim.experiments.spec import RunSpec
from sim.loop.closed_loop import ClosedLoopConfig
from torch_mppi.planner import PlannerConfig

SMALL = Path(__file__).parent / "data" / "small_loop.toml"
KW = dict(
    planners=("no-risk", "risk"), seed=3, config=PlannerConfig.paper(n_iter=5), loop=ClosedLoopConfig(lap_timeout=1.5)
)


def _read(d):
    return json.loads((d / "results.json").read_text())


@pytest.fixture
def counted(monkeypatch):
    """The planners built and flown by evaluate, in order."""
    built, flown = [], []
    make, fly = ev.make_planner, ev.run_closed_loop

    def making(name, *a, **k):
        built.append(name)
        return make(name, *a, **k)

    def flying(course, planner, *a, **k):
        flown.append(planner)
        return fly(course, planner, *a, **k)

    monkeypatch.setattr(ev, "make_planner", making)
    monkeypatch.setattr(ev, "run_closed_loop", flying)
    return built, flown


@pytest.mark.slow
def test_interrupted_evaluate_resumes_only_the_missing_planner(tmp_path, counted):
    built, flown = counted
    course = load(SMALL)
    ref = ev.evaluate(course, 1, out=tmp_path / "ref", figures=False, **KW)
    assert built == ["no-risk", "risk"] and len(flown) == 2 and ref["complete"]
    built.clear(), flown.clear()

    out = tmp_path / "run"

    def stop_after_first(name, r):
        raise KeyboardInterrupt

    with pytest.raises(ev.EvaluationInterrupted, match=r"finished planner\(s\) no-risk.*1 of 2 planners"):
        ev.evaluate(course, 1, out=out, figures=False, on_run=stop_after_first, **KW)
    # in lockstep (the default) both flights started together; the interrupt ended the second
    assert built == ["no-risk", "risk"] and len(flown) == 2
    doc = _read(out)
    assert doc["complete"] is False and list(doc["planners"]) == ["no-risk"] and "run_key" in doc
    kept_bytes = (out / "series_no-risk.npz").read_bytes()
    built.clear(), flown.clear()

    # the restart flies (and builds) only the missing planner; the file ends as an uninterrupted run's
    runs = []
    got = ev.evaluate(course, 1, out=out, figures=True, on_run=lambda n, r: runs.append(n), **KW)
    assert built == ["risk"] and len(flown) == 1 and runs == ["risk"]
    final = _read(out)
    assert final["complete"] is True and list(final["planners"]) == ["no-risk", "risk"]
    assert without_timing({k: v for k, v in final.items() if k != "figures"}) == without_timing(_read(tmp_path / "ref"))
    # kept as it was, timings included; only its ratios against the other planners of the run
    # (lap_time_ratio_all_laps) are derived again once the run holds them
    derived = "lap_time_ratio_all_laps"
    kept = {k: v for k, v in final["planners"]["no-risk"].items() if k != derived}
    assert kept == {k: v for k, v in doc["planners"]["no-risk"].items() if k != derived}
    assert doc["planners"]["no-risk"][derived] == {} and "risk" in final["planners"]["no-risk"][derived]
    assert (out / "series_no-risk.npz").read_bytes() == kept_bytes  # not rewritten
    for n in ("no-risk", "risk"):
        with np.load(out / f"series_{n}.npz") as a, np.load(tmp_path / "ref" / f"series_{n}.npz") as b:
            assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)
    # figures drawn from all runs (the kept one from its saved series)
    assert {Path(p).name for p in final["figures"]} >= {"trajectories.png", "clearance.png", "speed.png"}
    assert all(Path(p).stat().st_size > 5_000 for p in final["figures"])
    assert list(got["planners"]) == ["no-risk", "risk"] and got["complete"]
    built.clear(), flown.clear()

    # complete: a rerun flies nothing; an unreadable series file means that planner is flown again
    again = ev.evaluate(course, 1, out=out, figures=False, **KW)
    assert built == [] and flown == [] and without_timing(again["planners"]) == without_timing(final["planners"])
    (out / "series_risk.npz").write_bytes(b"truncated")
    ev.evaluate(course, 1, out=out, figures=False, **KW)
    assert built == ["risk"] and len(flown) == 1 and _read(out)["complete"]


def test_other_arguments_are_refused_unless_overwrite(tmp_path, counted):
    built, flown = counted
    course = load(SMALL)
    out = tmp_path / "run"
    kw = {**KW, "planners": ("no-risk",)}
    ev.evaluate(course, 1, out=out, figures=False, **kw)
    before = (out / "results.json").read_text()
    built.clear(), flown.clear()
    name = re.escape(str(out / "results.json"))
    with pytest.raises(ValueError, match=name + r" was written by other arguments \(differs in: seed\).*--force"):
        ev.evaluate(course, 1, out=out, figures=False, **{**kw, "seed": 4})
    with pytest.raises(ValueError, match=r"differs in: laps, loop.laps\)"):
        ev.evaluate(course, 2, out=out, figures=False, **kw)
    with pytest.raises(ValueError, match=r"differs in: loop.lap_timeout\)"):
        ev.evaluate(course, 1, out=out, figures=False, **{**kw, "loop": ClosedLoopConfig(lap_timeout=1.0)})
    with pytest.raises(ValueError, match=r"differs in: planner_config.n_iter\)"):
        ev.evaluate(course, 1, out=out, figures=False, **{**kw, "config": PlannerConfig.paper(n_iter=6)})
    moved = tmp_path / "moved.toml"  # the same course elsewhere matches; a changed number does not
    moved.write_text("# a comment\n" + SMALL.read_text())
    ev.evaluate(load(moved), 1, out=out, figures=False, **kw)
    assert flown == []
    text = SMALL.read_text()
    changed = re.sub(r"(?m)^goal_radius = (.*)$", lambda m: f"goal_radius = {float(m.group(1)) * 1.01!r}", text)
    assert changed != text
    moved.write_text(changed)
    with pytest.raises(ValueError, match=r"differs in: course.sha256\)"):
        ev.evaluate(load(moved), 1, out=out, figures=False, **kw)
    assert built == [] and flown == [] and (out / "results.json").read_text() == before  # nothing touched
    # overwrite: start afresh with the new arguments
    doc = ev.evaluate(course, 1, out=out, figures=False, overwrite=True, **{**kw, "seed": 4})
    assert built == ["no-risk"] and len(flown) == 1 and doc["seed"] == 4 and _read(out)["run_key"]["seed"] == 4
    with pytest.raises(ValueError, match="overwrite must be true or false"):
        ev.evaluate(course, 1, out=out, figures=False, overwrite="yes", **kw)


def test_run_key_names_what_makes_a_run():
    course = load(SMALL)
    key = run_key(RunSpec.build(course, 2, 1.0, seed=1))
    assert set(key) == {"course", "seed", "laps", "replan_period", "loop", "vehicle", "planner_config", "checkpoints"}
    assert key["course"]["name"] == "small_loop" and len(key["course"]["sha256"]) == 64
    assert set(key["checkpoints"]) == {"mlp", "vmax_linear", "mlp_rescaled", "speed_tube"} and all(
        key["checkpoints"][k]["safetensors_sha256"] for k in key["checkpoints"]
    )
    assert key == json.loads(json.dumps(key)) == run_key(RunSpec(course, ClosedLoopConfig(laps=2), seed=1))
    assert key["planner_config"] == run_key(RunSpec.build(course, 2, seed=1, config=PlannerConfig()))["planner_config"]
    wind = run_key(RunSpec.build(course, 2, 1.0, seed=1, loop=ClosedLoopConfig(disturbance="wind-light")))
    assert key_differences(key, wind) == ["loop.disturbance"]


def test_cli_force(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "results.json").write_text(json.dumps({"course": "small_loop", "run_key": {"seed": 99}, "planners": {}}))
    args = [
        "evaluate",
        "--course",
        str(SMALL),
        "--laps",
        "1",
        "--planners",
        "no-risk",
        "--lap-timeout",
        "1.5",
        "--out",
        str(out),
        "--no-figures",
        "--no-progress",
    ]
    assert cli.main(args) == 2
    err = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert len(err) == 1 and "was written by other arguments" in err[0] and "--force" in err[0], err
    assert cli.main(args + ["--force"]) == 0
    doc = _read(out)
    assert doc["complete"] and doc["run_key"]["seed"] == 0 and list(doc["planners"]) == ["no-risk"]
