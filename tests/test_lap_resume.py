"""Issue #30, class 2: an interrupted flight resumes from its last finished lap. The flight's whole
state (simulator, noise generators, wind, adaptive calibration, lap counters) is saved at each lap
boundary (sim.loop.flight_state, safetensors + JSON), and a resumed run is bit-identical to an
uninterrupted one: in the library, through evaluate's output folder and through the CLI. A state
file that is cut off, corrupt, or of another run is refused, never silently flown over."""

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

import risk_mppi_cli as cli
import sim.experiments.evaluate as ev
from sim.courses import load
from sim.experiments import outdir
from sim.experiments.report import without_timing
from sim.experiments.spec import RunSpec
from sim.loop import flight_state
from sim.loop.closed_loop import ClosedLoopConfig, run_closed_loop
from sim.loop.planners import make_planner
from torch_mppi.planner import PlannerConfig

SMALL = Path(__file__).parent / "data" / "small_loop.toml"
FAST = PlannerConfig.paper(n_iter=5)


class Stop(Exception):
    """Raised from on_checkpoint: the run ends right after its first lap boundary."""


def records(result):
    """Every lap's record (lap times, collisions, stalls, clearances, ...) without wall-clock timing."""
    return [without_timing(asdict(m)) for m in result.laps]


@pytest.mark.slow
def test_one_lap_checkpoint_resume_equals_two_laps(tmp_path):
    course = load(SMALL)
    # noise, wind turbulence, the adaptive bound and a fixed real-time latency: every generator
    # and every piece of state the next lap reads must come back for the records to match
    loop = ClosedLoopConfig(
        laps=2, lap_timeout=1.5, disturbance="wind-light", calibration="adaptive", realtime=True, latency_s=0.1
    )
    ref = run_closed_loop(course, make_planner("risk", course, FAST), loop, seed=3)
    path = tmp_path / "flight.safetensors"

    def save_and_stop(state):
        flight_state.save(path, state, {"laps_done": flight_state.laps_done(state)})
        raise Stop

    with pytest.raises(Stop):
        run_closed_loop(course, make_planner("risk", course, FAST), loop, seed=3, on_checkpoint=save_and_stop)
    meta, state = flight_state.load(path)
    assert meta == {"laps_done": 1} and flight_state.laps_done(state) == 1
    got = run_closed_loop(course, make_planner("risk", course, FAST), loop, seed=3, resume=state)
    assert len(got.laps) == 2 and records(got) == records(ref)  # compared exactly
    assert got.series.keys() == ref.series.keys()
    assert all(np.array_equal(got.series[k], ref.series[k], equal_nan=True) for k in ref.series)
    assert without_timing(got.summary()) == without_timing(ref.summary())
    assert got.calibration == ref.calibration and got.events == ref.events
    # the same state does not fit another run: refused, not flown
    with pytest.raises(ValueError, match="the flight state is of another run"):
        run_closed_loop(course, make_planner("risk", course, FAST), loop, seed=4, resume=state)


def cli_args(out):
    return [
        "evaluate",
        "--course",
        str(SMALL),
        "--laps",
        "2",
        "--planners",
        "no-risk",
        "--seed",
        "2",
        "--lap-timeout",
        "1.5",
        "--no-progress",
        "--no-figures",
        "--out",
        str(out),
    ]


@pytest.mark.slow
def test_cli_interrupted_after_lap_1_then_rerun_equals_an_uninterrupted_run(tmp_path, capsys, monkeypatch):
    assert cli.main(cli_args(tmp_path / "ref")) == 0
    capsys.readouterr()
    real = ev.run_closed_loop
    resumed_from = []

    def ctrl_c_after_first_lap(course, planner, loop, seed=0, on_checkpoint=None, resume=None, **kw):
        def checkpoint(state):
            on_checkpoint(state)  # saved first, as the real Ctrl-C would find it
            raise KeyboardInterrupt

        resumed_from.append(None if resume is None else flight_state.laps_done(resume))
        hook = checkpoint if resume is None else on_checkpoint
        return real(course, planner, loop, seed=seed, on_checkpoint=hook, resume=resume, **kw)

    monkeypatch.setattr(ev, "run_closed_loop", ctrl_c_after_first_lap)
    out = tmp_path / "run"
    assert cli.main(cli_args(out)) == 130
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    assert "kept 1 of 2 lap(s) of no-risk (flight_no-risk.safetensors)" in err[0]
    assert "rerun the same command to resume" in err[0] and "no-risk goes on from lap 2" in err[0]
    assert outdir.flight_state_path(out, "no-risk").is_file()
    doc = json.loads((out / "results.json").read_text())
    assert doc["complete"] is False and len(doc["in_progress"]["no-risk"]["laps"]) == 1

    saved = outdir.flight_state_path(out, "no-risk").read_bytes()
    outdir.flight_state_path(out, "no-risk").write_bytes(saved[:-100])  # cut off: refused, nothing flown
    assert cli.main(cli_args(out)) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "flight_no-risk.safetensors: cannot be resumed" in err[0] and "--force" in err[0], err
    assert resumed_from == [None]
    outdir.flight_state_path(out, "no-risk").write_bytes(saved)

    assert cli.main(cli_args(out)) == 0  # the same command again: resumed, not flown from lap 0
    assert resumed_from == [None, 1]
    got, ref = (json.loads((d / "results.json").read_text()) for d in (out, tmp_path / "ref"))
    assert got["complete"] and without_timing(got) == without_timing(ref)
    with np.load(out / "series_no-risk.npz") as a, np.load(tmp_path / "ref" / "series_no-risk.npz") as b:
        assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)
    assert not outdir.flight_state_path(out, "no-risk").exists()  # finished: nothing left to resume


def prepared(tmp_path, seed=2):
    """An output folder whose results.json has this run's key and no finished planner (an
    interrupted run), and that key."""
    spec = RunSpec.build(load(SMALL), 2, loop=ClosedLoopConfig(lap_timeout=1.5), config=FAST, seed=seed)
    out = tmp_path / "o"
    out.mkdir(parents=True)
    key = outdir.run_key(spec)
    (out / "results.json").write_text(json.dumps({"run_key": key, "complete": False, "planners": {}}))
    return out, key


def evaluate(out, **kw):
    kw = {"seed": 2, "out": out, "config": FAST, "loop": ClosedLoopConfig(lap_timeout=1.5), "figures": False, **kw}
    return ev.evaluate(load(SMALL), 2, ["no-risk"], **kw)


def test_a_cut_off_or_foreign_flight_state_is_refused_not_flown_over(tmp_path, monkeypatch):
    flown = []

    def stub(*a, resume=None, **k):
        flown.append(resume)
        raise Stop

    monkeypatch.setattr(ev, "run_closed_loop", stub)
    out, key = prepared(tmp_path)
    path = outdir.flight_state_path(out, "no-risk")
    state = {"format": flight_state.FORMAT, "laps": [{"lap": 0}], "x": np.arange(5.0)}
    outdir.save_flight_state(out, "no-risk", state, key)
    whole = path.read_bytes()
    before = (out / "results.json").read_bytes()

    path.write_bytes(whole[: len(whole) - 7])  # cut off
    with pytest.raises(ValueError, match=r"flight_no-risk.safetensors: cannot be resumed .*--force"):
        evaluate(out)
    # (second hostile pass) data damaged, header intact: zeros, then a NaN in place of a float
    x_at = whole.rindex(np.arange(5.0).tobytes())
    for patch in (bytes(16), np.array([np.nan]).tobytes()):
        path.write_bytes(whole[:x_at] + patch + whole[x_at + len(patch) :])
        with pytest.raises(ValueError, match=r"flight_no-risk.safetensors: cannot be resumed .*damaged.*--force"):
            evaluate(out)
    path.unlink()  # (third hostile pass) a link to a device was skipped and the planner flown again
    path.symlink_to("/dev/zero")
    with pytest.raises(ValueError, match=r"flight_no-risk.safetensors: cannot be resumed \(not a regular file\)"):
        evaluate(out)
    path.unlink()
    path.write_bytes(whole[:5])  # not even a header
    with pytest.raises(ValueError, match=r"flight_no-risk.safetensors: cannot be resumed .*not a flight state"):
        evaluate(out)
    _, other = prepared(tmp_path / "b", seed=7)  # saved by another seed
    outdir.save_flight_state(out, "no-risk", state, other)
    with pytest.raises(ValueError, match=r"flight_no-risk.safetensors was saved by other arguments \(differs in: seed"):
        evaluate(out)
    flight_state.save(path, state, {"run_key": key, "planner": "risk", "laps_done": 1})  # renamed by hand
    with pytest.raises(ValueError, match=r"holds the flight of planner 'risk', not 'no-risk'"):
        evaluate(out)
    # nothing was flown or touched; --force (overwrite) starts afresh and drops the old flight
    assert flown == [] and (out / "results.json").read_bytes() == before and path.is_file()
    with pytest.raises(Stop):  # the stubbed flight: evaluate got past the refusal
        evaluate(out, overwrite=True)
    assert flown == [None] and not path.exists()


def test_the_codec_reads_back_what_it_wrote(tmp_path):
    import torch

    rng = np.random.default_rng(5)
    state = {
        "rng": rng.bit_generator.state,
        "tuple": (1, 2.5, None),
        "inf": float("inf"),
        "ints": {3: "a", (1, 2): "b"},
        "a": np.arange(6, dtype=np.int32).reshape(2, 3),
        "t": torch.ones(2, dtype=torch.float64),
        "nested": [{"b": np.array([True, False])}],
    }
    path = flight_state.save(tmp_path / "s.safetensors", state, {"m": 1})
    meta, back = flight_state.load(path)
    assert meta == {"m": 1} and flight_state.read_meta(path) == {"m": 1}
    assert back["rng"] == state["rng"] and back["tuple"] == (1, 2.5, None) and back["inf"] == float("inf")
    assert back["ints"] == {3: "a", (1, 2): "b"} and back["a"].dtype == np.int32
    assert np.array_equal(back["a"], state["a"]) and torch.equal(back["t"], state["t"])
    assert np.array_equal(back["nested"][0]["b"], [True, False])
    with pytest.raises(TypeError, match="not object"):
        flight_state.save(tmp_path / "x.safetensors", {"o": object()})
    assert not (tmp_path / "x.safetensors").exists()
