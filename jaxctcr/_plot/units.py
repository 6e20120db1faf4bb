"""The units of a figure's delay axes (ms for windows under 1 s, s otherwise) and the name a figure
gives its system. Nothing here computes a result."""

from __future__ import annotations

import numpy as np

MS = 1e3  # delays are seconds everywhere; plots of windows under 1 s label milliseconds


def delay_unit(*spans) -> tuple[float, str]:
    """(scale, unit) of a figure's delay axes: ms for windows under 1 s, s otherwise."""
    top = max((float(np.nanmax(np.abs(v))) for v in spans if np.size(v)), default=0.0)
    return (MS, "ms") if top < 1.0 else (1.0, "s")


def system_title(system) -> str:
    """What a figure calls its system: the rig's name, else its kind and sizes."""
    name = type(system).__name__
    if name == "CartPendulum":
        return "cart-pendulum rig"
    kind = "quasi-polynomial" if hasattr(system, "exponents") else (
        "neutral system" if getattr(system, "is_neutral", False) else "state-space system")
    n = getattr(system, "n_states", None)
    size = f"{n} states, " if n is not None else ""
    return f"{kind} ({size}{getattr(system, 'n_delays', '?')} delays)"
