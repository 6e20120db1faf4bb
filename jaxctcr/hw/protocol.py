"""The delay-push wire protocol, shared by the host (:mod:`jaxctcr.hw`) and the rig (:mod:`jaxctcr_rig`, the folder ``hw/``).

Framing, HMAC-SHA256, strict JSON, key files, rig URLs and the byte links (TCP and pyserial).
The normative description is ``hw/PROTOCOL.md``; this module is its implementation. Nothing here
knows about delays beyond the grid check, which both sides need.

A frame is one ASCII line::

    PREFIX BODY SP MAC LF

``PREFIX`` is ``b"CTCR/1 Q "`` for requests (host -> rig) and ``b"CTCR/1 A "`` for replies
(rig -> host); ``BODY`` is compact JSON (ASCII only, no raw newline); ``MAC`` is the 64 lowercase hex
digits of HMAC-SHA256(key, PREFIX + BODY). The prefix is under the MAC, so a reply can never be
reflected back to the rig as a request.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import stat
import socket
import time
import urllib.parse

from .._core.errors import JaxctcrError

#: Protocol version (in the prefix and in every body as ``"v"``).
VERSION = 1
REQUEST_PREFIX = b"CTCR/1 Q "
REPLY_PREFIX = b"CTCR/1 A "
#: The longest frame (bytes, newline excluded); longer lines are discarded whole.
MAX_FRAME = 4096
MIN_KEY_BYTES = 32
#: The longest key file read: a longer one is refused, never cut.
MAX_KEY_BYTES = 1 << 16
MAC_HEX = 64
#: Marker a :class:`LineBuffer` yields in place of an over-long line.
TOO_LONG = object()


class ProtocolError(JaxctcrError, ValueError):
    """A frame or request that breaks the protocol; ``code`` is the machine-readable reason."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


# ------------------------------------------------------------------------------------------------
# Keys
# ------------------------------------------------------------------------------------------------

def load_key(key) -> bytes:
    """The raw key: ``bytes`` as given, or the whole content of a key file (str / PathLike)."""
    if isinstance(key, (bytes, bytearray, memoryview)):
        raw, where = bytes(key), "the key"
    elif isinstance(key, (str, os.PathLike)):
        path = os.fspath(key)
        where = f"key file {path!r}"
        if isinstance(key, str) and not key:
            raise ValueError("key file: an empty path; give the path of the raw key file")
        from .._maps.h5read import read_bounded

        try:
            st = os.stat(path)
        except FileNotFoundError:
            raise ValueError(
                f"{where}: no such file; create one with at least {MIN_KEY_BYTES} random bytes "
                f"(e.g. `head -c 32 /dev/urandom > {path}`) and give the same file to the rig"
            ) from None
        except OSError as exc:
            raise ValueError(f"{where}: cannot be read ({exc.strerror or exc})") from None
        if stat.S_ISDIR(st.st_mode):
            raise ValueError(f"{where} is a directory; give the path of the raw key file")
        if not os.access(path, os.R_OK):
            raise ValueError(f"{where}: permission denied; make it readable by this user")
        raw = read_bounded(path, MAX_KEY_BYTES, "key file", ValueError)
    else:
        raise TypeError(f"key must be raw bytes or the path of a key file; got {type(key).__name__}")
    if len(raw) < MIN_KEY_BYTES:
        raise ValueError(
            f"{where} holds {len(raw)} bytes; a key must be at least {MIN_KEY_BYTES} raw bytes "
            f"(e.g. `head -c 32 /dev/urandom > KEY`)"
        )
    return raw


def key_file_warning(path) -> str | None:
    """A warning when the key file can be read by group or others (POSIX), else None."""
    if not isinstance(path, (str, os.PathLike)):
        return None
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    if os.name == "posix" and mode & 0o077:
        return f"key file {os.fspath(path)} is readable by group/others (mode {oct(mode & 0o777)}); chmod 600 it"
    return None


def system_digest(system) -> str:
    """sha256 hex of a system's canonical JSON (sorted keys, compact, ASCII): what the rig reports as
    the system it runs, and what a map file's system must match to be pushed."""
    text = json.dumps(system.to_json(), sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


# ------------------------------------------------------------------------------------------------
# Strict JSON
# ------------------------------------------------------------------------------------------------

def _no_duplicates(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {k!r}")
        out[k] = v
    return out


def _finite_float(text):
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"number {text[:40]!r} is out of range")
    return v


def _no_constant(name):
    raise ValueError(f"{name} is not allowed (numbers must be finite)")


def loads_strict(data: bytes):
    """JSON with no duplicate keys, no NaN/Infinity, no overflowing floats."""
    return json.loads(
        data.decode("ascii"),
        object_pairs_hook=_no_duplicates,
        parse_float=_finite_float,
        parse_constant=_no_constant,
    )


def dumps_compact(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":"), sort_keys=True, ensure_ascii=True, allow_nan=False).encode("ascii")


# ------------------------------------------------------------------------------------------------
# Frames
# ------------------------------------------------------------------------------------------------

def mac_hex(key: bytes, signed: bytes) -> bytes:
    return hmac.new(key, signed, hashlib.sha256).hexdigest().encode("ascii")


def encode_frame(key: bytes, prefix: bytes, body: dict) -> bytes:
    """One frame, newline included."""
    signed = prefix + dumps_compact(body)
    frame = signed + b" " + mac_hex(key, signed) + b"\n"
    if len(frame) - 1 > MAX_FRAME:
        raise ProtocolError("malformed", f"frame of {len(frame) - 1} bytes exceeds the {MAX_FRAME}-byte limit")
    return frame


_HEX = frozenset(b"0123456789abcdef")


def split_frame(prefix: bytes, line: bytes) -> tuple[bytes, bytes]:
    """(signed part, mac) of a frame line; checks the shape only (no key needed)."""
    if not isinstance(line, (bytes, bytearray)):
        raise ProtocolError("malformed", "a frame must be bytes")
    line = bytes(line)
    if line.endswith(b"\n"):
        line = line[:-1]
    if line.endswith(b"\r"):
        line = line[:-1]
    if len(line) > MAX_FRAME:
        raise ProtocolError("malformed", f"frame longer than {MAX_FRAME} bytes")
    if not line.startswith(prefix):
        if line.startswith(b"CTCR/") and not line.startswith(b"CTCR/1 "):
            raise ProtocolError(
                "version",
                f"unsupported protocol version {line[:8]!r}; this side speaks CTCR/{VERSION}: "
                "update the host or the rig so that both speak the same version",
            )
        other = REPLY_PREFIX if prefix == REQUEST_PREFIX else REQUEST_PREFIX
        if line.startswith(other):
            raise ProtocolError("malformed", f"frame has the prefix {other!r} of the other direction")
        raise ProtocolError("malformed", f"frame does not start with {prefix!r}")
    if len(line) < len(prefix) + 2 + MAC_HEX or line[-MAC_HEX - 1] != 0x20:
        raise ProtocolError("malformed", "frame must end with a space and 64 hex digits of HMAC-SHA256")
    mac = line[-MAC_HEX:]
    if not set(mac) <= _HEX:
        raise ProtocolError("malformed", "the MAC must be 64 lowercase hex digits")
    return line[: -MAC_HEX - 1], mac


def decode_frame(key: bytes, prefix: bytes, line: bytes) -> tuple[dict, bytes]:
    """(body, signed bytes) of an authenticated frame; raises :class:`ProtocolError` otherwise.

    The MAC is checked (with :func:`hmac.compare_digest`) before the body is parsed.
    """
    signed, mac = split_frame(prefix, line)
    if not hmac.compare_digest(mac_hex(key, signed), mac):
        raise ProtocolError(
            "bad_mac",
            "HMAC-SHA256 check failed: the frame was not signed with this side's key "
            "(the host's and the rig's key files differ, or the frame was altered in transit); "
            "use the same key file on both sides",
        )
    body = parse_body(signed[len(prefix):])
    return body, signed


def parse_body(raw: bytes) -> dict:
    try:
        body = loads_strict(raw)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise ProtocolError("malformed", f"frame body is not valid JSON ({str(exc)[:120]})") from None
    if not isinstance(body, dict):
        raise ProtocolError("malformed", "frame body must be a JSON object")
    v = body.get("v")
    if type(v) is not int or v != VERSION:
        raise ProtocolError("version", f"body has protocol version {v!r}; this side speaks {VERSION}")
    return body


def peek_body(prefix: bytes, line: bytes):
    """The body of a frame WITHOUT authenticating it (for reporting a refusal only), or None."""
    try:
        signed, _ = split_frame(prefix, line)
        return parse_body(signed[len(prefix):])
    except ProtocolError:
        return None


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------
# Delay grid (both sides)
# ------------------------------------------------------------------------------------------------

def is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def is_finite_number(v) -> bool:
    """A JSON number (not a bool) that is finite as a float (huge integers are not)."""
    if not is_number(v):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def delay_samples(tau, name: str, dt: float, min_samples: int, max_samples: int) -> int:
    """Samples of a delay in seconds; rejects (never clips) off-grid and out-of-range values."""
    if not is_finite_number(tau):
        raise ProtocolError("bad_value", f"{name} must be a finite number of seconds; got {str(tau)[:40]}")
    x = float(tau) / dt
    inherent, top = min_samples * dt, max_samples * dt
    if not math.isfinite(x) or abs(x) > 2.0 ** 52:  # e.g. 1e308 s: no sample count, but plainly too long
        if x > 0:
            raise ProtocolError(
                "above_buffer",
                f"{name} = {str(tau)[:40]} s is above the rig's delay buffer ({top:.3f} s, {max_samples} samples); "
                f"push at most {top:.3f} s or restart the rig with a larger --max-delay",
            )
        raise ProtocolError(
            "below_inherent",
            f"{name} = {str(tau)[:40]} s is below the rig's inherent delay of {inherent:.3f} s; the rig can only "
            f"add delay, so push a value of at least {inherent:.3f} s",
        )
    n = round(x)
    if abs(x - n) > 1e-6:
        lo, hi = math.floor(x) * dt, math.ceil(x) * dt
        raise ProtocolError(
            "off_grid",
            f"{name} = {tau!r} s is not on the {dt * 1e3:g} ms sample grid of the {1 / dt:g} Hz loop; "
            f"use {lo:.3f} or {hi:.3f} s",
        )
    if n < min_samples:
        raise ProtocolError(
            "below_inherent",
            f"{name} = {tau!r} s is below the rig's inherent delay of {inherent:.3f} s; the rig can only "
            f"add delay, so push a value of at least {inherent:.3f} s",
        )
    if n > max_samples:
        raise ProtocolError(
            "above_buffer",
            f"{name} = {tau!r} s is above the rig's delay buffer ({top:.3f} s, {max_samples} samples); push "
            f"at most {top:.3f} s or restart the rig with a larger --max-delay",
        )
    return int(n)


# ------------------------------------------------------------------------------------------------
# Byte links
# ------------------------------------------------------------------------------------------------

class LineBuffer:
    """Splits a byte stream into lines; an over-long line is dropped whole and reported once."""

    def __init__(self, limit: int = MAX_FRAME + 2):
        self.limit = limit
        self._buf = bytearray()
        self._discarding = False

    def feed(self, data: bytes) -> list:
        out = []
        self._buf += data
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                if len(self._buf) > self.limit:
                    if not self._discarding:
                        out.append(TOO_LONG)
                    self._discarding = True
                    self._buf.clear()
                return out
            line = bytes(self._buf[: i + 1])
            del self._buf[: i + 1]
            if self._discarding:
                self._discarding = False
                continue
            if len(line) > self.limit:
                out.append(TOO_LONG)
                continue
            out.append(line)


class Link:
    """A bidirectional byte link carrying frames; :meth:`readline` honours a deadline."""

    def __init__(self):
        self._lines = LineBuffer()
        self._pending: list = []

    def _read_some(self, timeout: float) -> bytes:  # pragma: no cover - abstract
        raise NotImplementedError

    def send(self, data: bytes) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def readline(self, deadline: float):
        """The next line (bytes or TOO_LONG) before ``deadline`` (time.monotonic()); TimeoutError if none."""
        while not self._pending:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no reply before the deadline")
            data = self._read_some(min(left, 0.25))
            if data:
                self._pending.extend(self._lines.feed(data))
        return self._pending.pop(0)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SocketLink(Link):
    def __init__(self, sock: socket.socket, name: str = "tcp"):
        super().__init__()
        self.sock = sock
        self.name = name

    def _read_some(self, timeout):
        self.sock.settimeout(max(timeout, 1e-3))
        try:
            data = self.sock.recv(65536)
        except socket.timeout:
            return b""
        if not data:
            raise ConnectionResetError("the peer closed the connection")
        return data

    def send(self, data):
        self.sock.settimeout(5.0)
        self.sock.sendall(data)

    def close(self):
        try:
            self.sock.close()
        except OSError:
            pass


class SerialLink(Link):
    """A pyserial port (``serial.Serial`` or anything from ``serial.serial_for_url``)."""

    def __init__(self, port, name: str = "serial"):
        super().__init__()
        self.port = port
        self.name = name

    def _read_some(self, timeout):
        self.port.timeout = max(timeout, 1e-3)
        n = getattr(self.port, "in_waiting", 0) or 1
        return self.port.read(n)

    def send(self, data):
        self.port.write(data)
        try:
            self.port.flush()
        except (OSError, AttributeError):
            pass

    def close(self):
        try:
            self.port.close()
        except Exception:  # noqa: BLE001 - closing must not raise
            pass


#: pyserial URL handlers (``serial.serial_for_url``) a rig address may name besides tcp:// and serial:
SERIAL_SCHEMES = frozenset({"socket", "rfc2217", "loop", "spy", "alt", "hwgrep", "cp2110"})

_URL_HELP = "give tcp://HOST:PORT, serial:DEVICE?baud=N, or a pyserial URL such as socket://HOST:PORT or loop://"


def parse_rig_url(url: str):
    """('tcp', (host, port)) or ('serial', (device_or_url, baud)) for a rig address."""
    if not isinstance(url, str) or not url:
        raise ValueError(f"rig address must be a non-empty string; {_URL_HELP}")
    if url.startswith("tcp://"):
        parts = urllib.parse.urlsplit(url)
        try:
            host, port = parts.hostname, parts.port
        except ValueError as exc:
            raise ValueError(f"rig address {url!r}: {exc}; {_URL_HELP}") from None
        if not host or port is None or parts.path not in ("", "/") or parts.query:
            raise ValueError(f"rig address {url!r} must be tcp://HOST:PORT; {_URL_HELP}")
        return "tcp", (host, port)
    if url.startswith("serial:"):
        rest = url[len("serial:"):]
        device, _, query = rest.partition("?")
        baud = 115200
        if query:
            q = urllib.parse.parse_qs(query, strict_parsing=False)
            unknown = set(q) - {"baud"}
            if unknown:
                raise ValueError(f"rig address {url!r}: unknown option(s) {sorted(unknown)}; only baud=N is known")
            try:
                baud = int(q["baud"][-1])
            except (KeyError, ValueError):
                raise ValueError(f"rig address {url!r}: baud must be an integer, e.g. serial:/dev/ttyUSB0?baud=115200") from None
            if baud <= 0:
                raise ValueError(f"rig address {url!r}: baud must be > 0")
        if not device:
            raise ValueError(f"rig address {url!r} names no device; e.g. serial:/dev/ttyUSB0?baud=115200")
        return "serial", (device, baud)
    if "://" in url:
        scheme = url.split("://", 1)[0].lower()
        if scheme not in SERIAL_SCHEMES:
            raise ValueError(
                f"rig address {url!r}: {scheme}:// is not a rig transport (the rig speaks its own line protocol "
                f"over TCP or a serial line, not {scheme}); {_URL_HELP}")
        return "serial", (url, 115200)
    raise ValueError(f"rig address {url!r} is not understood; {_URL_HELP}")


def open_link(url: str, timeout: float) -> Link:
    """Open a link to a rig address (see :func:`parse_rig_url`)."""
    kind, target = parse_rig_url(url)
    if kind == "tcp":
        host, port = target
        sock = socket.create_connection((host, port), timeout=timeout)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return SocketLink(sock, url)
    import serial  # pyserial

    device, baud = target
    try:
        if "://" in device:
            port = serial.serial_for_url(device, baudrate=baud, timeout=timeout, write_timeout=timeout)
        else:
            port = serial.Serial(device, baudrate=baud, timeout=timeout, write_timeout=timeout)
    except (serial.SerialException, ValueError) as exc:
        raise ConnectionError(f"cannot open serial link {device!r}: {exc}") from None
    try:
        port.reset_input_buffer()
    except Exception:  # noqa: BLE001 - not every URL handler supports it
        pass
    return SerialLink(port, url)
