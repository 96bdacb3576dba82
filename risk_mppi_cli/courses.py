"""``risk-mppi courses generate|list|plot``: procedural obstacle courses
(:func:`sim.courses.generate.generate`, :func:`~sim.courses.generate.write_course`)."""

from __future__ import annotations

import errno
import io
import os
from pathlib import Path

from .options import seed

__all__ = ["add_arguments", "run"]


def add_arguments(parser) -> None:
    """Sub-commands ``generate``, ``list`` and ``plot`` of ``risk-mppi courses``."""
    from sim.courses.generate import FAMILIES

    sub = parser.add_subparsers(dest="courses_command", required=True)
    g = sub.add_parser("generate", help="generate one course TOML")
    g.add_argument("--family", required=True, help=f"one of {', '.join(FAMILIES)}")
    g.add_argument("--seed", type=seed, required=True, help="integer >= 0")
    g.add_argument("--difficulty", type=float, default=0.5, help="in [0, 1] (default 0.5)")
    g.add_argument("--out", required=True, help="output course file (must end in .toml; an existing one: --force)")
    g.add_argument("--force", action="store_true", help="replace an existing --out course file")
    sub.add_parser("list", help="families and suite seed ranges")
    p = sub.add_parser("plot", help="draw a course top-down")
    p.add_argument("path", help="course name or .toml path")
    p.add_argument("--out", required=True, help="output image: .png, .pdf or .svg (the suffix picks the format)")


#: the image formats of ``courses plot --out``, picked by its suffix
IMAGE_SUFFIXES = (".png", ".pdf", ".svg")


def _check_suffix(out: str, suffixes: tuple, what: str, case: bool = False) -> str:
    """The suffix of ``--out`` (lower case unless ``case``) if it is one of ``suffixes``;
    ``ValueError`` otherwise (checked before anything is made: the suffix says what the file is).
    A folder at ``out`` is that ``IsADirectoryError`` (what :func:`risk_models.files.atomic_write` says)."""
    if Path(out).is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder (a file path is expected)", out)
    suffix = Path(out).suffix if case else Path(out).suffix.lower()
    if suffix not in suffixes:
        raise ValueError(f"--out must end in {', '.join(suffixes)} ({what}), got {out!r}")
    return suffix


def run(args) -> int:
    """Run the ``courses`` sub-command in ``args``; ValueError (one line) on bad input."""
    from sim.courses.generate import FAMILIES, FAMILY_DESCRIPTIONS, SUITES, check_request, generate, write_course

    cmd = args.courses_command
    if cmd == "generate":
        _check_suffix(args.out, (".toml",), "a course file", case=True)  # the loader reads *.toml
        check_request(args.family, args.seed, args.difficulty)  # bad input first, then the file, then the work
        if os.path.lexists(args.out) and not args.force:  # a course may be hand-edited: never replaced silently
            raise ValueError(f"{args.out} exists; pass --force to replace it, or choose another --out")
        doc = generate(args.family, args.seed, args.difficulty)
        path = write_course(doc, args.out)
        print(
            f"wrote {path}: {doc['name']}, {len(doc['obstacles'])} obstacles, "
            f"{len(doc['laps']['goals'])} goals, {len(doc.get('regions', []))} passages"
        )
        return 0
    if cmd == "list":
        for f in FAMILIES:
            print(f"{f:9s} {FAMILY_DESCRIPTIONS[f]}")
        for s, r in SUITES.items():
            print(f"suite {s}: seeds {r.start}..{r.stop - 1}")
        return 0
    if cmd == "plot":
        from risk_models.files import write_bytes_atomic
        from sim.courses import load, plot_course

        fmt = _check_suffix(args.out, IMAGE_SUFFIXES, "the image format").lstrip(".")
        course = load(args.path)
        ax = plot_course(course)
        buf = io.BytesIO()
        ax.figure.savefig(buf, format=fmt, dpi=120)
        print(f"wrote {write_bytes_atomic(args.out, buf.getvalue())}")
        return 0
    raise ValueError(f"unknown courses command {cmd!r}")
