"""sim.experiments.suite: every planner on every generated course, paired seeds, resumable, aggregated with
intervals; the `benchmark` command (a 1-course, 1-lap run here; the suites are run by hand)."""

import json

import pytest

import risk_mppi_cli as cli
import sim.experiments.suite as suite
from sim.experiments.report import format_markdown, without_timing
from sim.loop.backends import fan_out
from sim.loop.closed_loop import ClosedLoopConfig
from sim.loop.stats import aggregate
from sim.sensors import OdometryNoise
from sim.vehicle import load_vehicle
from torch_mppi.planner import PlannerConfig

FAST = dict(
    planners=["no-risk", "risk"],
    laps=1,
    config=PlannerConfig.paper(n_iter=5),
    loop=ClosedLoopConfig(lap_timeout=1.5),
    figures=False,
)


@pytest.fixture
def flown(monkeypatch):
    """The (course, planner) runs flown (not skipped) by run_suite, in order, as ``course/planner``."""
    calls = []
    real = suite.evaluate_spec

    def counting(spec, planners, **kw):
        g = spec.course.generator
        calls.extend(f"{g['family']}-{g['seed']}/{n}" for n in planners)  # a task's planners (lockstep)
        return real(spec, planners, **kw)

    monkeypatch.setattr(suite, "evaluate_spec", counting)
    return calls


#: the ESDFs built under :func:`one_esdf`, by world (kept for the module's tests)
ESDFS: dict = {}


@pytest.fixture
def one_esdf(monkeypatch):
    """Every World of the same obstacles, bounds and resolution shares one ESDF (built once for
    the module's tests, not once per planner run: the same field, the same flights, a fraction of
    the time)."""
    import torch_mppi.world as world

    built = ESDFS
    real = world.ESDF

    def cached(w, resolution, margin):
        key = (repr(w.obstacles), repr(w.bounds), resolution, margin)
        if key not in built:
            built[key] = real(w, resolution, margin)
        return built[key]

    monkeypatch.setattr(world, "ESDF", cached)
    return built


def _pairs(*courses):
    return [f"{c}/{n}" for c in courses for n in FAST["planners"]]


@pytest.mark.slow
def test_restart_flies_only_the_missing_course(tmp_path, flown, one_esdf):
    out = tmp_path / "s"
    doc = suite.run_suite("dev", 2, out, families=["gates"], **FAST)
    assert flown == _pairs("gates-0", "gates-1") and doc["complete"] is True
    for c in ("gates-0", "gates-1"):
        res = json.loads((out / c / "results.json").read_text())
        assert res["complete"] and list(res["planners"]) == ["no-risk", "risk"] and (out / c / "course.toml").is_file()
        assert res["requested"] == ["no-risk", "risk"] and not (out / c / "partial.json").exists()
        assert res["suite_run"]["suite"] == "dev" and res["suite_run"]["planners"] == ["no-risk", "risk"]
    lap = doc["courses"][0]["results"]["planners"]["risk"]["laps"][0]
    assert "segments" not in lap and "segments" in res["planners"]["risk"]["laps"][0]  # bulky: course file only
    assert json.loads((out / "suite.json").read_text())["aggregate"] == json.loads(json.dumps(doc["aggregate"]))
    seeds = [c["results"]["seed"] for c in doc["courses"]]
    assert seeds == [suite.course_noise_seed(0, "gates", s) for s in (0, 1)] and seeds[0] != seeds[1]
    # delete the aggregate and one course: a rerun flies that course only, and aggregates the same
    (out / "suite.json").unlink()
    for p in (out / "gates-1").iterdir():
        p.unlink()
    (out / "gates-1").rmdir()
    again = suite.run_suite("dev", 2, out, families=["gates"], **FAST)
    assert flown == _pairs("gates-0", "gates-1", "gates-1")
    for n in ("no-risk", "risk"):
        a, b = doc["aggregate"]["planners"][n], again["aggregate"]["planners"][n]
        assert (
            (a["laps_flown"], a["collisions"], a["stalls"])
            == (b["laps_flown"], b["collisions"], b["stalls"])
            == (2, a["collisions"], a["stalls"])
        )
    # an incomplete course file (interrupted) is flown again; all complete: nothing is flown
    res = json.loads((out / "gates-0" / "results.json").read_text())
    (out / "gates-0" / "results.json").write_text(json.dumps({**res, "complete": False}))

    class InProcess:  # a sim.loop.backends backend (e.g. Ray's) receives the (course, planner) tasks
        tasks = []

        def imap_unordered(self, fn, tasks, max_retries=2):
            self.tasks += tasks
            return ((i, fn(*t)) for i, t in enumerate(tasks))

    suite.run_suite("dev", 2, out, families=["gates"], backend=InProcess(), **FAST)
    # in lockstep (the default) a task is a course's missing planners, flown together
    assert [(t[0], t[1], t[3]) for t in InProcess.tasks] == [("gates", 0, ["no-risk", "risk"])]
    suite.run_suite("dev", 2, out, families=["gates"], **FAST)
    assert flown == _pairs("gates-0", "gates-1", "gates-1", "gates-0")
    # other arguments are never mixed in
    with pytest.raises(ValueError, match=r"gates-0/results.json was made with other arguments \(differs in: laps\)"):
        suite.run_suite("dev", 2, out, families=["gates"], **{**FAST, "laps": 2})
    assert (out / "suite.md").read_text().startswith("# Suite `dev`: 2 courses")


def test_sensitivity_options_reach_the_flown_vehicle_and_the_noise(tmp_path):
    spec = suite.write_vehicle_toml("crazyflie2", tmp_path / "vehicle.toml", 0.07)
    v = load_vehicle(spec)
    assert v.collision_radius == 0.07 and v.name == "crazyflie2"
    assert v.mass == load_vehicle("crazyflie2").mass
    n = suite.scaled_noise(OdometryNoise(), 2.0)
    assert (n.position, n.velocity, n.attitude, n.body_rate) == (0.01, 0.04, 0.01, 0.04)
    assert n.delay == OdometryNoise().delay and suite.scaled_noise(None, 2.0) is None
    with pytest.raises(ValueError, match="vehicle_radius must be > 0"):
        suite.write_vehicle_toml("crazyflie2", tmp_path / "v.toml", -0.01)


@pytest.mark.slow
def test_a_radius_that_makes_goals_unplannable_excludes_the_course_for_every_planner(tmp_path, flown):
    """Geometry alone decides: at a radius whose inflated obstacles swallow a goal the course is
    excluded before anything is flown (listed with its reason); at the generation radius it is not."""
    assert suite.unplannable_goal("corridor", 0, 0.5, PlannerConfig.fast(), "crazyflie2") is None
    big = suite.write_vehicle_toml("crazyflie2", tmp_path / "big.toml", 0.3)
    why = suite.unplannable_goal("corridor", 0, 0.5, PlannerConfig.fast(), big)
    assert why is not None and "radius 0.3 m" in why
    # the paper's planner (Euclidean goal, no candidates, no recovery) needs no cost-to-go
    assert suite.unplannable_goal("corridor", 0, 0.5, PlannerConfig.paper(), big) is None
    doc = suite.run_suite(
        "dev",
        1,
        tmp_path / "out",
        families=["corridor"],
        vehicle_radius=0.3,
        **{**FAST, "config": PlannerConfig.fast()},
    )
    assert flown == [] and doc["aggregate"]["courses"] == 0
    assert [e["dir"] for e in doc["excluded"]] == ["corridor-0"] and "radius 0.3 m" in doc["excluded"][0]["reason"]
    assert "Excluded (1 courses" in (tmp_path / "out" / "suite.md").read_text()


def _lap(coll, completed=True, t=10.0, stalls=None, clean=None, depths=None):
    lap = {
        "completed": completed,
        "lap_time_s": t,
        "collisions": coll,
        "events": [{"time": 1.0} if depths is None else {"time": 1.0, "depth": d} for d in (depths or [0] * coll)],
    }
    if stalls is not None:
        lap["stalls"] = stalls
    if clean is not None:
        lap["clean"] = clean
    return lap


def test_aggregate_numbers():
    def course(fam, seed, risk_laps, base_laps, risk_t, base_t):
        return {
            "family": fam,
            "seed": seed,
            "results": {
                "planners": {
                    "risk": {"laps": risk_laps, "mean_lap_time_s": risk_t},
                    "no-risk": {"laps": base_laps, "mean_lap_time_s": base_t},
                }
            },
        }

    cs = [
        course("forest", 0, [_lap(0), _lap(1)], [_lap(2), _lap(0)], 11.0, 10.0),
        course("gates", 0, [_lap(0), _lap(0, completed=False, t=60.0)], [_lap(1), _lap(0)], 12.0, 10.0),
    ]
    agg = aggregate(cs, ["risk", "no-risk"])
    r = agg["planners"]["risk"]
    assert (r["laps_flown"], r["laps_completed"], r["collisions"]) == (4, 3, 1)
    assert r["collisions_per_lap"]["estimate"] == 0.25 and r["collisions_per_lap"]["high"] > 0.25
    assert r["laps_with_collision"]["successes"] == 1 and r["laps_with_collision"]["trials"] == 4
    assert r["lap_time_s"]["completed"]["n"] == 3 and r["lap_time_s"]["completed"]["max"] == 10.0
    # fields an older results.json lacks are None, not guessed
    assert r["stalls_per_lap"] is None and r["clean_laps"] is None and r["penetration_depth_m"] is None
    assert r["laps_with_stall"] is None and r["stalls_by_reason"] is None and r["planner_latency_ms"] is None
    # the headline ratio is over every completed lap of each course (the failed 60 s lap has no lap time)
    assert r["lap_time_ratio_all_laps"]["no-risk"]["per_course"] == [1.0, 1.0]
    assert r["lap_time_all_laps_s"]["n"] == 3 and r["lap_time_all_laps_s"]["mean"] == 10.0
    ratio = r["lap_time_ratio_vs_no-risk"]
    assert ratio["per_course"] == pytest.approx([1.1, 1.2]) and ratio["estimate"] == pytest.approx(1.15)
    assert ratio["basis"].startswith("mean lap time on completed laps")
    assert "lap_time_ratio_vs_no-risk" not in agg["planners"]["no-risk"]
    assert agg["planners"]["no-risk"]["collisions"] == 3
    assert agg["families"]["gates"]["planners"]["no-risk"]["collisions"] == 1
    # with the per-lap fields of the new closed loop
    laps = [_lap(2, stalls=1, clean=False, depths=[0.01, 0.03]), _lap(0, stalls=0, clean=True, t=9.0)]
    cs = [{"family": "city", "seed": 3, "results": {"planners": {"risk": {"laps": laps}}}}]
    r = aggregate(cs, ["risk"])["planners"]["risk"]
    assert r["penetration_depth_m"]["values"] == [0.01, 0.03] and r["penetration_depth_m"]["max"] == 0.03
    assert r["stalls"] == 1 and r["stalls_per_lap"]["estimate"] == 0.5 and r["clean_laps"] == 1
    assert r["lap_time_s"]["clean"]["n"] == 1 and r["lap_time_s"]["clean"]["median"] == 9.0
    md = format_markdown(
        {
            "suite": "dev",
            "laps": 2,
            "seed": 0,
            "replan_period": 1.0,
            "vehicle_radius_m": 0.06,
            "noise_scale": 1.0,
            "loop": {},
            "complete": True,
            "aggregate": aggregate(cs, ["risk"]),
        }
    )
    assert "| risk | 1 | 2 (2) | 9.50 | 9.50 | 1.000 [" in md and "0.0300" in md


def test_fan_out_runs_in_process_or_on_the_given_backend():
    got = []
    fan_out(lambda a, b: a - b, [(2, 3), (3, 2)], 1, got.append)  # in process: closures, in order
    assert got == [-1, 1]

    class Reversed:  # any sim.loop.backends backend: results as they finish (here: last first)
        def imap_unordered(self, fn, tasks, max_retries=2):
            return reversed([(i, fn(*t)) for i, t in enumerate(tasks)])

    got.clear()
    fan_out(pow, [(2, 3), (3, 2), (5, 1)], 7, got.append, backend=Reversed())
    assert got == [5, 9, 8]  # (the process pools themselves are tested with sim.loop.backends)


def _no_record(doc: dict) -> dict:
    """``doc`` (without timing) less what says which planners were added."""
    doc = without_timing(doc)
    doc.pop("added_planners", None)
    doc.pop("this_run", None)
    for c in doc.get("courses", ()):
        c["results"].pop("added_planners", None)
    return doc


@pytest.mark.slow
def test_planners_added_to_a_finished_suite_equal_one_run_with_all(tmp_path, flown, one_esdf, capsys):
    """Issue 30: more planners into a finished suite (as evaluate adds them to a finished run): only
    the new ones are flown, the old runs are kept, and every file -- course results with their paired
    ratios, suite.json's aggregate, suite.md -- equals one run with all the planners for the same
    seeds, but for ``added_planners`` (which planners came later). Other differences (seed, courses)
    are still refused, naming the field."""
    out = tmp_path / "s"
    first = suite.run_suite("dev", 1, out, families=["gates"], **{**FAST, "planners": ["no-risk"]})
    assert first["added_planners"] == [] and first["this_run"] == {"flown": 1, "added": []}
    doc = suite.run_suite("dev", 1, out, families=["gates"], **{**FAST, "planners": ["risk"]})
    assert flown == ["gates-0/no-risk", "gates-0/risk"] and doc["planners"] == ["no-risk", "risk"]
    assert doc["added_planners"] == ["risk"] and doc["this_run"] == {"flown": 1, "added": ["risk"]}
    assert "this_run" not in json.loads((out / "suite.json").read_text())  # what one call did: not written
    ref_out = tmp_path / "ref"
    ref = suite.run_suite("dev", 1, ref_out, families=["gates"], **FAST)  # both at once
    assert flown[2:] == ["gates-0/no-risk", "gates-0/risk"] and ref["added_planners"] == []
    for f in ("suite.json", "gates-0/results.json"):
        a, b = (json.loads((o / f).read_text()) for o in (out, ref_out))
        assert _no_record(a) == _no_record(b), f
    res = json.loads((out / "gates-0" / "results.json").read_text())
    assert set(res["planners"]["no-risk"]["lap_time_ratio_all_laps"]) == {"risk"}  # paired with the new one
    assert res["requested"] == res["suite_run"]["planners"] == ["no-risk", "risk"]
    assert res["added_planners"] == ["risk"] and "added_planners" not in json.loads(
        (ref_out / "gates-0" / "results.json").read_text()
    )
    assert not (out / "gates-0" / "partial.json").exists()
    assert (out / "suite.md").read_text() == format_markdown(json.loads((out / "suite.json").read_text()))
    assert "| risk |" in (out / "suite.md").read_text() and _no_record(doc) == _no_record(ref)
    # a planner it holds: nothing flown, the suite keeps all of them (and the record)
    again = suite.run_suite("dev", 1, out, families=["gates"], **{**FAST, "planners": ["no-risk"]})
    assert len(flown) == 4 and again["planners"] == ["no-risk", "risk"] and again["added_planners"] == ["risk"]
    assert again["this_run"] == {"flown": 0, "added": []}  # the record stays; this run added nothing
    # any other difference is refused before anything is flown, naming it (not the planners)
    with pytest.raises(ValueError, match=r"gates-0/results.json was made with other arguments \(differs in: seed\)"):
        suite.run_suite("dev", 1, out, families=["gates"], seed=1, **{**FAST, "planners": ["inflate"]})
    with pytest.raises(ValueError, match=r"\(differs in: courses_per_family\)"):
        suite.run_suite("dev", 2, out, families=["gates"], **{**FAST, "planners": ["inflate"]})
    code = cli.main(["benchmark", "--suite", "dev", "--families", "gates", "--seed", "3", "--planners", "inflate",
                     "--out", str(out), "--no-progress"])  # fmt: skip
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert code == 2 and len(lines) == 1 and "differs in: " in lines[0] and "seed" in lines[0], lines
    assert "planners" not in lines[0].split("differs in: ")[1] and len(flown) == 4


@pytest.mark.slow
def test_benchmark_adds_planners_to_a_finished_suite_and_says_so(tmp_path, flown, one_esdf, capsys):
    """`benchmark --planners no-risk`, then the same command with `--planners risk inflate` (before,
    refused: the suite "was made with other arguments"): only the two new planners are flown, an
    interrupted addition resumes, and the output says which planners were added."""
    out = tmp_path / "b"
    cmd = ["benchmark", "--suite", "dev", "--families", "gates", "--laps", "1", "--lap-timeout", "1.5",
           "--no-figures", "--out", str(out), "--no-progress"]  # fmt: skip
    assert cli.main([*cmd, "--planners", "no-risk"]) == 0
    assert "added planner" not in capsys.readouterr().out
    counting = suite.evaluate_spec

    def interrupted(spec, planners, **kw):  # Ctrl-C when the second new planner starts
        if planners[0] == "inflate":
            raise KeyboardInterrupt
        return counting(spec, planners, **kw)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(suite, "evaluate_spec", interrupted)
        # one task per (course, planner) run (in lockstep both new planners would be one task)
        assert cli.main([*cmd, "--planners", "risk,inflate", "--lockstep", "off"]) not in (0, 2)
    assert flown == ["gates-0/no-risk", "gates-0/risk"] and (out / "gates-0" / "partial.json").is_file()
    capsys.readouterr()
    assert cli.main([*cmd, "--planners", "risk,inflate"]) == 0
    cap = capsys.readouterr()
    assert flown == ["gates-0/no-risk", "gates-0/risk", "gates-0/inflate"], flown  # resumed: inflate only
    said = [l for l in cap.out.splitlines() if l.startswith("added planner")]
    assert said and "risk, inflate" in said[0] and str(out) in said[0], cap.out
    doc = json.loads((out / "suite.json").read_text())
    assert doc["planners"] == ["no-risk", "risk", "inflate"] and doc["added_planners"] == ["risk", "inflate"]
    res = json.loads((out / "gates-0" / "results.json").read_text())
    assert list(res["planners"]) == ["no-risk", "risk", "inflate"] and res["added_planners"] == ["risk", "inflate"]
    # hostile pass #146: a rerun with planners the suite holds said "added planner(s) risk, inflate"
    # (suite.json's record of earlier runs); it says what it did: nothing
    for planners in ("no-risk", "no-risk,risk,inflate"):
        assert cli.main([*cmd, "--planners", planners]) == 0
        cap = capsys.readouterr().out
        assert "added planner" not in cap and f"nothing to fly: all runs are in {out}" in cap, cap
    assert len(flown) == 3 and json.loads((out / "suite.json").read_text())["added_planners"] == ["risk", "inflate"]


# ---------------------------------------------------------------- the CLI
@pytest.mark.slow
def test_benchmark_one_course_one_lap(tmp_path, capsys):
    out = tmp_path / "b"
    code = cli.main(
        [
            "benchmark",
            "--suite",
            "dev",
            "--courses-per-family",
            "1",
            "--families",
            "gates",
            "--laps",
            "1",
            "--lap-timeout",
            "2",
            "--vehicle-radius",
            "0.07",
            "--noise-scale",
            "0.5",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    cap = capsys.readouterr()
    assert code == 0, cap.err
    doc = json.loads((out / "suite.json").read_text())
    assert [c["dir"] for c in doc["courses"]] == ["gates-0"] and doc["complete"]
    assert doc["vehicle_radius_m"] == 0.07 and doc["noise_scale"] == 0.5 and doc["planners"] == ["risk", "no-risk"]
    assert set(doc["aggregate"]["planners"]) == {"risk", "no-risk"}
    assert "## gates (1 courses)" in cap.out and "| risk |" in cap.out
    for fig in ("paths_gates.png", "rates.png"):
        assert (out / fig).stat().st_size > 5_000
    res = json.loads((out / "gates-0" / "results.json").read_text())
    assert res["suite_run"]["vehicle_radius_m"] == 0.07


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--families", "forest,warp"], "unknown family 'warp'"),
        (["--difficulty", "1.5"], "difficulty must be <= 1"),
        (["--suite", "train"], "invalid choice"),
        (["--noise-scale", "-1"], "--noise-scale"),
        (["--vehicle-radius", "0"], "--vehicle-radius"),
        (["--courses-per-family", "1001"], "courses_per_family must be an integer <= 1000"),
    ],
)
def test_benchmark_bad_input_exits_2(tmp_path, capsys, args, needle):
    base = {"--suite": "dev", "--out": str(tmp_path / "b")}
    for k, v in zip(args[::2], args[1::2]):
        base[k] = v
    code = cli.main(["benchmark", *[x for kv in base.items() for x in kv]])
    lines = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert code == 2 and len(lines) == 1 and needle in lines[0], lines


def part_key(d):
    """The suite arguments of the ``partial.json`` in course folder ``d``."""
    return json.loads((d / "partial.json").read_text())["suite_run"]


@pytest.mark.slow
def test_interrupted_suite_says_what_is_kept_and_resumes_the_missing_runs(tmp_path, monkeypatch, flown):
    real = suite.evaluate_spec  # (the counting one)
    calls = []

    def interrupted_at(k):
        def nth_interrupted(spec, planners, **kw):
            calls.append(spec.seed)
            if len(calls) == k:  # what evaluate_spec says when Ctrl-C stops a flight without an out folder
                raise KeyboardInterrupt("interrupted; nothing was written (no output folder)")
            return real(spec, planners, **kw)

        return nth_interrupted

    out = tmp_path / "s"
    monkeypatch.setattr(suite, "evaluate_spec", interrupted_at(1))  # the first run: nothing kept
    with pytest.raises(KeyboardInterrupt) as e:
        suite.run_suite("dev", 2, out, families=["gates"], lockstep=False, **FAST)  # a task per (course, planner)
    tail = " (a restart with the same arguments flies only the missing runs; suite.json was not written)"
    assert str(e.value) == f"interrupted; 0 of 2 courses are complete in {out}{tail}"
    # hostile pass #148: the second planner of the second course. The message said "last course:
    # interrupted; nothing was written (no output folder)" (the flight's own words) beside a course
    # folder holding a finished run; it is read back from the files
    calls.clear()
    monkeypatch.setattr(suite, "evaluate_spec", interrupted_at(4))
    with pytest.raises(KeyboardInterrupt) as e:
        suite.run_suite("dev", 2, out, families=["gates"], lockstep=False, **FAST)
    d = out / "gates-1"
    assert str(e.value) == (
        f"interrupted; 1 of 2 courses are complete in {out}; unfinished: gates-1, 1 of 2 planner runs kept in {d}{tail}"
    )
    assert suite.kept_on_disk(out, part_key(d), ["no-risk", "risk", "inflate"], [("gates", 1, 0.5)]) == (
        f"0 of 1 courses are complete in {out}; unfinished: gates-1, 1 of 3 planner runs kept in {d}{tail}"
    )
    assert not (out / "suite.json").exists() and (out / "gates-0" / "results.json").is_file()
    # the unfinished course: no results.json, its finished planner in partial.json with its series
    assert not (out / "gates-1" / "results.json").exists() and (out / "gates-1" / "series_no-risk.npz").is_file()
    part = json.loads((out / "gates-1" / "partial.json").read_text())
    assert list(part["planners"]) == ["no-risk"] and part["suite_run"]["suite"] == "dev"
    monkeypatch.setattr(suite, "evaluate_spec", real)
    del flown[:]
    doc = suite.run_suite("dev", 2, out, families=["gates"], **FAST)
    assert flown == ["gates-1/risk"] and doc["complete"]  # only the missing (course, planner) pair
    res = json.loads((out / "gates-1" / "results.json").read_text())
    assert res["complete"] and list(res["planners"]) == ["no-risk", "risk"] and res["requested"] == ["no-risk", "risk"]
    unpaired = lambda s: {k: v for k, v in s.items() if k != "lap_time_ratio_all_laps"}  # noqa: E731
    assert unpaired(res["planners"]["no-risk"]) == unpaired(part["planners"]["no-risk"])
    assert not (out / "gates-1" / "partial.json").exists()
    assert part["planners"]["no-risk"]["lap_time_ratio_all_laps"] == {}  # flown alone: no other planner yet
    assert set(res["planners"]["no-risk"]["lap_time_ratio_all_laps"]) == {"risk"}  # paired once both are in
    assert res["seed"] == suite.course_noise_seed(0, "gates", 1)


@pytest.mark.slow
def test_per_planner_tasks_equal_evaluate_on_the_course(tmp_path):
    """The (course, planner) tasks give what one evaluate of the whole course gives (the former
    one-task-per-course scheme): the same noise seed, the same per-planner summaries."""
    from sim.courses.generate import generate, generate_course, suite_courses, to_toml
    from sim.experiments.evaluate import evaluate

    doc = suite.run_suite("dev", 1, tmp_path / "s", families=["gates"], **FAST)
    [(family, cseed, diff)] = suite_courses("dev", 1, None, ["gates"])
    res = json.loads((tmp_path / "s" / "gates-0" / "results.json").read_text())
    text = to_toml(generate(family, cseed, diff))
    assert (tmp_path / "s" / "gates-0" / "course.toml").read_text() == text
    course = generate_course(family, cseed, diff)
    seed = suite.course_noise_seed(0, family, cseed)
    ref = evaluate(
        course,
        1,
        FAST["planners"],
        seed=seed,
        config=FAST["config"],
        loop=FAST["loop"],
        figures=False,
        out=tmp_path / "ref",
    )
    ref = json.loads((tmp_path / "ref" / "results.json").read_text())
    assert res["seed"] == ref["seed"] == seed and res["run_key"] == ref["run_key"]
    assert list(res["planners"]) == list(ref["planners"]) == ["no-risk", "risk"]
    assert without_timing(res["planners"]) == without_timing(ref["planners"])
    assert doc["courses"][0]["results"]["seed"] == seed


def test_fewer_courses_than_workers_split_a_course_across_them(tmp_path, one_esdf):
    """In lockstep a task is a course's missing planners; with fewer courses to fly than the
    backend's slots a course is cut into several tasks, so every worker gets work (one course
    and two workers flew in one process while the other sat idle); a backend without slots()
    still gets one task per course."""

    class InProcess:
        def __init__(self, slots=None):
            self.tasks = []
            if slots is not None:
                self.slots = lambda: slots

        def imap_unordered(self, fn, tasks, max_retries=2):
            self.tasks += tasks
            return ((i, fn(*t)) for i, t in enumerate(tasks))

    two, old = InProcess(slots=2), InProcess()
    doc = suite.run_suite("dev", 1, tmp_path / "two", families=["corridor"], backend=two, **FAST)
    assert [t[3] for t in two.tasks] == [["no-risk"], ["risk"]] and doc["complete"] is True
    suite.run_suite("dev", 1, tmp_path / "old", families=["corridor"], backend=old, **FAST)
    assert [t[3] for t in old.tasks] == [["no-risk", "risk"]]
    a, b = (json.loads((tmp_path / d / "corridor-0" / "results.json").read_text()) for d in ("two", "old"))
    assert without_timing(a["planners"]) == without_timing(b["planners"])
    with pytest.raises(ValueError, match=r"backend\.slots\(\) must be an integer >= 1, got 0"):
        suite.run_suite("dev", 1, tmp_path / "zero", families=["corridor"], backend=InProcess(slots=0), **FAST)
