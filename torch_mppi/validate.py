"""Input validation at the public boundary: one small set of checks, one message format.

Every check raises ``ValueError`` with the message ``NAME must be WHAT, got VALUE`` -- also for a
value of the wrong type: at the public boundary a string where a number belongs is bad *input*,
and the CLI reports every ``ValueError`` as such (exit 2), while a ``TypeError`` escaping from
inner code is a bug and is reported as an internal error. Checks return the value in canonical
form (``float``, ``int``, a tuple, a float64 array). Inner code then assumes valid input and stays
branch-free (DESIGN.md, conventions).

This module is the lowest layer of the project, so every package uses it: ``torch_mppi``
imports nothing else of ours, ``sim``, ``risk_models`` and ``train`` import it from here.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "fail",
    "number",
    "integer",
    "boolean",
    "vec3",
    "vector",
    "array",
    "one_of",
    "name_rule",
    "NAME_RE",
    "fmt_point",
    "round_up",
]

#: names that become file names, MuJoCo geom names or table keys (courses, obstacles, vehicles)
NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")


def fail(name: str, what: str, value: Any, exc: type[Exception] = ValueError) -> None:  # noqa: D401
    """Raise ``exc(f"{name} must be {what}, got {value!r}")``."""
    raise exc(f"{name} must be {what}, got {value!r}")


def _is_real(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def number(
    x,
    name: str,
    *,
    positive: bool = False,
    nonneg: bool = False,
    min: float | None = None,
    max: float | None = None,
    finite: bool = True,
) -> float:
    """A real number (not a bool) as ``float``; optionally ``> 0`` (``positive``), ``>= 0``
    (``nonneg``), ``>= min``, ``<= max``. Non-finite values are rejected unless ``finite=False``."""
    if not _is_real(x):
        fail(name, "a number", x)
    v = float(x)
    if finite and not math.isfinite(v):
        fail(name, "finite", x)
    if math.isnan(v):
        fail(name, "a number (not NaN)", x)
    if positive and not v > 0:
        fail(name, "> 0", x)
    if nonneg and not v >= 0:
        fail(name, ">= 0", x)
    if min is not None and v < min:
        fail(name, f">= {min:g}", x)
    if max is not None and v > max:
        fail(name, f"<= {max:g}", x)
    return v


def integer(x, name: str, *, min: int | None = None, max: int | None = None) -> int:
    """An integer (not a bool, not a float) as ``int``, optionally within ``[min, max]``."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, np.integer)):
        fail(name, "an integer", x)
    v = int(x)
    if min is not None and v < min:
        fail(name, f"an integer >= {min}", x)
    if max is not None and v > max:
        fail(name, f"an integer <= {max}", x)
    return v


def boolean(x, name: str) -> bool:
    """``True`` or ``False`` (numpy bools accepted; 0/1 are not)."""
    if not isinstance(x, (bool, np.bool_)):
        fail(name, "true or false", x)
    return bool(x)


def vector(x, name: str, n: int, **bounds) -> tuple[float, ...]:
    """A sequence of ``n`` numbers as a tuple of floats; ``bounds`` as in :func:`number`
    (applied to every entry, the message names the entry)."""
    try:
        items = list(x)
    except TypeError:
        fail(name, f"a sequence of {n} numbers", x)
    if len(items) != n:
        fail(name, f"a sequence of {n} numbers", x)
    return tuple(number(c, f"{name}[{i}]", **bounds) for i, c in enumerate(items))


def vec3(x, name: str, **bounds) -> tuple[float, float, float]:
    """Three numbers as a tuple of floats (see :func:`vector`)."""
    return vector(x, name, 3, **bounds)  # type: ignore[return-value]


def array(x, name: str, shape: Sequence[int | None] | None = None, finite: bool = True) -> np.ndarray:
    """A float64 array (numpy, torch or nested sequences) of ``shape`` (``None`` entries match
    any size), finite unless ``finite=False``."""
    if hasattr(x, "detach"):  # a torch tensor, without importing torch here
        x = x.detach().cpu().numpy()
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        fail(name, "an array of numbers", x)
    if shape is not None and (a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape))):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if finite and not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite, got {a.size - int(np.isfinite(a).sum())} non-finite entries")
    return a


def one_of(x, name: str, choices: Sequence) -> Any:
    """``x`` if it is one of ``choices``."""
    if x not in choices:
        fail(name, "one of " + ", ".join(repr(c) for c in choices), x)
    return x


def name_rule(x, name: str) -> str:
    """A safe identifier (``[A-Za-z_][A-Za-z0-9_.-]*``): no path separators, no ``..``."""
    if not isinstance(x, str):
        fail(name, "a string", x)
    if not NAME_RE.match(x) or ".." in x:
        fail(name, "a name of letters, digits, '_', '.' and '-' (starting with a letter or '_', no '..')", x)
    return x


def fmt_point(t) -> str:
    """A point for messages: ``(x, y, z)`` with 4 significant digits (a tensor or a sequence)."""
    values = t.tolist() if hasattr(t, "tolist") else list(t)
    return "(" + ", ".join(f"{float(v):.4g}" for v in values) + ")"


def round_up(x: float, digits: int = 3) -> float:
    """``x > 0`` rounded up to ``digits`` significant digits (``0.1093 -> 0.11``, ``0.2236 ->
    0.224``): a limit advised in a message (``use resolution >= ...``) that is enough when
    followed literally, as ``:.3g`` alone is not (it may round down)."""
    step = 10.0 ** (math.floor(math.log10(x)) - digits + 1)
    return round(math.ceil(x / step - 1e-9) * step, 12)
