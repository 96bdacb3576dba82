"""Re-read a suite's results with this version's summaries (JSON output; never a timed test).

    python benchmarks/recompute_suite.py SUITE_JSON [--out OUT] [--aggregate-only]

Recomputes from the laps that ``SUITE_JSON`` (a ``risk-mppi benchmark`` ``suite.json``, also one
of an older version) holds what this version reports (:func:`sim.experiments.suite.reaggregate`):
per course and planner the user outcomes (lap time over all completed laps, laps with a stall,
stalls by reason, the paired lap-time ratio against every other planner), and the aggregate per
planner and per family (the same, with percentile-bootstrap intervals over courses, pooled
latency percentiles, and the secondary clean-lap ratio, which says what it conditions on).
Fields an older file does not record (per-plan stall reasons, per-plan latencies) come out
``null``. Nothing is flown.

``--out``: a ``.json`` path (the document, with the Markdown tables next to it as ``.md``) or a
folder (``suite.json`` and ``suite.md`` in it); both written atomically. ``--aggregate-only``
leaves the courses out of the written document (the tables and the aggregate only). Without
``--out`` only the headline is printed. The input is never overwritten.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from risk_models.files import write_json_atomic, write_text_atomic
from sim.experiments.outdir import read_json_object
from sim.experiments.report import format_markdown
from sim.experiments.suite import reaggregate


def outputs(out: Path) -> tuple[Path, Path]:
    """The JSON and Markdown paths ``--out`` names."""
    if out.suffix == ".json":
        return out, out.with_suffix(".md")
    return out / "suite.json", out / "suite.md"


def recompute(path: Path, aggregate_only: bool = False) -> dict:
    """The recomputed document of the suite in ``path``, with ``recomputed_from`` (the input path)."""
    doc = reaggregate(read_json_object(path))
    doc["recomputed_from"] = str(path)
    if aggregate_only:
        doc = {k: v for k, v in doc.items() if k != "courses"}
    return doc


def headline(doc: dict) -> list[str]:
    """One line per planner: mean lap over all laps, collisions, stalls, laps with a stall, ratios."""
    lines = []
    for n, a in doc["aggregate"]["planners"].items():
        if not a.get("laps_flown"):
            lines.append(f"{n}: no lap")
            continue
        st, spl = a.get("laps_with_stall"), a.get("stalls_per_lap")
        ratios = ", ".join(
            f"/{o} {r['estimate']:.3f}" + ("" if r.get("low") is None else f" [{r['low']:.3f}, {r['high']:.3f}]")
            for o, r in a["lap_time_ratio_all_laps"].items()
            if r.get("estimate") is not None
        )
        lt = a["lap_time_all_laps_s"]
        lines.append(
            f"{n}: mean lap (all laps) {lt['mean']:.2f} s over {lt['n']} laps, collisions {a['collisions']}, "
            f"stalls/lap {'-' if spl is None else format(spl['estimate'], '.3f')}, laps with a stall "
            f"{'-' if st is None else format(100 * st['estimate'], '.1f')} %; ratios {ratios}"
        )
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("suite_json", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="a .json file or a folder")
    ap.add_argument("--aggregate-only", action="store_true", help="leave the courses out of the written document")
    args = ap.parse_args(argv)
    try:
        doc = recompute(args.suite_json, args.aggregate_only)
        if args.out is not None:
            js, md = outputs(args.out)
            if js.resolve() == args.suite_json.resolve():
                raise ValueError(f"--out {args.out} would overwrite the input {args.suite_json}")
            write_json_atomic(js, doc)
            write_text_atomic(md, format_markdown(doc))
    except ValueError as e:
        print(f"recompute_suite: {e}", file=sys.stderr)
        return 2
    print("\n".join(headline(doc)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
