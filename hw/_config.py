"""The rig emulator's configuration: timing, limits, the controller's system and the emulated plant."""

from __future__ import annotations

import dataclasses
import math

from jaxctcr.hw.protocol import MAX_FRAME, is_number

from ._audit import DEFAULT_KEEP, DEFAULT_MAX_BYTES


@dataclasses.dataclass(frozen=True)
class RigConfig:
    """Rig settings (seconds).

    Attributes:
        max_delay: the longest delay the ring buffers hold.
        safe: the pair in force at start-up and after a lease expires; ``None`` means motors off on
            lease expiry (start-up then uses the inherent delay on both channels).
        window: accepted |host timestamp - rig clock|.
        overrun_limit: a sample starting later than this, or the loop not ticking for this long,
            latches a fault (motors off).
        sensor_timeout: consecutive time without a sensor reading that latches a fault.
        ack_timeout: how long a request waits for the loop to take a new pair.
        max_connections: authenticated TCP sessions served at once (a further hello gets ``busy``).
        idle_timeout: an authenticated session with no authenticated frame for this long is closed
            (garbage never renews it).
        handshake_timeout: a TCP connection must complete an authenticated hello within this long
            after it was accepted (nothing it sends extends it), else it is closed.
        max_pending: connections waiting for their hello, served by one network thread without
            holding a session slot; when full, the oldest waiting one is dropped for a new one.
        pre_auth_lines, pre_auth_bytes: what a connection may send before its hello.
        unauth_log_lines: unauthenticated lines logged per connection (first bytes, length); the
            rest are counted in the connection's closing record.
        unauth_log_rate, unauth_log_burst: records per second (token bucket) that unauthenticated
            input may add to the log in all; beyond it they are counted in a summary record.
        log_max_bytes, log_keep: rotate the audit log at this size, keep this many old segments.
        min_lease, max_lease: bounds on the heartbeat period of a supervised lease.
        x0: initial plant state (x, theta, x', theta').
        plant: ``"nonlinear"`` (the simulation's equations) or ``"linear"`` (eq. (15), ZOH).
        system: the rig the controller runs (its gains K1, K2 and the digest it reports), a
            :class:`jaxctcr.CartPendulum`; None: Table I with eq. (18)'s gain.
        plant_params: the emulated plant's parameters (:class:`jaxctcr.RigParams`, e.g. from
            ``jaxctcr_rig.experiments.load_plant_params``); None: the controller's system's.
    """

    max_delay: float = 0.5
    safe: tuple | None = (0.007, 0.007)
    window: float = 10.0
    overrun_limit: float = 0.1
    sensor_timeout: float = 0.005
    ack_timeout: float = 1.0
    max_connections: int = 8
    idle_timeout: float = 300.0
    handshake_timeout: float = 2.0
    max_pending: int = 256
    pre_auth_lines: int = 16
    pre_auth_bytes: int = 65536
    unauth_log_lines: int = 2
    unauth_log_rate: float = 20.0
    unauth_log_burst: int = 200
    log_max_bytes: int = DEFAULT_MAX_BYTES
    log_keep: int = DEFAULT_KEEP
    min_lease: float = 0.01
    max_lease: float = 3600.0
    x0: tuple = (0.0, 0.02, 0.0, 0.0)
    plant: str = "nonlinear"
    system: object = None
    plant_params: object = None

    def __post_init__(self):
        if self.plant not in ("nonlinear", "linear"):
            raise ValueError(f"RigConfig.plant must be 'nonlinear' or 'linear'; got {self.plant!r}")
        from jaxctcr import CartPendulum, RigParams
        if self.system is not None and not isinstance(self.system, CartPendulum):
            raise ValueError(f"RigConfig.system must be a jaxctcr.CartPendulum; got {type(self.system).__name__}")
        if self.plant_params is not None and not isinstance(self.plant_params, RigParams):
            raise ValueError(f"RigConfig.plant_params must be a jaxctcr.RigParams; got {type(self.plant_params).__name__}")
        for name in ("max_delay", "window", "overrun_limit", "sensor_timeout", "ack_timeout",
                     "idle_timeout", "handshake_timeout", "min_lease", "max_lease", "unauth_log_rate"):
            v = getattr(self, name)
            if not is_number(v) or not math.isfinite(v) or v <= 0:
                unit = "records per second" if name == "unauth_log_rate" else "seconds"
                raise ValueError(f"RigConfig.{name} must be a finite number > 0 ({unit}); got {v!r}")
        for name, lo in (("max_connections", 1), ("max_pending", 1), ("pre_auth_lines", 1),
                         ("pre_auth_bytes", MAX_FRAME + 2), ("unauth_log_lines", 0), ("unauth_log_burst", 1),
                         ("log_max_bytes", 4096), ("log_keep", 0)):
            v = getattr(self, name)
            if type(v) is not int or v < lo:
                raise ValueError(f"RigConfig.{name} must be an int >= {lo}; got {v!r}")
        if self.safe is not None and (not isinstance(self.safe, (tuple, list)) or len(self.safe) != 2):
            raise ValueError(f"RigConfig.safe must be a pair of delays in seconds or None; got {self.safe!r}")
