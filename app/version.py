"""The lab's version, read once from the installed package's metadata (pyproject.toml)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

__all__ = ["PROJECT_VERSION"]

try:
    PROJECT_VERSION = version("expertpid-lab")
except PackageNotFoundError:  # a source tree that was never installed
    PROJECT_VERSION = "0+unknown"
