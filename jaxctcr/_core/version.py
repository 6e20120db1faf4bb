"""The package version (one place: the package top, result files and logs read it here)."""

__version__ = "0.1.0"
