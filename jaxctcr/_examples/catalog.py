"""The catalog of systems by name: the built-in examples (the paper's rig, the connected-vehicle
platoon) and system files, behind one entry point, :func:`load_system`.

It sits above :mod:`jaxctcr._core.system`, :mod:`jaxctcr._examples.rig` and :mod:`jaxctcr._examples.platoon` in the import
graph, so the generic system module never knows the examples (no cycle). The examples are
imported only when asked for by name (the rig's LQR gain needs scipy; a system file does not).
"""

from __future__ import annotations

import os

from .._core.system import MAX_SYSTEM_FILE_BYTES, System, SystemFileError, parse_system_text


def load_system(spec: str | os.PathLike) -> System:
    """A system by name (``cart-pendulum``; ``platoon`` or ``platoon:N``, the connected-vehicle
    platoon of :func:`jaxctcr.platoon` with N followers, default 10, n = 2N) or from a JSON file."""
    if str(spec) == "cart-pendulum":
        from .rig import cart_pendulum
        return cart_pendulum()
    name = str(spec)
    if (name == "platoon" or name.startswith("platoon:")) and not os.path.exists(name):
        from .platoon import platoon
        count = name.partition(":")[2] or "10"
        if not count.isdigit() or not 1 <= int(count) <= 10000:
            raise SystemFileError(f"system {name!r}: give platoon:N with N followers, an integer in 1..10000")
        return platoon(int(count))
    path = os.fspath(spec)
    if not os.path.exists(path):
        raise SystemFileError(
            f"system {path!r}: no such file; give 'cart-pendulum', 'platoon[:N]' or the path of a JSON system file"
        )
    if not os.path.isfile(path):
        raise SystemFileError(f"system {path!r}: not a regular file; give the path of a JSON system file")
    size = os.path.getsize(path)
    if size > MAX_SYSTEM_FILE_BYTES:
        raise SystemFileError(f"{path}: {size / 2**20:.0f} MiB is too big for a system file (at most "
                              f"{MAX_SYSTEM_FILE_BYTES // 2**20} MiB)")
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_SYSTEM_FILE_BYTES + 1)
    except OSError as exc:
        raise SystemFileError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise SystemFileError(f"{path}: not a UTF-8 text file; a system file is JSON") from None
    return parse_system_text(text, source=path)
