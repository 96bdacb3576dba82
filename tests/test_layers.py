"""The layers you can draw (docs/DESIGN.md): read every Python file of the repository (packages,
tests, benchmarks, the CLI) and check that imports form no cycle, that no module reaches for
another's private (``_name``) names, and that the arrows between the packages point one way.

A module's ``if __name__ == "__main__":`` block is its entry point, not the library: it belongs to
the command line (``python -m train.collect`` forwards to :mod:`risk_mppi_cli.collect` there), so
its imports draw no arrow (private names are still refused there)."""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: folders whose files are scripts that import their siblings by bare name (``import planner``)
SCRIPT_DIRS = ("tests", "benchmarks")
#: the library; the CLI (every argparse definition) stands on all of it
LIBRARY = ("torch_mppi", "risk_models", "sim", "train")
PACKAGES = (*LIBRARY, "risk_mppi_cli")
#: package -> the packages of ours it may import (the arrows of docs/DESIGN.md); nothing of the
#: library imports the CLI (but from an entry point: :func:`_entry_point_nodes`)
ALLOWED = {
    "torch_mppi": set(),
    "risk_models": {"torch_mppi"},
    "sim": {"torch_mppi", "risk_models"},
    "train": {"torch_mppi", "risk_models", "sim"},
    "risk_mppi_cli": {"torch_mppi", "risk_models", "sim", "train"},
}


def _files() -> list[Path]:
    skip = {".venv", "build", "dist", "results", "node_modules"}
    return sorted(
        p
        for p in ROOT.rglob("*.py")
        if not any(part in skip or part.startswith(".") for part in p.relative_to(ROOT).parts)
    )


def _name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_main_guard(node: ast.AST) -> bool:
    """``if __name__ == "__main__":`` (either operand order)."""
    if not isinstance(node, ast.If) or not isinstance(node.test, ast.Compare):
        return False
    t = node.test
    if len(t.ops) != 1 or not isinstance(t.ops[0], ast.Eq):
        return False
    sides = [t.left, t.comparators[0]]
    return any(isinstance(a, ast.Name) and a.id == "__name__" for a in sides) and any(
        isinstance(a, ast.Constant) and a.value == "__main__" for a in sides
    )


def _entry_point_nodes(tree: ast.Module) -> set[int]:
    """``id()`` of every node inside a module-level ``if __name__ == "__main__":`` block (its
    ``else`` too): the module run as a script, the CLI layer."""
    return {id(n) for top in tree.body if _is_main_guard(top) for n in ast.walk(top)}


@cache
def _graph():
    """``(modules, edges, private)``: every module of ours, the imports between them (function-local
    ones included; not those of an entry point, :func:`_entry_point_nodes`) and every private name
    taken from another module."""
    files = _files()
    modules = {_name(p): p for p in files}
    edges: dict[str, set[str]] = {m: set() for m in modules}
    private: list[str] = []
    for path in files:
        me = _name(path)
        package = me if path.name == "__init__.py" else me.rpartition(".")[0]
        script_dir = path.parent.name if path.parent.parent == ROOT and path.parent.name in SCRIPT_DIRS else None

        def resolve(name: str, script_dir=script_dir) -> str | None:
            if name in modules:
                return name
            if script_dir and f"{script_dir}.{name}" in modules:
                return f"{script_dir}.{name}"
            return None

        bound: dict[str, str] = {}  # local name -> one of our modules
        tree = ast.parse(path.read_text(encoding="utf-8"))
        entry = _entry_point_nodes(tree)
        for node in ast.walk(tree):
            arrows = edges[me] if id(node) not in entry else set()  # an entry point's imports: no arrow
            if isinstance(node, ast.Import):
                for a in node.names:
                    target = resolve(a.name)
                    if target:
                        arrows.add(target)
                        bound[a.asname or a.name] = target
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - node.level + 1]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                src = resolve(source)
                for a in node.names:
                    sub = resolve(f"{source}.{a.name}")
                    if sub:
                        arrows.add(sub)
                        bound[a.asname or a.name] = sub
                    elif src:
                        arrows.add(src)
                    if src and a.name.startswith("_") and not a.name.startswith("__") and src != me:
                        private.append(f"{path.relative_to(ROOT)}:{node.lineno}: from {source} import {a.name}")
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
                and isinstance(node.value, ast.Name)
                and bound.get(node.value.id, me) != me
            ):
                private.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value.id}.{node.attr}")
        edges[me].discard(me)
    return modules, edges, private


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in edges:
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(edges.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def _module_edges():
    """The import graph without package ``__init__`` re-exports (a package importing its own
    submodules is not a cycle of the modules)."""
    modules, edges, _ = _graph()
    inits = {m for m, p in modules.items() if p.name == "__init__.py"}
    return {m: {t for t in ts if t not in inits or not m.startswith(t + ".")} for m, ts in edges.items()}


def test_the_reader_sees_every_file():
    modules, edges, _ = _graph()
    assert {"torch_mppi.planner", "train.collect", "benchmarks.planner", "tests.test_layers", "risk_mppi_cli"} <= set(
        modules
    )
    assert "benchmarks.planner_quality" in edges["benchmarks.planner"]  # a sibling script import is resolved
    assert "train.shards" in edges["train.collect"]  # function-local and module-level imports both count
    assert "risk_mppi_cli.collect" not in edges["train.collect"]  # its `python -m` shim: the CLI layer
    assert "train.collect" in edges["risk_mppi_cli.collect"]


def test_an_entry_point_block_is_told_apart():
    tree = ast.parse(
        "import a\n"
        "def f():\n    import b\n"
        "if __name__ == '__main__':\n    import c\n    if x:\n        from d import e\n"
        "else:\n    import g\n"
        "if '__main__' == __name__:\n    import h\n"
        "if __name__ != '__main__':\n    import i\n"
    )
    entry = _entry_point_nodes(tree)
    imported = lambda n: [a.name for a in n.names] if isinstance(n, ast.Import) else [n.module]  # noqa: E731
    names = {
        x for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)) and id(n) in entry for x in imported(n)
    }
    assert names == {"c", "d", "g", "h"}


def test_the_library_runs_the_command_line_only_from_entry_points():
    """The ``python -m`` shims of the library (``train.collect``, ``train.risk``, ``train.logs``,
    ``train.rescale``, ``sim.experiments.render``, ``risk_models.checkpoint``) forward to the CLI
    package, from their ``__main__`` block only; no library module defines argparse options."""
    modules, _, _ = _graph()
    shims, argparse_users = set(), []
    for m, path in modules.items():
        if m.split(".")[0] not in LIBRARY:
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        entry = _entry_point_nodes(tree)
        for n in ast.walk(tree):
            if isinstance(n, (ast.Import, ast.ImportFrom)):
                names = [n.module or ""] if isinstance(n, ast.ImportFrom) else [a.name for a in n.names]
                if any(x.split(".")[0] == "risk_mppi_cli" for x in names):
                    assert id(n) in entry, f"{m}:{n.lineno} imports the CLI outside its entry point"
                    shims.add(m)
                if "argparse" in names:
                    argparse_users.append(m)
    assert argparse_users == []
    assert {
        "train.collect",
        "train.risk",
        "train.logs",
        "train.rescale",
        "sim.experiments.render",
        "risk_models.checkpoint",
    } <= shims


def test_no_import_cycle_anywhere():
    edges = {m: {t for t in ts if not m.startswith(t + ".")} for m, ts in _module_edges().items()}
    assert _cycles(edges) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_private_name_crosses_a_module():
    _, _, private = _graph()
    assert private == []


@pytest.mark.parametrize("package", PACKAGES)
def test_the_arrows_point_one_way(package):
    bad = []
    for m, targets in _module_edges().items():
        if m.split(".")[0] != package:
            continue
        for t in targets:
            top = t.split(".")[0]
            if top != package and top not in ALLOWED[package]:
                bad.append(f"{m} -> {t}")
    assert bad == []


#: the layers inside :mod:`sim`, bottom up: the simulator (every other module of ``sim``), the
#: closed loop, the experiments. A module imports its own layer or those below; ``train`` stands on
#: the loop, never on the experiments.
SIM_LAYERS = ("sim", "sim.loop", "sim.experiments")


def _sim_layer(module: str) -> int | None:
    if module.split(".")[0] == "train":
        return 1  # train stands where the loop does
    if module.split(".")[0] != "sim":
        return None
    return max(i for i, p in enumerate(SIM_LAYERS) if module == p or module.startswith(p + "."))


def _is_deprecated_alias(path: Path) -> bool:
    """A former module path kept until 0.5 (it warns on import and re-exports or becomes its new
    home): it points at the layer its names moved to, whatever its own name says."""
    return "will be removed in 0.5" in path.read_text(encoding="utf-8") and "DeprecationWarning" in path.read_text(
        encoding="utf-8"
    )


def test_the_sim_layers_point_down():
    modules, _, _ = _graph()
    edges = _module_edges()
    bad = []
    for m, targets in edges.items():
        mine = _sim_layer(m)
        if mine is None or _is_deprecated_alias(modules[m]):
            continue
        for t in targets:
            theirs = _sim_layer(t) if t.split(".")[0] == "sim" else None
            if theirs is not None and theirs > mine:
                bad.append(f"{m} -> {t}")
    assert bad == []


def test_the_sim_layers_are_told_apart():
    assert [_sim_layer(m) for m in ("sim.fly", "sim.courses.generate", "sim.loop.laps", "sim.experiments.view")] == [
        0,
        0,
        1,
        2,
    ]
    assert _sim_layer("train.closed_loop") == 1 and _sim_layer("torch_mppi.planner") is None
    # the loop layer is real: train flies through it, the experiments stand on it
    edges = _module_edges()
    assert "sim.loop.closed_loop" in edges["train.closed_loop"]
    assert "sim.loop.closed_loop" in edges["sim.experiments.evaluate"]


#: the sizes issue #29 set for the packages: a class a reader takes in, a function that fits a screen
MAX_CLASS_LINES, MAX_FUNCTION_LINES = 300, 80


def _oversized(tree: ast.AST, where: str) -> list[str]:
    """``where:name (n lines)`` for every class over :data:`MAX_CLASS_LINES` and function (method,
    nested function) over :data:`MAX_FUNCTION_LINES` in ``tree``, counted from the ``def`` /
    ``class`` line to the last, the docstring included."""
    out = []
    for node in ast.walk(tree):
        n = (node.end_lineno - node.lineno + 1) if hasattr(node, "end_lineno") else 0
        if isinstance(node, ast.ClassDef) and n > MAX_CLASS_LINES:
            out.append(f"{where}:{node.name} (class, {n} lines)")
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and n > MAX_FUNCTION_LINES:
            out.append(f"{where}:{node.name} (function, {n} lines)")
    return out


def test_no_class_over_300_lines_and_no_function_over_80_in_the_packages():
    files = [p for p in _files() if p.relative_to(ROOT).parts[0] in PACKAGES]
    assert len(files) > 100  # the reader sees the packages
    big = [b for p in files for b in _oversized(ast.parse(p.read_text()), str(p.relative_to(ROOT)))]
    assert not big, big


def test_the_size_check_finds_a_long_function_and_a_long_class():
    body = "".join(f"    x{i} = {i}\n" for i in range(80))
    tree = ast.parse(f"def f():\n{body}\nclass C:\n" + "".join(f"    y{i} = {i}\n" for i in range(300)))
    assert _oversized(tree, "m") == ["m:f (function, 81 lines)", "m:C (class, 301 lines)"]
    assert _oversized(ast.parse("def g():\n" + body[: body.index("x79")]), "m") == []
