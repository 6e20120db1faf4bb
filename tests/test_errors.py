"""Every public exception derives from ``jaxctcr.JaxctcrError`` and still from the builtin it
subclassed before (``except ValueError`` code keeps working); every public warning from
``jaxctcr.JaxctcrWarning``, a ``UserWarning``."""

from __future__ import annotations

import pytest

import jaxctcr
import jaxctcr_rig
from jaxctcr import cli, hw

# name -> the builtin it has always subclassed (Exception: none more specific)
BUILTIN = {
    "UncertifiedError": RuntimeError, "LimitError": ValueError, "ResultFileError": ValueError,
    "PartialFileError": ValueError, "IntervalError": RuntimeError, "WindowError": ValueError,
    "ScheduleError": ValueError, "SnapError": ValueError, "SampledModelUnavailable": NotImplementedError,
    "StabilityMapError": RuntimeError, "SystemFileError": ValueError, "ExpansionTooLarge": ValueError,
    "NeutralSystemError": ValueError, "FilePolicyError": ValueError, "OutputLockedError": ValueError,
    "FeedbackError": ValueError, "MarginError": ValueError, "SimulationInputError": ValueError,
    "IdentificationError": ValueError,
    # the host side of the rig (jaxctcr.hw), the frame format and the rig side (jaxctcr_rig)
    "RigError": Exception, "RigRefused": Exception, "RigAuthError": Exception, "RigUnreachable": Exception,
    "UnstablePairError": Exception, "SystemMismatchError": Exception, "MapFileError": ValueError,
    "ProtocolError": ValueError, "AuditLogError": ValueError, "LogVerifyError": ValueError,
    "CLIError": Exception,
}
WARNINGS = {"SystemFileWarning", "CheckpointWarning", "KeyFileWarning", "IdentificationWarning"}


def _public_classes():
    """Exception and warning classes of the public surface: jaxctcr, jaxctcr.hw, the rig side, the frame
    format's ProtocolError and the command line's CLIError."""
    from jaxctcr.hw import protocol as _protocol

    out = {"ProtocolError": _protocol.ProtocolError, "CLIError": cli.CLIError}
    for mod, names in ((jaxctcr, jaxctcr.__all__), (hw, hw.__all__), (jaxctcr_rig, dir(jaxctcr_rig))):
        for name in names:
            obj = getattr(mod, name)
            if isinstance(obj, type) and issubclass(obj, BaseException):
                out[name] = obj
    return out


def test_every_public_exception_has_the_common_base_and_its_builtin():
    found = _public_classes()
    errors = {k: v for k, v in found.items() if not issubclass(v, Warning) and k != "JaxctcrError"}
    assert set(errors) == set(BUILTIN), set(errors) ^ set(BUILTIN)  # a new one: add it here
    for name, cls in errors.items():
        assert issubclass(cls, jaxctcr.JaxctcrError), name
        assert issubclass(cls, BUILTIN[name]), name
    assert issubclass(jaxctcr.JaxctcrError, Exception) and not issubclass(jaxctcr.JaxctcrError, ValueError)


def test_every_public_warning_has_the_common_base():
    found = _public_classes()
    warns = {k: v for k, v in found.items() if issubclass(v, Warning) and k != "JaxctcrWarning"}
    assert set(warns) == WARNINGS
    for name, cls in warns.items():
        assert issubclass(cls, jaxctcr.JaxctcrWarning) and issubclass(cls, UserWarning), name
    assert not issubclass(jaxctcr.JaxctcrWarning, jaxctcr.JaxctcrError)


def test_a_stability_map_error_is_still_an_internal_error_of_the_cli():
    """It is a JaxctcrError now, but two independent counts disagreeing is a bug (exit 1, traceback)."""
    from jaxctcr._ctcr.regions import StabilityMapError

    assert not cli._user_error(StabilityMapError("counts disagree"))
    assert cli._user_error(jaxctcr.UncertifiedError("x")) and cli._user_error(hw.RigRefused("no"))
    assert cli._user_error(jaxctcr.WindowError("bad")) and not cli._user_error(RuntimeError("bug"))


def test_fix_is_checked_once_with_one_rule():
    """fix= has one check (jaxctcr._core.grid.check_fix) for the CTCR windows and the map grids: the same
    error type and message for a bad index (0, a bool), a non-number, a negative delay."""
    from jaxctcr._ctcr.problem import check_window
    from jaxctcr._core.grid import delay_grid

    for bad in ({0: 0.1}, {True: 0.1}, {1: "x"}, {1: -1.0}):
        errs = []
        for call in (lambda: delay_grid(3, [0.0, 0.1], [0.0, 0.1], fix=bad),
                     lambda: check_window([(0.0, 0.1), (0.0, 0.1)], 3, fix=bad)):
            with pytest.raises(jaxctcr.WindowError) as e:
                call()
            errs.append(str(e.value))
        assert errs[0] == errs[1] and errs[0].startswith("fix: ")
