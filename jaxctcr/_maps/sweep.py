"""Resumable large sweeps: a map computed in tiles, each checkpointed in ``FILE.h5.partial``.

The checkpoint (format 2):

* every per-point dataset of the final layout (:func:`jaxctcr._maps.io.map_arrays`) is allocated in
  full when the checkpoint is created, uncompressed and contiguous, so that writing a tile only
  overwrites bytes in place: no allocation, no metadata change, nothing a ``kill -9`` can tear;
* a ledger per tile: ``tile_done`` (uint8), ``tile_digest`` (a BLAKE2b digest of the tile's rows of
  every per-point dataset and of its ``tile_settings`` entry, with its index and rows) and
  ``tile_settings`` (the tile's method settings, JSON). A tile's data is written and flushed before its ``tile_done`` flag is set and
  flushed, so a set flag always has its data on disk;
* the attribute ``sweep_signature``: a SHA-256 of the system, grids, fixed delays, settings and tile
  size; ``--resume`` continues only a checkpoint of the same request.

On ``resume`` the checkpoint is read as untrusted input (:mod:`jaxctcr._maps.h5read`: no links, every
dtype and shape, the header equal to this request's) and every finished tile is verified against
its digest before anything is computed: a tile marked done whose data or settings do not match
(tampered, or never written: its points still hold the fill values) is reported with the file and
tile and recomputed; a tile whose data cannot be read at all is reported and the run refused. The
digest is unkeyed: it does not stop an edit that recomputes it (the README's threat model). The
checkpoint is written through plain writes (a full disk is a clear error that leaves nothing), and a
run that fails before its first tile removes it.
After the last tile all tiles are verified again; the finished map is then written to a temporary
file next to ``FILE.h5`` (compressed, with the map product of :mod:`jaxctcr._maps.product`: the CTCR
regions and the NU cross-check) and renamed onto it, and only then is the checkpoint removed. A
failure at any point before the rename leaves the checkpoint resumable; ``FILE.h5`` only ever holds a complete map.

File policy (with the lock of :func:`jaxctcr._core.files.output_lock` held on ``FILE.h5``): a
checkpoint found without ``resume`` or ``restart`` is refused; ``restart`` discards it; an existing
``FILE.h5`` is replaced only with ``overwrite`` (and never when it is not a jaxctcr result).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np

from .._core.errors import JaxctcrWarning
from .._core.files import check_result_target, default_file_mode, output_lock, remove_stale_temporaries
from .h5read import axes_attr, check_links, dataset, fixed_attr, int_attr, json_attr, open_h5, read, text_attr
from . import product as _product
from .io import (DatasetReader, ResultFileError, atomic_h5, disk_h5, map_arrays, map_from_arrays,
                 write_map_datasets)
from .._core.grid import delay_axes, resolve_mode
from .._runtime.memory import release_freed_memory
from .._runtime.progress import progress_bar, tile_clock
from .._core.system import as_linear_dde
from .._core.validate import integer

if TYPE_CHECKING:  # annotations only
    from numpy.typing import ArrayLike
    from typing import Callable
    from typing import Mapping
    from .product import MapProduct
    from .results import DominantMap
    from .._core.system import DelaySystem
    from .._core.system import QuasiPolynomial

SWEEP_FORMAT = 2
#: Bytes of JSON kept per tile for its method settings.
SETTINGS_BYTES = 8192
#: Most tiles a sweep may have (a tile's ledger entry is ~8 KiB).
MAX_TILES = 100_000


class PartialFileError(ResultFileError):
    """A checkpoint file that cannot be resumed."""


class CheckpointWarning(JaxctcrWarning):
    """Something about a checkpoint the user should know (e.g. tiles recomputed)."""


def dominant_map(*args, **kwargs):
    """:func:`jaxctcr.dominant_map`, imported on the first tile: importing this module (the CLI's
    checks use MAX_TILES and the checkpoint policy) imports no JAX."""
    from .results import dominant_map as compute
    return compute(*args, **kwargs)


def partial_path(path) -> str:
    return os.fspath(path) + ".partial"


def _signature(system, tau1, tau2, fix, map_kwargs, tile_rows):
    text = json.dumps({
        "format": SWEEP_FORMAT,
        "system": system.to_json(),
        "tau1": [float(v) for v in tau1], "tau2": [float(v) for v in tau2],
        "fixed": {str(k): float(v) for k, v in sorted((fix or {}).items())},
        "options": _options(system, tau1, tau2, map_kwargs),
        "tile_rows": int(tile_rows),
    }, sort_keys=True)
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


def _options(system, tau1, tau2, map_kwargs) -> dict:
    """The map options that decide the result: the path that runs (mode "auto" resolved on the
    whole grid, so that it resumes a checkpoint of the same path), never ``mesh`` (where the
    points run, not what they are)."""
    opts = {k: map_kwargs[k] for k in sorted(map_kwargs) if k != "mesh"}
    if "mode" in opts:
        opts["mode"] = resolve_mode(opts["mode"], system, len(tau1) * len(tau2), map_kwargs.get("mesh"))
    return opts


def tile_rows_slice(t: int, tile_rows: int, n1: int) -> slice:
    return slice(int(t) * tile_rows, min((int(t) + 1) * tile_rows, n1))


def _rows_text(rows: slice) -> str:
    return f"tau1 rows {rows.start}..{rows.stop - 1}"


def _empty_arrays(system, axes, fix):
    """Per-point datasets of a 1 x 1 map that holds nothing yet: their dtypes and fill values."""
    from .results import DominantMap      # here: importing this module (the CLI's checks) needs no JAX

    empty = DominantMap(system=system, tau1=np.zeros(1), tau2=np.zeros(1),
                        rightmost=np.full((1, 1), np.nan + 0j), nu_spectral=np.full((1, 1), np.nan),
                        verified=np.zeros((1, 1), bool), order=np.zeros((1, 1), np.int32),
                        axes=axes, fixed=dict(fix or {}), settings={},
                        **({"essential_spectrum_bound": np.full((1, 1), np.nan)}
                           if as_linear_dde(system).is_neutral else {}))
    return map_arrays(empty)


def _allocate(fh, name, shape, dtype, fill):
    """A contiguous dataset allocated (and filled) now, so that later writes never allocate: the
    first write to a contiguous dataset allocates all of it and writes the fill value."""
    dtype = np.dtype(dtype)
    fill = np.array(fill, dtype=dtype)
    ds = fh.create_dataset(name, shape=tuple(int(v) for v in shape), dtype=dtype, fillvalue=fill)
    if ds.size:
        ds[(0,) * len(shape)] = fill
    return ds


def _create_partial(path, system, tau1, tau2, axes, fix, signature, n_tiles, tile_rows=None):
    import h5py

    from .io import _version

    tau1 = np.asarray(tau1, dtype=np.float64).reshape(-1)
    tau2 = np.asarray(tau2, dtype=np.float64).reshape(-1)
    if tile_rows is None:
        tile_rows = -(-tau1.size // max(int(n_tiles), 1))
    # written through plain writes, then reopened: a full disk is a clear error with nothing left
    # behind, and every byte a tile overwrites later is allocated on disk already
    with disk_h5(path) as fh:
        fh.create_dataset("tau1", data=tau1)
        fh.create_dataset("tau2", data=tau2)
        names = []
        for name, arr in _empty_arrays(system, axes, fix).items():
            _allocate(fh, name, (tau1.size, tau2.size), arr.dtype, arr.reshape(-1)[0])
            names.append(name)
        _allocate(fh, "tile_done", (n_tiles,), np.uint8, 0)
        _allocate(fh, "tile_digest", (n_tiles, 32), np.uint8, 0)
        _allocate(fh, "tile_settings", (n_tiles,), f"S{SETTINGS_BYTES}", b"")
        fh.attrs["kind"] = "map"
        fh.attrs["system"] = json.dumps(system.to_json())
        fh.attrs["jaxctcr_version"] = _version()
        fh.attrs["axes"] = np.asarray(axes, dtype=np.int64)
        fh.attrs["fixed"] = json.dumps({str(k): float(v) for k, v in (fix or {}).items()})
        fh.attrs["sweep_signature"] = signature
        fh.attrs["sweep_format"] = SWEEP_FORMAT
        fh.attrs["tile_rows"] = int(tile_rows)
        fh.attrs["tile_datasets"] = json.dumps(names)
        fh.attrs["complete"] = 0
    os.chmod(path, default_file_mode())
    return h5py.File(path, "r+")


def _open_partial(path, signature, n_tiles, system=None, tau1=None, tau2=None, axes=None, fix=None,
                  tile_rows=None):
    """The checkpoint ``path`` opened for resuming, after everything that decides the final file was
    checked: no links (:mod:`jaxctcr._maps.h5read`), the signature of this request, the ledger's and every
    per-point dataset's dtype and shape, and every header attribute equal to what this request
    writes (so that nothing in the header can change the result)."""
    import h5py

    if not os.path.isfile(path):
        raise PartialFileError(f"{path}: exists and is not a regular file; remove it or choose another --out")
    try:
        fh = h5py.File(path, "r+")
    except OSError as exc:
        raise PartialFileError(
            f"{path}: the checkpoint of an interrupted run is not readable ({exc}); it is kept as it is: "
            "pass --restart to discard it and start afresh (the finished result file, if any, is "
            "untouched)") from None
    try:
        check_links(fh, path, PartialFileError)
        sig = text_attr(fh, "sweep_signature", path, PartialFileError)
        if sig is None or "tile_done" not in fh:
            raise PartialFileError(f"{path}: not a jaxctcr sweep checkpoint (no ledger); pass --restart to "
                                   "discard it or choose another --out")
        if int_attr(fh, "sweep_format", path, PartialFileError, default=1) != SWEEP_FORMAT:
            raise PartialFileError(
                f"{path}: a checkpoint in an older format (written by an earlier jaxctcr); it cannot be "
                "resumed: pass --restart to discard it and start afresh")
        if sig != signature:
            raise PartialFileError(
                f"{path}: the checkpoint was made for a different system, grid, --fix or settings; "
                "rerun with the original arguments, or pass --restart to discard it and start afresh")
        _check_partial(fh, path, n_tiles, system, tau1, tau2, axes, fix, tile_rows)
    except PartialFileError as exc:
        fh.close()
        if "--restart" in str(exc):
            raise
        raise PartialFileError(f"{exc}; pass --restart to discard the checkpoint and start afresh") from None
    except BaseException:
        fh.close()
        raise
    return fh


def _check_partial(fh, path, n_tiles, system, tau1, tau2, axes, fix, tile_rows):
    err = PartialFileError
    dataset(fh, "tile_done", path, err, kinds="u", shape=(n_tiles,))
    if fh["tile_done"].dtype != np.uint8:
        raise err(f"{path}: dataset 'tile_done' has dtype {fh['tile_done'].dtype}, expected uint8")
    dataset(fh, "tile_digest", path, err, kinds="u", shape=(n_tiles, 32))
    dataset(fh, "tile_settings", path, err, kinds="S", shape=(n_tiles,))
    if fh["tile_digest"].dtype != np.uint8 or fh["tile_settings"].dtype.itemsize != SETTINGS_BYTES:
        raise err(f"{path}: the ledger's dtypes are not those of a jaxctcr checkpoint (tile_digest uint8, "
                  f"tile_settings S{SETTINGS_BYTES})")
    names = json_attr(fh, "tile_datasets", path, err, default=None, types=(list,))
    if system is None:                  # the signature alone (preflight without the request's details)
        if names is None or not all(isinstance(n, str) for n in names):
            raise err(f"{path}: attribute 'tile_datasets' must list the per-point datasets")
        return
    expected = _empty_arrays(system, axes, fix)
    if names != list(expected):
        raise err(f"{path}: attribute 'tile_datasets' is not the list of this map's per-point datasets "
                  f"{list(expected)}; the checkpoint was edited")
    n1, n2 = int(np.size(tau1)), int(np.size(tau2))
    for name, arr in expected.items():
        ds = dataset(fh, name, path, err, kinds=arr.dtype.kind, shape=(n1, n2))
        if ds.dtype != arr.dtype:
            raise err(f"{path}: dataset {name!r} has dtype {ds.dtype}, expected {arr.dtype}; the checkpoint "
                      "was edited")
    for name, grid in (("tau1", tau1), ("tau2", tau2)):
        got = read(fh, name, path, err, kinds="f", shape=(np.size(grid),))
        if not np.array_equal(np.asarray(got, np.float64), np.asarray(grid, np.float64)):
            raise err(f"{path}: dataset {name!r} differs from the request's grid; the checkpoint was edited")
    header = {"tile_rows": int_attr(fh, "tile_rows", path, err), "axes": axes_attr(fh, path, err, system.n_delays),
              "fixed": fixed_attr(fh, path, err, system.n_delays, axes_attr(fh, path, err, system.n_delays)),
              "kind": text_attr(fh, "kind", path, err), "system": text_attr(fh, "system", path, err)}
    want = {"tile_rows": int(tile_rows), "axes": tuple(int(a) for a in axes),
            "fixed": {int(k): float(v) for k, v in (fix or {}).items()}, "kind": "map",
            "system": json.dumps(system.to_json())}
    for key, value in want.items():
        if header[key] != value:
            raise err(f"{path}: attribute {key!r} differs from what this request writes; the checkpoint was "
                      "edited")


def _digest(t, rows, arrays: dict, settings: bytes = b"") -> bytes:
    """A tile's digest: its index and rows, every per-point dataset's rows and its method settings
    (everything of the tile that goes into the final file)."""
    h = hashlib.blake2b(digest_size=32)
    h.update(f"tile {int(t)} rows {rows.start}:{rows.stop}".encode())
    for name in sorted(arrays):
        h.update(name.encode())
        h.update(np.ascontiguousarray(arrays[name]).tobytes())
    h.update(b"settings")
    h.update(bytes(settings).rstrip(b"\0"))
    return h.digest()


def _unwritten(fh, arrays: dict) -> bool:
    """True when some point of a tile still holds the fill value (set when the checkpoint was
    created) of every per-point dataset: a tile marked done that was never written."""
    blank = None
    for name, arr in arrays.items():
        arr = np.asarray(arr)
        fill = np.asarray(fh[name].fillvalue, dtype=arr.dtype)
        same = arr == fill
        if arr.dtype.kind == "f" and np.isnan(fill):
            same = np.isnan(arr)
        blank = same if blank is None else blank & same
    return bool(blank is not None and blank.any())


def _tile_settings(raw) -> dict | None:
    """A tile's settings entry parsed (None when it is not a JSON object)."""
    try:
        text = bytes(raw).rstrip(b"\0").decode("utf-8")
        data = json.loads(text) if text else None
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    return data if isinstance(data, dict) else None


def _tile_names(fh):
    return json.loads(fh.attrs.get("tile_datasets", "[]"))


def verify_tiles(fh, tiles, tile_rows=None):
    """(tiles whose data does not match their digest, [(tile, error)] for tiles that cannot be read).

    A tile fails when its data, its settings entry or its digest was changed, when its settings are
    not a JSON object, or when it was never written (a point still holds every fill value)."""
    n1 = fh["tau1"].shape[0]
    tile_rows = int(fh.attrs["tile_rows"]) if tile_rows is None else int(tile_rows)
    names = _tile_names(fh)
    bad, unreadable = [], []
    for t in tiles:
        rows = tile_rows_slice(t, tile_rows, n1)
        try:
            arrays = {name: fh[name][rows, :] for name in names}
            stored = bytes(np.asarray(fh["tile_digest"][t], dtype=np.uint8))
            settings = bytes(fh["tile_settings"][t])
        except (OSError, ValueError, TypeError, KeyError) as exc:
            unreadable.append((int(t), str(exc)))
            continue
        if (_digest(t, rows, arrays, settings) != stored or _tile_settings(settings) is None
                or _unwritten(fh, arrays)):
            bad.append(int(t))
    return bad, unreadable


def _tiles_text(tiles, tile_rows, n1, limit=5):
    parts = [f"{t} ({_rows_text(tile_rows_slice(t, tile_rows, n1))})" for t in tiles[:limit]]
    more = f" and {len(tiles) - limit} more" if len(tiles) > limit else ""
    return ", ".join(parts) + more


def checkpoint_status(fh, path) -> dict:
    """How far a checkpoint got, for ``jaxctcr info``: tiles and points done, tiles failing their digest
    (every ledger field checked first: a malformed one is a PartialFileError naming it)."""
    err = PartialFileError
    done = (np.asarray(read(fh, "tile_done", path, err, kinds="biu", ndim=1)).astype(bool) if "tile_done" in fh
            else np.zeros(0, bool))
    n1 = dataset(fh, "tau1", path, err, kinds="fiu", ndim=1).shape[0] if "tau1" in fh else 0
    n2 = dataset(fh, "tau2", path, err, kinds="fiu", ndim=1).shape[0] if "tau2" in fh else 0
    out = {"incomplete": True, "tiles_done": int(done.sum()), "tiles": int(done.size),
           "fraction_done": float(done.mean()) if done.size else 0.0}
    if "tile_rows" in fh.attrs and n1:
        tr = int_attr(fh, "tile_rows", path, err)
        if not 1 <= tr <= n1 or -(-n1 // tr) != done.size:
            raise err(f"{path}: attribute 'tile_rows' is {tr}, which does not split the {n1} tau1 rows into the "
                      f"ledger's {done.size} tiles; the checkpoint was edited")
        out["tile_rows"] = tr
        out["points_done"] = int(sum((tile_rows_slice(t, tr, n1).stop - tile_rows_slice(t, tr, n1).start) * n2
                                     for t in np.nonzero(done)[0]))
        out["points"] = int(n1 * n2)
        if int_attr(fh, "sweep_format", path, err, default=1) == SWEEP_FORMAT and "tile_digest" in fh:
            dataset(fh, "tile_digest", path, err, kinds="u", shape=(done.size, 32))
            dataset(fh, "tile_settings", path, err, kinds="S", shape=(done.size,))
            names = json_attr(fh, "tile_datasets", path, err, default=[], types=(list,))
            for name in names:
                if not isinstance(name, str):
                    raise err(f"{path}: attribute 'tile_datasets' must list dataset names")
                dataset(fh, name, path, err, shape=(n1, n2))
            bad, unreadable = verify_tiles(fh, np.nonzero(done)[0], tr)
            out["corrupt_tiles"] = sorted(bad + [t for t, _ in unreadable])
        else:
            out["format"] = "older; cannot be resumed (--restart discards it)"
    out["resume_with"] = "jaxctcr map ... --resume (the same arguments)"
    out["discard_with"] = "jaxctcr map ... --restart"
    return out


def _settings_bytes(settings: dict) -> bytes:
    text = json.dumps(settings, sort_keys=True)
    if len(text.encode()) > SETTINGS_BYTES:             # keep the counters, drop the bulkiest entries
        small = dict(settings)
        for key in sorted(small, key=lambda k: -len(json.dumps(small[k]))):
            if len(json.dumps(small, sort_keys=True).encode()) <= SETTINGS_BYTES - 32:
                break
            if not isinstance(small[key], (int, float)):
                small.pop(key)
        small["trimmed"] = True
        text = json.dumps(small, sort_keys=True)
    return text.encode()


def run_tiled_map(system: DelaySystem | QuasiPolynomial, tau1: ArrayLike, tau2: ArrayLike, out: str | os.PathLike, *,
                  fix: Mapping[int, float] | None = None, tile_rows: int = 16, resume: bool = False,
                  restart: bool = False, overwrite: bool = False, regions: bool = True,
                  progress: bool | None = None, on_tile: Callable[[int, int], None] | None = None,
                  attrs: Mapping[str, Any] | None = None, **map_kwargs) -> DominantMap | None:
    """Compute a :class:`DominantMap` tile by tile into ``out + '.partial'``, then rename to ``out``:
    the map file ``jaxctcr map`` writes.

    Arguments:
        tile_rows: rows of the tau1 grid per tile (each tile spans the whole tau2 grid) (default 16).
        resume: continue from the finished tiles of an existing partial file (default False).
        restart: discard an existing partial file and start afresh (default False).
        overwrite: replace an existing finished ``out`` (never a file that is not a jaxctcr result)
            (default False).
        regions: also the map product of :mod:`jaxctcr._maps.product`: the CTCR regions (computed
            before the sweep; a grid they cannot handle raises MapRegionsError before any tile runs,
            regions that are not valid for the system are skipped with a MapRegionsWarning) and the
            cross-check of the spectral NU against them (its investigated points written as
            recomputed); the map returned is the checked one (default True).
        on_tile: ``on_tile(done, total)`` after each checkpointed tile (the CLI prints a line) (default None).
        attrs: more attributes of the finished file, written with it (e.g. ``inherent``) (default None).
        map_kwargs: passed to :func:`dominant_map` for each tile (order, mode, mesh, ...).

    Without ``resume`` or ``restart`` an existing partial file is refused (PartialFileError). The
    output is locked for the whole run: a second writer of ``out`` gets OutputLockedError at once.

    Several processes (``jax.distributed``; ``mesh=`` over all their devices, mode "auto",
    "certified" or "fast"): every process calls this with the same arguments; each tile is computed
    by all of them together, and only process 0 touches the files (lock, checkpoint ledger, result).
    It tells the others which tiles are left (on ``resume``) and, after each tile, that it is
    written; the result is the same as in one process, bit for bit. Returns the map on process 0,
    None on the others.
    """
    dmap, _ = tiled_map_product(system, tau1, tau2, out, fix=fix, tile_rows=tile_rows, resume=resume,
                                restart=restart, overwrite=overwrite, regions=regions, progress=progress,
                                on_tile=on_tile, attrs=attrs, **map_kwargs)
    return dmap


def tiled_map_product(system, tau1, tau2, out, *, fix=None, tile_rows: int = 16, resume: bool = False,
                      restart: bool = False, overwrite: bool = False, regions: bool = True, progress=None,
                      on_tile=None, say: Callable[[str], None] | None = None, skip: str = "regions=False",
                      attrs: Mapping[str, Any] | None = None, **map_kwargs) -> tuple[DominantMap | None, MapProduct | None]:
    """:func:`run_tiled_map`, and what its map product holds (a :class:`MapProduct`, None on the
    processes other than 0): the command line's report. ``say`` and ``skip`` are
    :func:`jaxctcr._maps.product.map_regions`'s."""
    out = os.fspath(out)
    if resume and restart:
        raise ValueError("resume and restart exclude each other: continue the checkpoint or discard it")
    mesh = map_kwargs.get("mesh")
    map_kwargs.setdefault("mode", "auto")                # dominant_map's default, resolved for the whole grid
    if mesh is not None and map_kwargs["mode"] == "robust":
        raise ValueError("mesh= needs mode='auto', 'fast' or 'certified' (the robust path runs per point "
                         "on the default device)")
    link = _Link(_multiprocess(mesh))
    integer(tile_rows, "tile_rows", 1, "grid rows per tile")
    dde = as_linear_dde(system)
    tau1 = np.asarray(tau1, dtype=np.float64).reshape(-1)
    tau2 = np.asarray(tau2, dtype=np.float64).reshape(-1)
    axes = delay_axes(dde.n_delays, tau1, tau2, fix)          # validates grids and fix
    n_tiles = -(-tau1.size // tile_rows)
    if n_tiles > MAX_TILES:
        raise ValueError(f"{n_tiles} tiles of {tile_rows} tau1 rows exceed the {MAX_TILES} a checkpoint holds; "
                         "give more rows per tile (--tile-rows)")
    signature = _signature(system, tau1, tau2, fix, map_kwargs, tile_rows)
    part = partial_path(out)
    if link.follower:
        return _follow(link, system, tau1, tau2, fix, n_tiles, tile_rows, map_kwargs), None
    try:
        folder = os.path.dirname(os.path.abspath(out))
        if not os.path.isdir(folder):
            raise ResultFileError(f"{out}: folder {folder!r} does not exist; create it first")
        with output_lock(out, "map"):
            check_result_target(out, "--out", overwrite)
            remove_stale_temporaries(out)
            product = {"regions": None, "ss": None}
            if regions:                 # before the checkpoint: a refusal or an interrupt here leaves nothing
                preflight_checkpoint(system, tau1, tau2, out, fix=fix, tile_rows=tile_rows, resume=resume,
                                     restart=restart, **map_kwargs)
                product["regions"], product["ss"] = _product.map_regions(system, tau1, tau2, fix, say=say,
                                                                         skip=skip)
            extras = _product.with_attrs(_product_writer(system, product) if product["regions"] is not None
                                         else None, attrs)
            fh = _checkpoint_for(part, system, tau1, tau2, axes, fix, signature, n_tiles, tile_rows, resume,
                                 restart, out=out)
            created = not resume or not bool(np.any(fh["tile_done"][()]))
            try:
                dmap = _sweep(fh, part, out, system, tau1, tau2, axes, fix, n_tiles, tile_rows, extras,
                              progress, on_tile, map_kwargs, link)
                dmap = product.get("dmap", dmap)
                return dmap, _product.MapProduct(product["regions"], product["ss"], product.get("summary", {}),
                                                 product.get("overlay"))
            except Exception:
                # a run refused (or failed) before its first tile leaves no checkpoint: nothing is lost
                with contextlib.suppress(Exception):
                    if created and fh.id.valid and not np.any(fh["tile_done"][()]):
                        fh.close()
                        os.remove(part)
                raise
            finally:
                with contextlib.suppress(Exception):
                    fh.close()
    except BaseException:
        link.stop(n_tiles)                  # the other processes stop too instead of waiting
        raise


def _product_writer(system, product: dict):
    """``extras(dmap) -> (checked map, writer(final))`` of :func:`_finish`: the map product's
    cross-check and datasets, what it found kept in ``product``."""
    def extras(dmap):
        writer, product["overlay"], product["summary"], product["dmap"] = _product.map_extras(
            system, dmap, smap=product["regions"])
        return product["dmap"], writer
    return extras


def _multiprocess(mesh) -> bool:
    if mesh is None:
        return False
    import jax
    return jax.process_count() > 1


def _broadcast(values) -> np.ndarray:
    """Process 0's int32 ``values`` on every process (all pass the same shape)."""
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.broadcast_one_to_all(np.asarray(values, dtype=np.int32)))


class _Link:
    """What process 0 tells the other processes of a multi-process sweep: the plan (go, and which
    tiles to compute), then for each tile "go" before it and "written" after it; a 0 instead stops
    them. Nothing without several processes."""

    def __init__(self, multi: bool):
        self.multi = multi
        self.follower = False
        if multi:
            import jax
            self.follower = jax.process_index() != 0
        # setup: the others wait for the plan; between: for a tile's go; computing: in the tile's
        # collectives; written: for its word; over: they are done
        self.state = "setup"
        self.left = 0

    def _say(self, word):
        if self.multi:
            _broadcast(word)

    def plan(self, todo):
        todo = np.asarray(todo, dtype=bool)
        self._say(np.concatenate([[1], todo.astype(np.int32)]))
        self.left = int(todo.sum())
        self.state = "between" if self.left else "over"

    def go(self):
        self._say([1])
        self.state = "computing"

    def computed(self):
        self.state = "written"

    def written(self):
        self._say([1])
        self.left -= 1
        self.state = "between" if self.left else "over"

    def stop(self, n_tiles):
        """Process 0 failed: tell the others, where they wait for a word (a failure inside a tile's
        computation cannot be told: they notice it through jax.distributed's heartbeat)."""
        if not self.multi or self.follower:
            return
        with contextlib.suppress(Exception):
            if self.state == "setup":
                _broadcast(np.zeros(n_tiles + 1, dtype=np.int32))
            elif self.state in ("between", "written"):
                _broadcast([0])
        self.state = "over"


def _follow(link, system, tau1, tau2, fix, n_tiles, tile_rows, map_kwargs):
    """A process other than 0: compute the tiles process 0 names, with it, and write nothing."""
    import jax

    me = jax.process_index()
    plan = _broadcast(np.zeros(n_tiles + 1, dtype=np.int32))
    if plan[0] != 1:
        raise RuntimeError(f"process {me}: process 0 did not start the map (its error says why); nothing "
                           "was computed here")
    tile_kwargs = _tile_kwargs(system, tau1, tau2, map_kwargs)
    together = tile_kwargs.get("mode") != "robust"        # the robust path runs on process 0 alone
    for t in np.nonzero(plan[1:])[0]:
        rows = tile_rows_slice(t, tile_rows, tau1.size)
        if _broadcast([0])[0] != 1:
            raise RuntimeError(f"process {me}: process 0 stopped the map before tile {t} of {n_tiles}; its "
                               "error says why (its checkpoint keeps the finished tiles)")
        if together:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)     # process 0 reports them
                dominant_map(system, tau1[rows], tau2, fix=fix, progress=False, **tile_kwargs)
        if _broadcast([0])[0] != 1:
            raise RuntimeError(f"process {me}: process 0 could not checkpoint tile {t} of {n_tiles} "
                               f"({_rows_text(rows)}); its error says why")
    return None


def _tile_kwargs(system, tau1, tau2, map_kwargs) -> dict:
    """dominant_map's arguments for every tile: mode "auto" resolved once for the whole grid."""
    tile_kwargs = dict(map_kwargs)
    if tile_kwargs.get("mode") == "auto":               # one path for the whole grid, not per tile
        tile_kwargs["mode"] = resolve_mode("auto", system, len(tau1) * len(tau2), tile_kwargs.get("mesh"))
    return tile_kwargs


def preflight_checkpoint(system, tau1, tau2, out, *, fix=None, tile_rows: int = 16, resume: bool = False,
                         restart: bool = False, **map_kwargs) -> None:
    """The checkpoint policy of :func:`run_tiled_map`, checked without changing anything (so that a
    caller can refuse before computing what precedes the sweep)."""
    part = partial_path(out)
    if not os.path.lexists(part) or _leftover(part, out):
        return
    if not os.path.isfile(part):
        raise PartialFileError(f"{part}: exists and is not a regular file; remove it or choose another --out")
    if restart:
        return
    if not resume:
        raise PartialFileError(
            f"{part}: the checkpoint of an unfinished run ({_peek(part)}) is there; pass --resume to "
            "continue it or --restart to discard it")
    tau1 = np.asarray(tau1, dtype=np.float64).reshape(-1)
    tau2 = np.asarray(tau2, dtype=np.float64).reshape(-1)
    n_tiles = -(-tau1.size // tile_rows)
    axes = delay_axes(as_linear_dde(system).n_delays, tau1, tau2, fix)
    fh = _open_partial(part, _signature(system, tau1, tau2, fix, map_kwargs, tile_rows), n_tiles, system, tau1,
                       tau2, axes, fix, tile_rows)
    fh.close()


def _peek(part) -> str:
    import h5py

    try:
        with open_h5(part, PartialFileError) as fh:
            done = np.asarray(fh["tile_done"][()])
            return f"{int(np.count_nonzero(done))} of {done.size} tiles done"
    except Exception:
        return "not readable"


def _leftover(part, out) -> bool:
    """True when ``part`` is the checkpoint of the finished ``out`` (a crash between the final
    rename and the checkpoint's removal): same signature, every tile done, ``out`` complete."""
    import h5py

    if not (os.path.isfile(part) and os.path.isfile(out)):
        return False
    try:
        with open_h5(out, PartialFileError) as fo, open_h5(part, PartialFileError) as fp:
            sig = fp.attrs.get("sweep_signature")
            return (sig is not None and fo.attrs.get("sweep_signature") == sig
                    and int(fo.attrs.get("complete", 0)) == 1 and bool(np.all(fp["tile_done"][()])))
    except Exception:
        return False


def _checkpoint_for(part, system, tau1, tau2, axes, fix, signature, n_tiles, tile_rows, resume, restart,
                    out=None):
    if out is not None and _leftover(part, out):
        os.remove(part)
    if os.path.lexists(part):
        if not os.path.isfile(part):
            raise PartialFileError(f"{part}: exists and is not a regular file; remove it or choose another --out")
        if resume:
            return _open_partial(part, signature, n_tiles, system, tau1, tau2, axes, fix, tile_rows)
        if not restart:
            raise PartialFileError(
                f"{part}: the checkpoint of an unfinished run ({_peek(part)}) is there; pass --resume to "
                "continue it or --restart to discard it")
        os.remove(part)
    elif resume:
        warnings.warn(f"no checkpoint {part}; starting afresh", CheckpointWarning, stacklevel=3)
    return _create_partial(part, system, tau1, tau2, axes, fix, signature, n_tiles, tile_rows)


def _hint(exc, text):
    if isinstance(exc, (Exception, KeyboardInterrupt)) and not getattr(exc, "checkpoint_hint", None):
        with contextlib.suppress(Exception):
            exc.checkpoint_hint = text
            exc.add_note(text)


def _sweep(fh, part, out, system, tau1, tau2, axes, fix, n_tiles, tile_rows, extras, progress, on_tile,
           map_kwargs, link=None):
    n1 = tau1.size
    names = _tile_names(fh)
    done = np.asarray(fh["tile_done"][()]).astype(bool)
    if done.any():                                      # verify what is there before computing anything
        bad, unreadable = verify_tiles(fh, np.nonzero(done)[0], tile_rows)
        if unreadable:
            t, msg = unreadable[0]
            raise PartialFileError(
                f"{part}: tile {t} of {n_tiles} ({_rows_text(tile_rows_slice(t, tile_rows, n1))}) cannot be "
                f"read ({msg}); the checkpoint is damaged: pass --restart to discard it")
        if bad:
            warnings.warn(
                f"{part}: {len(bad)} tile(s) marked finished fail their checksum (never written, corrupt or "
                f"tampered): tile {_tiles_text(bad, tile_rows, n1)}; recomputing them", CheckpointWarning,
                stacklevel=3)
            for t in bad:
                fh["tile_done"][t] = 0
            fh.flush()
            done[bad] = False
    todo = np.nonzero(~done)[0]
    tile_kwargs = _tile_kwargs(system, tau1, tau2, map_kwargs)
    link = link if link is not None else _Link(False)
    link.plan(~done)
    bar = clock = None
    try:
        bar = progress_bar(progress, sys.stderr.isatty() and todo.size > 1, total=n_tiles,
                           initial=int(done.sum()), desc="map tiles", unit="tile")
        clock = tile_clock(n_tiles, int(done.sum()))    # what tile_text reads: elapsed time, ETA
        clock.__enter__()
        for t in todo:
            rows = tile_rows_slice(t, tile_rows, n1)
            link.go()
            tile = dominant_map(system, tau1[rows], tau2, fix=fix, progress=False, **tile_kwargs)
            link.computed()
            arrays = {name: np.ascontiguousarray(arr, dtype=fh[name].dtype)
                      for name, arr in map_arrays(tile).items() if name in names}
            for name, arr in arrays.items():
                fh[name][rows, :] = arr
            settings = _settings_bytes(
                tile.settings if tile_kwargs.get("mode") == map_kwargs.get("mode")
                else {"requested_mode": map_kwargs["mode"], **tile.settings})
            fh["tile_settings"][t] = settings
            fh["tile_digest"][t] = np.frombuffer(_digest(t, rows, arrays, settings), dtype=np.uint8)
            fh.flush()                                  # the data first ...
            fh["tile_done"][t] = 1
            fh.flush()                                  # ... then the flag that says it is there
            link.written()
            bar.update(1)
            if on_tile is not None:
                on_tile(int(np.count_nonzero(fh["tile_done"][()])), n_tiles)
    except BaseException as exc:
        try:
            kept = bool(np.any(fh["tile_done"][()]))
        except Exception:  # noqa: BLE001 - an unreadable ledger: say it is kept
            kept = True
        if kept or not isinstance(exc, Exception):     # else nothing is kept: run_tiled_map removes it
            _hint(exc, f"the finished tiles are kept in {part}: rerun with --resume to continue")
        raise
    finally:
        if clock is not None:
            clock.__exit__()
        if bar is not None:
            bar.close()
    try:
        return _finish(fh, part, out, system, tau1, tau2, axes, fix, n_tiles, tile_rows, names, extras)
    except BaseException as exc:
        _hint(exc, f"all {n_tiles} tiles are kept in {part}: rerun with --resume to finish without "
                   "recomputing them")
        raise


def _merge_settings(tiles):
    if not tiles:
        return {}
    merged = dict(tiles[0])
    merged.pop("trimmed", None)
    for key in ("uncertified_points", "recomputed_points"):
        if key in merged:
            merged[key] = int(sum(int(t.get(key, 0)) for t in tiles))
    if "unknown_reasons" in merged:
        acc: dict = {}
        for t in tiles:
            for k, v in t.get("unknown_reasons", {}).items():
                acc[k] = acc.get(k, 0) + int(v)
        merged["unknown_reasons"] = acc
    if "orders_used" in merged:
        merged["orders_used"] = sorted({int(v) for t in tiles for v in t.get("orders_used", [])})
    return merged


def _finish(fh, part, out, system, tau1, tau2, axes, fix, n_tiles, tile_rows, names, extras):
    n1 = tau1.size
    done = np.asarray(fh["tile_done"][()]).astype(bool)
    if not done.all():
        raise PartialFileError(f"{part}: tiles missing after the sweep; rerun with --resume")
    bad, unreadable = verify_tiles(fh, range(n_tiles), tile_rows)
    bad = sorted(bad + [t for t, _ in unreadable])
    if bad:
        raise PartialFileError(
            f"{part}: tile {_tiles_text(bad, tile_rows, n1)} of {n_tiles} fail their checksum after the "
            "sweep (the checkpoint changed while it ran); nothing was written to the result: rerun with "
            "--resume to recompute them")
    settings = _merge_settings([_tile_settings(fh["tile_settings"][t]) for t in range(n_tiles)])
    settings["tiles"] = n_tiles
    signature = fh.attrs["sweep_signature"]
    # the map held once: freed memory returned first, datasets read and written one at a time
    release_freed_memory()
    dmap = map_from_arrays(system, tau1, tau2, DatasetReader(fh, names), axes, fix, settings)
    fh.close()
    written, write_more = (dmap, None) if extras is None else extras(dmap)
    del dmap                                            # the checked map (cross-checked before the write) is kept
    with atomic_h5(out) as final:
        write_map_datasets(final, written, settings=settings)
        if write_more is not None:
            write_more(final)
        final.attrs["sweep_signature"] = signature      # tells a leftover checkpoint from a live one
        final.attrs["complete"] = 1
    with contextlib.suppress(OSError):
        os.remove(part)
    return written
