"""What may be written where: output locks and the replace/overwrite policy of result files.

Policies (the command line applies them to every file it writes: ``map --out/--plot``,
``simulate --out/--plot``):

* **Lock.** Before a result path is opened, ``PATH.lock`` is created next to it and locked
  exclusively (``fcntl.flock``); it holds the writer's pid, host, start time and command. A second
  writer of the same path refuses at once, naming the first. The lock dies with its process (a
  ``kill -9`` leaves no stale lock) and its file is removed on release.
* **Never replaced:** a directory, a read-only file, and a file that is not a jaxctcr result (not
  HDF5 with a ``jaxctcr_version`` attribute: e.g. a system JSON given as ``--out``) or, for a
  figure, not an image.
* **Replaced only with --overwrite:** an existing jaxctcr result (or figure).
* Refused before any computation: a missing folder, a folder that cannot be written, an output
  that is the same file as another of the request's inputs or outputs.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import sys
import tempfile
import threading
import time

from .errors import JaxctcrError

try:
    import fcntl
except ImportError:  # pragma: no cover - not on POSIX: no locking
    fcntl = None


class FilePolicyError(JaxctcrError, ValueError):
    """An output that may not be written (exists, foreign, read-only, a directory, no folder)."""


class OutputLockedError(FilePolicyError):
    """Another process is writing the same result."""


def lock_path(path) -> str:
    return os.fspath(path) + ".lock"


_held: dict = {}
_held_guard = threading.Lock()


def _holder(lock_file: str) -> str:
    fields = {}
    for _ in range(40):                 # the holder writes its pid just after it takes the lock
        try:
            with open(lock_file, "r", encoding="utf-8", errors="replace") as fh:
                text = fh.read(2000).strip()
        except OSError:
            return "a process that could not be identified"
        fields = dict(part.split("=", 1) for part in text.split("\n") if "=" in part)
        if fields.get("pid") and fields.get("command") is not None:
            break
        time.sleep(0.025)
    pid = fields.get("pid")
    if not pid:
        return "another process (it is starting up)"
    desc = f"pid {pid}"
    if fields.get("host") and fields["host"] != socket.gethostname():
        desc += f" on {fields['host']}"
    if fields.get("since"):
        desc += f", since {fields['since']}"
    if fields.get("command"):
        desc += f": {fields['command'][:160]}"
    return desc


def lock_holder(path) -> str | None:
    """Who holds the lock of result ``path`` now (None when nobody does)."""
    if fcntl is None:  # pragma: no cover
        return None
    lf = lock_path(os.path.abspath(os.fspath(path)))
    if os.path.abspath(os.fspath(path)) in _held:
        return f"pid {os.getpid()} (this process)"
    try:
        fd = os.open(lf, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return _holder(lf)
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


@contextlib.contextmanager
def output_lock(path, what: str = "result"):
    """Hold the exclusive lock of result ``path`` (re-entrant within a process)."""
    path = os.path.abspath(os.fspath(path))
    with _held_guard:
        if path in _held:
            _held[path][1] += 1
            reentrant = True
        else:
            reentrant = False
    if reentrant:
        try:
            yield
        finally:
            with _held_guard:
                _held[path][1] -= 1
        return
    lf = lock_path(path)
    fd = _acquire(lf, path, what)
    with _held_guard:
        _held[path] = [fd, 1]
    try:
        yield
    finally:
        with _held_guard:
            _held.pop(path, None)
        with contextlib.suppress(OSError):
            os.unlink(lf)
        os.close(fd)


def _acquire(lf: str, path: str, what: str) -> int:
    if fcntl is None:  # pragma: no cover
        return os.open(os.devnull, os.O_RDONLY)
    for _ in range(50):
        try:
            fd = os.open(lf, os.O_RDWR | os.O_CREAT, 0o644)
        except PermissionError:
            raise FilePolicyError(f"{path}: cannot create the lock file {lf} (permission denied); the "
                                  "folder is not writable: choose another location") from None
        except IsADirectoryError:
            raise FilePolicyError(f"{path}: its lock {lf} is a directory; remove it or choose another "
                                  "path") from None
        except OSError as exc:
            raise FilePolicyError(f"{path}: cannot create the lock file {lf} ({exc.strerror or exc})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputLockedError(
                f"{path} is being written by another jaxctcr process ({_holder(lf)}); wait for it to "
                f"finish or choose another output (lock: {lf})") from None
        except OSError as exc:
            os.close(fd)
            raise FilePolicyError(f"{path}: cannot lock {lf} ({exc.strerror or exc}); this file system "
                                  "may not support locks: choose another location") from None
        # the file may have been removed (and re-created) by its previous holder in between
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(lf))
        except OSError:
            same = False
        if not same:
            os.close(fd)
            continue
        prog = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "python"
        prog = "jaxctcr" if prog in ("cli.py", "jaxctcr", "__main__.py") else prog
        command = " ".join([prog, *sys.argv[1:]])[:500]
        info = (f"pid={os.getpid()}\nhost={socket.gethostname()}\n"
                f"since={time.strftime('%Y-%m-%d %H:%M:%S')}\ncommand={command}\n"
                f"writes={what}\n")
        os.ftruncate(fd, 0)
        os.write(fd, info.encode("utf-8", "replace"))
        return fd
    raise FilePolicyError(f"{path}: could not take the lock {lf} (it keeps being re-created)")


# --------------------------------------------------------------------------------------------
# The replace policy
# --------------------------------------------------------------------------------------------

def jaxctcr_result_kind(path) -> str | None:
    """The ``kind`` of a jaxctcr HDF5 result (or 'result' when it has none), None for anything else."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError:
        return None
    if head != b"\x89HDF\r\n\x1a\n":
        return None
    try:
        import h5py

        with h5py.File(path, "r") as fh:
            attrs = fh.attrs
            if "jaxctcr_version" not in attrs and "sweep_signature" not in attrs:
                return None
            kind = attrs.get("kind", "result")
            return kind.decode() if isinstance(kind, bytes) else str(kind)
    except Exception:
        return None


def _read_only(path) -> bool:
    """No write permission for us, or no write bit at all (also for root, who may write anything)."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return not os.access(path, os.W_OK) or not (mode & 0o222)


def check_folder(path, flag: str) -> str:
    """The absolute folder of ``path``: it must exist and be writable, and path not be a directory."""
    path = os.fspath(path)
    if not path:
        raise FilePolicyError(f"{flag}: an empty path")
    if os.path.isdir(path) or path.endswith(os.sep):
        raise FilePolicyError(f"{flag} {path}: is a directory; give a file name inside it")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise FilePolicyError(f"{flag} {path}: folder {folder} does not exist; create it first")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise FilePolicyError(f"{flag} {path}: folder {folder} is not writable; choose another location")
    return folder


def check_result_target(path, flag: str, overwrite: bool, kind: str | None = None) -> None:
    """Policy for a result file (HDF5): may ``path`` be (re)written?"""
    path = os.fspath(path)
    check_folder(path, flag)
    if not os.path.lexists(path):
        return
    if not os.path.isfile(path):
        raise FilePolicyError(f"{flag} {path}: exists and is not a regular file; it is never replaced")
    found = jaxctcr_result_kind(path)
    if found is None:
        raise FilePolicyError(
            f"{flag} {path}: exists and is not a jaxctcr result file; it is never replaced, even with "
            "--overwrite: choose another name")
    if _read_only(path):
        raise FilePolicyError(f"{flag} {path}: is read-only; a read-only file is never replaced, even with "
                              "--overwrite")
    if not overwrite:
        raise FilePolicyError(
            f"{flag} {path}: a jaxctcr {found} file already exists; pass --overwrite to replace it or "
            "choose another name")


_IMAGE_MAGIC = (b"\x89PNG", b"%PDF", b"%!PS", b"\xc5\xd0\xd3\xc6", b"\xff\xd8\xff", b"II*\x00", b"MM\x00*",
                b"\x1f\x8b")


def _is_image(path) -> bool:
    try:
        with open(path, "rb") as fh:
            head = fh.read(512)
    except OSError:
        return False
    if head.startswith(_IMAGE_MAGIC):
        return True
    if head.startswith(b"RIFF") and head[8:12] == b"WEBP":
        return True
    text = head.lstrip().lower()
    return text.startswith(b"<?xml") and b"<svg" in head.lower() or text.startswith(b"<svg") \
        or text.startswith(b"%% creator: matplotlib")


def supported_plot_formats() -> dict:
    from matplotlib.backend_bases import FigureCanvasBase

    return FigureCanvasBase.get_supported_filetypes()


def check_plot_target(path, flag: str, overwrite: bool) -> str:
    """Policy for a figure: a supported extension, an existing folder, an image to replace only with
    --overwrite. Returns the format (the extension)."""
    path = os.fspath(path)
    check_folder(path, flag)
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    formats = supported_plot_formats()
    if not ext:
        raise FilePolicyError(f"{flag} {path}: give a file name with an extension naming the format "
                              f"(e.g. .png, .pdf, .svg)")
    if ext not in formats:
        raise FilePolicyError(f"{flag} {path}: format '.{ext}' is not supported; use one of "
                              + ", ".join("." + k for k in sorted(formats)))
    if os.path.lexists(path):
        if not os.path.isfile(path):
            raise FilePolicyError(f"{flag} {path}: exists and is not a regular file; it is never replaced")
        if not _is_image(path):
            raise FilePolicyError(f"{flag} {path}: exists and is not an image; it is never replaced, even "
                                  "with --overwrite: choose another name")
        if _read_only(path):
            raise FilePolicyError(f"{flag} {path}: is read-only; a read-only file is never replaced")
        if not overwrite:
            raise FilePolicyError(f"{flag} {path}: the figure already exists; pass --overwrite to replace it")
    return ext


def check_distinct(paths: dict) -> None:
    """Refuse one file named by two of a request's arguments ({flag: path}, None skipped)."""
    seen = {}
    for flag, p in paths.items():
        if not p:
            continue
        key = os.path.realpath(os.fspath(p))
        if key in seen:
            raise FilePolicyError(f"{flag} and {seen[key]} name the same file {p}; give different files")
        seen[key] = flag


def default_file_mode() -> int:
    """0666 less the process umask: the mode open() would give a new file (mkstemp gives 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path):
    """A temporary file name next to ``path`` (same folder, so the rename is atomic); on success
    it gets the umask's mode (mkstemp makes 0600) and is renamed onto ``path``; on failure removed."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def save_figure(fig, path, fmt: str, **kwargs) -> None:
    """fig.savefig to a temporary file next to ``path``, renamed into place on success only."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=fmt, **kwargs)


def remove_stale_temporaries(path) -> list:
    """Remove ``PATH.XXXXXXXX.tmp`` files that a killed writer of ``path`` left (call under its lock)."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    pat = re.compile(re.escape(os.path.basename(path)) + r"\.[a-z0-9_]{8}\.tmp$")
    gone = []
    try:
        names = os.listdir(folder)
    except OSError:
        return gone
    for name in names:
        if pat.fullmatch(name):
            with contextlib.suppress(OSError):
                os.remove(os.path.join(folder, name))
                gone.append(name)
    return gone
