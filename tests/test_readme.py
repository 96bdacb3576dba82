"""The user-facing docs hold what they promise.

* The README stays a README: at most ``MAX_LINES`` lines, with the two commands CI and users call
  (``.ci/run``, the Makefile) exactly as they are.
* Every ``>>>`` example of the README runs (``doctest``), one fenced block at a time, from the
  repository root (the examples load ``checkpoints/`` by relative path).
* Every internal link of README.md, docs/results/README.md and CHANGELOG.md points to a file or
  folder that exists, and a ``#fragment`` to a heading of the file it names (GitHub's anchors).
"""

import doctest
import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
RESULTS = ROOT / "docs" / "results" / "README.md"
LINKED_DOCS = [README, RESULTS, ROOT / "CHANGELOG.md"]
MAX_LINES = 400

# the two commands, character for character (CI runs the second through .ci/run)
COMMANDS = (
    "make demo   # fresh machine: set up .venv (torch==2.13.0 CPU first, then this project) and run the main job",
    "make test   # fresh machine: the same set-up plus the extras the tests use, `ruff check`, then the test suite"
    " (.ci/run calls it)",
)

FENCE = re.compile(r"^(```|~~~)")
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")  # http:, https:, mailto:, ...


def _blocks(text: str) -> tuple[list[str], list[list[str]]]:
    """The lines outside fenced code blocks, and each fenced block's lines."""
    outside, blocks, current = [], [], None
    for line in text.splitlines():
        if FENCE.match(line.strip()):
            if current is None:
                current = []
            else:
                blocks.append(current)
                current = None
            continue
        (outside if current is None else current).append(line)
    assert current is None, "an unclosed code fence"
    return outside, blocks


def _doctest_blocks() -> list[str]:
    _, blocks = _blocks(README.read_text(encoding="utf-8"))
    return ["\n".join(b) + "\n" for b in blocks if any(line.lstrip().startswith(">>> ") for line in b)]


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip())  # a link keeps its text
    return re.sub(r"[^\w\- ]", "", text.lower()).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    outside, _ = _blocks(path.read_text(encoding="utf-8"))
    seen: dict[str, int] = {}
    anchors = set()
    for line in outside:
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        slug = _slug(m.group(1))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        anchors.add(slug if n == 0 else f"{slug}-{n}")
    return anchors


def _links(path: Path) -> list[str]:
    outside, _ = _blocks(path.read_text(encoding="utf-8"))
    text = "\n".join(outside)
    text = re.sub(r"`[^`\n]*`", lambda m: " " * len(m.group(0)), text)  # no links inside inline code
    return [m.group(1) for m in LINK.finditer(text)]


def test_readme_is_short():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_LINES, f"README.md has {n} lines (at most {MAX_LINES}); results go to docs/results/README.md"


def test_the_two_commands_are_there_exactly():
    lines = README.read_text(encoding="utf-8").splitlines()
    for command in COMMANDS:
        assert command in lines, command
    assert "make test" in (ROOT / ".ci" / "run").read_text()


def test_readme_has_doctests():
    examples = [e for block in _doctest_blocks() for e in doctest.DocTestParser().get_examples(block)]
    assert len(examples) >= 10


@pytest.mark.slow
@pytest.mark.parametrize("index", range(len(_doctest_blocks())))
def test_readme_examples_run(index, monkeypatch):
    monkeypatch.chdir(ROOT)
    block = _doctest_blocks()[index]
    name = f"README.md block {index}"
    test = doctest.DocTestParser().get_doctest(block, {"__name__": "README"}, name, str(README), 0)
    report: list[str] = []
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    runner.run(test, out=report.append, clear_globs=True)
    assert runner.tries == len(test.examples) > 0
    assert runner.failures == 0, "".join(report)


def test_the_link_checker_sees_links():
    assert any(link.startswith("docs/results/README.md") for link in _links(README))
    assert _slug("The headline: the `test` suite, issue #28") == "the-headline-the-test-suite-issue-28"
    assert _slug("Tracking error (issue #19's and v0.3's models)") == "tracking-error-issue-19s-and-v03s-models"


@pytest.mark.parametrize("doc", LINKED_DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_internal_links_resolve(doc):
    broken = []
    for link in _links(doc):
        if EXTERNAL.match(link):
            continue
        target, _, fragment = link.partition("#")
        path = (doc.parent / unquote(target)).resolve() if target else doc
        if not path.exists():
            broken.append(f"{link}: no such file")
            continue
        if ROOT not in path.parents and path != ROOT:
            broken.append(f"{link}: outside the repository")
            continue
        if fragment and path.suffix == ".md" and unquote(fragment) not in _anchors(path):
            broken.append(f"{link}: no heading '#{fragment}' in {path.relative_to(ROOT)}")
    assert not broken, f"{doc.relative_to(ROOT)}:\n" + "\n".join(broken)
