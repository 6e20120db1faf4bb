"""Writes the feedback-form example systems beside this file (run it to regenerate them).

    python jaxctcr/_examples/feedback/_generate.py

* ``cart_pendulum_place.json``: the rig's linear plant (Table I) under a pole-placement gain
  (scipy.signal.place_poles, poles POLES), split into the cart channel (x, x': tau1) and the
  pendulum channel (theta, theta': tau2);
* ``cross_term.json``: two states, two inputs, whose characteristic quasi-polynomial has the cross
  term 1.5 e^{-s (tau1 + tau2)};
* ``oscillator_chain.json``: four masses in a chain of springs (8 states), forces on the two end
  masses, position feedback through tau1 and velocity feedback through tau2;
* ``rig.json``: the paper's loop itself (LQR gain, eqs. (17)-(19)), gains [-K1, -K2].
"""

import json
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
#: the closed-loop poles of the pole-placement gain (1/s)
POLES = (-4.0, -5.0, -6.0, -7.0)
CART, PENDULUM = np.array([1.0, 0.0, 1.0, 0.0]), np.array([0.0, 1.0, 0.0, 1.0])


def cart_pendulum_place():
    from scipy.signal import place_poles

    from jaxctcr._examples.rig import linear_model

    A, B = linear_model()
    B = B.reshape(4, 1)
    K = place_poles(A, B, POLES).gain_matrix.reshape(4)        # eig(A - B K) = POLES
    return {"kind": "feedback", "name": "cart-pendulum, pole placement",
            "description": f"the rig's linear plant, u = -K x with eig(A - B K) = {list(POLES)} (place_poles); "
                           "cart channel (x, x') through tau1, pendulum channel (theta, theta') through tau2",
            "A": A.tolist(), "B": B.tolist(), "gains": [(-K * CART).tolist(), (-K * PENDULUM).tolist()]}


def cross_term():
    return {"kind": "feedback", "name": "two delays with a cross term",
            "description": "x' = A x + u, u = K1 x(t - tau1) + K2 x(t - tau2); CE = s^2 + s + 2 + s z1 + 1.5 s z2 "
                           "+ z1 + 1.5 z1 z2 with z_j = exp(-s tau_j)",
            "A": [[0.0, 1.0], [-2.0, -1.0]], "B": [[1.0, 0.0], [0.0, 1.0]],
            "gains": [[[-1.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, -1.5]]]}


def oscillator_chain():
    k, c, kp, kv = 1.0, 0.05, 0.6, 0.8
    S = 2 * k * np.eye(4) - k * (np.eye(4, k=1) + np.eye(4, k=-1))      # the chain's stiffness (fixed ends)
    A = np.block([[np.zeros((4, 4)), np.eye(4)], [-S, -c * np.eye(4)]])
    B = np.zeros((8, 2))
    B[4, 0] = B[7, 1] = 1.0                                              # forces on masses 1 and 4
    Kp = np.zeros((2, 8))
    Kv = np.zeros((2, 8))
    Kp[0, 0], Kp[1, 3] = -kp, -kp
    Kv[0, 4], Kv[1, 7] = -kv, -kv
    return {"kind": "feedback", "name": "chain of four oscillators",
            "description": f"unit masses, springs k = {k}, damping c = {c}; forces on the end masses: position "
                           f"feedback -{kp} q(t - tau1), velocity feedback -{kv} v(t - tau2)",
            "A": A.tolist(), "B": B.tolist(), "gains": [Kp.tolist(), Kv.tolist()]}


def rig():
    from jaxctcr._examples.rig import cart_pendulum

    cp = cart_pendulum()
    return {"kind": "feedback", "name": "the rig (paper's eq. (19))",
            "description": "x' = A x - B K1 x(t - tau1) - B K2 x(t - tau2), LQR gain of eq. (17) (error "
                           "coordinates: the gains carry the minus sign)",
            "A": cp.A.tolist(), "B": cp.B.reshape(4, 1).tolist(), "gains": [(-cp.K1).tolist(), (-cp.K2).tolist()]}


def dumps(obj) -> str:
    """One field per line, one matrix row per line."""
    def field(v):
        if isinstance(v, list) and v and isinstance(v[0], list) and v[0] and isinstance(v[0][0], list):
            return "[\n  " + ",\n  ".join(field(x) for x in v) + "\n ]"
        if isinstance(v, list) and v and isinstance(v[0], list):
            return "[" + ",\n   ".join(json.dumps(r) for r in v) + "]"
        return json.dumps(v)
    return "{\n" + ",\n".join(f" {json.dumps(k)}: {field(v)}" for k, v in obj.items()) + "\n}\n"


def main():
    for name, make in (("cart_pendulum_place", cart_pendulum_place), ("cross_term", cross_term),
                       ("oscillator_chain", oscillator_chain), ("rig", rig)):
        with open(os.path.join(HERE, name + ".json"), "w", encoding="utf-8") as fh:
            fh.write(dumps(make()))


if __name__ == "__main__":
    main()
