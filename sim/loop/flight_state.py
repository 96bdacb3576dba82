"""A closed-loop flight's whole state at a lap boundary: captured, restored, and stored without pickle.

:func:`capture` takes everything the rest of a run depends on from a running flight (the
closed loop calls it through ``run_closed_loop(on_checkpoint=...)`` at the end of every
replanning period in which a lap ended, before ``on_lap``): the simulator
(:meth:`sim.fly.QuadrotorBatch.state_dict`: MuJoCo's integration state, the reference, motors,
controller heading, odometry with its noise generator and pending measurements, wind with its
generators, divergence and contacts), the laps so far (records, metrics, series), the open
executed segment, the plan being flown, the collision log, the latency model, the adaptive
calibration and the loop's counters (clock offset, plan index, warm-start flag). The planner
itself keeps nothing between plans (each plan is seeded by its index), so a planner built again
from the same arguments is all a resumed run needs besides the state.

:func:`restore` puts such a state into a flight built for the same run; the loop then goes on
from there, and the run is bit-identical to one that was never interrupted wherever the run is
reproducible (``ClosedLoopConfig.reproducible``: paused time, or real time with a fixed
``latency_s``). With the measured latency (real time, ``latency_s=None``) the plans' wall times
steer the flight, so a resumed run is a valid continuation of the interrupted one, not a copy of
an uninterrupted one. A restored plan being flown carries no cost breakdown
(:attr:`torch_mppi.planner.PlanResult.cost_terms` raises), the loop never reads it.

Files (:func:`save`, :func:`load`, :func:`read_meta`): one ``.safetensors`` file, written
atomically. Arrays and tensors are its tensors; everything else is one JSON document (its own
uint8 tensor, so the file is one write), where tuples, non-finite floats and dicts with other
keys than strings are tagged (``{"$tuple": [...]}``, ``{"$float": "inf"}``, ``{"$items": [...]}``)
so that every value reads back as it was; the caller's ``meta`` (a run key, say) is in the
header's metadata, readable without loading the rest. Numpy generators are stored by their
``bit_generator.state`` (JSON).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import struct
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from risk_models import files
from torch_mppi.estimator import PlanInputs
from torch_mppi.planner import PlanResult

from .laps import LapMetrics, LapRecord, Segment

__all__ = ["FORMAT", "capture", "restore", "laps_done", "save", "load", "read_meta", "encode", "decode"]

#: the state's format (a state of another format is refused)
FORMAT = "risk-mppi flight state 1"
_DOC = "$state"  # the tensor that holds the JSON document


# ---------------------------------------------------------------------------- capture / restore
def _identity(flight) -> dict:
    """What a state must match to be restored into ``flight``."""
    run = {"course": flight.course.name, "seed": flight.seed, "laps": flight.config.laps}
    return {**run, "bound": flight.has_bound, "adaptive": flight.recal.adaptive is not None}


def _plan(result: PlanResult | None) -> dict | None:
    if result is None:
        return None
    out = {f.name: getattr(result, f.name) for f in fields(result) if not f.name.startswith("_")}
    out["inputs"] = None if result.inputs is None else asdict(result.inputs)
    return out


def _plan_from(state: dict | None) -> PlanResult | None:
    if state is None:
        return None
    s = dict(state)
    s["inputs"] = None if s["inputs"] is None else PlanInputs(**s["inputs"])
    return PlanResult(**s)


def capture(flight) -> dict:
    """The whole state of ``flight`` (a closed loop's flight between two replanning periods) as a
    tree of plain values, numpy arrays and tensors (copies: the flight may go on)."""
    counters = ("offset", "active_t0", "fresh_goal", "plan_index", "flown_steps")
    return {
        "format": FORMAT,
        "identity": _identity(flight),
        "simulator": flight.sim.state_dict(),
        "counters": {k: getattr(flight, k) for k in counters},
        "active": _plan(flight.active),
        "segment": None if flight.segment is None else flight.segment.state_dict(),
        "lap": flight.lap.state_dict(),
        "done": [lap.state_dict() for lap in flight.done],
        "laps": [asdict(m) for m in flight.laps],
        "collisions": flight.collisions.state_dict(),
        "latency": flight.latency.state_dict(),
        "calibration": flight.recal.state_dict(flight.segment),
        "commanded": copy.deepcopy(flight.commanded),
    }


def laps_done(state: dict) -> int:
    """The laps a state has finished (the next one it flies is this number, 0-based)."""
    return len(state["laps"])


def restore(flight, state: dict) -> None:
    """Put ``state`` (:func:`capture`, possibly read back by :func:`load`) into ``flight``, a
    flight just built for the same run; ``ValueError`` if it is of another format or run, or
    does not fit."""
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        got = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"resume must be a flight state of format {FORMAT!r}, got {got!r}")
    mine, theirs = _identity(flight), state.get("identity")
    if mine != theirs:
        raise ValueError(f"the flight state is of another run ({theirs}), this run is {mine}")
    try:
        flight.sim.load_state_dict(state["simulator"])
        for k, v in state["counters"].items():
            setattr(flight, k, v)
        flight.active = _plan_from(state["active"])
        flight.segment = None if state["segment"] is None else Segment.from_state(state["segment"])
        flight.lap = LapRecord.from_state(state["lap"])
        flight.done = [LapRecord.from_state(s) for s in state["done"]]
        flight.laps = [LapMetrics(**copy.deepcopy(m)) for m in state["laps"]]
        flight.collisions.load_state_dict(state["collisions"])
        flight.latency.load_state_dict(state["latency"])
        flight.recal.load_state_dict(state["calibration"], flight.segment)
        flight.commanded = copy.deepcopy(state["commanded"])
    except (KeyError, TypeError, IndexError, AttributeError) as e:
        raise ValueError(f"the flight state does not fit this run ({type(e).__name__}: {e})") from None


# ---------------------------------------------------------------------------- the codec
def encode(x, arrays: dict):
    """``x`` as a JSON value; its numpy arrays and tensors go to ``arrays`` (name -> tensor,
    copies) and are referred to by name (``{"$array": name}``, ``{"$tensor": name}``)."""
    if x is None or isinstance(x, (bool, str)):
        return x
    if isinstance(x, (int, np.integer)) and not isinstance(x, np.bool_):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else {"$float": repr(float(x))}
    if isinstance(x, list):
        return [encode(v, arrays) for v in x]
    if isinstance(x, tuple):
        return {"$tuple": [encode(v, arrays) for v in x]}
    if isinstance(x, dict):
        if all(isinstance(k, str) and not k.startswith("$") for k in x):
            return {k: encode(v, arrays) for k, v in x.items()}
        return {"$items": [[encode(k, arrays), encode(v, arrays)] for k, v in x.items()]}
    if isinstance(x, np.ndarray):
        if x.dtype == object:
            raise TypeError("a flight state holds no object arrays")
        name = f"a{len(arrays)}"
        arrays[name] = torch.from_numpy(np.array(x, copy=True, order="C"))
        return {"$array": name}
    if isinstance(x, torch.Tensor):
        name = f"a{len(arrays)}"
        arrays[name] = x.detach().cpu().clone().contiguous()
        return {"$tensor": name}
    raise TypeError(f"a flight state holds plain values, arrays and tensors, not {type(x).__name__}")


def decode(x, arrays: dict):
    """The value :func:`encode` made ``x`` of (``arrays``: the tensors it referred to)."""
    if isinstance(x, list):
        return [decode(v, arrays) for v in x]
    if not isinstance(x, dict):
        return x
    if len(x) == 1:
        ((tag, v),) = x.items()
        if tag == "$array":
            return arrays[v].numpy()
        if tag == "$tensor":
            return arrays[v]
        if tag == "$tuple":
            return tuple(decode(e, arrays) for e in v)
        if tag == "$float":
            return float(v)
        if tag == "$items":
            return {decode(k, arrays): decode(e, arrays) for k, e in v}
    return {k: decode(v, arrays) for k, v in x.items()}


# ---------------------------------------------------------------------------- files
def save(path, state: dict, meta: dict | None = None) -> Path:
    """``state`` (:func:`capture`) as one ``.safetensors`` file at ``path``, atomically
    (:func:`risk_models.files.write_bytes_atomic`); ``meta`` (JSON values) in its header."""
    arrays: dict = {}
    doc = json.dumps(encode(state, arrays), allow_nan=False, separators=(",", ":")).encode()
    arrays[_DOC] = torch.from_numpy(np.frombuffer(doc, dtype=np.uint8).copy())
    header = {
        "format": FORMAT,
        "meta": json.dumps(files.to_json(meta or {}), allow_nan=False),
        "sha256": _digest(arrays),
    }
    return files.write_bytes_atomic(path, save_tensors(arrays, metadata=header))


def _digest(arrays: dict) -> str:
    """SHA-256 over every tensor (name, dtype, shape, bytes) in name order: a file whose data was
    damaged with its header intact is told apart from the one saved."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        t = arrays[k].contiguous()
        h.update(f"{k}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def _metadata(data: bytes, path) -> dict:
    """The safetensors ``__metadata__`` of a flight-state file's bytes ``data``, its format
    checked and its ``meta`` decoded (``ValueError`` naming ``path``)."""
    try:
        (n,) = struct.unpack("<Q", data[:8])
        head = json.loads(data[8 : 8 + n].decode("utf-8"))["__metadata__"]
        if head["format"] != FORMAT:
            raise ValueError(f"format {head['format']!r}, not {FORMAT!r}")
        return {**head, "meta": json.loads(head["meta"])}
    except (struct.error, UnicodeDecodeError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a flight state ({e})") from None


def read_meta(path) -> dict:
    """The ``meta`` a flight-state file was saved with (reads its header only); ``ValueError``
    naming the file if it is not one, ``OSError`` if it cannot be read."""
    with open(path, "rb") as f:
        start = f.read(8)
        n = struct.unpack("<Q", start)[0] if len(start) == 8 else 0
        return _metadata(start + f.read(min(n, 100_000_000)), path)["meta"]


def load(path) -> tuple[dict, dict]:
    """``(meta, state)`` of a flight-state file (:func:`save`); ``ValueError`` naming the file if
    it is not a complete one."""
    data = Path(path).read_bytes()
    head = _metadata(data, path)
    try:
        arrays = load_tensors(data)
        if head.get("sha256") != _digest(arrays):
            raise ValueError("its data does not match the SHA-256 it was saved with: damaged")
        doc = json.loads(arrays.pop(_DOC).numpy().tobytes().decode("utf-8"))
        return head["meta"], decode(doc, arrays)
    except (SafetensorError, KeyError, UnicodeDecodeError, ValueError, TypeError) as e:
        raise ValueError(f"{path}: not a complete flight state ({e})") from None
