"""Several training files, each flight once: the check :func:`train.risk.concatenate` makes
before it puts the datasets of ``--data`` together (``risk-mppi train``, ``python -m
train.rescale``).

A flight given twice would be trained on twice, and -- the groups of every file being kept apart
-- its copies would land in different parts of the split: the same flights in train, calibration
and test, which inflates the held-out coverage. Refused (``ValueError``, one line naming both
files), cheapest test first:

1. the same file twice (the same path, or two names of one file: a link, ``./a.npz`` and
   ``a.npz``);
2. two files with the same contents (their ``checksum``: the SHA-256 of every array, verified
   when the file was read, :func:`train.shards.content_hash`): a copy;
3. two files imported from one flight log (``import-log``: the same ``file_sha256``, the
   SHA-256 of the log file, in their metadata), whatever their ``--segment`` or ``--stride``:
   their segments cut the same flight, so they overlap;
4. a whole flight (every row of one ``group``) of one file found again in another: two
   collections that share flights (the same ``--seed``: a collection and a larger one, or one
   re-merged under another name), or a dataset together with one built from part of it. Rows
   are compared by their bytes: the commanded trajectory (``coefficients``, or the samples of an
   imported log), the labels and the plan-time inputs.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

__all__ = ["check_distinct", "flight_digests"]

#: the per-row arrays that identify a trajectory (those a dataset has)
IDENTITY = ("coefficients", "commanded_pos", "commanded_vel", "d_hausdorff", "d_window_directed", "plan_inputs")


def _same_file(a, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return Path(os.fspath(a)).resolve() == Path(os.fspath(b)).resolve()


def _log_sha256(data: dict) -> str | None:
    """The SHA-256 of the flight log a dataset was imported from (its metadata's ``file_sha256``,
    :func:`train.logs.import_log`); ``None`` for collected data."""
    meta = data.get("metadata")
    sha = meta.get("file_sha256") if isinstance(meta, dict) else None
    return sha if isinstance(sha, str) and sha else None


def flight_digests(data: dict) -> dict[bytes, int]:
    """``{digest: group}``: one digest per flight (``group``) over the bytes of its rows of
    :data:`IDENTITY`, in their order."""
    group = np.asarray(data["group"])
    M = len(group)
    arrays = [np.ascontiguousarray(data[k]) for k in IDENTITY if k in data and np.shape(data[k])[:1] == (M,)]
    rows = [a.reshape(M, -1).view(np.uint8).reshape(M, -1) if a.size else a.reshape(M, 0) for a in arrays]
    out: dict[bytes, int] = {}
    order = np.argsort(group, kind="stable")
    bounds = np.flatnonzero(np.diff(group[order])) + 1
    for idx in np.split(order, bounds) if M else []:
        h = hashlib.blake2b(digest_size=16)
        for r in rows:
            h.update(np.ascontiguousarray(r[idx]).tobytes())
        out.setdefault(h.digest(), int(group[idx[0]]))
    return out


def _first_equal(values: list) -> tuple[int, int] | None:
    """``(i, j)``, ``i < j``, of the first two equal values that are not ``None`` (in the order of
    ``j``), or ``None``."""
    seen: dict = {}
    for j, v in enumerate(values):
        if v is not None and v in seen:
            return seen[v], j
        if v is not None:
            seen[v] = j
    return None


def check_distinct(datasets: list[dict], paths: list) -> None:
    """Refuse (``ValueError``, one line naming the two files) a file given twice, two copies of
    one file or two files that share a flight (module doc). ``datasets``: the loaded files of
    ``paths``, in order."""
    why = "each of its flights would be trained on twice and land in more than one of train, calibration and test"
    for j in range(len(paths)):
        for i in range(j):
            if os.fspath(paths[i]) == os.fspath(paths[j]):
                raise ValueError(f"--data: {paths[j]} is given twice ({why}); give each file once")
            if _same_file(paths[i], paths[j]):
                raise ValueError(f"--data: {paths[i]} and {paths[j]} are the same file ({why}); give it once")
    sums = [str(d["checksum"]) if "checksum" in d else None for d in datasets]
    logs = [_log_sha256(d) for d in datasets]
    same = (  # (hashes, what two equal ones mean): a byte copy, then two imports of one log
        (sums, "hold the same data (SHA-256 {h}...: a copy; {why}); give one of them"),
        (
            logs,
            "are imported from one flight log (file_sha256 {h}...): their segments cut the same "
            "flight, so {why}; give one of them",
        ),
    )
    for hashes, what in same:
        if pair := _first_equal(hashes):
            i, j = pair
            raise ValueError(f"--data: {paths[i]} and {paths[j]} " + what.format(h=hashes[i][:16], why=why))
    digests = [flight_digests(d) for d in datasets]
    for j in range(len(paths)):
        for i in range(j):
            shared = [digests[i][k] for k in digests[i].keys() & digests[j].keys()]
            if shared:
                groups = ", ".join(str(g) for g in sorted(shared)[:5]) + (", ..." if len(shared) > 5 else "")
                raise ValueError(
                    f"--data: {paths[i]} and {paths[j]} share {len(shared)} of their flights (group {groups} of "
                    f"{paths[i]}; collected with the same seed?): {why}; give each flight once"
                )
