"""sim.loop.backends: the local pool and a real local Ray instance behind one interface -- same results,
a task whose worker dies is retried with the same result, bad addresses fail in one line.

Ray costs several seconds to start: one module-scoped instance (2 CPUs) serves the Ray tests. The
worker processes import this file to run its tasks, so it imports nothing heavy at module level."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sim.loop import backends  # light: no torch (the pool and Ray workers import this file)

# every test here starts worker processes or a Ray instance (seconds each)
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def seeded(seed: int, n: int) -> list:
    """A deterministic task: its result depends only on its arguments."""
    import numpy as np

    return np.random.default_rng(seed).standard_normal(n).round(12).tolist()


def die_once(marker: str, seed: int, n: int) -> list:
    """Kill this worker process the first time (no marker file yet), succeed the second time."""
    if not os.path.exists(marker):
        Path(marker).write_text("died once")
        os._exit(1)
    return seeded(seed, n)


def fails(x):
    raise ValueError(f"bad task {x}")


def allocator_tuned(_) -> bool:
    """Whether this worker runs with torch_mppi.tune_allocator in effect."""
    from torch_mppi import allocator

    return allocator.tuned()


def test_local_backend_in_process_pool_and_retry(tmp_path):
    tasks = [(s, 3) for s in range(4)]
    expected = {i: seeded(*t) for i, t in enumerate(tasks)}
    with backends.make_backend(1) as here:
        assert isinstance(here, backends.LocalBackend) and isinstance(here, backends.Backend)
        assert "in this process" in here.describe() and here.slots() == 1
        assert list(here.imap_unordered(seeded, tasks)) == list(expected.items())  # in order
        closure = lambda k: k + len(tasks)  # in-process: closures are fine
        assert dict(here.imap_unordered(closure, [(1,)])) == {0: 5}
    with backends.LocalBackend(2) as pool:
        assert "2 worker process(es)" in pool.describe() and pool.slots() == 2
        marker = tmp_path / "died"
        got = dict(pool.imap_unordered(die_once, [(str(marker), *t) for t in tasks], max_retries=1))
        assert marker.exists() and got == expected  # the pool broke once, all tasks reran alike
        with pytest.raises(ValueError, match="bad task 7"):  # fn's own error: not retried, same type
            list(pool.imap_unordered(fails, [(7,)]))
        assert dict(pool.imap_unordered(seeded, tasks[:2])) == {0: expected[0], 1: expected[1]}  # usable after
        (tmp_path / "died").unlink()
        with pytest.raises(RuntimeError, match="max_retries 0"):
            list(pool.imap_unordered(die_once, [(str(marker), 0, 3)], max_retries=0))
    with pytest.raises(ValueError, match="workers must be"):
        backends.make_backend(0)
    with pytest.raises(ValueError, match="max_retries must be"):
        backends.LocalBackend(1).imap_unordered(seeded, tasks, max_retries=-1)


def test_pool_workers_take_the_parents_allocator_setting(monkeypatch):
    """The allocator setting is an opt-in of the process that runs the experiment (the CLI, a
    benchmark); the worker processes it starts take the same setting, and none without it."""
    from torch_mppi import allocator

    monkeypatch.setattr(allocator, "_done", None)
    with backends.LocalBackend(2) as pool:
        assert set(dict(pool.imap_unordered(allocator_tuned, [(0,), (1,)])).values()) == {False}
    if not allocator.tune_allocator():
        pytest.skip("no glibc mallopt here")
    with backends.LocalBackend(2) as pool:
        assert set(dict(pool.imap_unordered(allocator_tuned, [(0,), (1,)])).values()) == {True}


def test_evaluate_refuses_a_backend_without_slots_before_any_folder(tmp_path):
    """A backend written before ``slots()`` joined the contract: one TypeError naming it."""
    from sim.courses import load
    from sim.experiments.evaluate import evaluate

    class Old:
        def imap_unordered(self, fn, tasks, *, max_retries=2):
            return iter(())

    course = load(ROOT / "tests" / "data" / "small_loop.toml")
    with pytest.raises(TypeError, match=r"backend must be None or a Backend \(imap_unordered and slots\), got 'Old'"):
        evaluate(course, out=tmp_path / "x", backend=Old(), planners=("no-risk",), laps=1, figures=False)
    assert not (tmp_path / "x").exists()


@pytest.mark.ray
def test_ray_bad_input_is_one_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the extra were not installed
    with pytest.raises(ValueError, match=r"pip install 'risk-mppi\[ray\]'"):
        backends.make_backend(ray="auto")
    monkeypatch.undo()
    import ray

    assert not ray.is_initialized()  # (this test runs before the Ray fixture): every address is tried for real
    for address, what in (
        ("127.0.0.1:1", "cannot reach"),
        ("ray://127.0.0.1:1", "cannot reach"),
        ("no-such-host.invalid:6379", "cannot reach"),
        ("nonsense", "must be"),
    ):
        with pytest.raises(ValueError, match=f"--ray {address}: {what}|--ray must be"):
            backends.RayBackend(address)
    assert not ray.is_initialized()
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "train.collect",
            "--out",
            "x.npz",
            "--trajectories",
            "2",
            "--seed",
            "0",
            "--ray",
            "127.0.0.1:1",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "risk-mppi collect: error: --ray 127.0.0.1:1: cannot reach the Ray cluster (Connection refused)"
    ], r.stderr


@pytest.fixture(scope="module")
def ray_instance():
    ray = pytest.importorskip("ray")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # Ray workers cannot import this test file
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.mark.ray
def test_ray_backend_results_retry_and_errors(ray_instance, tmp_path):
    tasks = [(s, 3) for s in range(4)]
    expected = {i: seeded(*t) for i, t in enumerate(tasks)}
    with backends.make_backend(workers=5, ray="auto") as b:  # joins the running instance
        assert isinstance(b, backends.RayBackend) and isinstance(b, backends.Backend)
        assert "2 CPUs" in b.describe()
        marker = tmp_path / "died"
        got = dict(b.imap_unordered(die_once, [(str(marker), *tasks[0])], max_retries=1))
        assert marker.exists() and got == {0: expected[0]}  # its worker died once; Ray reran it
        assert dict(b.imap_unordered(seeded, tasks)) == expected
        with pytest.raises(ValueError, match="bad task 3"):
            list(b.imap_unordered(fails, [(3,)]))
    assert ray_instance.is_initialized()  # not ours to shut down


def without_timing(doc):
    from sim.experiments.report import without_timing

    return without_timing(doc)


def _sha(path):
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def die_once_then(marker: str, fn, *args):
    """``fn(*args)``, after killing this worker once (the fault a retry must absorb)."""
    if not os.path.exists(marker):
        Path(marker).write_text("died once")
        os._exit(1)
    return fn(*args)


#: the collection both Ray collect tests compare with
COLLECT_KW = dict(trajectories=4, seed=5, shard_size=2, progress=False)


@pytest.fixture(scope="module")
def local_collection(tmp_path_factory):
    """``train.collect.collect`` of :data:`COLLECT_KW` in this process (its shards kept beside)."""
    import train.collect as tc

    return tc.collect(tmp_path_factory.mktemp("local") / "local.npz", workers=1, **COLLECT_KW)


@pytest.mark.ray
def test_collect_on_ray_is_byte_identical(ray_instance, local_collection, tmp_path):
    import train.collect as tc

    with backends.RayBackend("auto") as b:
        remote = tc.collect(tmp_path / "ray.npz", backend=b, **COLLECT_KW)
    meta = [tc.load_dataset(p)["metadata"] for p in (local_collection, remote)]
    if meta[0]["code_fingerprint"] == meta[1]["code_fingerprint"]:  # (others may edit the code meanwhile)
        assert _sha(local_collection) == _sha(remote)
    shard = tmp_path / "ray.npz.shards" / "shard_00001.npz"
    assert _sha(shard) == _sha(local_collection.parent / "local.npz.shards" / "shard_00001.npz")


@pytest.mark.ray
def test_a_shard_task_on_a_worker_that_dies_once_is_rerun_to_the_same_bytes(ray_instance, local_collection, tmp_path):
    import numpy as np

    import train.collect as tc
    from sim.sensors import OdometryNoise

    shard = local_collection.parent / "local.npz.shards" / "shard_00001.npz"
    with np.load(shard, allow_pickle=False) as z:
        config_hash, before = str(z["config_hash"]), {k: z[k] for k in z.files}
    job = (5, 1, 2, 2, "crazyflie2", OdometryNoise(), config_hash, 1)
    with backends.RayBackend("auto") as b:
        [(_, again)] = list(
            b.imap_unordered(die_once_then, [(str(tmp_path / "died"), tc.shard_arrays, *job)], max_retries=1)
        )
    assert (tmp_path / "died").exists() and again.keys() == before.keys()
    assert all(np.array_equal(again[k], before[k]) for k in before)


@pytest.mark.ray
def test_evaluate_on_ray_equals_local_except_timing(ray_instance, tmp_path):
    import json

    from sim.courses import load
    from sim.experiments.evaluate import evaluate
    from sim.loop.closed_loop import ClosedLoopConfig
    from torch_mppi.planner import PlannerConfig

    course = load(ROOT / "tests" / "data" / "small_loop.toml")
    kw = dict(
        laps=1,
        planners=("no-risk", "risk", "inflate"),
        seed=2,
        config=PlannerConfig.paper(n_iter=5),
        loop=ClosedLoopConfig(lap_timeout=2.0),
        figures=False,
    )
    evaluate(course, out=tmp_path / "local", workers=1, **kw)
    with backends.RayBackend("auto") as b:
        assert b.slots() == 2  # the fixture's CPUs
        sent, imap = [], b.imap_unordered
        b.imap_unordered = lambda fn, tasks, **k: (sent.append([t[1] for t in tasks]), imap(fn, tasks, **k))[1]
        evaluate(course, out=tmp_path / "ray", backend=b, **kw)
    # each Ray task is a lockstep group: 3 planners on 2 CPUs in 2 tasks
    assert sent == [[["no-risk", "risk"], ["inflate"]]]
    docs = [json.loads((tmp_path / d / "results.json").read_text()) for d in ("local", "ray")]
    assert docs[0]["complete"] and list(docs[0]["planners"]) == ["no-risk", "risk", "inflate"]
    assert docs[0]["planners"]["risk"]["plans"] > 0
    assert without_timing(docs[0]) == without_timing(docs[1])
    for n in ("no-risk", "risk", "inflate"):
        assert _sha(tmp_path / "local" / f"series_{n}.npz") == _sha(tmp_path / "ray" / f"series_{n}.npz")
    # a restarted driver resumes from the files on disk: drop one planner's series, only it is flown again
    kept = _sha(tmp_path / "ray" / "series_no-risk.npz")
    (tmp_path / "ray" / "series_risk.npz").unlink()
    runs = []
    with backends.RayBackend("auto") as b:
        evaluate(course, out=tmp_path / "ray", backend=b, on_run=lambda n, r: runs.append(n), **kw)
    assert runs == ["risk"] and _sha(tmp_path / "ray" / "series_no-risk.npz") == kept
    assert without_timing(json.loads((tmp_path / "ray" / "results.json").read_text())) == without_timing(docs[0])
    assert _sha(tmp_path / "local" / "series_risk.npz") == _sha(tmp_path / "ray" / "series_risk.npz")


@pytest.mark.ray
def test_suite_on_ray_fans_out_course_planner_runs_equal_to_local(ray_instance, tmp_path):
    import json

    import sim.experiments.suite as suite
    from sim.loop.closed_loop import ClosedLoopConfig
    from torch_mppi.planner import PlannerConfig

    kw = dict(
        planners=["no-risk", "risk"],
        laps=1,
        config=PlannerConfig.paper(n_iter=5),
        loop=ClosedLoopConfig(lap_timeout=1.5),
        figures=False,
        families=["gates"],
    )
    suite.run_suite("dev", 1, tmp_path / "local", **kw)
    with backends.RayBackend("auto") as b:
        doc = suite.run_suite("dev", 1, tmp_path / "ray", backend=b, **kw)
    assert doc["complete"]
    docs = [json.loads((tmp_path / d / "gates-0" / "results.json").read_text()) for d in ("local", "ray")]
    assert list(docs[1]["planners"]) == ["no-risk", "risk"] and without_timing(docs[0]) == without_timing(docs[1])
    for n in ("no-risk", "risk"):
        assert _sha(tmp_path / "local" / "gates-0" / f"series_{n}.npz") == _sha(
            tmp_path / "ray" / "gates-0" / f"series_{n}.npz"
        )
