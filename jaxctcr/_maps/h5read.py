"""Reading back the files the tool wrote: every one of them is untrusted input.

One reader for every HDF5 file jaxctcr opens (a checkpoint to resume, a map for ``info``,
``push --map`` or :func:`jaxctcr.read_map`), and the "regular file, bounded size, refuse rather
than cut" rule for the small files it reads whole (key files, log segments):

* **Regular files only**, checked before anything is read: a FIFO, a device, a socket or a
  directory is refused (a symbolic link is judged by what it points to: a link to /dev/zero is a
  device). Small files are opened without blocking and checked again on the open descriptor.
* **No link of any kind is followed** inside an HDF5 file: a soft or external link, a dataset
  stored in an external file, or a virtual dataset is refused, so that writing a checkpoint tile
  can only ever touch the checkpoint itself.
* **Every dataset is checked** for its kind (float, integer, ...) and its shape before it is read.
* **Every attribute is parsed strictly**: bounded length, UTF-8, JSON without duplicate keys,
  nested at most :data:`MAX_JSON_DEPTH` levels, of the expected type; the ``system`` attribute
  goes through the system file parser itself.

Each refusal is one line naming the file and the field. The callers pass the exception class
their users expect (``ResultFileError``, ``PartialFileError``, ``MapFileError``).
"""

from __future__ import annotations

import json
import os
import stat

import numpy as np

#: Longest text attribute read (a system of 64 states with 8 delays is ~0.6 MB of JSON).
MAX_ATTR_BYTES = 16 << 20
#: Deepest nesting of a JSON attribute (settings are 3 levels deep; a system 4).
MAX_JSON_DEPTH = 16
#: Most objects an HDF5 file of the tool holds (a map with CTCR regions: ~10^4 curves at most).
MAX_OBJECTS = 200_000

_KIND_TEXT = {"f": "floating-point", "i": "integer", "u": "unsigned integer", "b": "boolean",
              "S": "byte string"}


def _what(mode) -> str | None:
    if stat.S_ISREG(mode):
        return None
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def regular_file(path, what: str, error=ValueError) -> os.stat_result:
    """``os.stat(path)`` of a regular file; ``error`` for anything else (missing, FIFO, device, ...)."""
    path = os.fspath(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"{what} {path}: no such file") from None
    except OSError as exc:
        raise error(f"{what} {path}: cannot be read ({exc.strerror or exc})") from None
    kind = _what(st.st_mode)
    if kind is not None:
        raise error(f"{what} {path} is {kind}, not a regular file; give the path of the file itself")
    return st


def read_bounded(path, limit: int, what: str, error=ValueError) -> bytes:
    """The whole content of the regular file ``path``, refused (never cut) past ``limit`` bytes."""
    path = os.fspath(path)
    regular_file(path, what, error)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise error(f"{what} {path}: no such file") from None
    except OSError as exc:
        raise error(f"{what} {path}: cannot be read ({exc.strerror or exc})") from None
    try:
        kind = _what(os.fstat(fd).st_mode)          # it may have been swapped since the stat
        if kind is not None:
            raise error(f"{what} {path} is {kind}, not a regular file; give the path of the file itself")
        chunks, size = [], 0
        while size <= limit:
            chunk = os.read(fd, min(1 << 20, limit + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    finally:
        os.close(fd)
    if size > limit:
        raise error(f"{what} {path} is larger than {limit} bytes, more than such a file ever holds; it is "
                    "refused rather than cut: give the right file")
    return b"".join(chunks)


# --------------------------------------------------------------------------------------------
# HDF5
# --------------------------------------------------------------------------------------------

def open_h5(path, error, mode: str = "r", what: str = "file"):
    """An h5py.File of the regular file ``path`` whose links are all hard links inside it."""
    import h5py

    path = os.fspath(path)
    _regular(path, what, error)
    try:
        fh = h5py.File(path, mode)
    except OSError as exc:
        if mode == "r" and "lock" in str(exc).lower():     # being written (HDF5's lock): read it as it stands
            try:
                fh = h5py.File(path, "r", locking=False)
            except (OSError, TypeError):
                fh = None
            if fh is not None:
                return _checked(fh, path, error)
        raise error(f"{path}: not a readable HDF5 file ({exc}); it may be truncated or foreign") from None
    return _checked(fh, path, error)


def _regular(path, what, error):
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except OSError as exc:
        raise error(f"{path}: cannot be read ({exc.strerror or exc})") from None
    kind = _what(st.st_mode)
    if kind is not None:
        raise error(f"{path} is {kind}, not a regular {what}; give the path of a jaxctcr result file")


def _checked(fh, path, error):
    try:
        check_links(fh, path, error)
    except BaseException:
        fh.close()
        raise
    return fh


def check_links(fh, path, error) -> None:
    """Refuse soft and external links, external raw storage and virtual datasets anywhere in ``fh``."""
    import h5py

    stack, seen = [("", fh)], 0
    while stack:
        prefix, group = stack.pop()
        try:
            names = list(group.keys())
        except (OSError, RuntimeError, KeyError) as exc:
            raise error(f"{path}: group {prefix or '/'} cannot be listed ({exc}); the file is corrupt") from None
        for name in names:
            seen += 1
            if seen > MAX_OBJECTS:
                raise error(f"{path}: holds more than {MAX_OBJECTS} objects, more than any jaxctcr file")
            full = f"{prefix}/{name}"
            try:
                link = group.get(name, getlink=True)
            except (OSError, RuntimeError, KeyError, ValueError) as exc:
                raise error(f"{path}: {full} cannot be read ({exc}); the file is corrupt") from None
            if isinstance(link, h5py.ExternalLink):
                raise error(f"{path}: {full} is an external link (to {link.filename}:{link.path}); a jaxctcr file "
                            "holds no links: it was tampered with, and is refused")
            if isinstance(link, h5py.SoftLink):
                raise error(f"{path}: {full} is a soft link (to {link.path}); a jaxctcr file holds no links: "
                            "it was tampered with, and is refused")
            try:
                obj = group[name]
            except (OSError, RuntimeError, KeyError, ValueError) as exc:
                raise error(f"{path}: {full} cannot be opened ({exc}); the file is corrupt") from None
            if isinstance(obj, h5py.Dataset):
                if obj.external or obj.is_virtual:
                    raise error(f"{path}: dataset {full} keeps its data in other files ("
                                f"{'virtual' if obj.is_virtual else 'external storage'}); a jaxctcr file "
                                "never does: it was tampered with, and is refused")
            elif isinstance(obj, h5py.Group):
                stack.append((full, obj))


def dataset(fh, name, path, error, *, kinds: str = "fiub", shape=None, ndim=None):
    """The h5py.Dataset ``name`` of ``fh``, checked: a dataset, of a dtype kind in ``kinds``, of
    ``shape`` (None entries match any length) or ``ndim`` dimensions."""
    import h5py

    if name not in fh:
        raise error(f"{path}: no dataset {name!r}; the file is incomplete or not a jaxctcr file")
    ds = fh[name]
    if not isinstance(ds, h5py.Dataset):
        raise error(f"{path}: {name!r} is a group, not a dataset; the file is corrupt")
    if ds.dtype.kind not in kinds or ds.dtype.fields is not None:
        want = " or ".join(_KIND_TEXT.get(k, k) for k in kinds)
        raise error(f"{path}: dataset {name!r} has dtype {ds.dtype}; expected {want}: the file is corrupt or "
                    "was edited")
    if shape is not None:
        if len(ds.shape) != len(shape) or any(w is not None and int(w) != s for w, s in zip(shape, ds.shape)):
            want = "(" + ", ".join("any" if w is None else str(int(w)) for w in shape) + ")"
            raise error(f"{path}: dataset {name!r} has shape {ds.shape}, expected {want}; the file is corrupt "
                        "or was edited")
    elif ndim is not None and len(ds.shape) != ndim:
        raise error(f"{path}: dataset {name!r} has {len(ds.shape)} dimensions, expected {ndim}; the file is "
                    "corrupt")
    return ds


def read(fh, name, path, error, **checks) -> np.ndarray:
    ds = dataset(fh, name, path, error, **checks)
    try:
        return ds[()]
    except (OSError, ValueError, TypeError) as exc:
        raise error(f"{path}: dataset {name!r} cannot be read ({exc}); the file is corrupt") from None


def grids(fh, path, error):
    """(tau1, tau2) of a map or checkpoint: 1-D, float, finite, not empty."""
    out = []
    for name in ("tau1", "tau2"):
        g = np.asarray(read(fh, name, path, error, kinds="fiu", ndim=1), dtype=np.float64)
        if g.size == 0 or not np.all(np.isfinite(g)):
            raise error(f"{path}: dataset {name!r} must be a non-empty grid of finite delays; the file is corrupt")
        out.append(g)
    return tuple(out)


def text_attr(fh, name, path, error, default=None):
    """A string attribute (bytes decoded as UTF-8), at most MAX_ATTR_BYTES."""
    if name not in fh.attrs:
        return default
    try:
        v = fh.attrs[name]
    except (OSError, TypeError, ValueError) as exc:
        raise error(f"{path}: attribute {name!r} cannot be read ({exc})") from None
    if isinstance(v, np.ndarray) and v.shape == () and v.dtype.kind in "SUO":
        v = v.item()
    if isinstance(v, bytes):
        if len(v) > MAX_ATTR_BYTES:
            raise error(f"{path}: attribute {name!r} is {len(v)} bytes long, more than {MAX_ATTR_BYTES}")
        try:
            v = v.decode("utf-8")
        except UnicodeDecodeError:
            raise error(f"{path}: attribute {name!r} is not UTF-8 text; the file is corrupt") from None
    if not isinstance(v, str):
        raise error(f"{path}: attribute {name!r} must be a text (JSON) string; got {_describe(v)}")
    if len(v) > MAX_ATTR_BYTES:
        raise error(f"{path}: attribute {name!r} is {len(v)} characters long, more than {MAX_ATTR_BYTES}")
    return v


def _describe(v) -> str:
    if isinstance(v, np.ndarray):
        return f"an array of shape {v.shape} ({v.dtype})"
    return type(v).__name__


class _Dup(Exception):
    pass


def _pairs(pairs):
    out = {}
    for k, v in pairs:
        if k in out:
            raise _Dup(k)
        out[k] = v
    return out


def _depth(obj) -> int:
    depth, stack = 0, [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, (dict, list)):
            depth = max(depth, d)
            if depth > MAX_JSON_DEPTH:
                return depth
            stack.extend((v, d + 1) for v in (o.values() if isinstance(o, dict) else o))
    return depth


def parse_json(text, field, path, error, types=(dict,), finite: bool = False):
    """Strict JSON of an attribute: no duplicate keys, bounded depth, of one of ``types``."""
    def constant(c):
        raise ValueError(f"{c} is not allowed here (numbers must be finite)")

    try:
        data = json.loads(text, object_pairs_hook=_pairs, **({"parse_constant": constant} if finite else {}))
    except _Dup as exc:
        raise error(f"{path}: attribute {field!r}: key {exc.args[0]!r} appears more than once; the file was "
                    "edited") from None
    except RecursionError:
        raise error(f"{path}: attribute {field!r} is nested deeper than {MAX_JSON_DEPTH} levels; the file was "
                    "edited") from None
    except ValueError as exc:
        raise error(f"{path}: attribute {field!r} is not valid JSON ({str(exc).splitlines()[0][:120]}); the "
                    "file is corrupt or was edited") from None
    if _depth(data) > MAX_JSON_DEPTH:
        raise error(f"{path}: attribute {field!r} is nested deeper than {MAX_JSON_DEPTH} levels; the file was "
                    "edited")
    if not isinstance(data, types):
        want = " or ".join({dict: "an object", list: "a list", str: "a string"}.get(t, t.__name__) for t in types)
        raise error(f"{path}: attribute {field!r} must be {want}; got {type(data).__name__}")
    return data


def json_attr(fh, name, path, error, default=None, types=(dict,), finite: bool = False):
    text = text_attr(fh, name, path, error)
    if text is None:
        return default
    return parse_json(text, name, path, error, types=types, finite=finite)


def int_attr(fh, name, path, error, default=None, allowed=None):
    """A scalar integer attribute (0-d or one element), in ``allowed`` when given."""
    if name not in fh.attrs:
        return default
    try:
        v = np.asarray(fh.attrs[name])
    except (OSError, TypeError, ValueError) as exc:
        raise error(f"{path}: attribute {name!r} cannot be read ({exc})") from None
    if v.size != 1 or v.dtype.kind not in "iub":
        raise error(f"{path}: attribute {name!r} must be one integer; got {_describe(v)}")
    out = int(v.reshape(-1)[0])
    if allowed is not None and out not in allowed:
        raise error(f"{path}: attribute {name!r} is {out}; expected one of {sorted(allowed)}")
    return out


def system_attr(fh, path, error):
    """The system stored in the ``system`` attribute, parsed like a system file."""
    from .._core.system import SystemError_, parse_system_text

    text = text_attr(fh, "system", path, error)
    if text is None:
        raise error(f"{path}: no 'system' attribute; not a jaxctcr result file")
    try:
        return parse_system_text(text, source=f"{path}: attribute 'system'")
    except SystemError_ as exc:
        raise error(str(exc)) from None


def axes_attr(fh, path, error, n_delays: int):
    """The 1-based delay indices of the map's two axes: two distinct integers in 1..n_delays."""
    if "axes" not in fh.attrs:
        return (1, 2)
    v = np.asarray(fh.attrs["axes"])
    if v.shape != (2,) or v.dtype.kind not in "iu":
        raise error(f"{path}: attribute 'axes' must be two integers (1-based delay indices); got "
                    f"{_describe(v)}")
    axes = tuple(int(a) for a in v)
    if not all(1 <= a <= n_delays for a in axes) or axes[0] == axes[1]:
        raise error(f"{path}: attribute 'axes' is {list(axes)}; expected two different delay indices in "
                    f"1..{n_delays}")
    return axes


def fixed_attr(fh, path, error, n_delays: int, axes):
    """The fixed delays {J: seconds} of a map: every delay not on an axis, finite and >= 0."""
    data = json_attr(fh, "fixed", path, error, default={}, finite=True)
    out = {}
    for k, v in data.items():
        if not (isinstance(k, str) and k.isdigit() and 1 <= int(k) <= n_delays) or int(k) in axes:
            raise error(f"{path}: attribute 'fixed' has key {k[:20]!r}; expected the index (1..{n_delays}) of "
                        "a delay not on an axis")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v >= 0):
            raise error(f"{path}: attribute 'fixed' delay {k} must be a finite number of seconds >= 0")
        out[int(k)] = float(v)
    if len(out) + 2 != n_delays:
        raise error(f"{path}: attribute 'fixed' fixes {len(out)} delays; a map of a {n_delays}-delay system fixes "
                    f"{n_delays - 2}")
    return out
