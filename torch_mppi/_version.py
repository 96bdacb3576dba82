"""The project's version, single-sourced: pyproject.toml reads it (``[tool.setuptools.dynamic]``),
``risk-mppi --version`` prints it, CITATION.cff and CHANGELOG.md state it (a test checks)."""

__version__ = "0.3.0"
