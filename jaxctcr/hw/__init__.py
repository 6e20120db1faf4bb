"""Push a chosen delay pair to the rig's real-time controller, and read back what is in force.

Thin host side of the protocol in ``hw/PROTOCOL.md`` (framing in :mod:`jaxctcr.hw.protocol`). All
delays are in seconds.

    >>> push_delays("tcp://127.0.0.1:5757", (0.054, 0.048), "rig.key", map="out/cart_pendulum.h5")
    {'applied': [0.054, 0.048], 'sample': 123456, ...}

With a map file the map must be complete (not a ``.partial`` checkpoint) and of the system the rig
runs (the rig reports the sha256 of its system's canonical JSON in its hello); the pair is checked
against the rig's range, then on the map's system with the rightmost-root engine, and an unstable
pair is refused unless ``force=True`` with a ``reason`` (which goes into the rig's audit log).
Every refusal raises a :class:`RigError` subclass whose message names the problem and the fix.
"""

from __future__ import annotations

import math
import os
import secrets
import sys
import time
import warnings
from typing import Callable, Sequence

import numpy as np

from .._core.errors import JaxctcrError, JaxctcrWarning
from .protocol import (
    REPLY_PREFIX,
    REQUEST_PREFIX,
    TOO_LONG,
    VERSION,
    ProtocolError,
    decode_frame,
    delay_samples,
    encode_frame,
    key_file_warning,
    load_key,
    open_link,
    parse_rig_url,
    peek_body,
    sha256_file,
    system_digest,
)
from .._core.tolerances import steps_up_to

__all__ = [
    "push_delays", "read_delays", "check_pair", "RigClient",
    "RigError", "RigRefused", "RigAuthError", "RigUnreachable", "UnstablePairError", "MapFileError",
    "SystemMismatchError", "KeyFileWarning", "check_map_file", "stderr_warner",
]


class RigError(JaxctcrError):
    """Base of every refusal or failure of a push; ``code`` names the reason."""

    code = "error"

    def __init__(self, message: str, code: str | None = None):
        super().__init__(message)
        if code is not None:
            self.code = code


class RigRefused(RigError):
    """The rig refused the request (range, grid, replay, fault, ...); nothing was applied."""


class RigAuthError(RigRefused):
    """HMAC check failed in either direction: the host's and the rig's keys differ (or a forger)."""

    code = "bad_mac"


class RigUnreachable(RigError):
    """No authenticated answer after the bounded retries (rig down, wrong address, link broken)."""

    code = "unreachable"


class UnstablePairError(RigError):
    """The map's system is unstable at the pair; pass force=True with a reason to push it anyway."""

    code = "unstable"


class MapFileError(JaxctcrError, ValueError):
    """The map file is missing, not HDF5, incomplete (a checkpoint), or has no valid ``system``."""


class SystemMismatchError(RigError):
    """The map is of another system than the one the rig runs; nothing was sent."""

    code = "system_mismatch"


class KeyFileWarning(JaxctcrWarning):
    """The key file can be read by group or others."""


def stderr_warner(prog: str) -> Callable[[str], None]:
    """A ``warn`` callback printing ``PROG: warning: MESSAGE`` on stderr (for command lines)."""
    def warn(message: str) -> None:
        print(f"{prog}: warning: {message}", file=sys.stderr)
    return warn


def _key(key, warn):
    """The raw key; warns (like the rig) when a key file is readable by group or others."""
    raw = load_key(key)
    msg = key_file_warning(key)
    if msg:
        if warn is None:
            warnings.warn(msg, KeyFileWarning, stacklevel=3)
        else:
            warn(msg)
    return raw


# ------------------------------------------------------------------------------------------------
# The map check
# ------------------------------------------------------------------------------------------------

def _map_system(path):
    """(system, sha256 hex of the file) of a complete map written by ``jaxctcr map``."""
    import h5py

    from .._core.system import system_from_json

    p = os.fspath(path)
    hint = "--map takes a stability map written by `jaxctcr map`"
    if p.endswith(".partial"):
        final = p[: -len(".partial")]
        raise MapFileError(
            f"map file {p!r} is an incomplete checkpoint of `jaxctcr map` (a .partial file), not a map; finish "
            f"it with `jaxctcr map ... --out {final} --resume` and push with --map {final}")
    if os.path.isdir(p):
        raise MapFileError(f"map file {p!r} is a directory; {hint}")
    if not os.path.isfile(p):
        raise MapFileError(f"map file {p!r}: no such file; {hint}")
    digest = sha256_file(p)
    from .._maps.h5read import int_attr, open_h5, parse_json, system_attr, text_attr
    from .._maps.io import ResultFileError, map_fields

    def fail(message):
        return MapFileError(message if message.startswith("map file") else f"map file {message}")

    try:
        fh = open_h5(p, fail, what="map file")
    except MapFileError as exc:
        raise MapFileError(f"{exc}; {hint}") from None
    with fh:
        if "system" not in fh.attrs:
            raise MapFileError(f"map file {p!r} has no 'system' attribute, so it was not written by "
                               f"`jaxctcr map`; {hint}")
        kind = text_attr(fh, "kind", p, fail)
        complete = int_attr(fh, "complete", p, fail, allowed=(0, 1))
        ledger = "tile_done" in fh
        if ledger or complete == 0:
            done = ""
            if ledger:
                try:
                    d = fh["tile_done"][()]
                    done = f" ({int(np.sum(d))} of {int(np.size(d))} tiles done)"
                except Exception:  # noqa: BLE001 - a damaged ledger is incomplete all the same
                    pass
            raise MapFileError(
                f"map file {p!r} is an incomplete checkpoint of `jaxctcr map`{done}, not a finished map; finish "
                "it with `jaxctcr map ... --resume` and push with the final map file")
        if kind is not None and kind != "map":
            raise MapFileError(f"map file {p!r} is a jaxctcr {kind!r} file, not a map; {hint}")
        raw = text_attr(fh, "system", p, fail)
        try:
            parse_json(raw, "system", p, fail, types=(dict, list, str, int, float, bool, type(None)))
        except MapFileError as exc:
            if "not valid JSON" in str(exc):
                raise MapFileError(f"{exc}; {hint}") from None
            raise
        system = system_attr(fh, p, fail)
        if system.n_delays != 2:
            raise MapFileError(f"map file {p!r} is for a system with {system.n_delays} delays; the rig takes a "
                               "pair (tau1, tau2): give a two-delay map")
        if kind is None:
            raise MapFileError(f"map file {p!r} has no 'kind' attribute (a map written by `jaxctcr map` has "
                               f"kind = 'map'); {hint}")
        missing = [k for k in ("tau1", "tau2", "rightmost_re") if k not in fh]
        if missing:
            raise MapFileError(f"map file {p!r} lacks the map datasets {missing}: it is incomplete or not a map; "
                               f"{hint}")
        try:
            map_fields(fh, p, system)
        except ResultFileError as exc:
            raise MapFileError(f"map file {exc}; {hint}") from None
    return system, digest


def check_map_file(path: str | os.PathLike) -> dict:
    """Check that ``path`` is a complete two-delay map; ``{"system", "map" (file sha256), "system_sha256"}``.

    Raises :class:`MapFileError` (a ValueError) naming the problem and the fix."""
    system, digest = _map_system(path)
    return {"system": system, "map": digest, "system_sha256": system_digest(system)}


def _rightmost(system, tau):
    """The seam to the rightmost-root engine (one root, exact pair)."""
    from .._roots.rightmost import rightmost_roots

    return rightmost_roots(system, np.asarray(tau, dtype=np.float64), count=1)


def check_pair(map_path: str | os.PathLike, tau: Sequence[float], *, _checked=None) -> dict:
    """Stability of the exact pair on the map's system.

    Returns ``{"stable": bool, "root": complex, "nu": int, "map": sha256 hex}``; stable means no root
    in the closed right half plane (nu == 0 and Re(rightmost root) < 0).
    """
    tau = _check_tau(tau)
    if _checked is None:
        system, digest = _map_system(map_path)
    else:
        system, digest = _checked["system"], _checked["map"]
    try:
        res = _rightmost(system, tau)
    except ImportError as exc:
        raise RigError(f"the rightmost-root engine (jaxctcr.rightmost_roots) is unavailable ({exc}); "
                       "cannot check the pair against the map", code="no_engine") from None
    root = complex(np.asarray(res.roots).reshape(-1)[0])
    nu = int(res.nu)
    stable = nu == 0 and root.real < 0
    return {"stable": bool(stable), "root": root, "nu": nu, "map": digest}


def _check_tau(tau) -> tuple[float, float]:
    try:
        arr = np.asarray(tau, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"tau must be a pair of delays (tau1, tau2) in seconds; got {tau!r:.60}") from None
    if arr.shape != (2,):
        raise ValueError(f"tau must be a pair of delays (tau1, tau2) in seconds; got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"tau must be finite; got {arr.tolist()}")
    return float(arr[0]), float(arr[1])


# ------------------------------------------------------------------------------------------------
# The client
# ------------------------------------------------------------------------------------------------

class RigClient:
    """One session with the rig: hello, then authenticated requests with increasing sequence numbers.

    Arguments:
        rig: ``tcp://HOST:PORT``, ``serial:DEVICE?baud=N`` or any pyserial URL.
        key: raw key bytes or the path of the key file.
        timeout: seconds to wait for each reply.
        retries: extra attempts after a timeout or a broken link (bounded; backoff 0.1 s, 0.2 s, ...).

    A request whose reply is lost is resent byte for byte; the rig answers a resend of its last
    request with the same reply and does not apply it twice.
    """

    def __init__(self, rig: str, key, timeout: float = 2.0, retries: int = 2, *, warn=None):
        parse_rig_url(rig)
        if not (isinstance(timeout, (int, float)) and math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout must be a positive number of seconds; got {timeout!r}")
        if type(retries) is not int or not 0 <= retries <= 10:
            raise ValueError(f"retries must be an integer in [0, 10]; got {retries!r}")
        self.url = rig
        self._key = _key(key, warn)
        self.timeout = float(timeout)
        self.retries = retries
        self._link = None
        self._nonce = None
        self._seq = 0
        self.rig_info: dict | None = None
        #: the last frame sent (for inspection)
        self.last_frame: bytes | None = None

    # -- plumbing -----------------------------------------------------------------------------
    def close(self):
        if self._link is not None:
            self._link.close()
        self._link = None
        self._nonce = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _await(self, match) -> dict:
        """The next authenticated reply satisfying ``match`` (stale replies are skipped)."""
        deadline = time.monotonic() + self.timeout
        while True:
            line = self._link.readline(deadline)
            if line is TOO_LONG:
                continue
            try:
                body, _ = decode_frame(self._key, REPLY_PREFIX, line)
            except ProtocolError as exc:
                if exc.code == "bad_mac":
                    said = peek_body(REPLY_PREFIX, line) or {}
                    if said.get("error") == "bad_mac":
                        raise RigAuthError(
                            f"the rig at {self.url} rejected our HMAC: the key file does not match the rig's "
                            "key (use the same key file on both sides); nothing was applied") from None
                    raise RigAuthError(
                        f"a reply from {self.url} failed the HMAC check: the rig uses a different key, or "
                        "something on the link forges or alters replies; nothing was trusted") from None
                continue  # noise on the link: not ours
            if body.get("ok") is False and body.get("re") is None and body.get("cn") is None:
                if body.get("error") in ("malformed", "bad_mac"):
                    # The rig (same key) saw a damaged frame: link noise, or ours altered in transit.
                    # Keep waiting; the timeout resends ours, and a resend is never applied twice.
                    continue
                raise RigRefused(f"the rig at {self.url} refused the frame: {body.get('message')}",
                                 code=str(body.get("error")))
            if match(body):
                return body

    def _open(self):
        if self._link is None:
            self._link = open_link(self.url, self.timeout)
            self._nonce = None

    def _hello(self):
        cn = secrets.token_hex(16)
        frame = encode_frame(self._key, REQUEST_PREFIX, {"v": VERSION, "op": "hello", "cn": cn, "ts": time.time()})
        self.last_frame = frame
        self._link.send(frame)
        body = self._await(lambda b: b.get("cn") == cn)
        if not body.get("ok"):
            raise self._refusal(body)
        self._nonce = body["nonce"]
        self._seq = 0
        self.rig_info = {k: body.get(k) for k in ("dt", "inherent", "max_delay", "boot", "time", "system")}

    def _refusal(self, body) -> RigError:
        code = str(body.get("error"))
        msg = f"the rig at {self.url} refused {body.get('op') or 'the request'}: {body.get('message')}"
        return (RigAuthError if code == "bad_mac" else RigRefused)(msg, code=code)

    def request(self, op: str, **fields) -> dict:
        """Send one request (with bounded retries) and return the reply body; raise on refusal."""
        frame = None
        last_exc = None
        for attempt in self._attempts():
            try:
                self._open()
                if frame is None:
                    if self._nonce is None:
                        self._hello()
                    self._seq += 1
                    nonce, seq = self._nonce, self._seq
                    frame = encode_frame(self._key, REQUEST_PREFIX, {
                        "v": VERSION, "op": op, "nonce": nonce, "seq": seq, "ts": time.time(), **fields})
                self.last_frame = frame
                self._link.send(frame)
                body = self._await(lambda b: b.get("re") == seq and b.get("nonce") == nonce)
            except (OSError, TimeoutError, EOFError) as exc:
                last_exc = exc
                self.close()  # a broken TCP link loses the session; the frame is resent as is
                continue
            if body.get("ok") is True:
                return body
            if body.get("error") == "stale_session" and attempt < self.retries:
                # the frame's session is gone (rig restarted or link reconnected) and the rig had not
                # applied it: start a new session and build the request afresh.
                self._nonce = None
                frame = None
                continue
            raise self._refusal(body)
        raise self._unreachable(last_exc)

    def _attempts(self):
        """Attempt numbers 0 .. retries, sleeping the backoff (0.1 s, 0.2 s, ...) before each retry."""
        for attempt in range(self.retries + 1):
            if attempt:
                time.sleep(0.1 * 2 ** (attempt - 1))
            yield attempt

    def _unreachable(self, last_exc) -> RigUnreachable:
        why = f"{type(last_exc).__name__}: {last_exc}" if last_exc else "session kept being reset"
        return RigUnreachable(
            f"no answer from the rig at {self.url} after {self.retries + 1} attempt(s) ({why}); check that the "
            "rig controller is running there (python -m jaxctcr_rig.rig --port PORT --key-file KEY) and the address")

    # -- operations ---------------------------------------------------------------------------
    def hello(self) -> dict:
        """Open the session if none is open; the rig's ``dt``, ``inherent``, ``max_delay``, ``boot``,
        ``system`` (sha256 of the system it runs; None from an older rig)."""
        last_exc = None
        for _ in self._attempts():
            try:
                self._open()
                if self._nonce is None:
                    self._hello()
                return dict(self.rig_info)
            except (OSError, TimeoutError, EOFError) as exc:
                last_exc = exc
                self.close()
        raise self._unreachable(last_exc)

    def check_range(self, tau) -> tuple[int, int]:
        """Samples of the pair on the rig's grid and range (as the rig reported them in its hello);
        :class:`RigRefused` with the rig's code (off_grid, below_inherent, above_buffer, bad_value)."""
        info = self.hello()
        dt, inherent, top = info.get("dt"), info.get("inherent"), info.get("max_delay")
        if not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in (dt, inherent, top)):
            raise RigRefused(f"the rig at {self.url} reported no usable dt/inherent/max_delay in its hello",
                             code="malformed")
        lo, hi = int(round(inherent / dt)), steps_up_to(top, dt)
        try:
            return (delay_samples(tau[0], "tau1", dt, lo, hi), delay_samples(tau[1], "tau2", dt, lo, hi))
        except ProtocolError as exc:
            raise RigRefused(f"the rig at {self.url} would refuse the pair: {exc}; nothing was sent",
                             code=exc.code) from None

    def push(self, tau, map_hash: str = "", force: bool = False, reason: str | None = None) -> dict:
        """Push (tau1, tau2) in seconds; returns ``{"applied", "samples", "sample", "map"}``."""
        t1, t2 = _check_tau(tau)
        if reason is not None and not isinstance(reason, str):
            raise TypeError("reason must be a string")
        body = self.request("push", tau=[t1, t2], map=map_hash, force=bool(force), reason=reason)
        return {"applied": body["applied"], "samples": body["samples"], "sample": body["sample"],
                "map": body["map"]}

    def read(self) -> dict:
        """The pair in force: ``{"tau", "samples", "sample" (since), "now", "map", "mode", ...}``."""
        body = self.request("read")
        keys = ("tau", "samples", "sample", "now", "map", "origin", "mode", "fault", "lease", "late_samples",
                "system")
        return {k: body.get(k) for k in keys}

    def lease(self, period: float) -> dict:
        """Open (or take over) a supervised lease: unless this session sends a request at least every
        ``period`` seconds, the rig falls back to its safe pair (or switches the motors off)."""
        return self.request("lease", period=float(period))

    def heartbeat(self) -> dict:
        return self.request("heartbeat")

    def release(self) -> dict:
        return self.request("release")


def push_delays(rig: str, tau: Sequence[float], key: bytes | str | os.PathLike, map: str | os.PathLike | None = None,
                force: bool = False, reason: str | None = None, *, timeout: float = 2.0, retries: int = 2,
                warn: Callable[[str], None] | None = None) -> dict:
    """Push the delay pair ``tau = (tau1, tau2)`` (seconds) to the rig controller at ``rig``.

    Arguments:
        rig: ``tcp://HOST:PORT``, ``serial:DEVICE?baud=N`` or a pyserial URL (``socket://``, ``loop://``).
        tau: the two delays in seconds; the rig accepts only multiples of its 1 ms sample period,
            between its inherent 7 ms and its buffer length.
        key: raw key bytes or the path of the key file (at least 32 bytes; warned about when readable
            by group or others).
        map: optional map HDF5 file (``jaxctcr map``): it must be complete (not a ``.partial``
            checkpoint) and of the system the rig runs; the pair is checked against the rig's range and
            then on the map's system, and the file's sha256 is sent with the pair. Without a map only
            the rig's range checks apply.
        force, reason: push a pair the map says is unstable; the reason is required and is recorded
            in the rig's audit log.
        warn: called with a warning message (default None: :func:`warnings.warn` with :class:`KeyFileWarning`).

    Returns ``{"applied": [tau1, tau2], "samples": [n1, n2], "sample": N, "map": sha256}``: the values
    the rig applied and the sample index at which both took effect.

    Raises :class:`UnstablePairError`, :class:`SystemMismatchError`, :class:`RigRefused`,
    :class:`RigAuthError`, :class:`RigUnreachable` (all :class:`RigError`), :class:`MapFileError` or
    ValueError.
    """
    t = _check_tau(tau)
    if force and not (isinstance(reason, str) and reason.strip()):
        raise ValueError("force needs a reason (--reason TEXT): it is recorded in the rig's audit log")
    key = _key(key, warn)
    checked = None if map is None else check_map_file(map)  # before anything goes on the wire
    with RigClient(rig, key, timeout=timeout, retries=retries) as client:
        map_hash = ""
        if checked is not None:
            info = client.hello()
            theirs = info.get("system")
            if not theirs:
                raise SystemMismatchError(
                    f"the rig at {rig} does not report the system it runs (an older rig), so the map "
                    f"{os.fspath(map)!r} cannot be checked against it; nothing was sent. Update the rig, or "
                    "push without --map")
            if theirs != checked["system_sha256"]:
                raise SystemMismatchError(
                    f"the map {os.fspath(map)!r} is of another system than the rig runs (system sha256 "
                    f"{checked['system_sha256'][:12]}... vs the rig's {theirs[:12]}...); nothing was sent. "
                    "Compute the map for the rig's system (jaxctcr map with the rig's system file), or push "
                    "without --map")
            client.check_range(t)  # the rig's grid and range first: never feed the engine 1e308 s
            chk = check_pair(map, t, _checked=checked)
            map_hash = chk["map"]
            if not chk["stable"] and not force:
                r = chk["root"]
                raise UnstablePairError(
                    f"the pair tau = ({t[0]:g}, {t[1]:g}) s is unstable on the system of map {os.fspath(map)!r}: "
                    f"rightmost root {r.real:.4g}{r.imag:+.4g}j, {chk['nu']} root(s) in the right half plane; "
                    "nothing was sent. Choose a pair inside a stable pocket of the map, or push it anyway "
                    "with force and a reason (--force --reason TEXT)")
        return client.push(t, map_hash=map_hash, force=force, reason=reason)


def read_delays(rig: str, key: bytes | str | os.PathLike, *, timeout: float = 2.0, retries: int = 2,
                warn: Callable[[str], None] | None = None) -> dict:
    """The delays in force at the rig: ``{"tau": [tau1, tau2], "sample": N, ...}``.

    ``sample`` is the index at which the pair took effect (the ``sample`` of the push that set it);
    ``now`` is the rig's current sample; ``mode`` is ``run``, ``fallback`` (lease expired) or ``fault``;
    ``system`` is the sha256 of the system the rig runs.
    """
    with RigClient(rig, _key(key, warn), timeout=timeout, retries=retries) as client:
        return client.read()
