"""Exported kernels (jaxctcr._runtime.cache.CachedKernel): the traced and lowered batch kernels kept on disk
beside the compilation cache. A file is used only when its key (JAX version, kernel source and
constants, static arguments, argument shapes) and its payload digest match; a stale, foreign or
corrupt file is ignored and rebuilt; two processes sharing the folder do not break each other.
No timings here (benchmarks/startup.py)."""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import numpy as np
import pytest

jax = pytest.importorskip("jax")
import jax.numpy as jnp  # noqa: E402

from jaxctcr._runtime import cache as _cache  # noqa: E402
from jaxctcr._certify import certificate as C  # noqa: E402
from jaxctcr._charfun.quasipoly import x64  # noqa: E402

ROOTS = np.array([[-1.0 + 2.0j, -2.0 + 0.5j, -3.0 + 0j, np.nan],
                  [0.5 + 1.0j, -0.25 + 3.0j, -4.0 + 1.0j, -5.0 + 0j],
                  [-0.1 + 0j, -0.2 + 0j, np.nan, np.nan]] * 3)


@pytest.fixture
def folder(tmp_path, monkeypatch):
    d = tmp_path / "exported"
    monkeypatch.setattr(_cache, "export_dir", lambda: str(d))
    return d


def _files(d):
    return sorted(p for p in os.listdir(d) if not p.startswith(".tmp-")) if d.exists() else []


def _kernel():
    return _cache.CachedKernel(C._line_batch, (("cut_at_zero", True),))


def _same(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True) for x, y in zip(a, b))


def _no_export(monkeypatch):
    """Make a new export fail loudly: a call that still works has loaded the file."""
    from jax import export as jex

    def refuse(*a, **k):
        raise AssertionError("exported again")

    monkeypatch.setattr(jex, "export", refuse)


def test_exported_once_then_loaded_with_the_same_result(folder, monkeypatch):
    with x64():
        arg = jnp.asarray(ROOTS)
        ref = jax.jit(lambda r: C._line_batch(r, cut_at_zero=True))(arg)
        got = _kernel()(arg)
        assert _same(got, ref)
        files = _files(folder)
        assert len(files) == 1 and files[0].startswith("_line_batch-")
        _no_export(monkeypatch)
        again = _kernel()(arg)                     # a new kernel object: reads the file
        assert _same(again, ref) and _files(folder) == files


def test_another_shape_or_static_argument_is_another_file(folder):
    with x64():
        _kernel()(jnp.asarray(ROOTS))
        _kernel()(jnp.asarray(ROOTS[:4]))
        _cache.CachedKernel(C._line_batch, (("cut_at_zero", False),))(jnp.asarray(ROOTS))
        assert len(_files(folder)) == 3


def test_a_stale_key_is_not_loaded(folder, monkeypatch):
    """A changed constant of the kernel's module (or a new JAX, format, source) is a new key:
    the old file is not used, a new one is built."""
    with x64():
        arg = jnp.asarray(ROOTS)
        _kernel()(arg)
        old = _files(folder)
        monkeypatch.setattr(C, "AP_SAFETY", 0.5)
        _kernel()(arg)
        monkeypatch.setattr(_cache, "EXPORT_FORMAT", _cache.EXPORT_FORMAT + 1)
        _kernel()(arg)
        assert len(_files(folder)) == 3 and set(old) < set(_files(folder))


@pytest.mark.parametrize("damage", ["truncate", "flip", "foreign", "bad-payload", "empty"])
def test_a_corrupt_or_foreign_file_is_ignored_and_rebuilt(folder, damage):
    import hashlib

    with x64():
        arg = jnp.asarray(ROOTS)
        ref = _kernel()(arg)
        (name,) = _files(folder)
        path = folder / name
        blob = path.read_bytes()
        head = len(_cache._MAGIC) + 128
        if damage == "truncate":
            path.write_bytes(blob[: len(blob) // 2])
        elif damage == "flip":
            path.write_bytes(blob[:-10] + bytes(b ^ 0xFF for b in blob[-10:]))
        elif damage == "foreign":                 # a valid file of another key under this name
            path.write_bytes(blob[:len(_cache._MAGIC)] + b"0" * 64 + blob[len(_cache._MAGIC) + 64:])
        elif damage == "bad-payload":             # key and digest match, the payload is junk
            junk = b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all}" + b"\x00" * 32
            key = blob[len(_cache._MAGIC):len(_cache._MAGIC) + 64]
            path.write_bytes(_cache._MAGIC + key + hashlib.sha256(junk).hexdigest().encode() + junk)
        else:
            path.write_bytes(b"")
        assert path.read_bytes() != blob
        got = _kernel()(arg)                      # ignored, exported again, rewritten
        assert _same(got, ref)
        keyed = len(_cache._MAGIC) + 64
        assert path.read_bytes()[:keyed] == blob[:keyed] and len(path.read_bytes()) > head
        assert _files(folder) == [name]


def test_not_exported_without_folder_or_for_closures(tmp_path, monkeypatch):
    with x64():
        arg = jnp.asarray(ROOTS)
        monkeypatch.setattr(_cache, "export_dir", lambda: None)
        assert _same(_kernel()(arg), jax.jit(lambda r: C._line_batch(r, cut_at_zero=True))(arg))
        d = tmp_path / "x"
        monkeypatch.setattr(_cache, "export_dir", lambda: str(d))
        scale = 2.0

        def closure(r):
            return jnp.real(r) * scale

        k = _cache.CachedKernel(closure)
        assert not k.exportable
        assert np.array_equal(np.asarray(k(arg)), np.real(ROOTS) * 2.0, equal_nan=True)
        assert _files(d) == []


def test_switched_off_by_the_environment(monkeypatch):
    monkeypatch.setenv("JAXCTCR_EXPORT", "off")
    assert _cache.export_dir() is None


def test_two_processes_sharing_the_folder(tmp_path):
    """Two processes start together on an empty cache folder, both export and write the same
    kernels: neither fails, both get the certified counts, and a third process loads the files."""
    cache = tmp_path / "cache"
    code = textwrap.dedent("""
        import json, os, sys
        import numpy as np
        import jaxctcr
        taus = np.array([[0.01, 0.02], [0.1, 0.05], [0.18, 0.17], [0.054, 0.048]])
        n = jaxctcr.count_right_roots(jaxctcr.cart_pendulum(), taus, 0.0)
        print("RESULT " + json.dumps([float(v) for v in n]))
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu", OPENBLAS_NUM_THREADS="1", JAXCTCR_CACHE_DIR=str(cache))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env.pop("JAXCTCR_EXPORT", None)
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    results = []
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
        results.append(json.loads([ln for ln in out.splitlines() if ln.startswith("RESULT ")][-1][7:]))
    assert results[0] == results[1]
    folder = cache / _cache.EXPORT_SUBDIR
    files = sorted(os.listdir(folder))
    assert files and not [f for f in files if f.startswith(".tmp-")]
    third = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert third.returncode == 0, third.stderr[-3000:]
    assert json.loads([ln for ln in third.stdout.splitlines() if ln.startswith("RESULT ")][-1][7:]) == results[0]
    assert sorted(os.listdir(folder)) == files       # loaded, nothing rebuilt


def test_pytree_arguments_are_exported_and_the_tree_is_in_the_key(folder, monkeypatch):
    """The CTCR kernels take a NamedTuple of arrays (PencilArrays) or a tuple (Reduced.arrays()):
    the export runs on the leaves, the result equals plain jit, a new kernel object loads the file,
    and the same leaves under another tree structure are another file."""
    from jaxctcr._ctcr import kernels as K
    from jaxctcr._ctcr.pencil import PencilArrays

    rng = np.random.default_rng(5)
    with x64():
        n = 3
        P = PencilArrays(jnp.asarray(rng.normal(size=(n, n)) - 2 * np.eye(n)), jnp.asarray(rng.normal(size=(2, n, n))),
                         jnp.asarray([[1.0, 0.0], [0.0, 1.0]]), jnp.zeros(2), jnp.asarray(3.0), jnp.asarray([1.5, 1.5]))
        X = jnp.asarray(np.column_stack([rng.uniform(0.5, 3, 8), rng.uniform(0, 6, (8, 2))]))
        ws = jnp.asarray(2.0)
        ref = jax.jit(K._residual_arrays)(P, X, ws)
        got = _cache.CachedKernel(K._residual_arrays)(P, X, ws)
        assert _same(got, ref)
        files = _files(folder)
        assert len(files) == 1 and files[0].startswith("_residual_arrays-")
        _no_export(monkeypatch)
        assert _same(_cache.CachedKernel(K._residual_arrays)(P, X, ws), ref) and _files(folder) == files
        monkeypatch.undo()
        monkeypatch.setattr(_cache, "export_dir", lambda: str(folder))
        # the same leaves as a plain tuple: the quasi-polynomial dispatch of _ce, another key
        coeffs = jnp.asarray([[1.0, 2.0, 1.0], [0.0, 0.5, 0.2], [0.0, 0.0, 0.3]])
        arrs = (coeffs, jnp.asarray([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]), jnp.zeros(3))
        ref2 = jax.jit(K._residual_arrays)(arrs, X, ws)
        assert _same(_cache.CachedKernel(K._residual_arrays)(arrs, X, ws), ref2)
        assert len(_files(folder)) == 2


def test_files_of_other_sources_are_pruned_when_a_kernel_is_exported(folder):
    """A kernel's files from package sources other than the KEEP_SOURCES most recently used (an
    upgrade: keys that match only if that source runs again) are removed when it is exported anew;
    the newer sources' files stay (two trees sharing the folder do not evict each other), as do
    other kernels' files and this source's; the old format without a source stamp goes."""
    import os

    folder.mkdir(parents=True)
    K = _cache.KEEP_SOURCES
    sources = [f"{i:012d}" for i in range(K + 1)]            # K + 1 other sources, oldest first
    files = []
    for age, src in enumerate(sources):
        f = folder / f"_line_batch-{src}-deadbeef.bin"
        f.write_bytes(b"x")
        os.utime(f, (1e9 + age, 1e9 + age))
        files.append(f)
    older = folder / "_line_batch-0123456789abcdef.bin"          # the format before the source stamp
    other = folder / "_walk_batch-000000000000-deadbeef.bin"
    for f in (older, other):
        f.write_bytes(b"x")
    with x64():
        _kernel()(jnp.asarray(ROOTS))
    names = _files(folder)
    kept = [f.name for f in files if f.name in names]
    # this source plus the K - 1 most recent others
    assert kept == [f.name for f in files[-(K - 1):]], kept
    assert older.name not in names and other.name in names
    mine = [n for n in names if n.startswith("_line_batch-" + _cache._source_digest()[:12] + "-")]
    assert mine
    # reading a kernel file marks it used: it outranks a newer-written file of another source
    path = folder / mine[0]
    os.utime(path, (1e9, 1e9))
    _cache._read_exported(str(path), mine[0][len("_line_batch-") + 13:-4])
    assert os.path.getmtime(path) > 1e9 + K + 1

def test_preload_builds_and_compiles_without_running(folder, monkeypatch):
    """CachedKernel.preload(specs): the signature is exported (a file), compiled and registered; the
    later call with arrays of those shapes builds nothing (a new export would fail loudly) and gives
    the plain-jit result. A signature called already is left alone."""
    with x64():
        arg = jnp.asarray(ROOTS)
        k = _kernel()
        k.preload(jax.ShapeDtypeStruct(arg.shape, arg.dtype))
        assert len(_files(folder)) == 1 and k._cache_size() == 1
        _no_export(monkeypatch)
        ref = jax.jit(lambda r: C._line_batch(r, cut_at_zero=True))(arg)
        assert _same(k(arg), ref) and k._cache_size() == 1
        k.preload(jax.ShapeDtypeStruct(arg.shape, arg.dtype))          # nothing to do
        assert k._cache_size() == 1


def test_source_digest_covers_every_subpackage(tmp_path, monkeypatch):
    """An exported kernel is keyed by the source of the whole package: editing a module in any
    subpackage (not only the cache's own folder) gives another digest, so a stale kernel never loads."""
    import shutil

    src = pathlib.Path(_cache.__file__).resolve().parent.parent
    copy = tmp_path / "jaxctcr"
    shutil.copytree(src, copy, ignore=shutil.ignore_patterns("__pycache__"))

    def digest():
        monkeypatch.setattr(_cache, "__file__", str(copy / "_runtime" / "cache.py"))
        monkeypatch.setattr(_cache, "_SOURCE_DIGEST", None)
        return _cache._source_digest()

    before = digest()
    assert digest() == before                                   # deterministic
    kernels = copy / "_ctcr" / "kernels.py"
    kernels.write_text(kernels.read_text() + "\n# an edit\n")
    assert digest() != before
