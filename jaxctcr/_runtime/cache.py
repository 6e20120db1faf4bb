"""A persistent compilation cache, so that a second run of any verb does not compile again.

JAX's own cache (``jax_compilation_cache_dir``) in the user's cache folder:
``$JAXCTCR_CACHE_DIR`` if set (``off`` or ``0`` disables it), else
``$XDG_CACHE_HOME/jaxctcr/jax`` (``~/.cache/jaxctcr/jax``). JAX writes each entry to a new file
and renames it into place, so processes can share the folder. A cache directory configured by the
user for JAX (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config``) is left as it is.

``import jaxctcr`` does not import JAX (the command line's ``--help`` stays fast): it calls
:func:`enable_when_jax_loads`, which turns the cache on at once if JAX is already imported, else
right after the process's first ``import jax`` (by jaxctcr's modules or anyone's), so that it is on
before anything compiles.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time

from . import config

_DONE = False


def cache_dir() -> str | None:
    v = config.read("JAXCTCR_CACHE_DIR")
    if v is not None:
        v = v.strip()
        if v.lower() in _OFF:
            return None
        if v:
            return os.path.abspath(os.path.expanduser(v))
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxctcr", "jax")


def enable() -> str | None:
    """Turn the cache on once per process; returns the folder in use (None if off)."""
    global _DONE
    import jax

    if _DONE:
        return jax.config.jax_compilation_cache_dir
    _DONE = True
    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    path = cache_dir()
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None                       # an unwritable home: run without the cache
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)   # small kernels too: a load beats a compile
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


class _AfterJaxImport:
    """A meta path finder that finds nothing itself: on the first ``import jax`` it takes itself
    off ``sys.meta_path``, lets the other finders find JAX, and wraps the loader so that
    :func:`enable` runs as soon as the ``jax`` package has been executed. (Not a subclass of
    importlib.abc.MetaPathFinder: importing importlib.abc costs 20 ms of every ``--help``.)"""

    def find_spec(self, name, path=None, target=None):
        if name != "jax":
            return None
        import importlib.util

        _remove_hook()
        spec = importlib.util.find_spec(name)
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        exec_module = loader.exec_module

        def exec_then_enable(module):
            exec_module(module)
            try:
                enable()
            except Exception:                   # never break `import jax` over a cache
                pass

        loader.exec_module = exec_then_enable
        return spec


def _remove_hook():
    for f in [f for f in sys.meta_path if isinstance(f, _AfterJaxImport)]:
        sys.meta_path.remove(f)


def enable_when_jax_loads() -> None:
    """:func:`enable` now if JAX is imported already, else just after its first import."""
    if _DONE:
        return
    if "jax" in sys.modules:
        enable()
    elif not any(isinstance(f, _AfterJaxImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterJaxImport())


# --------------------------------------------------------------------------------------------
# Exported kernels: the traced and lowered batch kernels, kept on disk beside the compilation
# cache, so that a warm process neither traces nor lowers them again
# --------------------------------------------------------------------------------------------
#
# JAX's persistent cache saves XLA's compilation, not JAX's tracing and lowering, which cost a
# warm map process seconds (the grid kernels unroll every term). A kernel called through
# :func:`cached_kernel` is exported once per argument signature (``jax.export``: the traced and
# lowered StableHLO, serialized) into ``<compilation cache>/jaxctcr-exported/``; a later process
# deserializes it and calls it (``Exported.call`` under ``jax.jit``), whose XLA compilation then
# hits the persistent cache. The file's name and its header carry a key: the format, the JAX,
# jaxlib and Python versions, the backend, the kernel's module and name, its static arguments,
# the shapes and dtypes of its arguments, a digest of the package's source files and of the
# constants of the modules the kernel uses. A changed kernel, constant or JAX version therefore
# never loads a stale file; a file name also carries the package source's digest, and exporting a
# kernel removes that kernel's files of other sources (so the folder does not grow with every
# upgrade). Files are written to a temporary name and renamed into place (two
# processes may share the folder); a file whose header, key or payload digest does not match,
# or that does not deserialize, is ignored and rebuilt, never trusted.
# ``JAXCTCR_EXPORT=off`` (or the cache off) runs the kernels under plain ``jax.jit``.

EXPORT_FORMAT = 1
EXPORT_SUBDIR = "jaxctcr-exported"
_MAGIC = b"JAXCTCR-EXPORTED-KERNEL\n"
_OFF = ("0", "off", "no", "false", "none")


def switched_off(var: str, *more: str) -> bool:
    """The environment variable ``var`` says off (one of _OFF, or of ``more``)."""
    return (config.read(var) or "").strip().lower() in _OFF + more
_SOURCE_DIGEST = None


def export_dir() -> str | None:
    """The folder of exported kernels (inside the compilation cache), or None when off."""
    if switched_off("JAXCTCR_EXPORT"):
        return None
    import jax

    enable()
    base = jax.config.jax_compilation_cache_dir
    if not base or "://" in str(base):
        return None
    return os.path.join(str(base), EXPORT_SUBDIR)


def _source_digest() -> str:
    """sha256 over every .py file of the package, its subpackages included (path and content), once
    per process: a kernel exported by other code is never loaded."""
    global _SOURCE_DIGEST
    if _SOURCE_DIGEST is None:
        import hashlib

        pkg = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))     # the whole jaxctcr package
        h = hashlib.sha256()
        files = []
        for root, dirs, names in os.walk(pkg):
            dirs[:] = sorted(d for d in dirs if d != "__pycache__")
            files += [os.path.join(root, n) for n in names if n.endswith(".py")]
        for path in sorted(files):
            with open(path, "rb") as fh:
                rel = os.path.relpath(path, pkg).replace(os.sep, "/")
                h.update(rel.encode() + b"\0" + hashlib.sha256(fh.read()).digest())
        _SOURCE_DIGEST = h.hexdigest()
    return _SOURCE_DIGEST


def _constants(fn) -> list[str]:
    """The upper-case constants (numbers, strings, tuples) of the kernel's module and of the
    package modules it uses (imported modules, or the modules of imported functions): a constant
    changed at run time (a test's monkeypatch) changes the key."""
    mods = {fn.__module__}
    for v in getattr(fn, "__globals__", {}).values():
        name = getattr(v, "__name__", None) if isinstance(v, type(sys)) else getattr(v, "__module__", None)
        if isinstance(name, str) and (name == "jaxctcr" or name.startswith("jaxctcr.")):
            mods.add(name)
    out = []
    for m in sorted(mods):
        d = getattr(sys.modules.get(m), "__dict__", {})
        for k in sorted(d):
            v = d[k]
            if k.isupper() and isinstance(v, (bool, int, float, str, tuple)):
                out.append(f"{m}.{k}={v!r}")
    return out


def kernel_key(fn, static: tuple, signature: tuple) -> str:
    """The key of one exported kernel (hex sha256); see the section comment."""
    import hashlib
    import platform

    import jax
    import jaxlib

    parts = [f"format={EXPORT_FORMAT}", f"jax={jax.__version__}", f"jaxlib={jaxlib.__version__}",
             f"python={platform.python_version()}", f"backend={jax.default_backend()}",
             f"x64={bool(jax.config.jax_enable_x64)}", f"kernel={fn.__module__}.{fn.__qualname__}",
             f"static={static!r}", f"args={signature!r}", f"source={_source_digest()}", *_constants(fn)]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def _tree_encode(tree):
    """A pytree of tuples, lists, str-keyed dicts and None with int leaves, as JSON data."""
    if tree is None:
        return {"n": 0}
    if isinstance(tree, int):
        return tree
    if type(tree) is tuple:
        return {"t": [_tree_encode(v) for v in tree]}
    if type(tree) is list:
        return {"l": [_tree_encode(v) for v in tree]}
    if type(tree) is dict and all(isinstance(k, str) for k in tree):
        return {"d": [[k, _tree_encode(v)] for k, v in sorted(tree.items())]}
    raise TypeError(f"no JSON form for a pytree node of type {type(tree).__name__}")


def _tree_decode(data):
    if isinstance(data, int) and not isinstance(data, bool):
        return data
    if isinstance(data, dict) and len(data) == 1:
        (tag, val), = data.items()
        if tag == "n":
            return None
        if tag == "t":
            return tuple(_tree_decode(v) for v in val)
        if tag == "l":
            return [_tree_decode(v) for v in val]
        if tag == "d":
            return {str(k): _tree_decode(v) for k, v in val}
    raise ValueError("not an encoded pytree")


def _treedef_json(treedef):
    import jax

    n = treedef.num_leaves
    return _tree_encode(jax.tree_util.tree_unflatten(treedef, list(range(n))))


def _treedef_from_json(data):
    import jax

    return jax.tree_util.tree_structure(_tree_decode(data))


def _avals_json(avals):
    return [[list(a.shape), str(a.dtype), bool(getattr(a, "weak_type", False))] for a in avals]


def _avals_from_json(data):
    import jax
    import numpy as np

    return tuple(jax.core.ShapedArray(tuple(int(d) for d in shape), np.dtype(dtype), weak_type=bool(weak))
                 for shape, dtype, weak in data)


def _exported_payload(exp) -> bytes:
    """An Exported as bytes: a JSON header (avals, trees, platforms, calling convention) and the
    serialized StableHLO module. Only unsharded, effect-free exports of one device qualify (the
    batch kernels); anything else raises (the caller then runs plain jit). No pickle: reading a
    file never runs code from it."""
    import json

    if (exp.ordered_effects or exp.unordered_effects or exp.disabled_safety_checks or exp.nr_devices != 1
            or any(s is not None for s in tuple(exp.in_shardings_hlo) + tuple(exp.out_shardings_hlo))
            or any(s is not None for s in tuple(getattr(exp, "_in_named_shardings", ()) or ())
                   + tuple(getattr(exp, "_out_named_shardings", ()) or ()))):
        raise ValueError("only unsharded, effect-free one-device kernels are exported")
    head = {"fun_name": exp.fun_name, "in_tree": _treedef_json(exp.in_tree), "in_avals": _avals_json(exp.in_avals),
            "out_tree": _treedef_json(exp.out_tree), "out_avals": _avals_json(exp.out_avals),
            "has_named_shardings": bool(getattr(exp, "_has_named_shardings", False)),
            "platforms": list(exp.platforms), "calling_convention_version": int(exp.calling_convention_version),
            "module_kept_var_idx": [int(i) for i in exp.module_kept_var_idx],
            "uses_global_constants": bool(exp.uses_global_constants)}
    hb = json.dumps(head, sort_keys=True).encode()
    return len(hb).to_bytes(8, "little") + hb + bytes(exp.mlir_module_serialized)


def _exported_from_payload(payload: bytes):
    import dataclasses
    import json

    from jax import export as jex

    n = int.from_bytes(payload[:8], "little")
    if not 0 < n < len(payload) - 8:
        raise ValueError("bad header length")
    head = json.loads(payload[8:8 + n].decode())
    module = bytes(payload[8 + n:])
    in_avals, out_avals = _avals_from_json(head["in_avals"]), _avals_from_json(head["out_avals"])
    fields = {f.name for f in dataclasses.fields(jex.Exported)}
    kw = dict(fun_name=str(head["fun_name"]), in_tree=_treedef_from_json(head["in_tree"]), in_avals=in_avals,
              out_tree=_treedef_from_json(head["out_tree"]), out_avals=out_avals,
              in_shardings_hlo=(None,) * len(in_avals), out_shardings_hlo=(None,) * len(out_avals),
              nr_devices=1, platforms=tuple(str(p) for p in head["platforms"]), ordered_effects=(),
              unordered_effects=(), disabled_safety_checks=(), mlir_module_serialized=module,
              calling_convention_version=int(head["calling_convention_version"]),
              module_kept_var_idx=tuple(int(i) for i in head["module_kept_var_idx"]),
              uses_global_constants=bool(head["uses_global_constants"]), _get_vjp=None)
    if "_has_named_shardings" in fields:
        kw.update(_has_named_shardings=bool(head["has_named_shardings"]),
                  _in_named_shardings=(None,) * len(in_avals), _out_named_shardings=(None,) * len(out_avals))
    missing = fields - set(kw)
    if missing:
        raise ValueError(f"unknown Exported fields {sorted(missing)}")
    return jex.Exported(**kw)


def _read_exported(path: str, key: str):
    """The Exported in `path` if its header, key and payload digest match and it decodes; else
    None (a missing, foreign, stale or damaged file: the caller rebuilds it)."""
    import hashlib

    try:
        with open(path, "rb") as fh:
            blob = fh.read()
    except OSError:
        return None
    head = len(_MAGIC) + 64 + 64
    if len(blob) <= head or not blob.startswith(_MAGIC):
        return None
    k = blob[len(_MAGIC):len(_MAGIC) + 64].decode("ascii", "replace")
    digest = blob[len(_MAGIC) + 64:head].decode("ascii", "replace")
    payload = blob[head:]
    if k != key or hashlib.sha256(payload).hexdigest() != digest:
        return None
    try:
        exp = _exported_from_payload(payload)
    except Exception:                          # a foreign or damaged file: rebuilt by the caller
        return None
    _touch(path)
    return exp


def _write_exported(path: str, key: str, payload: bytes) -> None:
    """Write atomically (a temporary file in the same folder, then rename); errors are ignored
    (the kernel still runs, it is just exported again next time)."""
    import hashlib
    import tempfile

    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=os.path.dirname(path))
    except OSError:
        return
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(_MAGIC + key.encode("ascii") + hashlib.sha256(payload).hexdigest().encode("ascii") + payload)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except OSError:
        try:
            os.remove(tmp)
        except OSError:
            pass


#: A kernel's files of this many package sources are kept, the most recently used first (this
#: source's always): two versions or trees sharing the folder (a user's two environments, a
#: developer's branches, CI beside a checkout) do not evict each other's kernels, and the folder
#: still stops growing with upgrades. (Keeping only this source's made two trees that share the
#: folder export every kernel again on each alternate run.)
KEEP_SOURCES = 4


def _touch(path: str) -> None:
    """Mark a kernel file as used now (its age orders the sources :func:`_prune_stale` keeps)."""
    try:
        os.utime(path)
    except OSError:
        pass


def _prune_stale(folder: str, name: str, stamp: str) -> None:
    """Remove this kernel's files of package sources other than the KEEP_SOURCES most recently
    used (this one included; files of the old format without a source stamp always go): their keys
    match only when that source runs again. A file of another kernel is left alone; errors are
    ignored (a process of another version sharing the folder just exports its kernel again)."""
    try:
        names = os.listdir(folder)
    except OSError:
        return
    mine = stamp[len(name) + 1:-1]
    groups: dict = {}
    for f in names:
        if not (f.startswith(name + "-") and f.endswith(".bin")):
            continue
        parts = f[len(name) + 1:-4].split("-")
        src = parts[0] if len(parts) == 2 and len(parts[0]) == len(mine) else None
        if src == mine:
            continue
        try:
            age = os.path.getmtime(os.path.join(folder, f))
        except OSError:
            continue
        newest, files = groups.get(src, (-math.inf, []))
        groups[src] = (max(newest, age), files + [f])
    legacy = groups.pop(None, (0.0, []))[1]
    ranked = sorted(groups.items(), key=lambda kv: kv[1][0], reverse=True)
    drop = legacy + [f for _, (_, files) in ranked[KEEP_SOURCES - 1:] for f in files]
    for f in drop:
        try:
            os.remove(os.path.join(folder, f))
        except OSError:
            pass


def _signature(leaves) -> tuple:
    """The argument signature a kernel is built for: each leaf's shape and dtype."""
    return tuple((tuple(getattr(a, "shape", ())), str(getattr(a, "dtype", type(a).__name__))) for a in leaves)


class CachedKernel:
    """``fn(*args, **static)`` under ``jax.jit``, traced and lowered at most once per argument
    signature across processes (see the section comment): call it with the positional arrays.
    Falls back to plain ``jax.jit`` when there is no cache folder, when a default device is set
    (the export is for the default backend), or when the export fails."""

    def __init__(self, fn, static: tuple = ()):
        import functools

        self.fn = fn
        self.static = tuple(static)
        self._partial = functools.partial(fn, **dict(self.static))
        self._calls = {}
        self._fresh = set()                       # signatures exported now, not yet compiled
        self._plain = None
        import threading

        self._lock = threading.Lock()             # one build per signature, also across threads
        # only a module-level function without a closure: captured values would not be in the key
        mod = sys.modules.get(getattr(fn, "__module__", None) or "")
        self.exportable = (getattr(fn, "__closure__", None) is None and mod is not None
                           and getattr(mod, getattr(fn, "__name__", ""), None) is fn)

    def _cache_size(self) -> int:
        """Compiled signatures so far (exported ones and plain-jit ones), like ``jax.jit``'s."""
        plain = self._plain._cache_size() if self._plain is not None else 0
        return sum(c is not None for c in self._calls.values()) + plain

    def plain(self):
        if self._plain is None:
            import jax

            self._plain = jax.jit(self._partial)
        return self._plain

    def __call__(self, *args):
        """Arguments are arrays or pytrees of arrays (tuples, NamedTuples such as
        :class:`jaxctcr._ctcr.pencil.PencilArrays`): the export takes their leaves, and the tree's
        structure (its node types' names included) is part of the key."""
        import jax

        if not self.exportable or jax.config.jax_default_device is not None:
            return self.plain()(*args)          # (a default device: the export is for the backend's)
        leaves, tree = jax.tree_util.tree_flatten(args)
        flat = tree == jax.tree_util.tree_structure(tuple(range(len(leaves))))
        sig = _signature(leaves)
        if not flat:
            sig = (("tree", str(tree)),) + sig
        if sig not in self._calls:
            with self._lock:
                if sig not in self._calls:
                    self._calls[sig] = self._build(leaves, sig, None if flat else tree)
        call = self._calls[sig]
        if call is None:
            return self.plain()(*args)
        if sig in self._fresh:                  # its first call compiles it: counted for the estimate
            self._fresh.discard(sig)
            t0 = time.monotonic()
            out = call(*leaves)
            _count_compile(time.monotonic() - t0)
            return out
        return call(*leaves)

    def preload(self, *specs) -> None:
        """Build (load or export) and compile the kernel for the flat argument signature ``specs``
        (``jax.ShapeDtypeStruct`` or arrays) without running it: a later call with arrays of these
        shapes and dtypes finds its executable loaded. Best effort (errors are the later call's)."""
        import jax

        if not self.exportable or jax.config.jax_default_device is not None:
            return
        sig = _signature(specs)
        with self._lock:                       # a call of this signature meanwhile waits for it
            if sig in self._calls:
                return
            call = self._build(list(specs), sig, None)
            t0 = time.monotonic()
            (self.plain() if call is None else call).lower(*specs).compile()
            if sig in self._fresh:
                self._fresh.discard(sig)
                _count_compile(time.monotonic() - t0)
            self._calls[sig] = call

    def _build(self, leaves, sig, tree=None):
        import jax

        folder = export_dir()
        if folder is None:
            return None
        try:
            key = kernel_key(self.fn, self.static, sig)
        except Exception:
            return None
        name = getattr(self.fn, "__name__", "kernel")
        stamp = f"{name}-{_source_digest()[:12]}-"
        path = os.path.join(folder, f"{stamp}{key}.bin")
        exp = _read_exported(path, key)
        fresh = exp is None
        if fresh:
            compile_notice()
            t0 = time.monotonic()
            try:
                from jax import export as jex

                if tree is None:
                    target = self.plain()
                else:                              # the kernel on the leaves of its pytree arguments
                    part = self._partial
                    target = jax.jit(lambda *lv: part(*jax.tree_util.tree_unflatten(tree, lv)))
                specs = [jax.ShapeDtypeStruct(np_shape, dt) for np_shape, dt in
                         ((tuple(getattr(a, "shape", ())), getattr(a, "dtype", None)) for a in leaves)]
                exp = jex.export(target)(*specs)
                payload = _exported_payload(exp)
            except Exception:                      # not exportable: plain jit
                return None
            _write_exported(path, key, payload)
            _prune_stale(folder, name, stamp)
            _count_build(time.monotonic() - t0)

        def call(*a):
            return exp.call(*a)

        call.__name__ = call.__qualname__ = getattr(self.fn, "__name__", "kernel")
        if fresh:
            self._fresh.add(sig)
        return jax.jit(call)


# --------------------------------------------------------------------------------------------
# The compile notice's estimate: the seconds this machine's recent first runs spent building kernels
# --------------------------------------------------------------------------------------------
#
# A process that builds kernels (exports them and compiles them for the first time) notes the
# span from its first build's start to its last build's end (wall seconds: kernels that build in
# two threads at once count once) and, at exit, appends it to ``<compilation cache>/jaxctcr-compile-seconds.json``
# (the folder survives an upgrade, whose new source digest makes every kernel a miss). Only runs
# that built at least FIRST_RUN_KERNELS kernels count (a new grid shape on a warm cache is not a
# first run); the last RECORDS are kept. The notice quotes them ("about 40 s", or "about 20 to
# 120 s" when they differ, two significant digits); with no record (a new cache folder) it gives
# the bounds of :data:`NO_RECORD_ESTIMATE`.

COMPILE_RECORD = "jaxctcr-compile-seconds.json"
FIRST_RUN_KERNELS = 3
RECORDS = 5
#: What the notice says without a record of this machine: whole `jaxctcr map --mode certified`
#: processes with an empty cache folder on the 2-core VM (a scalar two-delay system and the 8-state
#: oscillator chain over 0-1 s x 0-1 s, the cart-pendulum on its rig window).
NO_RECORD_ESTIMATE = "seconds to a minute (a first 100 x 100 map on 2 cores: about 13 s for 1 state, 16 s for 4, 25 s for 8)"
_BUILT = {"kernels": 0, "hooked": False}          # and "first", "last": the span of building (monotonic s)
_BUILT_LOCK = threading.Lock()


def _record_path() -> str | None:
    import jax

    base = jax.config.jax_compilation_cache_dir
    if not base or "://" in str(base):
        return None
    return os.path.join(str(base), COMPILE_RECORD)


def _round2(x: float) -> int:
    """Seconds to two significant digits (124 -> 120, 7.4 -> 7): an estimate, not a measurement."""
    if x < 10:
        return max(1, round(x))
    mag = 10 ** (len(str(int(x))) - 2)
    return int(round(x / mag) * mag)


def _records() -> list[float]:
    """The seconds of the recorded first runs (oldest first); [] when none or unreadable."""
    import json

    path = _record_path()
    if path is None:
        return []
    try:
        with open(path) as fh:
            runs = json.load(fh)["runs"]
        out = [float(r["seconds"]) for r in runs]
    except Exception:
        return []
    return [v for v in out if math.isfinite(v) and v > 0]


def compile_estimate() -> str:
    """"about N s" (or "about A to B s") from this machine's recent first runs, else
    :data:`NO_RECORD_ESTIMATE`."""
    runs = _records()
    if not runs:
        return NO_RECORD_ESTIMATE
    lo, hi = _round2(min(runs)), _round2(max(runs))
    return f"about {lo} s" if lo == hi else f"about {lo} to {hi} s"


def compile_notice() -> None:
    """The first miss of this process: :func:`jaxctcr._runtime.progress.compile_notice`."""
    from .progress import compile_notice as say

    try:
        say(compile_estimate())
    except Exception:                     # never fail a kernel over a message
        pass


def _count_build(seconds: float) -> None:
    """One kernel exported (its export took ``seconds``): counted, and the span of building extended."""
    import atexit

    now = time.monotonic()
    with _BUILT_LOCK:
        _BUILT["kernels"] += 1
        _BUILT["first"] = min(_BUILT.get("first", math.inf), now - seconds)
        _BUILT["last"] = max(_BUILT.get("last", -math.inf), now)
        if not _BUILT["hooked"]:
            _BUILT["hooked"] = True
            atexit.register(_write_record)


def _count_compile(seconds: float) -> None:
    """A freshly exported kernel's first compilation ended now (it took ``seconds``)."""
    with _BUILT_LOCK:
        _BUILT["last"] = max(_BUILT.get("last", -math.inf), time.monotonic())


def _write_record() -> None:
    """At exit: this run appended to the record, when it built FIRST_RUN_KERNELS kernels or more."""
    import json
    import tempfile

    if _BUILT["kernels"] < FIRST_RUN_KERNELS:
        return
    try:
        path = _record_path()
        if path is None:
            return
        runs = [{"seconds": v} for v in _records()]
        runs.append({"seconds": round(_BUILT["last"] - _BUILT["first"], 1), "kernels": _BUILT["kernels"]})
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=os.path.dirname(path))
        with os.fdopen(fd, "w") as fh:
            json.dump({"runs": runs[-RECORDS:]}, fh)
        os.replace(tmp, path)
    except Exception:
        pass
