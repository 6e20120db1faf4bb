"""The reference rig controller and emulator: the 1 kHz loop, the delay buffers, the request handler.

Layout (see ``hw/PROTOCOL.md`` for the wire protocol):

* the **real-time loop** (one thread) runs sample k at t0 + k * 1 ms: lease check, mailbox, sensor,
  the two feedback channels u1 = K1 e, u2 = K2 e (e = x_d - x, x_d = 0) each written into its own
  ring buffer, V = u1[k - n1] + u2[k - n2], plant step. It does no I/O, no parsing, no allocation
  beyond a few floats; the pair in force is one immutable tuple swapped in one assignment, so both
  delays change at the same sample boundary;
* the **watchdog** (one thread) latches a fault (motors off) when the loop stops ticking, and the
  loop itself latches one on an overrun or a sensor timeout;
* **connection threads** parse, authenticate and validate requests off the real-time path and hand a
  validated pair to the loop through a one-slot mailbox;
* the **audit log** thread appends every request, reply and event.

The plant (``jaxctcr_rig._plant``, the folder ``hw/``) is the nonlinear cart-pendulum of the simulation (eqs. (1)-(2), (5),
friction), or the linear eq. (15) with ``plant="linear"``; the rig is emulated, and a real controller
replaces :meth:`Rig._read_sensor` and the actuator write. The state is clipped at the physical stops
(track +/- 0.5 m, pendulum +/- 90 degrees) so that a forced unstable pair cannot overflow it; the
motor voltage saturates at +/- 10 V.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import socket
import threading
import time
from typing import NamedTuple

from jaxctcr import INHERENT_DELAY, SAMPLE_PERIOD, cart_pendulum
from jaxctcr.hw.protocol import (
    MAX_FRAME,
    REPLY_PREFIX,
    REQUEST_PREFIX,
    TOO_LONG,
    VERSION,
    ProtocolError,
    decode_frame,
    delay_samples,
    encode_frame,
    is_finite_number,
    key_file_warning,
    load_key,
    system_digest,
)
from jaxctcr._core.tolerances import steps_up_to

from ._audit import AuditLog
from ._plant import V_MAX as _V_MAX
from ._plant import make_plant
from ._config import RigConfig
from ._transport import Session, Transports

_HEX = frozenset("0123456789abcdef")
_TRACE = 1 << 13  # samples of (n1, n2) history kept for inspection


class InForce(NamedTuple):
    """The pair the loop uses: samples n1, n2, in force since sample ``since``."""

    n1: int
    n2: int
    since: int
    map_hash: str
    origin: str  # "start", "push", "fallback"


class _Swap:
    __slots__ = ("n1", "n2", "map_hash", "done", "sample", "error", "gen")

    def __init__(self, n1, n2, map_hash):
        self.n1, self.n2, self.map_hash = n1, n2, map_hash
        self.done = threading.Event()
        self.sample = None
        self.error = None
        self.gen = None


class _Lease:
    __slots__ = ("holder", "period", "deadline")

    def __init__(self, holder, period, deadline):
        self.holder, self.period, self.deadline = holder, period, deadline


class _Budget:
    """A token bucket bounding what unauthenticated input may add to the log."""

    def __init__(self, rate: float, burst: int):
        self.rate, self.burst = float(rate), float(burst)
        self.tokens = float(burst)
        self.t = time.monotonic()
        self.suppressed = 0
        self.lock = threading.Lock()

    def take(self, n: int = 1) -> bool:
        with self.lock:
            now = time.monotonic()
            self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
            self.t = now
            if self.tokens >= n:
                self.tokens -= n
                return True
            self.suppressed += 1
            return False

    def drain(self) -> int:
        with self.lock:
            n, self.suppressed = self.suppressed, 0
            return n


_FIELDS = {
    "hello": {"v", "op", "cn", "ts"},
    "push": {"v", "op", "nonce", "seq", "ts", "tau", "map", "force", "reason"},
    "read": {"v", "op", "nonce", "seq", "ts"},
    "lease": {"v", "op", "nonce", "seq", "ts", "period"},
    "heartbeat": {"v", "op", "nonce", "seq", "ts"},
    "release": {"v", "op", "nonce", "seq", "ts"},
}


def _is_hex(s, n) -> bool:
    return isinstance(s, str) and len(s) == n and set(s) <= _HEX


def _check_structure(body: dict) -> str:
    """The op of a well-formed request body; ProtocolError('malformed') otherwise."""
    op = body.get("op")
    if not isinstance(op, str) or op not in _FIELDS:
        raise ProtocolError("malformed", f"unknown op {op!r:.40}; known ops: {sorted(_FIELDS)}")
    want = _FIELDS[op]
    missing, extra = want - set(body), set(body) - want
    if missing:
        raise ProtocolError("malformed", f"op {op!r} lacks field(s) {sorted(missing)}")
    if extra:
        raise ProtocolError("malformed", f"op {op!r} has unknown field(s) {sorted(extra)[:5]}")
    if not is_finite_number(body["ts"]):
        raise ProtocolError("malformed", "ts must be a finite number (host clock, Unix seconds)")
    if op == "hello":
        if not _is_hex(body["cn"], 32):
            raise ProtocolError("malformed", "cn must be 32 lowercase hex digits (a fresh client nonce)")
        return op
    if not _is_hex(body["nonce"], 32):
        raise ProtocolError("malformed", "nonce must be the 32 hex digits the rig sent in its hello reply")
    seq = body["seq"]
    if type(seq) is not int or not 1 <= seq < 2 ** 63:
        raise ProtocolError("malformed", "seq must be an integer in [1, 2**63)")
    if op == "push":
        tau = body["tau"]
        if not isinstance(tau, list) or len(tau) != 2:
            raise ProtocolError("malformed", "tau must be a list of the two delays [tau1, tau2] in seconds")
        m = body["map"]
        if not (m == "" or _is_hex(m, 64)):
            raise ProtocolError("malformed", "map must be '' or the 64 hex digits of the map file's sha256")
        if type(body["force"]) is not bool:
            raise ProtocolError("malformed", "force must be true or false")
        r = body["reason"]
        if r is not None and (not isinstance(r, str) or len(r) > 1000):
            raise ProtocolError("malformed", "reason must be null or a string of at most 1000 characters")
    if op == "lease":
        p = body["period"]
        if not is_finite_number(p):
            raise ProtocolError("malformed", "period must be a finite number of seconds")
    return op


class Rig(Transports):
    """The reference controller and emulator. Use as a context manager or call start()/stop().

    Arguments:
        key: raw key bytes or the path of the key file (at least 32 bytes).
        config: a :class:`RigConfig`.
        log: path of the append-only audit log (JSON lines); ``None`` keeps no file (tests only).
    """

    def __init__(self, key, config: RigConfig | None = None, log=None):
        self._key = load_key(key)
        self.config = cfg = config if config is not None else RigConfig()
        self.dt = SAMPLE_PERIOD
        self._hz = round(1.0 / SAMPLE_PERIOD)
        self.min_samples = int(round(INHERENT_DELAY / self.dt))
        self.max_samples = steps_up_to(cfg.max_delay, self.dt)
        if self.max_samples < self.min_samples:
            raise ValueError(
                f"max_delay = {cfg.max_delay} s is below the inherent delay {INHERENT_DELAY} s; "
                "the buffers must hold at least the inherent delay"
            )
        if cfg.safe is not None:
            try:
                s1 = self._samples(cfg.safe[0], "safe tau1")
                s2 = self._samples(cfg.safe[1], "safe tau2")
            except ProtocolError as exc:
                raise ValueError(f"the configured safe pair is not pushable: {exc}") from None
            self._safe = (s1, s2)
        else:
            self._safe = None
        start = self._safe or (self.min_samples, self.min_samples)
        self.boot = secrets.token_hex(8)

        sysm = cfg.system if cfg.system is not None else cart_pendulum()
        #: sha256 of the canonical JSON of the system the rig runs (reported in hello and read)
        self.system_digest = system_digest(sysm)
        plant_sys = sysm if cfg.plant_params is None else cart_pendulum(cfg.plant_params)
        self._plant = make_plant(cfg.plant, plant_sys, self.dt)
        self._K1 = [float(v) for v in sysm.K1]
        self._K2 = [float(v) for v in sysm.K2]
        self._x = [float(v) for v in cfg.x0]
        if len(self._x) != 4:
            raise ValueError("RigConfig.x0 must have 4 entries (x, theta, x', theta')")

        L = self.max_samples + 1
        self._L = L
        self._buf1 = [0.0] * L  # channel 1 (cart): u1 = K1 e
        self._buf2 = [0.0] * L  # channel 2 (pendulum): u2 = K2 e
        self._tr1 = [0] * _TRACE
        self._tr2 = [0] * _TRACE

        self._force = InForce(start[0], start[1], 0, "", "start")
        self._gen = 0  # bumped whenever the rig changes the pair by itself
        self._k = 0
        self._mailbox = None
        self._mb_lock = threading.Lock()
        self._lease = None
        self._lease_lock = threading.Lock()
        self._lock = threading.Lock()  # request handling (sessions, caches)
        self._last_push = None  # (digest, reply frame, gen)
        self._applies = 0
        self._fault = None
        self._motors = True
        self._late = 0
        self._missed = 0
        self._sensor_dead = False
        self._stall = 0.0
        self._last_tick = None
        self._sid = 0
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._servers: list[socket.socket] = []
        self._slots = threading.BoundedSemaphore(cfg.max_connections)
        self._hellos: dict = {}  # cn -> expiry (monotonic): a hello is answered once
        self._budget = _Budget(cfg.unauth_log_rate, cfg.unauth_log_burst)
        self._summary_t = time.monotonic()
        self._started = False
        self.log = AuditLog(log, key=self._key, max_bytes=cfg.log_max_bytes, keep=cfg.log_keep, owner=self.boot)
        self.log.record(
            "event", event="boot", boot=self.boot, version=VERSION, dt=self.dt,
            inherent=self._sec(self.min_samples), max_delay=self._sec(self.max_samples),
            safe=None if self._safe is None else [self._sec(n) for n in self._safe],
            system=self.system_digest,
        )

    # -------------------------------------------------------------------------------------------
    # life cycle
    # -------------------------------------------------------------------------------------------

    def start(self) -> "Rig":
        if self._started:
            return self
        self._started = True
        self._last_tick = time.perf_counter()
        for target, name in ((self._run_loop, "rig-loop"), (self._run_watchdog, "rig-watchdog")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self, timeout: float = 5.0) -> None:
        if self._stopping.is_set():
            return
        self._stopping.set()
        for s in self._servers:
            try:
                s.close()
            except OSError:
                pass
        deadline = time.monotonic() + timeout
        for t in list(self._threads):
            t.join(max(0.0, deadline - time.monotonic()))
        self._log_suppressed(force=True)
        self.log.record("event", event="stop", boot=self.boot, sample=self._k, dropped=self.log.dropped)
        self.log.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # -------------------------------------------------------------------------------------------
    # the real-time loop
    # -------------------------------------------------------------------------------------------

    def _run_loop(self):
        dt = self.dt
        limit = self.config.overrun_limit
        t0 = time.perf_counter()
        k = 0
        stop = self._stopping
        while not stop.is_set():
            target = t0 + k * dt
            now = time.perf_counter()
            if now < target:
                time.sleep(target - now)
                continue
            late = now - target
            if late > limit and self._fault is None:
                self._set_fault(f"loop overrun: sample {k} started {late * 1e3:.0f} ms late "
                                f"(limit {limit * 1e3:.0f} ms)", k)
            elif late > 1.5 * dt:
                self._late += 1
            self._tick(k)
            k += 1
            self._k = k
            self._last_tick = time.perf_counter()
            if self._stall:
                s, self._stall = self._stall, 0.0
                time.sleep(s)

    def _tick(self, k: int) -> None:
        lease = self._lease
        if lease is not None and time.monotonic() > lease.deadline:
            self._expire_lease(lease, k)
        sw = self._mailbox
        if sw is not None and self._mb_lock.acquire(False):
            try:
                sw, self._mailbox = self._mailbox, None
            finally:
                self._mb_lock.release()
            if sw is not None:
                if self._fault is not None:
                    sw.error = self._fault
                else:
                    self._force = InForce(sw.n1, sw.n2, k, sw.map_hash, "push")
                    self._applies += 1
                    sw.sample = k
                    sw.gen = self._gen
                sw.done.set()
        # sensor
        x = self._read_sensor()
        if x is None:
            self._missed += 1
            if self._missed * self.dt >= self.config.sensor_timeout and self._fault is None:
                self._set_fault(f"sensor timeout: no reading for {self._missed} samples "
                                f"(limit {self.config.sensor_timeout * 1e3:.0f} ms)", k)
            x = self._x
        else:
            self._missed = 0
        # the two feedback channels, each through its own ring buffer
        f = self._force
        K1, K2 = self._K1, self._K2
        u1 = -(K1[0] * x[0] + K1[1] * x[1] + K1[2] * x[2] + K1[3] * x[3])
        u2 = -(K2[0] * x[0] + K2[1] * x[1] + K2[2] * x[2] + K2[3] * x[3])
        L = self._L
        i = k % L
        self._buf1[i] = u1
        self._buf2[i] = u2
        V = self._buf1[(k - f.n1) % L] + self._buf2[(k - f.n2) % L]
        j = k % _TRACE
        self._tr1[j] = f.n1
        self._tr2[j] = f.n2
        if not self._motors:
            V = 0.0
        elif V > _V_MAX:
            V = _V_MAX
        elif V < -_V_MAX:
            V = -_V_MAX
        self._plant_step(V)

    def _read_sensor(self):
        """The encoders (emulated: the plant state); None when the reading timed out."""
        if self._sensor_dead:
            return None
        return self._x

    def _plant_step(self, V: float) -> None:
        self._x = self._plant.step(self._x, V)

    def _set_fault(self, message: str, k: int) -> None:
        if self._fault is None:
            self._motors = False
            self._fault = message
            self.log.record_nowait("event", event="fault", message=message, sample=k)

    def _expire_lease(self, lease: _Lease, k: int) -> None:
        with self._lease_lock:
            if self._lease is not lease or time.monotonic() <= lease.deadline:
                return
            self._lease = None
        self._gen += 1
        if self._safe is not None:
            self._force = InForce(self._safe[0], self._safe[1], k, "", "fallback")
            self.log.record_nowait(
                "event", event="lease-expired", sample=k, period=lease.period,
                fallback=[self._sec(self._safe[0]), self._sec(self._safe[1])],
            )
        else:
            self.log.record_nowait("event", event="lease-expired", sample=k, period=lease.period,
                                   fallback="motors-off")
            self._set_fault(f"supervised lease expired at sample {k} (host silent for more than "
                            f"{lease.period} s); motors off", k)

    def _run_watchdog(self):
        limit = self.config.overrun_limit
        while not self._stopping.wait(min(0.01, limit / 4)):
            last = self._last_tick
            if self._fault is None and last is not None and time.perf_counter() - last > limit:
                self._set_fault(f"watchdog: the loop has not ticked for more than {limit * 1e3:.0f} ms "
                                f"(stalled after sample {self._k})", self._k)

    # -------------------------------------------------------------------------------------------
    # inspection and fault injection (in-process only; not reachable over the protocol)
    # -------------------------------------------------------------------------------------------

    @property
    def sample(self) -> int:
        return self._k

    @property
    def applies(self) -> int:
        """How many pushes the loop has applied."""
        return self._applies

    @property
    def fault(self):
        return self._fault

    def in_force(self) -> InForce:
        return self._force

    def trace(self, start: int | None = None, stop: int | None = None) -> list[tuple[int, int, int]]:
        """(k, n1, n2) actually used by the loop for samples start..stop-1 (the last 8192 at most)."""
        now = self._k
        lo = max(0, now - _TRACE + 1) if start is None else max(start, now - _TRACE + 1, 0)
        hi = now if stop is None else min(stop, now)
        return [(k, self._tr1[k % _TRACE], self._tr2[k % _TRACE]) for k in range(lo, hi)]

    def inject(self, fault: str, seconds: float = 0.0) -> None:
        """Emulate a fault: ``"sensor"`` (encoders stop answering) or ``"stall"`` (one sample hangs)."""
        if fault == "sensor":
            self._sensor_dead = True
        elif fault == "stall":
            self._stall = float(seconds)
        else:
            raise ValueError(f"unknown fault {fault!r}; use 'sensor' or 'stall'")

    @property
    def state(self) -> tuple:
        """The emulated plant state (x, theta, x', theta')."""
        return tuple(self._x)

    def advance(self, n: int) -> None:
        """Run n samples at once, off the clock (only before :meth:`start`; for tests and studies)."""
        if self._started:
            raise RuntimeError("advance() runs the loop off the clock; the real-time loop is running")
        for _ in range(int(n)):
            self._tick(self._k)
            self._k += 1

    def wait_sample(self, k: int, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        while self._k < k:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.001)
        return True

    # -------------------------------------------------------------------------------------------
    # requests (connection threads; never the loop)
    # -------------------------------------------------------------------------------------------

    def _sec(self, n: int) -> float:
        """Samples -> seconds, exactly as the decimal (9 -> 0.009, not 9 * 0.001)."""
        return n / self._hz

    def _samples(self, tau, name) -> int:
        return delay_samples(tau, name, self.dt, self.min_samples, self.max_samples)

    def _next_id(self) -> int:
        with self._lock:
            self._sid += 1
            return self._sid

    def new_session(self, peer: str) -> Session:
        sess = Session(self._next_id(), peer)
        self.log.record("event", event="connect", conn=sess.id, peer=peer)
        return sess

    def end_session(self, sess: Session, why: str = "closed") -> None:
        self.log.record("event", event="disconnect", conn=sess.id, peer=sess.peer, why=why, lines=sess.lines,
                        unauth_lines=sess.bad, unauth_bytes=sess.bad_bytes, unauth_logged=sess.bad_logged)

    def _reply(self, body: dict) -> bytes:
        return encode_frame(self._key, REPLY_PREFIX, {"v": VERSION, "boot": self.boot, **body})

    def _error(self, code, message, req=None, sess=None) -> bytes:
        return self._reply({
            "ok": False, "error": code, "message": message,
            "op": req.get("op") if isinstance(req, dict) and isinstance(req.get("op"), str) else None,
            "re": req.get("seq") if isinstance(req, dict) and type(req.get("seq")) is int else None,
            "nonce": req.get("nonce") if isinstance(req, dict) and _is_hex(req.get("nonce"), 32) else None,
            "cn": req.get("cn") if isinstance(req, dict) and _is_hex(req.get("cn"), 32) else None,
        })

    @staticmethod
    def _shown(line, limit=MAX_FRAME + 2) -> str:
        if line is TOO_LONG:
            return "<over-long line dropped>"
        return line[:limit].decode("ascii", "backslashreplace")

    def handle_line(self, sess: Session, line) -> bytes:
        """The reply frame to one received line (every line gets exactly one reply).

        Authenticated frames of a session are logged whole; anything else (garbage, a bad MAC, a
        frame replayed outside its session) is logged bounded: the first ``unauth_log_lines`` of the
        link (first bytes and length) within the global budget, the rest only counted."""
        t = time.time()
        sess.lines += 1
        sess.authed_line = False
        try:
            reply = self._handle(sess, line)
        except Exception as exc:  # noqa: BLE001 - the rig must never crash on input
            reply = self._error("internal", f"internal error while handling the frame ({type(exc).__name__}); "
                                "nothing was applied; report this with the audit log")
        if sess.authed_line:
            sess.last_auth = time.monotonic()
        if sess.authed_line and sess.nonce is not None:
            self.log.record("in", conn=sess.id, frame=self._shown(line), t=t)
            self.log.record("out", conn=sess.id, frame=reply.decode("ascii").rstrip("\n"))
        else:
            self._log_bounded(sess, line, reply, t)
        return reply

    def _log_bounded(self, sess: Session, line, reply: bytes, t: float) -> None:
        n = (MAX_FRAME + 3) if line is TOO_LONG else len(line)
        sess.bad += 1
        sess.bad_bytes += n
        if sess.bad_logged < self.config.unauth_log_lines and self._budget.take(2):
            sess.bad_logged += 1
            self.log.record_nowait("in", conn=sess.id, frame=self._shown(line, 200), bytes=n, bounded=True, t=t)
            self.log.record_nowait("out", conn=sess.id, frame=reply.decode("ascii").rstrip("\n"))

    def _log_suppressed(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._summary_t < 10.0:
            return
        self._summary_t = now
        n = self._budget.drain()
        if n:
            self.log.record_nowait("event", event="unauth-suppressed", records=n,
                                   detail="records of unauthenticated input left out (log budget); counted only")

    def _handle(self, sess: Session, line) -> bytes:
        if line is TOO_LONG:
            return self._error("malformed", f"frame longer than {MAX_FRAME} bytes was dropped; nothing applied")
        try:
            body, signed = decode_frame(self._key, REQUEST_PREFIX, line)
        except ProtocolError as exc:
            return self._error(exc.code, f"{exc}; nothing applied")
        sess.authed_line = True
        digest = hashlib.sha256(signed).digest()
        with self._lock:
            lp = self._last_push
            if lp is not None and lp[2] == self._gen and hmac.compare_digest(lp[0], digest):
                self.log.record("event", event="resend", conn=sess.id, what="last applied push")
                return lp[1]
            if sess.last is not None and hmac.compare_digest(sess.last[0], digest):
                self.log.record("event", event="resend", conn=sess.id, what="last request of this session")
                return sess.last[1]
            try:
                op = _check_structure(body)
            except ProtocolError as exc:
                return self._error(exc.code, f"{exc}; nothing applied", body)
            stale = self._stale_ts(body)
            if op == "hello":
                if stale is not None:
                    return stale
                now = time.monotonic()
                if body["cn"] in self._hellos and self._hellos[body["cn"]] > now:
                    return self._error(
                        "replay", "this hello (its client nonce cn) was already answered: a replayed frame; "
                        "a live host sends every hello with a fresh random cn", body)
                if len(self._hellos) > 4096:
                    self._hellos = {c: e for c, e in self._hellos.items() if e > now}
                self._hellos[body["cn"]] = now + 2 * self.config.window + 1.0
                sess.nonce = secrets.token_hex(16)
                sess.seq = 0
                sess.last = None
                return self._reply({
                    "ok": True, "op": "hello", "cn": body["cn"], "nonce": sess.nonce, "re": None,
                    "dt": self.dt, "inherent": self._sec(self.min_samples),
                    "max_delay": self._sec(self.max_samples), "time": time.time(),
                    "system": self.system_digest,
                })
            if sess.nonce is None or body["nonce"] != sess.nonce:
                return self._error(
                    "stale_session",
                    "the frame belongs to another session (an earlier connection, or the rig restarted "
                    "since); rejected as a replay. A live host starts a new session with hello", body)
            if body["seq"] <= sess.seq:
                return self._error(
                    "replay",
                    f"old sequence number {body['seq']} (this session is at {sess.seq}); rejected as a "
                    "replay. Send each new request with a larger seq", body)
            if stale is not None:
                return stale
            sess.seq = body["seq"]
            self._renew(sess)
            if op == "push":
                reply, gen = self._op_push(sess, body)
                if gen is not None:
                    self._last_push = (digest, reply, gen)
            else:
                reply = getattr(self, "_op_" + op)(sess, body)
            sess.last = (digest, reply)
            return reply

    def _stale_ts(self, body):
        """The replay refusal for a timestamp outside the window, or None."""
        skew = float(body["ts"]) - time.time()
        if abs(skew) <= self.config.window:
            return None
        return self._error(
            "replay",
            f"stale timestamp: the frame's ts is {skew:+.1f} s off the rig's clock (window "
            f"+/- {self.config.window:g} s); rejected as a replay. If this is a fresh request, "
            "synchronise the host clock with the rig (NTP)", body)

    def _renew(self, sess):
        with self._lease_lock:
            lease = self._lease
            if lease is not None and lease.holder == sess.nonce:
                lease.deadline = time.monotonic() + lease.period

    def _base(self, body, **extra) -> dict:
        return {"ok": True, "op": body["op"], "re": body["seq"], "nonce": body["nonce"], **extra}

    def _op_push(self, sess, body):
        """(reply, generation of the applied pair or None when nothing was applied)."""
        if body["force"] and not (body["reason"] or "").strip():
            return self._error("force_reason", "force is set without a reason; give a reason (it goes into "
                               "the rig's audit log) or drop force", body), None
        try:
            n1 = self._samples(body["tau"][0], "tau1")
            n2 = self._samples(body["tau"][1], "tau2")
        except ProtocolError as exc:
            return self._error(exc.code, f"{exc}; nothing applied", body), None
        if self._fault is not None:
            return self._error("fault", f"the rig is in a latched fault ({self._fault}); motors are off and "
                               "nothing was applied. Inspect the rig, then restart the controller", body), None
        sw = _Swap(n1, n2, body["map"])
        with self._mb_lock:
            self._mailbox = sw
        if not sw.done.wait(self.config.ack_timeout):
            with self._mb_lock:
                withdrawn = self._mailbox is sw
                if withdrawn:
                    self._mailbox = None
            if withdrawn:
                return self._error("timeout", f"the loop did not take the pair within {self.config.ack_timeout} s "
                                   "(stalled or stopped); nothing was applied. Read the rig status", body), None
            if not sw.done.wait(5.0):  # taken by the loop: it finishes within the same sample
                return self._error("internal", "the loop took the pair but did not confirm it; read the rig "
                                   "status to see what is in force", body), None
        if sw.error is not None:
            return self._error("fault", f"the rig is in a latched fault ({sw.error}); nothing was applied",
                               body), None
        self.log.record("event", event="apply", conn=sess.id, samples=[n1, n2], sample=sw.sample,
                        map=body["map"], force=body["force"], reason=body["reason"])
        reply = self._reply(self._base(body, applied=[self._sec(n1), self._sec(n2)], samples=[n1, n2],
                                       sample=sw.sample, map=body["map"]))
        return reply, sw.gen

    def _status(self, sess=None) -> dict:
        f = self._force
        lease = self._lease
        mode = "fault" if self._fault is not None else ("fallback" if f.origin == "fallback" else "run")
        return {
            "tau": [self._sec(f.n1), self._sec(f.n2)], "samples": [f.n1, f.n2], "sample": f.since,
            "now": self._k, "map": f.map_hash, "origin": f.origin, "mode": mode, "fault": self._fault,
            "lease": None if lease is None else {
                "period": lease.period, "yours": sess is not None and lease.holder == sess.nonce,
                "expires_in": max(0.0, lease.deadline - time.monotonic()),
            },
            "late_samples": self._late, "system": self.system_digest,
        }

    def status(self) -> dict:
        return self._status()

    def _op_read(self, sess, body) -> bytes:
        return self._reply(self._base(body, **self._status(sess)))

    def _op_lease(self, sess, body) -> bytes:
        p = float(body["period"])
        lo, hi = self.config.min_lease, self.config.max_lease
        if not lo <= p <= hi:
            return self._error("bad_value", f"lease period {p!r} s is outside [{lo:g}, {hi:g}] s; pick a "
                               "heartbeat period in that range", body)
        with self._lease_lock:
            previous = self._lease
            self._lease = _Lease(sess.nonce, p, time.monotonic() + p)
        self.log.record("event", event="lease", conn=sess.id, period=p,
                        replaced=previous is not None and previous.holder != sess.nonce)
        fb = "motors-off" if self._safe is None else [self._sec(self._safe[0]), self._sec(self._safe[1])]
        return self._reply(self._base(body, period=p, fallback=fb))

    def _no_lease(self, body) -> bytes:
        return self._error("no_lease", "this session holds no supervised lease (it expired and the rig fell "
                           "back, it was released, or another host took it over); read the status and "
                           "open a new lease", body)

    def _op_heartbeat(self, sess, body) -> bytes:
        with self._lease_lock:
            lease = self._lease
            if lease is None or lease.holder != sess.nonce:
                return self._no_lease(body)
            left = lease.deadline - time.monotonic()
        return self._reply(self._base(body, expires_in=left))

    def _op_release(self, sess, body) -> bytes:
        with self._lease_lock:
            lease = self._lease
            if lease is None or lease.holder != sess.nonce:
                return self._no_lease(body)
            self._lease = None
        self.log.record("event", event="release", conn=sess.id)
        return self._reply(self._base(body, released=True))


__all__ = ["Rig", "RigConfig", "InForce", "Session", "key_file_warning"]
