"""The catalog of systems by name: the built-in examples (the paper's rig, the connected-vehicle
platoon) and system files of every kind, behind one entry point, :func:`load_system`: the one
system-file reader of every verb. A file's ``kind`` picks its parser: ``state-space`` and
``quasi-polynomial`` (:func:`jaxctcr._core.system.system_from_json`), ``feedback``
(:func:`jaxctcr._core.feedback.feedback_from_json`) and ``identified-rig``, the rig file of
``jaxctcr identify`` (:func:`jaxctcr._examples.identified.rig_system_from_json`).

It sits above :mod:`jaxctcr._core.system`, :mod:`jaxctcr._examples.rig` and :mod:`jaxctcr._examples.platoon` in the import
graph, so the generic system module never knows the examples (no cycle). The examples are
imported only when asked for by name (the rig's LQR gain needs scipy; a system file does not).
"""

from __future__ import annotations

import os

from .._core.system import MAX_SYSTEM_FILE_BYTES, System, SystemFileError, read_system_json, system_from_json


def load_system(spec: str | os.PathLike) -> System:
    """A system by name (``cart-pendulum``; ``platoon`` or ``platoon:N``, the connected-vehicle
    platoon of :func:`jaxctcr.platoon` with N followers, default 10, n = 2N) or from a JSON system
    file of any kind (state-space, quasi-polynomial, feedback, identified-rig)."""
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
    return parse_system_json(text, source=path)


def parse_system_json(text: str, source: str = "system") -> System:
    """A system from the text of a JSON system file of any kind (dispatched on its ``kind``)."""
    data = read_system_json(text, source)
    kind = data.get("kind") if isinstance(data, dict) else None
    if kind == "feedback":
        from .._core.feedback import feedback_from_json
        return feedback_from_json(data, source=source)
    if kind == "identified-rig":
        from .identified import rig_system_from_json
        return rig_system_from_json(data, source=source)
    return system_from_json(data, source=source)
