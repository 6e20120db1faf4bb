"""The paper's cart-and-pendulum rig: Table I, the motor model eq. (5), eq. (15) and the LQR gain.

Sign convention (see the developers' brief): the control law V = K e with e = x_d - x and K of
eq. (18) is right, but in error coordinates the input enters with -B. In plant coordinates
x = (x, theta, x', theta') the regulated loop is

    x' = A x - B K1 x(t - tau1) - B K2 x(t - tau2),

with K1 = (K_1, 0, K_3, 0) the cart channel and K2 = (0, K_2, 0, K_4) the pendulum channel.
Its zero-delay eigenvalues are -23.07, -9.29, -2.73 +/- 1.54i.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg

from .._core.system import DelaySystem

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike

#: Rig constants of Section IV (seconds).
SAMPLE_PERIOD = 1e-3
INHERENT_DELAY = 7e-3
#: Test points of Section IV (seconds).
T1 = (7e-3, 7e-3)
T2 = (54e-3, 48e-3)
#: The paper's delay window (Fig. 3), seconds.
PAPER_WINDOW = ((0.0, 0.180), (0.0, 0.170))
#: eq. (18) as printed (rounded).
PRINTED_K = np.array([-67.08, -162.16, -57.87, -31.96])


@dataclasses.dataclass(frozen=True)
class RigParams:
    """Table I of the paper, SI units (the nomenclature's names)."""

    M: float = 0.911        # cart mass, kg
    m: float = 0.231        # pendulum mass, kg
    l: float = 0.32         # pendulum half length, m
    K_t: float = 0.00567    # motor torque constant, Nm/A
    K_e: float = 0.00622    # motor back-emf constant, Vs
    b: float = 8.4          # cart viscous friction, Ns/m
    b_0: float = 0.16       # cart Coulomb friction, N
    c: float = 0.0006       # hub viscous friction, Nms/rad
    c_0: float = 0.0003     # hub Coulomb friction, Nm
    n: float = 3.7          # gear ratio
    R: float = 2.87         # armature resistance, Ohm
    r: float = 0.0055       # pinion radius, m (0.55 cm)
    g: float = 9.8          # gravity, m/s^2

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ValueError(f"RigParams.{f.name} must be a finite number; got {v!r}")
        for name in ("M", "m", "l", "K_t", "n", "R", "r", "g"):
            if getattr(self, name) <= 0:
                raise ValueError(f"RigParams.{name} must be > 0; got {getattr(self, name)}")

    @property
    def I(self) -> float:
        """Pendulum inertia about its centre of gravity, I = m l^2 / 3 (0.00788 kg m^2 in Table I)."""
        return self.m * self.l ** 2 / 3.0

    @property
    def alpha(self) -> float:
        """eq. (5): F = alpha V_in - beta x', alpha = K_t n / (R r)."""
        return self.K_t * self.n / (self.R * self.r)

    @property
    def beta(self) -> float:
        """eq. (5): beta = K_t K_e n^2 / (R r^2)."""
        return self.K_t * self.K_e * self.n ** 2 / (self.R * self.r ** 2)


def linear_model(params: RigParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A and B of eq. (15) for states (x, theta, x', theta') in plant coordinates: x' = A x + B V."""
    p = params or RigParams()
    M, m, l, c, g = p.M, p.m, p.l, p.c, p.g
    d = 4 * M + m
    bb = p.b + p.beta
    A = np.array([
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [0.0, -3 * m * g / d, -4 * bb / d, 3 * c / (l * d)],
        [0.0, 3 * g * (m + M) / (l * d), 3 * bb / (l * d), -3 * c * (M + m) / (m * l ** 2 * d)],
    ])
    B = np.array([0.0, 0.0, 4 * p.alpha / d, -3 * p.alpha / (l * d)])
    return A, B


def lqr_gain(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike) -> np.ndarray:
    """K minimising eq. (16) for x' = A x + B V, V = -K x (scipy's continuous ARE)."""
    B2 = np.asarray(B, dtype=np.float64).reshape(A.shape[0], -1)
    R2 = np.atleast_2d(np.asarray(R, dtype=np.float64))
    P = scipy.linalg.solve_continuous_are(A, B2, np.asarray(Q, dtype=np.float64), R2)
    return np.linalg.solve(R2, B2.T @ P)


@dataclasses.dataclass(frozen=True, eq=False)
class CartPendulum(DelaySystem):
    """The rig as a two-delay :class:`DelaySystem` (tau1: x, x'; tau2: theta, theta'), plus its model.

    ``K`` is the computed LQR gain (the control law V = K e, e = x_d - x, eq. (18)); ``K1`` and
    ``K2`` are its cart and pendulum channels.
    """

    params: RigParams = dataclasses.field(default_factory=RigParams)
    A: np.ndarray = None
    B: np.ndarray = None
    K: np.ndarray = None
    K1: np.ndarray = None
    K2: np.ndarray = None

    @property
    def marked_points(self) -> tuple:
        """((points), (labels)): what figures of this system mark by default, the paper's operating
        points T1 and T2 (seconds). Any system may define it; generic plots ask for it by name."""
        return (T1, T2), ("T1", "T2")


def cart_pendulum(params: RigParams | None = None, lqr_Q: ArrayLike | None = None,
                  lqr_R: float | None = None) -> CartPendulum:
    """The paper's rig with its LQR state feedback fed back through two delays (eqs. (15)-(20)).

    Arguments:
        params: the rig's parameters (default None: Table I).
        lqr_Q: state weight (default None: diag(4500, 3000, 30, 30), eq. (17)).
        lqr_R: input weight (default None: 1).

    Returns the two-delay system x' = A x - B K1 x(t - tau1) - B K2 x(t - tau2).
    """
    p = params if params is not None else RigParams()
    if not isinstance(p, RigParams):
        raise TypeError(f"params must be a RigParams; got {type(p).__name__}")
    Q = np.diag([4500.0, 3000.0, 30.0, 30.0]) if lqr_Q is None else np.asarray(lqr_Q, dtype=np.float64)
    R = 1.0 if lqr_R is None else lqr_R
    if Q.shape != (4, 4) or not np.all(np.isfinite(Q)):
        raise ValueError(f"lqr_Q must be a finite (4, 4) matrix; got shape {Q.shape}")
    A, B = linear_model(p)
    K = lqr_gain(A, B, Q, R).reshape(4)
    # The LQR gain minimises the cost with V = -K_lqr x; the paper writes V = K e = -K x, so the
    # paper's K is K_lqr itself (eq. (18): [-67.08 -162.16 -57.87 -31.96]).
    K1 = K * np.array([1.0, 0.0, 1.0, 0.0])
    K2 = K * np.array([0.0, 1.0, 0.0, 1.0])
    delayed = np.stack([-np.outer(B, K1), -np.outer(B, K2)])
    for arr in (A, B, K, K1, K2):
        arr.setflags(write=False)
    return CartPendulum(A, delayed, params=p, A=A, B=B, K=K, K1=K1, K2=K2)
