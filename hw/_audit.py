"""The rig's append-only audit log: one JSON object per line, each chained to the previous line.

Every record carries ``prev``, the sha256 of the previous line's bytes (the empty string for the first
line of a new file), so that a truncated, edited or reordered log is detected by :func:`verify_log`.
The file is opened with ``O_APPEND`` and never truncated; a restarted rig continues the chain.
Writing happens on a background thread fed by a bounded queue, never on the real-time loop.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import threading
import time


def _last_line(path: str) -> bytes:
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            if size == 0:
                return b""
            back = min(size, 1 << 16)
            fh.seek(size - back)
            tail = fh.read(back)
    except FileNotFoundError:
        return b""
    lines = tail.rstrip(b"\n").split(b"\n")
    return lines[-1] + b"\n" if lines and lines[-1] else b""


class AuditLog:
    """Append-only JSON-lines log; ``record(kind, **fields)`` never blocks the caller for long."""

    def __init__(self, path: str | os.PathLike | None):
        self.path = os.fspath(path) if path is not None else None
        self.dropped = 0
        self._q: queue.Queue = queue.Queue(maxsize=20000)
        self._n = 0
        self._fd = None
        if self.path is not None:
            last = _last_line(self.path)
            self._prev = hashlib.sha256(last).hexdigest() if last else ""
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o640)
        else:
            self._prev = ""
        self._thread = threading.Thread(target=self._run, name="rig-audit", daemon=True)
        self._thread.start()

    def record(self, kind: str, **fields) -> None:
        rec = {"t": time.time(), "kind": kind, **fields}
        try:
            self._q.put(rec, timeout=1.0)
        except queue.Full:
            self.dropped += 1

    def record_nowait(self, kind: str, **fields) -> None:
        """For the real-time loop: never blocks; counts a drop if the queue is full."""
        try:
            self._q.put_nowait({"t": time.time(), "kind": kind, **fields})
        except queue.Full:
            self.dropped += 1

    def _write(self, rec: dict) -> None:
        rec["n"] = self._n
        rec["prev"] = self._prev
        line = (json.dumps(rec, sort_keys=True, ensure_ascii=True, default=str) + "\n").encode("ascii")
        self._n += 1
        self._prev = hashlib.sha256(line).hexdigest()
        if self._fd is not None:
            os.write(self._fd, line)

    def _run(self):
        while True:
            rec = self._q.get()
            if rec is None:
                return
            try:
                self._write(rec)
            except OSError:
                self.dropped += 1

    def close(self, timeout: float = 5.0) -> None:
        if self._thread.is_alive():
            try:
                self._q.put(None, timeout=timeout)
            except queue.Full:
                pass
            self._thread.join(timeout)
        if self._fd is not None:
            try:
                os.fsync(self._fd)
            except OSError:
                pass
            os.close(self._fd)
            self._fd = None


def read_log(path) -> list[dict]:
    with open(path, "rb") as fh:
        return [json.loads(line) for line in fh if line.strip()]


def verify_log(path) -> int:
    """Number of records; raises ValueError naming the first line whose chain link is broken."""
    prev = None
    n = 0
    with open(path, "rb") as fh:
        for i, line in enumerate(fh, 1):
            rec = json.loads(line)
            if prev is not None and rec.get("prev") != prev:
                raise ValueError(f"{path}: line {i} does not chain to line {i - 1}; the log was altered")
            if prev is None and i == 1 and rec.get("prev") not in ("",):
                raise ValueError(f"{path}: line 1 chains to a missing predecessor; the log was truncated")
            prev = hashlib.sha256(line if line.endswith(b"\n") else line + b"\n").hexdigest()
            n += 1
    return n
