"""Where a campaign's wall time goes, from a ``py-spy`` raw profile (JSON output).

Record a run with py-spy (``pip install py-spy``; not a dependency of the project), e.g. the
lockstep dev suite in this process::

    py-spy record -r 50 -f raw -o prof.txt -- python -m risk_mppi_cli benchmark --suite dev \\
        --families gates,forest,corridor,city --courses-per-family 1 --laps 1 \\
        --planners risk,no-risk,vmax-linear,inflate --workers 1 --out /tmp/prof_dev
    python benchmarks/pyspy_groups.py prof.txt --out docs/results/issue31/profile_lockstep_dev.json

Each sample's stack is put in one group by the first rule it matches (planning, the batch's
simulator steps, plots, result files, start-up imports, other), with planning and the simulator
split further. Samples of a thread waiting for its turn (``Condition.wait``: the lockstep
baton) are counted apart, not as work.
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

GROUPS = (  # (group, a frame the stack holds), first match wins
    ("planning", "_Flight.plan"),
    ("simulator (the batch's control steps)", "_Fleet.step"),
    ("simulator (the batch's control steps)", "QuadrotorBatch.advance"),
    ("plots", "plot_suite"),
    ("result files", "_write_suite"),
    ("start-up imports", "_find_and_load"),
)
PARTS = {  # within a group: (part, a frame the stack holds), first match wins
    "planning": (
        ("MPPI cost calls", "PlanCost.__call__"),
        ("goal fields (cost-to-go builds)", "World.cost_to_go"),
        ("exact check", "SafetyCheck.first_feasible"),
    ),
    "simulator (the batch's control steps)": (("Lee controller", "LeeKernel.commands"),),
}


def summarise(lines) -> dict:
    groups, parts = collections.Counter(), collections.Counter()
    work = waiting = 0
    for line in lines:
        stack, _, n = line.rstrip().rpartition(" ")
        if not stack:
            continue
        n = int(n)
        frames = [f.split(" (")[0] for f in stack.split(";")]
        if frames[-1] == "Condition.wait":
            waiting += n
            continue
        work += n
        held = set(frames)
        group = next((g for g, f in GROUPS if f in held), "other")
        groups[group] += n
        for part, f in PARTS.get(group, ()):
            if f in held:
                parts[f"{group}: {part}"] += n
                break
        else:
            if group in PARTS:
                parts[f"{group}: the rest"] += n
    share = lambda c: {k: round(v / max(work, 1), 4) for k, v in c.most_common()}  # noqa: E731
    return {
        "samples_working": work,
        "samples_waiting_for_the_baton": waiting,
        "groups": share(groups),
        "parts": share(parts),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("profile", help="a py-spy raw profile (-f raw)")
    ap.add_argument("--out", help="write the JSON here (default: print it)")
    ap.add_argument("--command", default="", help="the command that was profiled (kept in the JSON)")
    args = ap.parse_args(argv)
    with open(args.profile) as f:
        doc = {"profile": Path(args.profile).name, "profiled_command": args.command, **summarise(f)}
    if args.out:
        sys.path.insert(0, ".")
        from risk_models.files import write_json_atomic

        write_json_atomic(args.out, doc)
        print(f"wrote {args.out}", file=sys.stderr)
    else:
        import json

        print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
