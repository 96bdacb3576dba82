"""Project metadata stays consistent: one version everywhere, license and citation present."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

from torch_mppi import __version__

ROOT = Path(__file__).resolve().parents[1]


def test_version_is_single_sourced():
    assert re.fullmatch(r"\d+\.\d+\.\d+", __version__)
    cff = (ROOT / "CITATION.cff").read_text()
    assert re.search(rf"^version: {re.escape(__version__)}$", cff, re.M), "CITATION.cff version"
    first = re.search(r"^## \[(\d+\.\d+\.\d+)\]", (ROOT / "CHANGELOG.md").read_text(), re.M)
    assert first and first.group(1) == __version__, "CHANGELOG's newest entry"
    assert 'dynamic = ["version"]' in (ROOT / "pyproject.toml").read_text()


@pytest.mark.slow
def test_cli_prints_the_version():
    r = subprocess.run([sys.executable, "-m", "risk_mppi_cli", "--version"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.strip() == f"risk-mppi {__version__}"


def test_license_and_typing_markers():
    assert "MIT License" in (ROOT / "LICENSE").read_text()
    for pkg in ("torch_mppi", "risk_models", "sim", "train"):
        assert (ROOT / pkg / "py.typed").is_file(), pkg
