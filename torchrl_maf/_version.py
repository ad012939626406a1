"""The package version, in a leaf module: any module may read it without importing the package
root's API (pyproject.toml reads it from here too)."""

__version__ = "0.2.0"
