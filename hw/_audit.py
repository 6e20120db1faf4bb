"""The rig's audit log: JSON lines, each chained to the previous line and authenticated with the key.

Layout beside ``FILE`` (the ``--log`` path):

* ``FILE``: the live segment, one JSON object per line, opened with ``O_APPEND``. Every record holds
  ``prev`` (the sha256 of the previous line's bytes, across files; ``""`` at the very start), ``n``
  (its index in this rig run) and, last, ``mac``: HMAC-SHA256 with the rig's key of the line's bytes
  without the ``,"mac":"..."`` member. The first record of every segment is a ``segment`` event.
* ``FILE.1``, ``FILE.2``, ...: older segments. When ``FILE`` reaches ``max_bytes`` it is renamed to
  ``FILE.<its segment number>`` and a new ``FILE`` begins whose first record chains to the old file's
  last line; only the newest ``keep`` old segments are kept (the disk use is bounded by
  ``(keep + 1) * max_bytes`` plus one record).
* ``FILE.head``: the head record, rewritten (atomically, by rename) after every batch of writes: the
  segment number, the number of lines and bytes of that segment, the sha256 of its last line, all
  under the key's HMAC. A cut of the tail, an edit of the last record or a removed segment no longer
  matches the head; without the key nobody can forge a record or a head.
* ``FILE.lock``: ``flock``-ed while a rig writes the log, so a second rig on the same log refuses to
  start (naming the process that holds it).

Recovery at start-up: a torn last line (a crash in the middle of a write) is cut off and recorded in a
``recover`` event with its length, hash and first bytes; complete, authentic records written after the
last head update (a crash between the two writes) are adopted and recorded; anything else that fails
verification stops the rig: the log is evidence and is never rewritten.

Writing happens on a background thread fed by a bounded queue, never on the real-time loop.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import os
import queue
import re
import socket
import threading
import time

try:  # POSIX
    import fcntl
except ImportError:  # pragma: no cover - Windows: no lock
    fcntl = None

from jaxctcr._core.errors import JaxctcrError

HEAD_SUFFIX = ".head"
LOCK_SUFFIX = ".lock"
DEFAULT_MAX_BYTES = 16 << 20
DEFAULT_KEEP = 8

_MAC_OPEN = b',"mac":"'
_MAC_TAIL = len(_MAC_OPEN) + 64 + len(b'"}\n')  # bytes of the mac member, the closing brace, LF
_HEXB = frozenset(b"0123456789abcdef")


class AuditLogError(JaxctcrError, ValueError):
    """The audit log cannot be used: held by another rig, unwritable, or failing verification."""


class LogVerifyError(AuditLogError):
    """:func:`verify_log` found a cut, edited, reordered, forged or missing record.

    ``file`` and ``line`` (1-based, in that file) name the first bad record where there is one."""

    def __init__(self, message: str, file: str | None = None, line: int | None = None):
        super().__init__(message)
        self.file, self.line = file, line


def _sha(line: bytes) -> str:
    return hashlib.sha256(line).hexdigest()


def _mac(key: bytes, data: bytes) -> str:
    return hmac.new(key, data, hashlib.sha256).hexdigest()


def encode_record(rec: dict, key: bytes | None) -> bytes:
    """One log line (LF included); with a key the ``mac`` member is appended last."""
    body = json.dumps(rec, sort_keys=True, ensure_ascii=True, default=str).encode("ascii")
    if key is None:
        return body + b"\n"
    return body[:-1] + _MAC_OPEN + _mac(key, body).encode("ascii") + b'"}\n'


def _split_mac(line: bytes):
    """(signed bytes, mac hex bytes) of a line that ends with a mac member, else None."""
    if len(line) < _MAC_TAIL + 2 or not line.endswith(b'"}\n'):
        return None
    if line[-_MAC_TAIL:-_MAC_TAIL + len(_MAC_OPEN)] != _MAC_OPEN:
        return None
    mac = line[-67:-3]
    if not set(mac) <= _HEXB:
        return None
    return line[:-_MAC_TAIL] + b"}", mac


#: the largest log file read whole (a rig segment is at most max_bytes plus one record)
MAX_READ = 1 << 31


def _lines(path: str) -> list[bytes]:
    """The lines of a file, LF kept (a last line without LF is returned as is: torn)."""
    from jaxctcr._maps.h5read import read_bounded

    def refuse(message):
        return LogVerifyError(message, path)

    size = os.path.getsize(path)
    if size > MAX_READ:
        raise LogVerifyError(f"{path}: {size} bytes, more than any rig log segment ({MAX_READ}); it is not a rig "
                             "audit log (or give a smaller --log-max-bytes)", path)
    data = read_bounded(path, MAX_READ, "log segment", refuse)      # a regular file, never read past MAX_READ
    out = data.split(b"\n")
    tail = out.pop()
    lines = [x + b"\n" for x in out]
    if tail:
        lines.append(tail)
    return lines


def head_path(path) -> str:
    return os.fspath(path) + HEAD_SUFFIX


def lock_path(path) -> str:
    return os.fspath(path) + LOCK_SUFFIX


def _archives(path: str) -> dict[int, str]:
    """{segment number: file} of the old segments ``FILE.<n>`` beside ``path``."""
    folder = os.path.dirname(os.path.abspath(path))
    base = os.path.basename(path)
    pat = re.compile(re.escape(base) + r"\.([0-9]{1,9})$")
    out = {}
    try:
        names = os.listdir(folder)
    except OSError:
        return out
    for name in names:
        m = pat.match(name)
        if m:
            out[int(m.group(1))] = os.path.join(os.path.dirname(path), name)
    return out


def read_head(path, key: bytes | None = None) -> dict | None:
    """The head record beside the log ``path`` (None when there is none); checks its MAC with a key."""
    from jaxctcr._maps.h5read import read_bounded

    hp = head_path(path)
    if not os.path.lexists(hp):
        return None

    def refuse(message):
        return LogVerifyError(f"the head record: {message}", hp)

    raw = read_bounded(hp, 1 << 16, "head record", refuse)
    line = raw if raw.endswith(b"\n") else raw + b"\n"
    try:
        head = json.loads(line)
    except ValueError:
        raise LogVerifyError(f"{hp}: the head record is not JSON: it was damaged or replaced", hp) from None
    if not isinstance(head, dict) or head.get("kind") != "head":
        raise LogVerifyError(f"{hp}: not a head record", hp)
    for k in ("segment", "n", "size"):
        if type(head.get(k)) is not int or head[k] < 0:
            raise LogVerifyError(f"{hp}: the head record's {k!r} is not a count", hp)
    if key is not None:
        sm = _split_mac(line)
        if sm is None or not hmac.compare_digest(_mac(key, sm[0]).encode("ascii"), sm[1]):
            raise LogVerifyError(
                f"{hp}: the head record fails its HMAC check: it was forged or altered, or the log was "
                "written with another key", hp)
    return head


def _describe(rec) -> str:
    if isinstance(rec, dict):
        what = rec.get("event") or rec.get("kind")
        n = rec.get("n")
        return f" ({what}, n={n})" if what is not None else ""
    return ""


def _chain_files(path, head, archives, live_lines):
    """The log's files in chain order: the old segments (every one the rotation keeps must be
    there, numbered without gaps, below the live file's) and the live file. Returns (the live
    segment's number, [(segment, file)])."""
    live_seg = None
    if live_lines:
        try:
            first = json.loads(live_lines[0])
        except ValueError:
            first = None
        if isinstance(first, dict) and first.get("event") == "segment" and type(first.get("segment")) is int:
            live_seg = first["segment"]
        elif not archives:
            live_seg = 1
    if live_seg is None:
        if head is not None and not live_lines and head["segment"] in archives and head["segment"] == max(archives):
            live_seg = head["segment"] + 1  # a rotation was interrupted before the new file got a line
        elif archives:
            live_seg = max(archives) + 1
        else:
            live_seg = 1
    old = sorted(n for n in archives if n < live_seg)
    if any(n >= live_seg for n in archives):
        bad = min(n for n in archives if n >= live_seg)
        raise LogVerifyError(f"{archives[bad]}: an old segment numbered {bad} beside a live log at segment "
                             f"{live_seg}: the files were shuffled or replaced", archives[bad])
    if old:
        want = list(range(old[0], live_seg))
        gap = sorted(set(want) - set(old))
        if gap:
            miss = f"{path}.{gap[0]}"
            raise LogVerifyError(f"{miss}: this segment of the log is missing (between {path}.{old[0]} and "
                                 f"the live file): it was deleted or moved", miss)
        if head is not None and type(head.get("keep")) is int:
            expect = max(1, live_seg - head["keep"])
            if old[0] > expect:
                miss = f"{path}.{old[0] - 1}"
                raise LogVerifyError(f"{miss}: this segment of the log is missing (the rig keeps {head['keep']} "
                                     "old segments): it was deleted or moved", miss)
    elif live_seg > 1 and head is not None and type(head.get("keep")) is int and head["keep"] > 0:
        miss = f"{path}.{live_seg - 1}"
        raise LogVerifyError(f"{miss}: this segment of the log is missing (the rig keeps {head['keep']} old "
                             "segments): it was deleted or moved", miss)
    files = [(n, archives[n]) for n in old] + [(live_seg, path)]
    return live_seg, files


def _walk_chain(path, files, live_lines, head, key, notes):
    """Every record of every file in chain order: ends of line, JSON objects, MACs (with ``key``),
    segment records, the hash chain, and the record the head seals. Returns (sha256 of the last
    line, records, whether records carry MACs, (file index, line) of the sealed record or None,
    {segment: lines}, {segment: number of lines})."""
    prev = None
    count = 0
    macs = False  # seen a record with a mac
    sealed_at = None  # (file index, line) of the head's last line
    lines_of = {}
    pos = {}  # segment -> number of lines
    for fi, (seg, fp) in enumerate(files):
        if fp == path:
            lines = live_lines
        else:
            try:
                lines = _lines(fp)
            except OSError as exc:
                raise LogVerifyError(f"{fp}: cannot read ({exc.strerror})", fp) from None
        lines_of[seg] = lines
        pos[seg] = len(lines)
        for i, line in enumerate(lines, 1):
            where = f"{fp}: line {i}"
            if not line.endswith(b"\n"):
                if fp == path and i == len(lines):
                    raise LogVerifyError(
                        f"{where}: the last line is torn ({len(line)} bytes without an end of line): a crash "
                        "while writing; the rig cuts and records it at its next start", fp, i)
                raise LogVerifyError(f"{where}: line without an end of line", fp, i)
            try:
                rec = json.loads(line)
            except ValueError:
                raise LogVerifyError(f"{where}: not a JSON record: the line was damaged or inserted", fp, i) from None
            if not isinstance(rec, dict):
                raise LogVerifyError(f"{where}: not a JSON object: the line was damaged or inserted", fp, i)
            sm = _split_mac(line)
            if sm is not None:
                macs = True
                if key is not None and not hmac.compare_digest(_mac(key, sm[0]).encode("ascii"), sm[1]):
                    raise LogVerifyError(
                        f"{where}{_describe(rec)}: the record fails its HMAC check: it was edited or forged "
                        "(or the log was written with another key)", fp, i)
            elif macs:
                raise LogVerifyError(f"{where}{_describe(rec)}: the record carries no MAC where every record "
                                     "must: it was inserted or edited", fp, i)
            if i == 1 and fi > 0:
                if rec.get("event") != "segment" or rec.get("segment") != seg:
                    raise LogVerifyError(f"{where}: the segment does not begin with its segment record "
                                         f"(segment {seg}): the files were replaced or reordered", fp, i)
            if prev is None:
                p = rec.get("prev")
                if p not in ("", None) and not (rec.get("event") == "segment" and type(rec.get("segment")) is int
                                                  and rec["segment"] > 1):
                    raise LogVerifyError(f"{where}: line 1 chains to a missing predecessor; the log was truncated "
                                         "at its start", fp, i)
                if rec.get("event") == "segment" and type(rec.get("segment")) is int and rec["segment"] > 1:
                    notes.append(f"the chain starts at segment {rec['segment']} ({fp}); older segments were "
                                 "removed by the rotation policy")
            elif rec.get("prev") != prev:
                if i == 1:
                    raise LogVerifyError(f"{where}: the first line does not chain to the last line of the previous "
                                         "segment; that segment was cut or edited, or the files reordered", fp, i)
                raise LogVerifyError(f"{where}{_describe(rec)}: line {i} does not chain to line {i - 1}; the log was "
                                     "altered (a record edited, removed, inserted or moved)", fp, i)
            prev = _sha(line)
            count += 1
            if head is not None and seg == head["segment"] and i == head["n"]:
                sealed_at = (fi, i)
                if prev != head.get("last"):
                    raise LogVerifyError(
                        f"{where}{_describe(rec)}: the record differs from the one the head record {head_path(path)} "
                        "sealed: it was edited (or the log replaced)", fp, i)
    return prev, count, macs, sealed_at, lines_of, pos


def _check_head(path, head, files, count, macs, sealed_at, lines_of, pos, key, notes, recover):
    """The head record against the walked chain: the tail must reach the sealed record, whose file
    part must have the sealed size. Returns (records sealed, records after the seal)."""
    unsealed = 0
    if head is None:
        if macs:
            raise LogVerifyError(
                f"{head_path(path)}: the head record is missing, so a cut of the log's tail cannot be ruled out "
                "(it was deleted, or the log was copied without it)", head_path(path))
        notes.append("no head record (a log of an older rig): the tail is not sealed; a cut at the end "
                     "cannot be detected")
        sealed = count
    else:
        segs = [s for s, _ in files]
        if head["segment"] not in segs:
            raise LogVerifyError(f"{head_path(path)}: the head record seals segment {head['segment']}, which is "
                                 "not among the log files: files were removed or replaced", head_path(path))
        if head["n"] == 0:
            sealed_at = (segs.index(head["segment"]), 0)
        if sealed_at is None:
            have = pos[head["segment"]]
            fp = dict(files)[head["segment"]]
            raise LogVerifyError(
                f"{fp}: the log ends at line {have} but its head record says it had {head['n']} lines: the tail "
                f"(line {have + 1} on) was cut", fp, have + 1)
        fi, i = sealed_at
        size = sum(len(x) for x in lines_of[head["segment"]][:i])
        if size != head["size"]:
            fp = files[fi][1]
            raise LogVerifyError(f"{fp}: line {i}: the sealed part of the file has {size} bytes, the head record "
                                 f"says {head['size']}: the file was altered", fp, i)
        after = sum(pos[s] for s, _ in files[fi + 1:]) + (pos[files[fi][0]] - i)
        unsealed = after
        sealed = count - after
        if after:
            if key is None:
                notes.append(f"{after} record(s) after the head record, not authenticated without the key")
            elif not recover:
                notes.append(f"{after} record(s) written after the last head update (the rig is running, "
                             "or it stopped without sealing them)")
    return sealed, unsealed


def check_log(path: str | os.PathLike, key: bytes | None = None, *, _recover: bool = False) -> dict:
    """Verify the log ``path`` with its old segments and its head record; the report as a dict.

    Raises :class:`LogVerifyError` naming the first bad record (file and line) on a cut, edited,
    reordered, forged or missing record. With ``key`` every record's and the head's HMAC is checked;
    without it only the hash chain and the head's (unauthenticated) numbers are.

    The report: ``records``, ``files`` (in chain order), ``segment`` (the live segment),
    ``sealed`` (lines covered by the head), ``unsealed`` (authentic records written after the last
    head update), ``authenticated`` (MACs checked), ``notes``, and the state needed to continue the
    chain: ``last`` (sha256 of the last line), ``lines`` and ``size`` of the live file.
    """
    path = os.fspath(path)
    head = read_head(path, key)
    archives = _archives(path)
    live_exists = os.path.exists(path)
    notes: list[str] = []
    if os.path.isdir(path):
        raise LogVerifyError(f"{path} is a directory, not an audit log", path)
    if not live_exists and not archives and head is None:
        raise LogVerifyError(f"{path}: no such log file", path)

    live_lines = _lines(path) if live_exists else []
    live_seg, files = _chain_files(path, head, archives, live_lines)
    prev, count, macs, sealed_at, lines_of, pos = _walk_chain(path, files, live_lines, head, key, notes)
    sealed, unsealed = _check_head(path, head, files, count, macs, sealed_at, lines_of, pos, key, notes, _recover)
    return dict(
        records=count, files=[fp for _, fp in files], segment=live_seg, sealed=sealed, unsealed=unsealed,
        authenticated=key is not None and macs, notes=notes, last=prev or "",
        lines=len(live_lines), size=sum(len(x) for x in live_lines), head=head, legacy=not macs and count > 0,
    )


def verify_log(path: str | os.PathLike, key: bytes | str | os.PathLike | None = None) -> int:
    """Number of records of the log ``path`` (all its segments); raises :class:`LogVerifyError` (a
    ValueError) naming the first bad record on a cut, edited, reordered or forged log.

    ``key`` (raw bytes or the key file) checks every record's HMAC and the head record's; without it
    only the hash chain and the head's numbers are checked (so an edit by someone who recomputed the
    chain and the head goes unnoticed)."""
    if key is not None and not isinstance(key, (bytes, bytearray)):
        from jaxctcr.hw.protocol import load_key

        key = load_key(key)
    return check_log(path, None if key is None else bytes(key))["records"]


def read_log(path: str | os.PathLike) -> list[dict]:
    """The records of the live log file (a torn last line is skipped)."""
    out = []
    with open(path, "rb") as fh:
        for line in fh:
            if line.strip() and line.endswith(b"\n"):
                out.append(json.loads(line))
    return out


def _lock_holder(lp: str) -> str:
    try:
        with open(lp, "rb") as fh:
            info = json.loads(fh.read(4096) or b"{}")
    except (OSError, ValueError):
        return "another process"
    if not isinstance(info, dict):
        return "another process"
    since = info.get("since")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(since)) if isinstance(since, (int, float)) else "?"
    return f"pid {info.get('pid')} on {info.get('host')}, since {when}"


class AuditLog:
    """The rig's audit log; ``record(kind, **fields)`` never blocks the caller for long.

    Arguments:
        path: the log file (``None``: keep no file, tests only).
        key: the rig's key; records and the head record are authenticated with it.
        max_bytes: rotate the live file when it reaches this size.
        keep: old segments kept after a rotation (older ones are deleted).
        owner: an id written into the lock file (the rig's boot id).

    Raises :class:`AuditLogError` when another rig holds the log, the file cannot be written, or the
    existing log fails verification (other than a torn last line, which is recovered).
    """

    def __init__(self, path, key: bytes | None = None, *, max_bytes: int = DEFAULT_MAX_BYTES,
                 keep: int = DEFAULT_KEEP, owner: str | None = None):
        if type(max_bytes) is not int or max_bytes < 4096:
            raise ValueError(f"audit log max_bytes must be an integer >= 4096; got {max_bytes!r}")
        if type(keep) is not int or not 0 <= keep <= 100000:
            raise ValueError(f"audit log keep must be an integer in [0, 100000]; got {keep!r}")
        self.path = os.fspath(path) if path is not None else None
        self._key = None if key is None else bytes(key)
        self.max_bytes, self.keep = max_bytes, keep
        self.owner = owner
        self.dropped = 0
        self.recovered: list[dict] = []
        self._q: queue.Queue = queue.Queue(maxsize=20000)
        self._n = 0
        self._prev = ""
        self._fd = None
        self._lockfd = None
        self._segment = 1
        self._lines = 0
        self._size = 0
        self._dirty = False
        self._closed = False
        if self.path is not None:
            self._take_lock()
            try:
                self._open()
            except BaseException:
                self._release_lock()
                raise
        self._thread = threading.Thread(target=self._run, name="rig-audit", daemon=True)
        self._thread.start()
        for note in self.recovered:
            self.record("event", event="recover", **note)

    # -- opening --------------------------------------------------------------------------------
    def _take_lock(self):
        lp = lock_path(self.path)
        folder = os.path.dirname(os.path.abspath(self.path))
        if os.path.isdir(self.path):
            raise AuditLogError(f"the audit log {self.path} is a directory; give a file path with --log")
        if not os.path.isdir(folder):
            raise AuditLogError(f"the audit log's folder {folder} does not exist; create it or give another --log")
        try:
            fd = os.open(lp, os.O_RDWR | os.O_CREAT, 0o640)
        except OSError as exc:
            raise AuditLogError(f"cannot create the lock file {lp} of the audit log ({exc.strerror}); give a "
                                "writable location with --log") from None
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise AuditLogError(
                    f"the audit log {self.path} is in use by another rig ({_lock_holder(lp)}); two rigs on one log "
                    "would break its chain: stop that rig, or give this one another --log") from None
        info = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "since": time.time(),
                           "boot": self.owner}).encode("ascii") + b"\n"
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, info, 0)
        except OSError:
            pass
        self._lockfd = fd

    def _release_lock(self):
        if self._lockfd is not None:
            with contextlib.suppress(OSError):
                os.close(self._lockfd)  # closing releases the flock; the file stays (harmless)
            self._lockfd = None

    def _open(self):
        p = self.path
        if not os.path.exists(p) and not os.path.exists(head_path(p)) and not _archives(p):
            self._fd = self._open_append(p)
            return
        # a torn last line: a crash in the middle of a write. Cut it, keep its trace in a record.
        try:
            size = os.path.getsize(p)
        except FileNotFoundError:
            size = None
        if size:
            with open(p, "rb") as fh:
                back = min(size, 1 << 16)
                fh.seek(size - back)
                tail = fh.read(back)
            if not tail.endswith(b"\n"):
                j = tail.rfind(b"\n")
                if j < 0 and back < size:
                    raise AuditLogError(f"the audit log {p} ends in a line longer than 64 KiB without an end of "
                                        "line: it is not a rig log; move it aside or give another --log")
                keep_to = size - back + j + 1
                torn = tail[j + 1:]
                try:
                    os.truncate(p, keep_to)
                except OSError as exc:
                    raise AuditLogError(f"cannot repair the torn last line of the audit log {p} ({exc.strerror})") from None
                self.recovered.append({
                    "what": "torn-line", "bytes": len(torn), "sha256": _sha(torn), "at": keep_to,
                    "first": torn[:80].decode("ascii", "backslashreplace"),
                    "detail": "an incomplete last line (a crash while writing) was cut off the log",
                })
        try:
            rep = check_log(p, self._key, _recover=True)
        except LogVerifyError as exc:
            raise AuditLogError(
                f"the audit log {p} fails verification ({exc}); it is evidence, so the rig does not touch it: "
                "inspect it with `python -m jaxctcr_rig.rig --verify-log FILE --key-file KEY`, move it (and its .head "
                "and numbered segments) aside, or give another --log") from None
        if rep["legacy"]:
            self.recovered.append({"what": "adopt", "records": rep["records"],
                                   "detail": "a log without record MACs or head (an older rig) is continued"})
        if rep["unsealed"] and self._key is not None:
            self.recovered.append({"what": "unsealed", "records": rep["unsealed"],
                                   "detail": "authentic records written after the last head update (a crash "
                                   "between the two writes) are adopted"})
        self._prev = rep["last"]
        self._segment = rep["segment"]
        self._lines = rep["lines"]
        self._size = rep["size"]
        self._fd = self._open_append(p)
        if self._segment > 1 and self._lines == 0:
            self.recovered.append({"what": "rotation", "segment": self._segment,
                                   "detail": "a rotation interrupted by a crash was completed"})

    @staticmethod
    def _open_append(p):
        try:
            return os.open(p, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o640)
        except OSError as exc:
            raise AuditLogError(f"cannot open the audit log {p} for appending ({exc.strerror}); give a writable "
                                "file with --log") from None

    # -- recording ------------------------------------------------------------------------------
    def record(self, kind: str, **fields) -> None:
        rec = {"t": time.time(), "kind": kind, **fields}
        try:
            self._q.put(rec, timeout=1.0)
        except queue.Full:
            self.dropped += 1

    def record_nowait(self, kind: str, **fields) -> bool:
        """Never blocks (the real-time loop, the network thread); counts a drop if the queue is full."""
        try:
            self._q.put_nowait({"t": time.time(), "kind": kind, **fields})
            return True
        except queue.Full:
            self.dropped += 1
            return False

    # -- the writer thread ----------------------------------------------------------------------
    def _line(self, rec: dict) -> bytes:
        rec["n"] = self._n
        rec["prev"] = self._prev
        rec.pop("mac", None)
        line = encode_record(rec, self._key)
        self._n += 1
        self._prev = _sha(line)
        return line

    def _put(self, lines: list) -> None:
        data = b"".join(lines)
        view = memoryview(data)
        while view:
            k = os.write(self._fd, view)
            view = view[k:]

    def _segment_record(self, after_lines):
        rec = {"t": time.time(), "kind": "event", "event": "segment", "segment": self._segment,
               "after": None if self._segment == 1 else f"{os.path.basename(self.path)}.{self._segment - 1}",
               "after_lines": after_lines}
        return self._line(rec)

    def _write_batch(self, recs: list) -> None:
        if self._fd is None:  # no file: the chain is kept in memory only
            for rec in recs:
                self._line(rec)
            return
        buf: list[bytes] = []
        for rec in recs:
            if self._lines == 0:
                line = self._segment_record(None)
                buf.append(line)
                self._lines += 1
                self._size += len(line)
            elif self._size >= self.max_bytes:
                self._put(buf)
                buf = []
                self._rotate()
            line = self._line(rec)
            buf.append(line)
            self._lines += 1
            self._size += len(line)
        self._put(buf)
        self._write_head()

    def _rotate(self) -> None:
        self._write_head()  # seal the full segment first
        os.close(self._fd)
        self._fd = None
        old = f"{self.path}.{self._segment}"
        os.replace(self.path, old)
        after = self._lines
        self._segment += 1
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o640)
        line = self._segment_record(after)
        self._put([line])
        self._lines, self._size = 1, len(line)
        self._write_head()
        for n, fp in _archives(self.path).items():
            if n <= self._segment - 1 - self.keep:
                with contextlib.suppress(OSError):
                    os.remove(fp)

    def _write_head(self) -> None:
        head = {"kind": "head", "v": 1, "log": os.path.basename(self.path), "segment": self._segment,
                "n": self._lines, "size": self._size, "last": self._prev if self._lines else "",
                "keep": self.keep, "t": time.time(), "boot": self.owner}
        data = encode_record(head, self._key)
        hp = head_path(self.path)
        tmp = hp + ".tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o640)
        try:
            os.write(fd, data)
        finally:
            os.close(fd)
        os.replace(tmp, hp)

    def _run(self):
        while True:
            item = self._q.get()
            batch, marks, stop = [], [], False
            while True:
                if item is None:
                    stop = True
                    break
                if isinstance(item, threading.Event):
                    marks.append(item)
                else:
                    batch.append(item)
                if len(batch) >= 2000:
                    break
                try:
                    item = self._q.get_nowait()
                except queue.Empty:
                    break
            if batch:
                try:
                    self._write_batch(batch)
                except OSError:
                    self.dropped += len(batch)
            for m in marks:
                m.set()
            if stop:
                return

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until everything recorded so far is written (and sealed by the head record)."""
        if not self._thread.is_alive():
            return True
        ev = threading.Event()
        try:
            self._q.put(ev, timeout=timeout)
        except queue.Full:
            return False
        return ev.wait(timeout)

    def close(self, timeout: float = 5.0) -> None:
        if self._closed:
            return
        self._closed = True
        if self._thread.is_alive():
            try:
                self._q.put(None, timeout=timeout)
            except queue.Full:
                pass
            self._thread.join(timeout)
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.fsync(self._fd)
            os.close(self._fd)
            self._fd = None
        self._release_lock()
