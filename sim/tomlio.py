"""TOML files and tables: the one reader that every parameter and course loader uses.

* :func:`read_toml` parses a file (``tomllib`` on Python >= 3.11, the ``tomli`` backport on
  3.10) and turns every failure -- missing file, non-UTF-8 bytes, a syntax error -- into a
  ``ValueError`` that starts with the file's path.
* :func:`check_keys` rejects unknown keys and reports missing ones, in one message format:
  ``PATH: 'TABLE.KEY': unknown key (known: ...)`` / ``PATH: 'TABLE.KEY': missing required key``.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

__all__ = ["tomllib", "read_toml", "check_keys", "table"]


def read_toml(path) -> dict:
    """The parsed document of ``path``; ``ValueError`` naming the file on any failure."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, not a TOML file") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot be read ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not UTF-8 text (byte {e.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: malformed TOML ({e})") from None
    except RecursionError:
        raise ValueError(f"{path}: malformed TOML (nested too deeply)") from None


def check_keys(raw: dict, path, table: str, known: Iterable[str], required: Iterable[str] = ()) -> None:
    """``ValueError`` if ``raw`` has keys outside ``known`` or lacks one of ``required``.

    The message names the file and the full key, e.g.
    ``PATH: 'obstacles[0].colour': unknown key (known: center, kind, ...)``; ``table`` is the
    dotted path of ``raw`` inside the document (``""`` or ``"top level"`` for the top level).
    """
    top = table in ("", "top level")
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: '{table}' must be a table, got {type(raw).__name__}")
    known = list(known)
    full = lambda k: k if top else f"{table}.{k}"  # noqa: E731
    unknown = [k for k in raw if k not in known]
    if unknown:
        keys = ", ".join(f"'{full(k)}'" for k in unknown)
        raise ValueError(
            f"{path}: {keys}: unknown key{'s' if len(unknown) > 1 else ''} "
            f"(known{'' if top else ' in ' + repr(table)}: {', '.join(known)})"
        )
    missing = [k for k in required if k not in raw]
    if missing:
        keys = ", ".join(f"'{full(k)}'" for k in missing)
        raise ValueError(f"{path}: {keys}: missing required key{'s' if len(missing) > 1 else ''}")


def table(path, name: str, known: Iterable[str] | None = None, required: Iterable[str] = ()) -> dict:
    """Table ``[name]`` of the file ``path``, with its keys checked (if ``known`` is given)."""
    data = read_toml(path)
    if name not in data or not isinstance(data[name], dict):
        raise ValueError(f"{path}: no table [{name}] (found {sorted(data)})")
    if known is not None:
        check_keys(data[name], path, name, known, required)
    return data[name]
