"""Lazy package exports (PEP 562): ``import torch_mppi`` or ``import sim`` loads no submodule, so a
process that needs one light module (a CLI's ``--help``, a pool worker's task wrapper, the
validators) does not pay for torch and MuJoCo. A package's public names, and its submodules as
attributes, load on first access, exactly as eager imports would give them."""

from __future__ import annotations

import importlib
from collections.abc import Callable


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: ``exports`` maps each public name to the
    submodule (relative, ``".planner"``) that defines it; any other attribute that names a
    submodule imports it (``torch_mppi.planner`` after a bare ``import torch_mppi``)."""
    namespace = importlib.import_module(package).__dict__

    def __getattr__(name: str):
        home = exports.get(name)
        if home is not None:
            value = getattr(importlib.import_module(home, package), name)
        elif not name.startswith("__"):
            try:
                value = importlib.import_module(f"{package}.{name}")
            except ModuleNotFoundError as e:
                if e.name != f"{package}.{name}":
                    raise
                raise AttributeError(f"module {package!r} has no attribute {name!r}") from None
        else:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        namespace[name] = value  # cached: the next access is a plain attribute
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *exports})

    return __getattr__, __dir__
