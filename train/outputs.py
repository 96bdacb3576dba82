"""The files of one ``risk-mppi train`` run, written all or nothing.

A run's outputs (:func:`output_paths`: the checkpoints, the metrics JSON, the figure) are written
into a private folder inside ``--out`` (``.train-<pid>.<random>.tmp``) and moved into place
together (:func:`risk_models.files.replace_together`, the metrics JSON last) only when the whole
run -- training, calibration, metrics, every file -- succeeded (:func:`write_run`). A run that
fails or is interrupted anywhere leaves ``--out`` as it was (an earlier run's files too, under
``--force``) and no temporary folder; one killed outright (``kill -9``) leaves its private folder,
removed by the next run into that folder.

Every checkpoint of a run carries ``train_run`` (the run's id, the name of its metrics file and
the command that made it) and the metrics JSON its ``run_id``: the loader refuses a checkpoint
whose metrics file is missing or of another run, with the command that rebuilds it
(:mod:`risk_models.checkpoint`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shlex
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from risk_models.checkpoint import checkpoint_paths
from risk_models.files import pid_alive, replace_together, to_json
from train.tube import TUBE_MODELS

__all__ = [
    "output_paths",
    "check_overwrite",
    "run_id",
    "command",
    "write_run",
    "STAGING",
    "TrainInterrupted",
    "interrupted_message",
]

#: the private folder of a run in ``--out``: ``.train-<pid>.<random>.tmp``
STAGING = (".train-", ".tmp")


def output_paths(out, vehicle: str, tubes: bool = False) -> dict[str, Path]:
    """The files ``train`` writes, all directly inside ``out`` (checked, not assumed). With
    ``tubes`` (data with the per-time label) the learned tube is ``<vehicle>_mlp`` and the
    scalar MLP ``<vehicle>_mlp_scalar``."""
    base = Path(out)
    if base.exists() and not base.is_dir():
        raise ValueError(f"--out {str(base)!r} is not a directory")
    paths = {
        "mlp": base / f"{vehicle}_mlp{'_scalar' if tubes else ''}",
        "vmax_linear": base / f"{vehicle}_vmax_linear",
        "metrics": base / f"{vehicle}_metrics.json",
        "figure": base / f"{vehicle}_dh_vs_vmax.png",
    }
    if tubes:
        paths.update({name: base / f"{vehicle}_{suffix}" for name, suffix in TUBE_MODELS.items()})
    root = base.resolve()
    for p in paths.values():
        if p.resolve().parent != root:
            raise ValueError(f"output {str(p)!r} would not be inside --out {str(base)!r}")
    return paths


def _files(paths: dict) -> list[Path]:
    """Every file of the run, the metrics JSON last (what says the set is complete)."""
    models = [n for n in paths if n not in ("metrics", "figure")]
    return [f for name in models for f in checkpoint_paths(paths[name])] + [paths["figure"], paths["metrics"]]


def check_overwrite(paths: dict, force: bool) -> None:
    """Refuse (ValueError) to replace files of an earlier run without ``force``; the message
    says when they are the leftovers of a run that did not finish (no metrics JSON)."""
    existing = [f.name for f in _files(paths) if f.exists() or f.is_symlink()]
    if existing and not force:
        name = paths["metrics"].name
        unfinished = "" if name in existing else f" (left by a run that did not finish: no {name})"
        raise ValueError(
            f"{paths['metrics'].parent} already holds {', '.join(existing)}{unfinished}; pass --force to "
            f"overwrite (or choose another --out)"
        )


def run_id(metrics: dict) -> str:
    """The id of a run: the SHA-256 of its metrics document (canonical JSON, without
    ``wall_time_s`` and ``run_id``): equal for equal runs, different for any other."""
    body = {k: v for k, v in to_json(metrics).items() if k not in ("wall_time_s", "run_id")}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def command(paths_in: list, out, seed: int, label: str, **options) -> str:
    """The ``risk-mppi train`` command line of a run (what the loader tells a user to rerun):
    the datasets, ``--out``, ``--seed``, ``--label paper`` when not the default and every option
    of ``options`` (``--name value``) that is not ``None``."""
    parts = ["risk-mppi", "train", "--data", *map(str, paths_in), "--out", str(out), "--seed", str(seed)]
    if label != "window_directed":
        parts += ["--label", "paper"]
    for k, v in options.items():
        if v is not None:
            parts += [f"--{k.replace('_', '-')}", str(v)]
    return shlex.join(parts)


class TrainInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) during a ``train`` run; its message says truthfully what was kept."""


def interrupted_message(out) -> str:
    """What a run interrupted before its files were moved into place keeps: nothing (module doc)."""
    return (
        f"interrupted; nothing was written: --out {str(out)!r} is left as it was (an earlier run's files "
        f"too); rerun the same command to train again"
    )


def _remove_stale(out: Path) -> None:
    """The private folders of runs into ``out`` whose process is gone (killed outright)."""
    for d in out.glob(f"{STAGING[0]}*{STAGING[1]}"):
        pid = d.name[len(STAGING[0]) :].split(".", 1)[0]
        if d.is_dir() and pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(d, ignore_errors=True)


def _in_out(filename, tmp: Path, out: Path) -> str:
    """The file of ``out`` that ``filename`` (an error's: a file of the private folder ``tmp``, or
    none) stands for; ``out`` itself when the error names no file."""
    if filename is None:
        return str(out)
    p = Path(os.fsdecode(filename))
    if p == tmp:
        return str(out)
    return str(out / p.name) if p.parent == tmp else str(p)


def write_run(paths: dict, write: Callable[[dict], None]) -> None:
    """Call ``write(staged)`` with ``paths`` moved into a private folder of their ``--out``, then
    move every file it wrote into place together, the metrics JSON last (module doc); on any
    failure (an exception, Ctrl-C) remove the folder and leave ``--out`` as it was."""
    out = paths["metrics"].parent
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"--out {str(out)!r}: cannot create it ({e.strerror or e})") from None
    _remove_stale(out)
    tmp = Path(tempfile.mkdtemp(prefix=f"{STAGING[0]}{os.getpid()}.", suffix=STAGING[1], dir=out))
    try:
        staged = {name: tmp / p.name for name, p in paths.items()}
        write(staged)
        moves = list(zip(_files(staged), _files(paths)))
        missing = [src.name for src, _ in moves if not src.is_file()]
        if missing:  # pragma: no cover - a writer bug
            raise RuntimeError(f"train wrote no {', '.join(missing)}")
        try:
            replace_together(moves)
        except KeyboardInterrupt:  # held back until the set was in place (replace_together)
            if any(src.exists() for src, _ in moves):
                raise
            raise TrainInterrupted(
                f"interrupted once the run was written: its files are all in place in {str(out)!r} "
                f"({paths['metrics'].name} last); nothing to rerun"
            ) from None
    except OSError as e:  # named by the file of --out, never the private folder (removed below)
        if e.errno is None:
            raise
        raise type(e)(e.errno, e.strerror, _in_out(e.filename, tmp, out)) from None
    finally:
        with contextlib.suppress(OSError):
            shutil.rmtree(tmp)
