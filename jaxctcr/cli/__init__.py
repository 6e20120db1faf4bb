"""The ``jaxctcr`` command line: it parses, calls the library and prints. Delays are in seconds
everywhere.

One module per verb family (:mod:`.roots`, :mod:`.map`, :mod:`.curves`, :mod:`.intervals`,
:mod:`.margin`, :mod:`.simulate`, :mod:`.schedule`, :mod:`.identify`, :mod:`.rig`, :mod:`.info`),
each with the ``add_parser``-style function that registers its verb and the function that runs it;
:mod:`.common` holds what they share (limits, the file policy of outputs, JSON printing, grids).
This module builds the parser (:func:`build_parser`) and runs a command (:func:`main`): the error
handling and the exit statuses (0 done; 2 a usage error or bad input, one line; 3 ``--strict``'s
unknown points; 1 an internal error, its traceback in a file; 130 interrupted).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys

from .._core.errors import JaxctcrError
from . import common, curves, identify, info, intervals, map, margin, rig, roots, schedule, simulate
from .common import CLIError as CLIError

#: The verbs' parsers, in the order of ``jaxctcr --help``.
VERBS = (roots._add_roots, map._add_map, curves._add_curves, simulate._add_simulate, schedule._add_schedule,
         rig._add_push, rig._add_rig_status, info._add_info, intervals.add_parser, margin.add_parser,
         identify.add_parser)


def build_parser() -> argparse.ArgumentParser:
    parser = common._Parser(
        prog="jaxctcr",
        description="Stability maps (CTCR), rightmost roots and delay scheduling for multiple-delay "
        "LTI systems. Every delay is in seconds.",
    )
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    for add in VERBS:
        add(sub)
    # a value such as "-1:0.1" or "-0.01" is a (bad) delay, not an option: let it through to the
    # checks that explain what is wrong with it
    negative = re.compile(r"^-\.?\d")
    for p in (parser, *sub.choices.values()):
        p._negative_number_matcher = negative
    # bounds on work (see jaxctcr._core.limits): flag > environment variable > default
    for verb, flags in (("roots", ("points", "memory")), ("map", ("points", "memory")),
                        ("schedule", ("points", "memory")), ("simulate", ("samples", "memory"))):
        p = sub.choices[verb]
        if "points" in flags:
            p.add_argument("--max-points", metavar="N", default=None,
                           help="refuse requests of more delay points (default 1e8; env JAXCTCR_MAX_POINTS)")
        if "samples" in flags:
            p.add_argument("--max-samples", metavar="N", default=None,
                           help="refuse longer simulations: the rig's 1 ms samples, a general system's time steps "
                           "(default 1e8; env JAXCTCR_MAX_SAMPLES)")
        p.add_argument("--max-memory", metavar="SIZE", default=None,
                       help="refuse requests estimated to need more memory, e.g. 8G (default 75%% of the "
                       "machine's; env JAXCTCR_MAX_MEMORY)")
    return parser


#: Exit status of an internal error (a bug): not a usage error (2) nor --strict's unknown points (3).
INTERNAL_ERROR_STATUS = 1


def _one_line(exc) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def _is_package_error(exc) -> bool:
    mod = type(exc).__module__ or ""
    return mod == "jaxctcr" or mod == "jaxctcr_rig" or mod.startswith(("jaxctcr.", "jaxctcr_rig.", "hw.", "hw"))


def _user_error(exc) -> bool:
    """An error the user can act on (bad input, a refused file, a limit): one line, exit 2.

    A :class:`~jaxctcr.StabilityMapError` (two independent counts disagree) is a bug, not the user's:
    it gets the internal-error report although it is a JaxctcrError."""
    regions = sys.modules.get("jaxctcr._ctcr.regions")  # loaded whenever one could have been raised
    if regions is not None and isinstance(exc, regions.StabilityMapError):
        return False
    if isinstance(exc, (CLIError, ValueError, OSError, NotImplementedError, MemoryError)):
        return True
    return isinstance(exc, JaxctcrError) or (_is_package_error(exc) and not isinstance(exc, RuntimeError))


def _write_details(exc, argv) -> str:
    """The traceback of an internal error, in a file of the temp folder; returns its path."""
    import tempfile
    import time
    import traceback

    from .._core.version import __version__

    fd, path = tempfile.mkstemp(prefix="jaxctcr-error-", suffix=".txt")
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(f"jaxctcr {__version__} internal error at {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        fh.write(f"python {sys.version.split()[0]} on {sys.platform}\n")
        fh.write("command: jaxctcr " + " ".join(str(a) for a in argv) + "\n\n")
        fh.write("".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
    return path


def _warning_line(verb):
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"jaxctcr {verb}: warning: {_one_line(message)}", file=sys.stderr if file is None else file)
    return show


def _keep_freed_memory() -> None:
    """As a program (not a call of :func:`main` inside someone's process): glibc's malloc keeps
    freed memory for reuse instead of unmapping every large block (M_MMAP_MAX 0, M_TRIM_THRESHOLD
    1 GiB), so that the grid's many short-lived 10-100 MB arrays reuse pages already faulted in.
    A 10^6-point map spent ~4 s of its ~14 s in page faults on the project's VM (system time
    4.2 -> 2.3 s, wall -0.6 to -1.0 s). And numpy does not ask for transparent huge pages for its
    arrays (its default ``madvise(MADV_HUGEPAGE)`` on arrays of 4 MB and more): where the kernel's
    THP defrag policy is ``madvise`` (the common default), each such first touch waits for a 2 MB
    page to be compacted and zeroed; on the project's VM that made the certificate's gathers 3-10x
    slower (a warm 10^6 grid 6.7 -> 5.4 s); a NUMPY_MADVISE_HUGEPAGE of the user's stands.
    ``JAXCTCR_MALLOC=default`` leaves both alone; a libc without mallopt (not glibc) is left alone
    too."""
    from .._runtime.cache import switched_off

    if switched_off("JAXCTCR_MALLOC", "default") or not sys.platform.startswith("linux"):
        return
    if "NUMPY_MADVISE_HUGEPAGE" not in os.environ:        # (a user's own choice stands)
        core = sys.modules.get("numpy._core.multiarray") or sys.modules.get("numpy.core.multiarray")
        if core is None:
            os.environ["NUMPY_MADVISE_HUGEPAGE"] = "0"     # numpy reads it when imported
        elif hasattr(core, "_set_madvise_hugepage"):
            core._set_madvise_hugepage(False)
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    mallopt(-4, 0)              # M_MMAP_MAX: no mmap'd blocks, freed memory returns to the heap
    mallopt(-1, 1 << 30)        # M_TRIM_THRESHOLD: the heap's top is trimmed beyond 1 GiB free only


#: The exit status when the reader of the output went away (``jaxctcr curves ... | head``): 128 +
#: SIGPIPE, what a shell reports for a program a closed pipe ended.
BROKEN_PIPE_STATUS = 141


def _stdout_reader_gone() -> bool:
    """Whether stdout is a pipe whose reader closed it (a broken pipe elsewhere, e.g. the rig's
    socket, is an error like any other)."""
    import select

    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & select.POLLERR for _, events in poll.poll(0))
    except (AttributeError, OSError, ValueError):
        return False


def _reader_gone(as_program: bool) -> int:
    """Stop quietly when stdout's reader closed the pipe: no traceback, no message (the reader asked
    for no more); the rest of the output goes to the null device, so the interpreter's last flush
    does not fail again."""
    if as_program:
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return BROKEN_PIPE_STATUS


def main(argv=None) -> int:
    import warnings

    as_program = argv is None
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if as_program:
        _keep_freed_memory()
    program_token = common._AS_PROGRAM.set(as_program)
    verb = args.verb
    with warnings.catch_warnings(), contextlib.ExitStack() as stack:
        warnings.showwarning = _warning_line(verb)
        token = common._COMMAND_CONTEXTS.set(stack)
        try:
            status = int(args.func(args) or 0)
            if as_program:
                sys.stdout.flush()              # a closed pipe shows here, not at the interpreter's exit
            return status
        except KeyboardInterrupt as exc:
            hint = getattr(exc, "checkpoint_hint", "")
            print(f"jaxctcr {verb}: interrupted" + (f"; {hint}" if hint else ""), file=sys.stderr)
            return 130
        except Exception as exc:
            if isinstance(exc, BrokenPipeError) and _stdout_reader_gone():
                return _reader_gone(as_program)
            hint = getattr(exc, "checkpoint_hint", "")
            tail = f"; {hint}" if hint else ""
            if isinstance(exc, MemoryError) or "RESOURCE_EXHAUSTED" in str(exc)[:200]:
                print(f"jaxctcr {verb}: error: out of memory ({type(exc).__name__}); the request needs more "
                      "memory than is free: make it smaller, or lower --max-memory (JAXCTCR_MAX_MEMORY) so that "
                      f"the up-front estimate refuses it{tail}", file=sys.stderr)
                return 2
            if _user_error(exc):
                print(f"jaxctcr {verb}: error: {_one_line(exc)}{tail}", file=sys.stderr)
                return int(getattr(exc, "exit_status", 2))
            try:
                where = f"the details (traceback) are in {_write_details(exc, argv)}"
            except Exception as werr:                  # pragma: no cover - a full or read-only temp folder
                where = f"the details could not be written ({_one_line(werr)})"
            print(f"jaxctcr {verb}: internal error ({type(exc).__name__}: {_one_line(exc)[:300]}); this is a "
                  f"bug in jaxctcr, please report it: {where}{tail}", file=sys.stderr)
            return INTERNAL_ERROR_STATUS
        finally:
            common._COMMAND_CONTEXTS.reset(token)
            common._AS_PROGRAM.reset(program_token)

