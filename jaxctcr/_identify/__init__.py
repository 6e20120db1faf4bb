"""Identification of the cart-pendulum rig from its recordings (the CTCR paper's Section I.A):
:func:`identify` -> :class:`IdentificationResult` (``.params``, ``.system()``, ``.to_json()``,
``.plot()``), and :func:`rig_system_from_json` for the rig file it writes."""

from .errors import IdentificationError as IdentificationError
from .errors import IdentificationWarning as IdentificationWarning
from .estimate import Estimate as Estimate
from .pipeline import identify as identify
from .recordings import read_geometry as read_geometry
from .recordings import read_recording as read_recording
from .result import IdentificationResult as IdentificationResult
from .result import rig_system_from_json as rig_system_from_json
