"""The package version: one home, read by pyproject.toml (setuptools' dynamic version) and re-exported by the root."""

__version__ = "0.1.0"
