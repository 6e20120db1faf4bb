"""The simulation's JAX kernel (:func:`jaxctcr.simulate`): the plant of eqs. (1)-(2), (5), (7),
(12) (or eq. (15)), the 1 kHz digital controller or the continuous law of eq. (19), RK4, and the
lax.scan over samples of one segment; one compilation per static :class:`_Config`. The model and
its choices are described in :mod:`jaxctcr._sim.simulate`, which validates the inputs and builds
:class:`_Params` and the initial :class:`_Carry`."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._examples.rig import CartPendulum

#: Past this absolute size of any state a run is frozen (diverged) to avoid overflow.
_FREEZE = 1e6

# --------------------------------------------------------------------------------------------
# The kernel: one delay pair, R runs (the run and its undisturbed twin) side by side
# --------------------------------------------------------------------------------------------

class _Config(NamedTuple):
    """Static (shape- and branch-defining) settings; one compilation per distinct value."""

    linear: bool
    digital: bool
    substeps: int
    record_every: int
    seg_blocks: int
    buffer: int          # ring-buffer length (samples if digital, integration steps if not)
    n_dist: int
    runs: int            # 1, or 2 with the undisturbed twin
    filtered: bool
    limited: bool
    friction: bool
    stiction: bool


class _Params(NamedTuple):
    """Traced parameters shared by every delay pair (a pytree of float64 / int64 arrays)."""

    M: jax.Array
    m: jax.Array
    l: jax.Array
    J: jax.Array          # I + m l^2
    g: jax.Array
    alpha: jax.Array
    beta: jax.Array
    b: jax.Array
    b0: jax.Array
    c: jax.Array
    c0: jax.Array
    A: jax.Array          # (4, 4) eq. (15)
    B: jax.Array          # (4,)
    K: jax.Array          # (2, 4): K1, K2 (zero without control)
    h: jax.Array
    dt: jax.Array
    amp: jax.Array
    omega: jax.Array
    res: jax.Array        # (2,) encoder resolutions (x, theta); 0 = exact
    wc: jax.Array
    vlim: jax.Array
    veps: jax.Array
    tau_stick: jax.Array
    dist_k: jax.Array     # (n_dist,) sample index
    dist_pend: jax.Array  # (n_dist,) 1.0 for a pendulum impulse, 0.0 for the motor
    dist_size: jax.Array  # (n_dist,) N s
    k_rms0: jax.Array
    n_total: jax.Array
    x_bound: jax.Array
    th_bound: jax.Array


class _Carry(NamedTuple):
    q: jax.Array          # (R, 4) plant state (x, theta, x', theta')
    buf: jax.Array        # (R, L, 2) channel outputs u_j = K_j e
    p_prev: jax.Array     # (R, 2) last measured positions
    v_est: jax.Array      # (R, 2) velocity estimates
    frozen: jax.Array     # (R,) bool
    freeze_k: jax.Array   # (R,) first sample frozen, -1 if never
    sse: jax.Array
    cnt: jax.Array
    max_th: jax.Array
    exceed_k: jax.Array
    n_sat: jax.Array


def _reference(prm: _Params, t):
    """eq. (24) as the full reference state r = (x_d, 0, x_d', 0)."""
    s, c = jnp.sin(prm.omega * t), jnp.cos(prm.omega * t)
    z = jnp.zeros_like(s)
    return jnp.stack([prm.amp * s, z, prm.amp * prm.omega * c, z], axis=-1)


def _rhs(cfg: _Config, prm: _Params, q, V):
    """q' for R runs: q (R, 4), V (R,)."""
    if cfg.linear:
        return q @ prm.A.T + V[:, None] * prm.B
    x, th, v, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    s, co = jnp.sin(th), jnp.cos(th)
    mlc = prm.m * prm.l * co
    a11 = prm.M + prm.m
    Q1 = prm.alpha * V - prm.beta * v + prm.m * prm.l * w * w * s - prm.b * v
    Q2 = prm.m * prm.g * prm.l * s - prm.c * w
    if cfg.friction:
        Q2 = Q2 - prm.c0 * jnp.sign(w)
        if cfg.stiction:
            xdd_s = -v / prm.tau_stick
            thdd_s = (Q2 - mlc * xdd_s) / prm.J
            F_hold = Q1 - a11 * xdd_s - mlc * thdd_s       # friction that would hold the cart
            zone = jnp.abs(v) <= prm.veps
            stuck = zone & (jnp.abs(F_hold) <= prm.b0)
            F_slip = prm.b0 * jnp.where(zone, jnp.sign(F_hold), jnp.sign(v))
            Fc = jnp.where(stuck, F_hold, F_slip)
        else:
            Fc = prm.b0 * jnp.sign(v)
        Q1 = Q1 - Fc
    det = a11 * prm.J - mlc * mlc
    xdd = (prm.J * Q1 - mlc * Q2) / det
    thdd = (a11 * Q2 - mlc * Q1) / det
    return jnp.stack([v, w, xdd, thdd], axis=-1)


def _rk4(cfg, prm, q, V_at):
    """One RK4 step of dt; V_at(stage_fraction, q_stage) gives the voltage at each stage."""
    dt = prm.dt
    k1 = _rhs(cfg, prm, q, V_at(0.0, q))
    q2 = q + 0.5 * dt * k1
    k2 = _rhs(cfg, prm, q2, V_at(0.5, q2))
    q3 = q + 0.5 * dt * k2
    k3 = _rhs(cfg, prm, q3, V_at(0.5, q3))
    q4 = q + dt * k3
    k4 = _rhs(cfg, prm, q4, V_at(1.0, q4))
    return q + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def _impulse(cfg, prm, q, k):
    """Velocity jump of run 0 from the disturbances at sample k: M(theta) dq' = J."""
    if cfg.n_dist == 0:
        return q
    hit = (prm.dist_k == k).astype(q.dtype)
    Jx = jnp.sum(hit * prm.dist_size)
    co = jnp.float64(1.0) if cfg.linear else jnp.cos(q[0, 1])
    Jth = jnp.sum(hit * prm.dist_size * prm.dist_pend) * 2.0 * prm.l * co
    mlc = prm.m * prm.l * co
    a11 = prm.M + prm.m
    det = a11 * prm.J - mlc * mlc
    dv = (prm.J * Jx - mlc * Jth) / det
    dw = (a11 * Jth - mlc * Jx) / det
    return q.at[0, 2].add(dv).at[0, 3].add(dw)


def _limit(cfg, prm, V):
    return jnp.clip(V, -prm.vlim, prm.vlim) if cfg.limited else V


def _sample(cfg: _Config, prm: _Params, d, carry: _Carry, k):
    """One controller sample [kh, (k+1)h) for the R runs of one delay pair."""
    L = cfg.buffer
    q = _impulse(cfg, prm, carry.q, k)
    t = k * prm.h
    r = _reference(prm, t)
    p_prev, v_est, buf = carry.p_prev, carry.v_est, carry.buf
    if cfg.digital:
        pos = q[:, :2]
        res = prm.res
        pm = jnp.where(res > 0, res * jnp.round(pos / jnp.where(res > 0, res, 1.0)), pos)
        if cfg.filtered:
            v = (v_est + prm.wc * (pm - p_prev)) / (1.0 + prm.wc * prm.h)
        else:
            v = q[:, 2:]
        e = r[None, :] - jnp.concatenate([pm, v], axis=-1)
        buf = buf.at[:, k % L, :].set(e @ prm.K.T)
        V_raw = buf[:, (k - d[0]) % L, 0] + buf[:, (k - d[1]) % L, 1]
        V = _limit(cfg, prm, V_raw)
        p_prev, v_est = pm, v

        def sub(_, qq):
            return _rk4(cfg, prm, qq, lambda frac, qs: V)

        qn = jax.lax.fori_loop(0, cfg.substeps, sub, q)
    else:
        def sub(i, state):
            qq, bb, V0, V0raw = state
            n = k * cfg.substeps + i
            tn = n * prm.dt
            bb = bb.at[:, n % L, :].set((_reference(prm, tn)[None, :] - qq) @ prm.K.T)
            lag0 = jnp.stack([bb[:, (n - d[j]) % L, j] for j in range(2)], axis=-1)
            lag1 = jnp.stack([bb[:, (n - d[j] + 1) % L, j] for j in range(2)], axis=-1)
            now = d[None, :] == 0

            def V_at_raw(frac, qs):
                cur = (_reference(prm, tn + frac * prm.dt)[None, :] - qs) @ prm.K.T
                if frac == 0.0:
                    lag = lag0
                elif frac == 1.0:
                    lag = lag1
                else:
                    lag = 0.5 * (lag0 + lag1)
                return jnp.sum(jnp.where(now, cur, lag), axis=-1)

            v0raw = V_at_raw(0.0, qq)
            qq = _rk4(cfg, prm, qq, lambda frac, qs: _limit(cfg, prm, V_at_raw(frac, qs)))
            first = i == 0
            return (qq, bb, jnp.where(first, _limit(cfg, prm, v0raw), V0),
                    jnp.where(first, v0raw, V0raw))

        zero = jnp.zeros(q.shape[0], q.dtype)
        qn, buf, V, V_raw = jax.lax.fori_loop(0, cfg.substeps, sub, (q, buf, zero, zero))

    bad = ~jnp.all(jnp.isfinite(qn), axis=-1) | (jnp.max(jnp.abs(qn), axis=-1) > _FREEZE)
    frozen = carry.frozen | bad
    freeze_k = jnp.where((carry.freeze_k < 0) & bad, k, carry.freeze_k)
    qn = jnp.where(frozen[:, None], q, qn)

    # run-0 statistics at the sample instant t_k
    valid = k < prm.n_total
    err = r[0] - q[0, 0]
    in_rms = valid & (k >= prm.k_rms0)
    finite = jnp.all(jnp.isfinite(q[0])) & ~carry.frozen[0]
    out = valid & (~finite | (jnp.abs(q[0, 1]) > prm.th_bound) | (jnp.abs(err) > prm.x_bound))
    new = _Carry(
        q=qn, buf=buf, p_prev=p_prev, v_est=v_est, frozen=frozen, freeze_k=freeze_k,
        sse=carry.sse + jnp.where(in_rms, err * err, 0.0),
        cnt=carry.cnt + in_rms.astype(carry.cnt.dtype),
        max_th=jnp.maximum(carry.max_th, jnp.where(valid, jnp.abs(q[0, 1]), 0.0)),
        exceed_k=jnp.where((carry.exceed_k < 0) & out, k, carry.exceed_k),
        n_sat=carry.n_sat + (valid & (jnp.abs(V_raw[0]) > prm.vlim)).astype(carry.n_sat.dtype),
    )
    if cfg.runs == 2:
        dev = jnp.hypot(q[0, 0] - q[1, 0], prm.l * (q[0, 1] - q[1, 1]))
    else:
        dev = jnp.zeros((), q.dtype)
    return new, (q[0], V[0], dev)


def _segment(cfg: _Config, prm: _Params, carry: _Carry, k0, d):
    """seg_blocks blocks of record_every samples from sample k0: the recorded series per block."""

    def block(c, b):
        ks = k0 + b * cfg.record_every + jnp.arange(cfg.record_every)
        c, (qs, Vs, devs) = jax.lax.scan(functools.partial(_sample, cfg, prm, d), c, ks)
        return c, (qs[0], Vs[0], jnp.max(devs))

    return jax.lax.scan(block, carry, jnp.arange(cfg.seg_blocks))


@functools.lru_cache(maxsize=32)
def _compiled(cfg: _Config):
    kernel = functools.partial(_segment, cfg)
    return jax.jit(jax.vmap(kernel, in_axes=(None, 0, None, 0)))


# --------------------------------------------------------------------------------------------
# The initial state: run 0 at rest, run 1 (the undisturbed twin) at rest or on the steady state
# --------------------------------------------------------------------------------------------

def _steady_state(rig: CartPendulum, taus, amp, omega):
    """X with x_ss(t) = Im(X e^{i omega t}) for the linear loop eq. (19) tracking eq. (24)."""
    A, B = rig.A, rig.B
    R = amp * np.array([1.0, 0.0, 1j * omega, 0.0])
    out = np.zeros(taus.shape[:-1] + (4,), dtype=np.complex128)
    for i, (t1, t2) in enumerate(taus.reshape(-1, 2)):
        Kw = rig.K1 * np.exp(-1j * omega * t1) + rig.K2 * np.exp(-1j * omega * t2)
        X = np.linalg.solve(1j * omega * np.eye(4) - A + np.outer(B, Kw), B * (Kw @ R))
        out.reshape(-1, 4)[i] = X
    return out


def _initial_carry(cfg, rig, flat_taus, flat_d, x0, amp, omega, h, dt, K, ss_start, res):
    """Run 0 at rest at x0 with empty delay lines; run 1 the same, or on the steady state."""
    N, R, L = flat_taus.shape[0], cfg.runs, cfg.buffer
    q = np.broadcast_to(x0, (N, R, 4)).copy()
    buf = np.zeros((N, R, L, 2))
    res = np.asarray(res, dtype=np.float64)

    def quant(p):
        return np.where(res > 0, res * np.round(p / np.where(res > 0, res, 1.0)), p)

    p_prev = np.broadcast_to(quant(x0[:2]), (N, R, 2)).copy()
    v_est = np.broadcast_to(x0[2:], (N, R, 2)).copy()
    if ss_start and R == 2:
        X = _steady_state(rig, flat_taus, amp, omega)                  # (N, 4)

        def x_ss(t):                                                   # t (T,) -> (N, T, 4)
            return np.imag(X[:, None, :] * np.exp(1j * omega * t)[None, :, None])

        def r_of(t):
            return amp * np.stack([np.sin(omega * t), 0 * t, omega * np.cos(omega * t), 0 * t], axis=-1)

        q[:, 1] = x_ss(np.zeros(1))[:, 0]
        step = h if cfg.digital else dt
        n_hist = L - 1
        kk = -np.arange(1, n_hist + 1)                                 # k = -1 .. -(L-1)
        tk = kk * step
        e = r_of(tk)[None] - x_ss(tk)                                  # (N, T, 4)
        u = e @ K.T                                                    # (N, T, 2)
        buf[:, 1, kk % L, :] = u
        p_prev[:, 1] = quant(x_ss(np.array([-h]))[:, 0, :2])
        v_est[:, 1] = x_ss(np.zeros(1))[:, 0, 2:]
    z = np.zeros(N)
    return _Carry(
        q=jnp.asarray(q), buf=jnp.asarray(buf), p_prev=jnp.asarray(p_prev), v_est=jnp.asarray(v_est),
        frozen=jnp.zeros((N, R), dtype=bool), freeze_k=jnp.full((N, R), -1, dtype=jnp.int64), sse=jnp.asarray(z), cnt=jnp.zeros(N, dtype=jnp.int64),
        max_th=jnp.asarray(z), exceed_k=jnp.full(N, -1, dtype=jnp.int64),
        n_sat=jnp.zeros(N, dtype=jnp.int64),
    )
