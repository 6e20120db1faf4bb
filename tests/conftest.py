import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np
import pytest


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    import matplotlib.pyplot as plt
    plt.close("all")


@pytest.fixture(scope="session")
def rig():
    import jaxctcr
    return jaxctcr.cart_pendulum()


def det_characteristic(system, s, tau):
    """Independent reference: det(sI - A0 - sum_j A_j e^{-s tau_j}) by numpy.linalg.det."""
    n = system.n_states
    M = s * np.eye(n) - system.A0
    for Aj, tj in zip(system.delayed, tau):
        M = M - Aj * np.exp(-s * tj)
    return np.linalg.det(M)
