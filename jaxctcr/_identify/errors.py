"""The identification's exceptions and warnings (the warning of a rig file that is not confident
lives where the rig file is read, :mod:`jaxctcr._examples.identified`, and is re-exported here)."""

from __future__ import annotations

from .._core.errors import JaxctcrError
from .._examples.identified import IdentificationWarning as IdentificationWarning


class IdentificationError(JaxctcrError, ValueError):
    """A recording or geometry file that cannot be identified from (the message names the file and
    what is wrong with it)."""
