"""The identification's exceptions and warnings."""

from __future__ import annotations

from .._core.errors import JaxctcrError, JaxctcrWarning


class IdentificationError(JaxctcrError, ValueError):
    """A recording or geometry file that cannot be identified from (the message names the file and
    what is wrong with it)."""


class IdentificationWarning(JaxctcrWarning):
    """An identified parameter that is not confident (its fit did not converge, or its standard
    error is at least its size), or a rig file built from one."""
