"""HDF5 storage of results. Every delay is stored in seconds.

Map file layout (``jaxctcr map``):

    /tau1 (n1), /tau2 (n2)            grids of the two free delays (axis 0, axis 1), seconds;
                                      HDF5 dimension scales of every (n1, n2) dataset
    /rightmost_re, /rightmost_im      (n1, n2) rightmost root, rightmost_im >= 0
    /gamma                            (n1, n2) dominant time constant -1/Re(s_dom), s; +inf if unstable
    /nu_spectral                      (n1, n2) float, unstable roots counted by the certified spectral path
                                      (NaN where unknown)
    /verified                         (n1, n2) uint8, argument-principle certificate held
    /order                            (n1, n2) int, collocation order used
    attrs: system (the system as JSON), jaxctcr_version, kind = "map", axes (1-based delay
           indices of axis 0/1), fixed (JSON {J: seconds}), method settings (JSON)

    A neutral system's map also holds (attrs neutral = 1; see :class:`jaxctcr.DominantMap`):

    /essential_spectrum_bound         (n1, n2) C_D(tau), the robust essential spectrum bound, 1/s
                                      (-inf where no neutral term has a delay > 0); where C_D >= 0
                                      nu_spectral and gamma are +inf, rightmost NaN, verified 1
    /rightmost_attained               (n1, n2) uint8, a certified root attains the spectral abscissa;
                                      0 at a verified point: no root right of certificate_line
                                      (rightmost NaN, gamma the upper bound -1/certificate_line)
    /certificate_line                 (n1, n2) abscissa of the neutral certificate, 1/s (NaN where
                                      unknown or C_D >= 0)

    attrs also: complete = 1 (a sweep checkpoint FILE.h5.partial has complete = 0 and a tile ledger,
           see :mod:`jaxctcr._maps.sweep`; :func:`read_map` refuses it)

The file is written to a temporary name in the same folder and renamed, so a killed run never
leaves a half-written result under the final name.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from .._core.errors import REASON_CODES, JaxctcrError, reason_codes
from .._core.files import atomic_path, default_file_mode  # noqa: F401  (atomic writes live with the file policy)

from .h5read import axes_attr, dataset, fixed_attr, grids, int_attr, json_attr, open_h5, read, system_attr

if TYPE_CHECKING:  # annotations only
    import h5py
    from typing import Callable
    from .results import DominantMap
    from .._ctcr.regions import StabilityMap
    from .._core.system import DelaySystem


class ResultFileError(JaxctcrError, ValueError):
    """A result file that is missing, not HDF5, foreign, or corrupt."""


#: The map's 2-D datasets: deflate (gzip, readable by any HDF5 tool) at level 1 after the byte
#: shuffle filter: on a 10^6-point map ~2x faster to write than level 4 without it, and smaller.
H5_COMPRESSION = {"compression": "gzip", "compression_opts": 1, "shuffle": True}
#: ... except the root values themselves, stored as they are: float64 mantissas hardly compress, and
#: gzip would cost more time there than all the flags, counts and NaN-heavy datasets together.
H5_UNCOMPRESSED = frozenset({"rightmost_re", "rightmost_im", "estimate_re", "estimate_im"})


def h5_options(name: str) -> dict:
    """The create_dataset options of a map dataset (compression, see H5_COMPRESSION)."""
    return {} if name in H5_UNCOMPRESSED else H5_COMPRESSION


@contextlib.contextmanager
def atomic_h5(path):
    """Open a new HDF5 file for ``path`` on a temporary file next to it (:func:`disk_h5`), renamed
    onto ``path`` when the block ends without error, removed when it fails: ``path`` only ever
    holds a complete file."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ResultFileError(f"{path}: folder {folder!r} does not exist; create it first")
    with atomic_path(path) as tmp, disk_h5(tmp, path) as fh:
        yield fh


@contextlib.contextmanager
def disk_h5(path, name=None):
    """A new HDF5 file at ``path`` (``name`` in messages), fsync'd when the block ends without
    error, removed when it fails. HDF5 writes through :class:`PlainFile`, so a full disk is an
    ordinary error (:class:`DiskFullError`), and the file is never held in memory whole (a
    10^7-point map's is 330 MB)."""
    import h5py

    name = path if name is None else name
    disk = PlainFile(path)
    try:
        fh = h5py.File(disk, "w")
        try:
            yield fh
        finally:
            fh.close()                      # HDF5 writes what it still holds through ``disk``
        disk.sync()
    except BaseException as exc:
        disk.close()
        with contextlib.suppress(OSError):
            os.remove(path)
        if disk.error is None or not isinstance(exc, Exception):
            raise
        raise _write_error(disk.error, path, f"{disk.size} bytes written", name) from None
    disk.close()


class PlainFile:
    """The file object h5py's ``fileobj`` driver reads and writes (``h5py.File(PlainFile(path))``):
    plain ``os`` calls on one descriptor. The first error of a write (a full disk) is kept in
    ``error``, because HDF5 reports it only as a failed write or close of its own."""

    def __init__(self, path):
        self.fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
        self.error: OSError | None = None
        self.size = 0                       # the bytes written, for the error's message

    def seek(self, pos, whence=os.SEEK_SET):
        return os.lseek(self.fd, pos, whence)

    def tell(self):
        return os.lseek(self.fd, 0, os.SEEK_CUR)

    def read(self, n=-1):
        if n is None or n < 0:
            n = max(0, os.fstat(self.fd).st_size - self.tell())
        return os.read(self.fd, n)

    def readinto(self, buf):
        data = os.read(self.fd, len(buf))
        buf[:len(data)] = data
        return len(data)

    def write(self, data):
        view, done = memoryview(data).cast("B"), 0
        try:
            while done < len(view):
                done += os.write(self.fd, view[done:done + (16 << 20)])
        except OSError as exc:
            self.error = self.error or exc
            raise
        self.size += done
        return done

    def truncate(self, size=None):
        os.ftruncate(self.fd, self.tell() if size is None else size)
        return size

    def flush(self):
        pass

    def sync(self):
        try:
            os.fsync(self.fd)
        except OSError as exc:
            self.error = self.error or exc
            raise

    def close(self):
        with contextlib.suppress(OSError):
            os.close(self.fd)


class DiskFullError(ResultFileError):
    """The disk filled while a result or checkpoint was written; what was finished before is kept."""


def _write_error(exc: OSError, path, size: str, name) -> ResultFileError:
    """The error of a failed write to ``path`` (``name`` in the message, ``size`` says how much):
    DiskFullError for a full disk or quota, with the free space, else a ResultFileError."""
    import errno

    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        import shutil

        try:
            free = shutil.disk_usage(os.path.dirname(os.path.abspath(path))).free
        except OSError:
            return DiskFullError(f"{name}: the disk is full; free some space and rerun")
        return DiskFullError(f"{name}: the disk is full ({size}, {free} bytes free); free "
                             "some space and rerun (with --resume for a map: its finished tiles are "
                             "kept)")
    return ResultFileError(f"{name}: cannot be written ({exc.strerror or exc})")


def _version():
    from .._core.version import __version__
    return __version__


#: Units of the per-point map datasets.
MAP_UNITS = {"rightmost_re": "1/s", "rightmost_im": "rad/s", "gamma": "s", "estimate_re": "1/s",
             "estimate_im": "rad/s", "essential_spectrum_bound": "1/s", "certificate_line": "1/s"}

#: The per-point datasets a neutral system's map adds.
NEUTRAL_MAP_DATASETS = ("essential_spectrum_bound", "rightmost_attained", "certificate_line")


def map_arrays(dmap) -> dict:
    """The per-point (n1, n2) datasets of a map, by name, in their stored dtypes: the one place that
    says what a map file holds per point (the tiled sweep writes, hashes and reads back these)."""
    return {name: make() for name, make in _map_array_makers(dmap).items()}


def _map_array_makers(dmap) -> dict:
    """:func:`map_arrays` as functions, one per dataset: a writer makes, writes and drops them one at
    a time (a 10^7-point map holds one dataset's copy at a time, not all of them)."""
    makers = {
        "rightmost_re": lambda: np.asarray(dmap.rightmost.real, dtype=np.float64),
        "rightmost_im": lambda: np.abs(np.asarray(dmap.rightmost.imag, dtype=np.float64)),
        "gamma": lambda: np.asarray(dmap.gamma, dtype=np.float64),
        "nu_spectral": lambda: np.asarray(dmap.nu_spectral, dtype=np.float64),
        "verified": lambda: np.asarray(dmap.verified).astype(np.uint8),
        "order": lambda: np.asarray(dmap.order).astype(np.int32),
        "estimate_re": lambda: np.asarray(dmap.estimate.real, dtype=np.float64),
        "estimate_im": lambda: np.abs(np.asarray(dmap.estimate.imag, dtype=np.float64)),
        "unknown_reason": lambda: _reason_codes(dmap.diagnosis),
    }
    if getattr(dmap, "is_neutral", False):
        makers.update({
            "essential_spectrum_bound": lambda: np.asarray(dmap.essential_spectrum_bound, dtype=np.float64),
            "rightmost_attained": lambda: np.asarray(dmap.rightmost_attained).astype(np.uint8),
            "certificate_line": lambda: np.asarray(dmap.certificate_line, dtype=np.float64)})
    return makers


def _neutral_fields(arrays: dict) -> dict:
    """The DominantMap fields of a neutral map's datasets ({} for a retarded map)."""
    if "essential_spectrum_bound" not in arrays:
        return {}
    return {"essential_spectrum_bound": np.asarray(arrays["essential_spectrum_bound"], dtype=np.float64),
            "rightmost_attained": np.asarray(arrays["rightmost_attained"]).astype(bool),
            "certificate_line": np.asarray(arrays["certificate_line"], dtype=np.float64)}


def _diagnosis(codes):
    """Diagnosis strings (object array) of reason codes: one look-up per distinct code."""
    names = {v: k for k, v in REASON_CODES.items()}
    codes = np.asarray(codes)
    uniq, inv = np.unique(codes, return_inverse=True)
    table = np.empty(uniq.size, dtype=object)
    table[:] = [names.get(int(c), "not-verified") for c in uniq]
    return table[inv.reshape(-1)].reshape(codes.shape)


def _reason_codes(diagnosis):
    """:func:`jaxctcr._core.errors.reason_codes`, with the empty diagnoses (certified points, most of a
    map) coded 0 without a Python call each."""
    d = np.asarray(diagnosis, dtype=object)
    out = np.zeros(d.shape, dtype=np.uint8)
    rest = d != ""
    if rest.any():
        out[rest] = reason_codes(d[rest])
    return out


class DatasetReader(Mapping):
    """The named datasets of an open HDF5 group as a read-only mapping that reads each one (whole,
    into memory) when it is asked for and keeps nothing: :func:`map_from_arrays` of a checkpoint."""

    def __init__(self, group, names):
        self._group, self._names = group, tuple(names)

    def __getitem__(self, name):
        if name not in self._names:
            raise KeyError(name)
        return self._group[name][()]

    def __iter__(self):
        return iter(self._names)

    def __len__(self):
        return len(self._names)


def _complex(re, im) -> np.ndarray:
    """``re + 1j * im`` without its two complex temporaries (a 10^7-point map's are 160 MB each)."""
    out = np.empty(np.shape(re), dtype=np.complex128)
    out.real = re
    out.imag = im
    return out


def map_from_arrays(system, tau1, tau2, arrays: Mapping[str, Any], axes, fixed, settings):
    """The inverse of :func:`map_arrays`: a DominantMap from its per-point datasets.

    ``arrays`` is read one name at a time and each value is used once, so a mapping that loads on
    access (an open HDF5 group) holds one dataset in memory beside the map, never all of them."""
    from .results import DominantMap

    rm = _complex(arrays["rightmost_re"], arrays["rightmost_im"])
    est = _complex(arrays["estimate_re"], arrays["estimate_im"]) if "estimate_re" in arrays else rm
    diag = _diagnosis(arrays["unknown_reason"]) if "unknown_reason" in arrays else None
    return DominantMap(system=system, tau1=tau1, tau2=tau2, rightmost=rm, estimate=est, diagnosis=diag,
                       nu_spectral=np.asarray(arrays["nu_spectral"], dtype=np.float64),
                       verified=arrays["verified"].astype(bool), order=arrays["order"], axes=tuple(axes),
                       fixed=dict(fixed or {}), settings=settings, **_neutral_fields(arrays))


def write_map_datasets(fh, dmap, settings: Mapping[str, Any] | None = None) -> None:
    """Write a DominantMap into an open HDF5 file (root group); ``settings`` are the file's
    ``settings`` and ``method_*`` attributes (default ``dmap.settings``)."""
    settings = dmap.settings if settings is None else settings
    t1 = fh.create_dataset("tau1", data=dmap.tau1)
    t2 = fh.create_dataset("tau2", data=dmap.tau2)
    t1.attrs["units"] = "s"
    t2.attrs["units"] = "s"
    t1.make_scale("tau1")
    t2.make_scale("tau2")
    for name, make in _map_array_makers(dmap).items():
        ds = fh.create_dataset(name, data=make(), **h5_options(name))
        ds.dims[0].attach_scale(t1)
        ds.dims[1].attach_scale(t2)
        if name in MAP_UNITS:
            ds.attrs["units"] = MAP_UNITS[name]
    fh["unknown_reason"].attrs["codes"] = json.dumps(REASON_CODES)
    fh.attrs["kind"] = "map"
    fh.attrs["system"] = json.dumps(dmap.system.to_json())
    fh.attrs["jaxctcr_version"] = _version()
    fh.attrs["axes"] = np.asarray(dmap.axes, dtype=np.int64)
    fh.attrs["fixed"] = json.dumps({str(k): float(v) for k, v in dmap.fixed.items()})
    fh.attrs["settings"] = json.dumps(settings)
    fh.attrs["uncertified_points"] = int(dmap.verified.size - np.count_nonzero(dmap.verified))
    fh.attrs["neutral"] = int(bool(getattr(dmap, "is_neutral", False)))
    for k, v in settings.items():
        fh.attrs[f"method_{k}"] = json.dumps(v) if not isinstance(v, (str, int, float)) else v
    fh.attrs["complete"] = 1


def write_map(path: str | os.PathLike, dmap: DominantMap, extra: Callable | None = None) -> None:
    """Write a DominantMap to ``path`` atomically. ``extra(fh)`` may add datasets before the rename."""
    with atomic_h5(path) as fh:
        write_map_datasets(fh, dmap)
        if extra is not None:
            extra(fh)


def checkpoint_progress(fh):
    """(tiles done, tiles) of an open sweep checkpoint (``FILE.h5.partial``), None for a finished file."""
    if "tile_done" in fh:
        try:
            done = np.asarray(fh["tile_done"][()])
        except (OSError, TypeError, ValueError, AttributeError):
            return (0, 0)
        return int(np.count_nonzero(done)), int(done.size)
    complete = int_attr(fh, "complete", fh.filename, ResultFileError, default=None, allowed=(0, 1))
    if complete == 0:
        return (0, 0)
    return None


def _open(path):
    """A result file opened for reading through the untrusted-file reader (:mod:`jaxctcr._maps.h5read`):
    a regular file, no links followed."""
    return open_h5(path, ResultFileError)


def read_system(path: str | os.PathLike) -> DelaySystem:
    """The system stored in a result file's ``system`` attribute."""
    with _open(path) as fh:
        return system_attr(fh, os.fspath(path), ResultFileError)


#: The per-point datasets of a map: their dtype kinds.
MAP_DATASET_KINDS = {"rightmost_re": "f", "rightmost_im": "f", "gamma": "f", "nu_spectral": "f",
                     "verified": "biu", "order": "iu", "estimate_re": "f", "estimate_im": "f",
                     "unknown_reason": "iu", "essential_spectrum_bound": "f", "rightmost_attained": "biu",
                     "certificate_line": "f", "nu": "iu", "stable": "biu"}


def map_fields(fh, path, system=None):
    """(system, tau1, tau2, axes, fixed) of an open map file or checkpoint, every one checked: the
    grids 1-D and finite, axes and fixed delays consistent with the system, every per-point dataset
    present of its kind and of shape (n1, n2)."""
    err = ResultFileError
    system = system if system is not None else system_attr(fh, path, err)
    n_delays = int(system.n_delays)
    if n_delays < 2:
        raise err(f"{path}: the map's system has {n_delays} delay; a map spans two")
    tau1, tau2 = grids(fh, path, err)
    axes = axes_attr(fh, path, err, n_delays)
    fixed = fixed_attr(fh, path, err, n_delays, axes)
    for name, kinds in MAP_DATASET_KINDS.items():
        if name in fh:
            dataset(fh, name, path, err, kinds=kinds, shape=(tau1.size, tau2.size))
    return system, tau1, tau2, axes, fixed


def read_map(path: str | os.PathLike) -> DominantMap:
    """Read a map file written by :func:`write_map` back into a DominantMap."""
    from .results import DominantMap

    p = os.fspath(path)
    with _open(path) as fh:
        system = system_attr(fh, p, ResultFileError)
        progress = checkpoint_progress(fh)
        if progress is not None:
            done, total = progress
            raise ResultFileError(
                f"{p}: an incomplete map checkpoint ({done} of {total} tiles done), not a "
                "finished map; finish it with `jaxctcr map ... --resume` (the same arguments)")
        needed = ("tau1", "tau2", "rightmost_re", "rightmost_im")
        missing = [k for k in needed if k not in fh]
        if missing:
            raise ResultFileError(f"{p}: missing datasets {missing}; not a jaxctcr map file")
        system, tau1, tau2, axes, fixed = map_fields(fh, p, system)

        def get(k, default=None):
            if k not in fh:
                return default
            return read(fh, k, p, ResultFileError, kinds=MAP_DATASET_KINDS.get(k, "fiub"))

        rm = get("rightmost_re") + 1j * get("rightmost_im")
        est = (get("estimate_re") + 1j * get("estimate_im")) if "estimate_re" in fh and "estimate_im" in fh else rm
        diag = _diagnosis(get("unknown_reason")) if "unknown_reason" in fh else None
        nu = np.asarray(get("nu_spectral", np.full(rm.shape, np.nan)), dtype=np.float64)
        if "essential_spectrum_bound" in fh:
            missing = [k for k in NEUTRAL_MAP_DATASETS if k not in fh]
            if missing:
                raise ResultFileError(f"{p}: a neutral map without the datasets {missing}; the file is incomplete "
                                      "or corrupt")
            neutral = _neutral_fields({k: get(k) for k in NEUTRAL_MAP_DATASETS})
        elif system.is_neutral:
            raise ResultFileError(f"{p}: a neutral system's map without the dataset "
                                  "'essential_spectrum_bound'; the file is incomplete or corrupt")
        else:
            neutral = {}
        return DominantMap(
            system=system, tau1=tau1, tau2=tau2, rightmost=rm, estimate=est, diagnosis=diag,
            nu_spectral=nu,
            verified=get("verified", np.zeros(rm.shape, np.uint8)).astype(bool),
            order=get("order", np.zeros(rm.shape, np.int32)),
            axes=axes, fixed=fixed,
            settings=json_attr(fh, "settings", p, ResultFileError, default={}), **neutral,
        )


# --------------------------------------------------------------------------------------------
# jaxctcr info: a summary of any result file
# --------------------------------------------------------------------------------------------

def write_stability(fh: h5py.Group, smap: StabilityMap) -> None:
    """Write a :class:`~jaxctcr._ctcr.regions.StabilityMap` into an open HDF5 file or group.

    Writes /tau1 and /tau2 too when the group has none yet (a stand-alone stability file)."""
    if "tau1" not in fh:
        for name, g in (("tau1", smap.tau1), ("tau2", smap.tau2)):
            ds = fh.create_dataset(name, data=g)
            ds.attrs["units"] = "s"
            ds.make_scale(name)
    t1, t2 = fh["tau1"], fh["tau2"]
    if t1.shape != (smap.tau1.size,) or t2.shape != (smap.tau2.size,) or not (
            np.allclose(t1[()], smap.tau1, rtol=0, atol=1e-15) and np.allclose(t2[()], smap.tau2, rtol=0, atol=1e-15)):
        raise ResultFileError("write_stability: the stability map's grids differ from the file's tau1/tau2")
    for name, arr in (("nu", smap.nu.astype(np.int32)), ("stable", np.asarray(smap.stable, dtype=bool))):
        ds = fh.create_dataset(name, data=arr, **H5_COMPRESSION)
        try:
            ds.dims[0].attach_scale(t1)
            ds.dims[1].attach_scale(t2)
        except (TypeError, ValueError, RuntimeError):      # grids that are not dimension scales
            pass
    cur = smap.curves
    grp = fh.create_group("curves")
    grp.attrs["crossing_frequencies"] = np.asarray(cur.crossing_frequencies, dtype=np.float64).reshape(-1, 2)
    grp.attrs["omega_max"] = float(cur.omega_max)
    grp.attrs["method"] = cur.method
    grp.attrs["window"] = np.asarray(cur.window, dtype=np.float64)
    grp.attrs["free"] = np.asarray([j + 1 for j in cur.free], dtype=np.int64)
    grp.attrs["fixed"] = json.dumps({str(k): float(v) for k, v in cur.fixed.items()})
    grp.attrs["nu0"] = int(smap.nu0)
    grp.attrs["nu_origin"] = int(smap.nu_origin)
    grp.attrs["zero_root"] = bool(smap.zero_root)
    grp.attrs["units"] = json.dumps({"tau": "s", "omega": "rad/s", "re_ds_dtau": "1/s^2"})
    if getattr(smap, "strongly_stable", None) is not None:      # a neutral system's map
        grp.attrs["strongly_stable"] = int(bool(smap.strongly_stable))
        grp.attrs["strong_stability"] = str(smap.strong_stability)
        grp.attrs["gamma0"] = float(smap.gamma0)
        if not smap.strongly_stable:
            # NU = -1 (not counted) everywhere; C_D per point and where it is >= 0
            g = grp.create_group("not_strongly_stable")
            g.create_dataset("essential_spectrum_bound", data=np.asarray(smap.essential_spectrum_bound, np.float64))
            g.create_dataset("essential_spectrum_nominal", data=np.asarray(smap.essential_spectrum_nominal, np.float64))
            g.create_dataset("nu_infinite", data=np.asarray(smap.nu_infinite, dtype=bool))
            g.create_dataset("nu_infinite_nominal", data=np.asarray(smap.nu_infinite_nominal, dtype=bool))
    for i, c in enumerate(cur.curves):
        g = grp.create_group(f"curve_{i:03d}")
        g.create_dataset("tau", data=np.asarray(c.tau, dtype=np.float64))
        g.create_dataset("omega", data=np.asarray(c.omega, dtype=np.float64))
        g.create_dataset("rt", data=np.asarray(c.rt, dtype=np.int8))
        g.create_dataset("kernel", data=np.asarray(c.kernel, dtype=np.uint8))
        g.create_dataset("degenerate", data=np.asarray(c.degenerate, dtype=np.uint8))
        g.create_dataset("re_ds_dtau", data=np.asarray(c.sensitivity.real, dtype=np.float64))


def read_stability(source: str | os.PathLike | h5py.Group) -> StabilityMap:
    """Read /nu, /stable and /curves/ (a path or an open HDF5 file/group) back into a StabilityMap."""
    import h5py

    from .._ctcr.curves import CrossingCurves, Curve
    from .._ctcr.regions import StabilityMap

    if isinstance(source, (h5py.File, h5py.Group)):
        return _read_stability_group(source, None, CrossingCurves, Curve, StabilityMap)
    system = read_system(source)
    with _open(source) as fh:
        return _read_stability_group(fh, system, CrossingCurves, Curve, StabilityMap, name=os.fspath(source))


def _read_stability_group(fh, system, CrossingCurves, Curve, StabilityMap, name="file"):
    missing = [k for k in ("tau1", "tau2", "nu", "curves") if k not in fh]
    if missing:
        raise ResultFileError(f"{name}: missing {missing}; not a jaxctcr file with CTCR regions "
                              "(written by `jaxctcr map` or write_stability)")
    if system is None and "system" in fh.attrs:
        system = system_attr(fh, name, ResultFileError)
    g = fh["curves"]
    curves = []
    for key in sorted(k for k in g.keys() if k.startswith("curve_")):
        c = g[key]
        tau = c["tau"][()]
        curves.append(Curve(omega=c["omega"][()], tau=tau, rt=c["rt"][()].astype(np.int8),
                            kernel=c["kernel"][()].astype(bool), degenerate=c["degenerate"][()].astype(bool),
                            residual=np.full(tau.shape[0], np.nan),
                            sensitivity=(c["re_ds_dtau"][()] if "re_ds_dtau" in c else np.zeros(tau.shape)) + 0j))
    fix = {int(k): float(v) for k, v in json.loads(g.attrs.get("fixed", "{}")).items()}
    free = tuple(int(v) - 1 for v in g.attrs.get("free", (1, 2)))
    cc = CrossingCurves(system=system, window=np.asarray(g.attrs["window"]), fixed=fix, free=free,
                        omega_max=float(g.attrs["omega_max"]),
                        crossing_frequencies=np.asarray(g.attrs["crossing_frequencies"]).reshape(-1, 2),
                        slice_frequencies=np.asarray(g.attrs["crossing_frequencies"]).reshape(-1, 2),
                        crossing_set_exact=True, curves=curves, kernel_loops=[], method=str(g.attrs["method"]),
                        zero_root=bool(g.attrs.get("zero_root", False)))
    nu = fh["nu"][()]
    tau1, tau2 = fh["tau1"][()], fh["tau2"][()]
    if nu.shape != (tau1.size, tau2.size):
        raise ResultFileError(f"{name}: nu has shape {nu.shape}, expected ({tau1.size}, {tau2.size}); the file is corrupt")
    marks = {}
    if "strongly_stable" in g.attrs:
        marks = dict(strongly_stable=bool(int(g.attrs["strongly_stable"])),
                     strong_stability=str(g.attrs.get("strong_stability", "")),
                     gamma0=float(g.attrs.get("gamma0", np.nan)))
        if "not_strongly_stable" in g:
            h = g["not_strongly_stable"]
            marks.update(essential_spectrum_bound=h["essential_spectrum_bound"][()],
                         essential_spectrum_nominal=h["essential_spectrum_nominal"][()],
                         nu_infinite=h["nu_infinite"][()].astype(bool),
                         nu_infinite_nominal=(h["nu_infinite_nominal"][()].astype(bool)
                                              if "nu_infinite_nominal" in h else None))
    return StabilityMap(system=system, tau1=tau1, tau2=tau2, axes=tuple(j + 1 for j in free), fixed=fix, nu=nu,
                        nu0=int(g.attrs.get("nu0", -1)), nu_origin=int(g.attrs.get("nu_origin", -1)), curves=cc,
                        zero_root=bool(g.attrs.get("zero_root", False)), **marks)
