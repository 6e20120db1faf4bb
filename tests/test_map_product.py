"""The map product belongs to the library: ``jaxctcr.run_tiled_map`` and ``jaxctcr map`` write the
same file (the CTCR regions, the NU cross-check and its rewrites included), and every system-file
kind (feedback, identified-rig) reaches the verbs through the one system-file reader."""

import json
import os

import h5py
import numpy as np
import pytest

import jaxctcr
from jaxctcr import cli

EXAMPLES = os.path.join(os.path.dirname(jaxctcr.__file__), "_examples", "feedback")
#: Attributes that may differ between the two files (none: the map file holds no command line, no
#: timestamp and no path; the sweep signature is the request's, the same for both).
MAY_DIFFER: frozenset = frozenset()
#: HDF5's own bookkeeping of dimension scales (object references into each file).
H5_INTERNAL = frozenset({"DIMENSION_LIST", "REFERENCE_LIST"})


def _content(path):
    """{object name: (data or None, {attribute: value})} of an HDF5 file, the root as ''."""
    out = {}

    def attrs(obj):
        return {k: obj.attrs[k] for k in obj.attrs if k not in H5_INTERNAL}

    with h5py.File(path, "r") as fh:
        out[""] = (None, attrs(fh))

        def visit(name, obj):
            out[name] = (obj[()] if isinstance(obj, h5py.Dataset) else None, attrs(obj))
        fh.visititems(visit)
    return out


def _same(a, b):
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind in "fc":
        return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)


def test_run_tiled_map_and_the_cli_write_the_same_file(tmp_path, capsys):
    a, b = tmp_path / "cli.h5", tmp_path / "lib.h5"
    rc = cli.main(["map", "cart-pendulum", "--tau1", "0:0.1:9", "--tau2", "0:0.1:8", "--out", str(a), "--json"])
    info = json.loads(capsys.readouterr().out)
    assert rc == 0
    rig = jaxctcr.cart_pendulum()
    tau1, tau2 = np.linspace(0.0, 0.1, 9), np.linspace(0.0, 0.1, 8)
    # the command line's request: mode auto (certified on 72 points), its default tile of the whole grid
    dmap = jaxctcr.run_tiled_map(rig, tau1, tau2, b, tile_rows=9, order=None, mode="auto")
    fa, fb = _content(a), _content(b)
    # the command line adds what it was told beyond the map: the rig's inherent delays (7 ms each)
    assert json.loads(fa[""][1].pop("inherent")) == [0.007, 0.007] and "inherent" not in fb[""][1]
    assert sorted(fa) == sorted(fb)
    assert {"nu", "stable", "curves", "nu_disagreement"} <= set(fb)        # the product is the library's
    for name in fa:
        (da, aa), (db, ab) = fa[name], fb[name]
        assert (da is None) == (db is None), name
        if da is not None:
            assert _same(da, db), name
        assert set(aa) == set(ab), name
        for key in set(aa) - MAY_DIFFER:
            assert _same(aa[key], ab[key]), (name, key)
    # the numbers against a second method: the CTCR NU of the file is the certified spectral count
    # at every certified point (the cross-check found no disagreement), and the returned map is the file's
    nu, nu_spec, verified = fb["nu"][0], fb["nu_spectral"][0], fb["verified"][0].astype(bool)
    assert verified.all() and np.array_equal(nu[verified], nu_spec[verified])
    assert int(fb[""][1]["nu_disagreements"]) == 0 and not fb["nu_disagreement"][0].any()
    np.testing.assert_array_equal(dmap.rightmost.real, fb["rightmost_re"][0])
    assert info["ctcr"]["stable_fraction"] == pytest.approx(float(np.mean(fb["stable"][0])))
    assert info["stable_fraction"] == pytest.approx(float(np.mean(nu_spec == 0)))


def test_run_tiled_map_without_regions_writes_the_spectral_map_only(tmp_path):
    out = tmp_path / "m.h5"
    jaxctcr.run_tiled_map(jaxctcr.cart_pendulum(), [0.0, 0.05], [0.0, 0.05], out, regions=False, mode="robust")
    names = set(_content(out))
    assert "rightmost_re" in names and not {"nu", "stable", "curves", "nu_disagreement"} & names


# --------------------------------------------------------------------------------------------
# System-file kinds through the verbs
# --------------------------------------------------------------------------------------------

def _feedback_reference(path):
    """The feedback file's loop x' = A x + sum_j B K_j x(t - tau_j), built from its matrices here."""
    with open(path) as fh:
        obj = json.load(fh)
    A, B = np.array(obj["A"]), np.array(obj["B"]).reshape(len(obj["A"]), -1)
    delayed = np.stack([B @ np.array(K).reshape(B.shape[1], -1) for K in obj["gains"]])
    return jaxctcr.DelaySystem(A, delayed)


PARAMS = dict(M=1.05, m=0.25, l=0.3)          # not Table I's: the file's parameters must be the ones used


def _rig_file(path):
    params = jaxctcr.RigParams(**PARAMS)
    obj = {"kind": "identified-rig", "format": 1, "confident": True,
           "parameters": {k: {"value": getattr(params, k), "stderr": 0.0} for k in
                          ("M", "m", "l", "K_t", "K_e", "R", "b", "b_0", "c", "c_0", "n", "r", "g")},
           "lqr": {"Q": np.diag([4500.0, 3000.0, 30.0, 30.0]).tolist(), "R": 1.0}}
    path.write_text(json.dumps(obj))
    return jaxctcr.cart_pendulum(params)


@pytest.fixture
def system_files(tmp_path):
    rig = tmp_path / "RIG.json"
    return {"feedback": (os.path.join(EXAMPLES, "rig.json"), _feedback_reference(os.path.join(EXAMPLES, "rig.json"))),
            "identified-rig": (str(rig), _rig_file(rig))}


@pytest.mark.parametrize("kind", ["feedback", "identified-rig"])
def test_roots_and_map_take_every_system_file_kind(kind, system_files, tmp_path, capsys):
    path, ref = system_files[kind]
    taus = [[0.02, 0.03], [0.0, 0.05]]
    rc = cli.main(["roots", path, "--tau", "0.02", "0.03", "--tau", "0", "0.05", "--count", "2", "--json"])
    got = json.loads(capsys.readouterr().out)
    assert rc == 0
    want = jaxctcr.rightmost_roots(ref, np.array(taus), count=2)
    for g, root_row in zip(got, want.roots):
        z = np.array([complex(r["re"], r["im"]) for r in g["roots"]])
        np.testing.assert_allclose(z, [complex(w.real, abs(w.imag)) for w in root_row], rtol=1e-9, atol=1e-9)
    if kind == "identified-rig":                # the file's parameters, not Table I's
        table = jaxctcr.rightmost_roots(jaxctcr.cart_pendulum(), np.array(taus), count=1).roots[:, 0]
        assert np.all(np.abs(table - want.roots[:, 0]) > 1e-3)
    out = tmp_path / f"{kind}.h5"
    rc = cli.main(["map", path, "--tau1", "0:0.04:3", "--tau2", "0:0.04:2", "--out", str(out), "--no-regions"])
    capsys.readouterr()
    assert rc == 0
    with h5py.File(out, "r") as fh:
        re_map, verified = fh["rightmost_re"][()], fh["verified"][()].astype(bool)
    grid = np.array([[t1, t2] for t1 in np.linspace(0, 0.04, 3) for t2 in np.linspace(0, 0.04, 2)])
    ref_re = jaxctcr.rightmost_roots(ref, grid, count=1).roots[:, 0].real.reshape(3, 2)
    assert verified.all()
    np.testing.assert_allclose(re_map, ref_re, rtol=1e-8, atol=1e-10)


def test_the_loader_dispatches_on_kind_and_reads_strictly(tmp_path, system_files):
    path, ref = system_files["identified-rig"]
    sys_ = jaxctcr.load_system(path)
    np.testing.assert_array_equal(sys_.K, ref.K)
    np.testing.assert_array_equal(sys_.delayed, ref.delayed)
    fb = jaxctcr.load_system(system_files["feedback"][0])
    np.testing.assert_allclose(fb.delayed, system_files["feedback"][1].delayed, rtol=1e-15)
    bad = tmp_path / "dup.json"
    bad.write_text('{"kind": "identified-rig", "kind": "feedback"}')
    with pytest.raises(jaxctcr.SystemFileError, match="more than once"):
        jaxctcr.load_system(bad)
    bad.write_text('{"kind": "feedback", "A": [[0]], "B": [1], "gains": [[1]], "Q": 1}')
    with pytest.raises(jaxctcr.SystemFileError, match="unknown field 'Q'"):
        jaxctcr.load_system(bad)
    bad.write_text('{"kind": "identified-rig", "parameters": {}}')
    with pytest.raises(jaxctcr.SystemFileError, match=r"parameters\.M\.value"):
        jaxctcr.load_system(bad)
