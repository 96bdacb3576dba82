"""The former module paths (``sim.evaluate``, ``sim.backends``, ``sim.closed_loop``,
``sim.plots``, ``sim.stats``, ``sim.suite``) are deprecated aliases of :mod:`sim.experiments`,
removed in 0.5: importing one warns naming its replacement, every name it exports is the object of
its home module (``sim.evaluate.run_key``, a thin wrapper that warns, aside), there is one
``make_planner``, and the project's own code, tests and benchmarks import none of them (this file
is the one place that does)."""

import ast
import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

import sim.experiments.evaluate
import sim.experiments.outdir
import sim.experiments.plots
import sim.experiments.report
import sim.experiments.suite
import sim.loop.backends
import sim.loop.closed_loop
import sim.loop.planners
import sim.loop.stats
from sim.courses import load
from sim.experiments.spec import RunSpec

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sim", "train", "risk_models", "torch_mppi")
HERE = Path(__file__).resolve()

#: each alias: its home modules and the names each gives it (together, the alias's ``__all__``)
HOMES = {
    "sim.evaluate": {
        "sim.experiments.evaluate": ("evaluate", "EvaluationInterrupted", "region_speeds"),
        "sim.loop.planners": (
            "PLANNERS",
            "DEFAULT_CHECKPOINTS",
            "THRUST_AUTHORITY",
            "make_planner",
            "vehicle_planner_config",
            "PLANNER_PRESETS",
            "DEFAULT_PRESET",
            "planner_preset",
            "top_speed_bound",
        ),
        "sim.experiments.outdir": ("save_series", "series_arrays", "check_output_dir", "run_key"),
        "sim.loop.backends": ("fan_out",),
        "sim.experiments.report": ("format_table", "without_timing"),
    },
    "sim.backends": {"sim.loop.backends": tuple(sim.loop.backends.__all__)},
    "sim.closed_loop": {
        "sim.loop.closed_loop": (
            "ClosedLoopConfig",
            "LapMetrics",
            "ClosedLoopResult",
            "run_closed_loop",
            "lap_progress",
            "latency_stats",
            "REPLAN_FROM",
            "CALIBRATIONS",
        )
    },
    "sim.plots": {"sim.experiments.plots": tuple(sim.experiments.plots.__all__)},
    "sim.stats": {"sim.loop.stats": tuple(sim.loop.stats.__all__)},
    "sim.suite": {
        "sim.experiments.suite": (
            "SUITE_SCHEMA",
            "run_suite",
            "course_dir_name",
            "course_noise_seed",
            "scaled_noise",
            "write_vehicle_toml",
            "unplannable_goal",
        ),
        "sim.loop.stats": ("BASELINE", "aggregate"),
        "sim.experiments.report": ("format_markdown",),
        "sim.experiments.plots": ("plot_suite",),
    },
}
#: the loop's modules under their former paths: each alias is its home module itself (in sys.modules)
MOVED = {
    f"sim.experiments.{m}": f"sim.loop.{m}"
    for m in (
        "closed_loop",
        "laps",
        "latency",
        "collisions",
        "recalibration",
        "backends",
        "reasons",
        "planners",
        "stats",
    )
}
ALIASES = (*HOMES, *MOVED)
#: the documented wrappers: (alias, name) -> keeps a former signature and warns when called
WRAPPERS = {("sim.evaluate", "run_key")}


def fresh_import(name: str):
    """Import alias ``name`` afresh (dropped from ``sys.modules`` first, so its body runs again):
    the module and the warnings its import raised."""
    sys.modules.pop(name, None)
    with pytest.warns(DeprecationWarning) as record:
        module = importlib.import_module(name)
    return module, record


@pytest.mark.parametrize("alias", tuple(HOMES))
def test_importing_an_alias_warns_naming_its_replacement(alias):
    _, record = fresh_import(alias)
    ours = [w for w in record if issubclass(w.category, DeprecationWarning) and str(w.message).startswith(alias)]
    assert len(ours) == 1, [str(w.message) for w in record]
    message = str(ours[0].message)
    assert message.startswith(f"{alias} is deprecated and will be removed in 0.5; import from sim.")
    for home in HOMES[alias]:
        assert re.search(rf"\b{re.escape(home)}\b", message), (home, message)


def test_the_warning_points_at_the_importing_line():
    # stacklevel=2: the warning is the importer's (Python's default filters show it in __main__)
    sys.modules.pop("sim.stats", None)
    with pytest.warns(DeprecationWarning, match=r"^sim\.stats is deprecated") as record:
        import sim.stats
    assert sim.stats.aggregate is sim.loop.stats.aggregate
    assert {Path(w.filename).resolve() for w in record if str(w.message).startswith("sim.stats")} == {HERE}


@pytest.mark.parametrize("alias", tuple(HOMES))
def test_every_name_of_an_alias_is_its_home_modules_object(alias):
    module, _ = fresh_import(alias)
    homes = HOMES[alias]
    names = [n for ns in homes.values() for n in ns]
    assert sorted(module.__all__) == sorted(names) and len(set(names)) == len(names)
    for home, ns in homes.items():
        real = importlib.import_module(home)
        for n in ns:
            assert n in real.__all__, (home, n)
            if (alias, n) in WRAPPERS:
                assert getattr(module, n) is not getattr(real, n)
            else:
                assert getattr(module, n) is getattr(real, n), (alias, n, home)


def test_the_star_aliases_export_their_homes_all():
    for alias, home in (("sim.backends", "sim.loop"), ("sim.plots", "sim.experiments"), ("sim.stats", "sim.loop")):
        module, _ = fresh_import(alias)
        assert module.__all__ == importlib.import_module(alias.replace("sim", home, 1)).__all__


@pytest.mark.parametrize("alias", tuple(MOVED))
def test_a_moved_module_warns_and_is_its_new_home(alias):
    home = importlib.import_module(MOVED[alias])
    sys.modules.pop(alias, None)
    with pytest.warns(
        DeprecationWarning,
        match=rf"^{re.escape(alias)} is deprecated and will be removed in 0.5; import {re.escape(MOVED[alias])}$",
    ):
        module = importlib.import_module(alias)
    # the module itself, not a copy of its names: patching either path patches what the loop calls
    assert module is home and sys.modules[alias] is home
    assert getattr(sim.experiments, alias.rpartition(".")[2]) is home


def test_one_make_planner():
    module, _ = fresh_import("sim.evaluate")
    assert module.make_planner is sim.loop.planners.make_planner
    assert module.evaluate is sim.experiments.evaluate.evaluate
    assert module.THRUST_AUTHORITY == sim.loop.planners.THRUST_AUTHORITY == 0.8


def test_the_former_run_key_is_a_wrapper_that_warns():
    module, _ = fresh_import("sim.evaluate")
    course = load(ROOT / "tests" / "data" / "small_loop.toml")
    with pytest.warns(DeprecationWarning, match=r"sim\.experiments\.outdir\.run_key\(.*RunSpec\.build"):
        key = module.run_key(course, 3, 2, 0.5)
    assert key == sim.experiments.outdir.run_key(RunSpec.build(course, 2, 0.5, seed=3))


# --- nobody imports an alias ------------------------------------------------------------------


def _module_name(path: Path) -> str:
    """The dotted module name of ``path`` under the repository root (``sim/x/__init__.py`` ->
    ``sim.x``)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def alias_imports(source: str, module: str, is_package: bool = False) -> list[tuple[int, str]]:
    """``(line, alias)``, sorted, for every import of an alias module in ``source`` (the code of module
    ``module``): ``import sim.evaluate``, ``from sim import stats``, ``from sim.suite import x``,
    a relative ``from . import plots`` in ``sim``, and a string naming one
    (``importlib.import_module("sim.backends")``, ``["-m", "sim.backends"]``, a monkeypatch
    target ``"sim.evaluate.evaluate"``)."""
    package = module if is_package else module.rpartition(".")[0]
    found = []

    def check(line: int, name: str) -> None:
        for alias in ALIASES:
            if name == alias or name.startswith(alias + "."):
                found.append((line, alias))

    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for a in node.names:
                check(node.lineno, a.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: against the package, up one level per extra dot
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - (node.level - 1)])
                mod = f"{base}.{node.module}" if node.module else base
            else:
                mod = node.module or ""
            check(node.lineno, mod)
            for a in node.names:
                check(node.lineno, f"{mod}.{a.name}")
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if re.fullmatch(r"[A-Za-z_][\w.]*", node.value):
                check(node.lineno, node.value)
    return sorted(set(found))


def test_the_scan_finds_every_form_of_import():
    src = "\n".join(
        [
            "import sim.evaluate",
            "import sim.stats as s",
            "from sim import plots, fly",
            "from sim.suite import run_suite",
            "from . import closed_loop",
            "importlib.import_module('sim.backends')",
            "monkeypatch.setattr('sim.evaluate.evaluate', f)",
            "import sim.experiments.evaluate",
            "from sim.experiments import stats",
            "from . import evaluate",
            "x = 'written by sim.suite'",
        ]
    )
    assert alias_imports(src, "sim.fly") == [
        (1, "sim.evaluate"),
        (2, "sim.stats"),
        (3, "sim.plots"),
        (4, "sim.suite"),
        (5, "sim.closed_loop"),
        (6, "sim.backends"),
        (7, "sim.evaluate"),
        (9, "sim.experiments.stats"),  # a moved module under its former path
        (10, "sim.evaluate"),
    ]
    # relative imports resolve against the importing module's package
    assert alias_imports("from .. import suite\nfrom . import suite", "sim.experiments.x") == [(1, "sim.suite")]
    assert alias_imports("from . import stats", "sim", is_package=True) == [(1, "sim.stats")]
    assert alias_imports("from .experiments import report", "sim.stats") == []
    assert alias_imports("from .experiments import stats", "sim.stats") == [(1, "sim.experiments.stats")]


def _first_party_files() -> list[Path]:
    files = []
    for folder in ("tests", "benchmarks", "risk_mppi_cli", *PACKAGES):
        files += sorted((ROOT / folder).rglob("*.py"))
    return [f for f in files if f.resolve() != HERE]


def test_no_first_party_file_imports_an_alias():
    offenders = []
    for path in _first_party_files():
        name = _module_name(path)
        for line, alias in alias_imports(path.read_text(), name, path.name == "__init__.py"):
            offenders.append(f"{path.relative_to(ROOT)}:{line}: {alias}")
    assert not offenders, "import the sim.experiments or sim.loop module instead:\n" + "\n".join(offenders)


def test_no_document_runs_an_alias():
    # `python -m sim.backends` is `python -m sim.loop.backends` (the CHANGELOG is history)
    docs = [ROOT / "Makefile", ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    pattern = re.compile(r"-m\s+(" + "|".join(re.escape(a) for a in ALIASES) + r")\b(?!\.)")
    offenders = [
        f"{d.relative_to(ROOT)}: {m.group(0)}" for d in docs if d.exists() for m in pattern.finditer(d.read_text())
    ]
    assert not offenders


@pytest.mark.slow
def test_the_library_imports_without_an_alias():
    # what the CLI and the experiments load pulls in no alias (and so raises no deprecation warning)
    code = (
        "import sys, warnings\n"
        "warnings.filterwarnings('error', message=r'sim\\.\\w+ is deprecated', category=DeprecationWarning)\n"
        "import risk_mppi_cli, sim, sim.experiments.evaluate, sim.experiments.suite, sim.experiments.plots\n"
        "import sim.experiments.render, train.collect, train.closed_loop, train.risk, train.logs\n"
        f"print(sorted(m for m in sys.modules if m in {list(ALIASES)!r}))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
