"""Systems, quasi-polynomials, the exact conversion, system files and their errors."""

import dataclasses
import json

import numpy as np
import pytest

import jaxctcr
from jaxctcr import DelaySystem, QuasiPolynomial, NeutralSystemError, SystemFileError

from conftest import det_characteristic

RNG = np.random.default_rng(7)


def random_system(n, m, rank_full=True):
    A0 = RNG.normal(size=(n, n))
    delayed = RNG.normal(size=(m, n, n))
    return DelaySystem(A0, delayed)


@pytest.mark.parametrize("n,m", [(1, 1), (2, 2), (3, 2), (4, 3), (5, 2)])
def test_conversion_matches_numerical_determinant(n, m):
    sys_ = random_system(n, m)
    qp = jaxctcr.to_quasi_polynomial(sys_)
    for _ in range(5):
        s = complex(RNG.normal(), RNG.normal() * 3)
        tau = RNG.uniform(0, 2, size=m)
        ref = det_characteristic(sys_, s, tau)
        assert abs(qp(s, tau) - ref) <= 1e-11 * max(1.0, abs(ref))


def test_full_rank_multi_input_has_cross_terms():
    sys_ = random_system(3, 2)
    qp = sys_.to_quasi_polynomial()
    exps = {tuple(e) for e in qp.exponents}
    assert (1, 1) in exps and (2, 1) in exps and (0, 3) in exps
    assert qp.degree == 3


def test_rank_one_feedback_is_affine_in_each_exponential(rig):
    # single-input state feedback: the cross term e^{-(tau1 + tau2)s} cancels exactly
    qp = rig.to_quasi_polynomial()
    assert sorted(map(tuple, qp.exponents)) == [(0, 0), (0, 1), (1, 0)]


def test_quasi_polynomial_sums_repeated_terms_and_sorts():
    qp = QuasiPolynomial([[1], [0], [1]], [[1.0], [1.0, 2.0], [0.5]])
    assert qp.exponents.tolist() == [[0], [1]]
    np.testing.assert_allclose(qp.coeffs, [[1.0, 2.0], [0.0, 1.5]])


def test_neutral_quasi_polynomial_accepted_advanced_refused():
    # a delayed term of the delay-free degree is neutral (accepted), above it advanced
    assert QuasiPolynomial([[0], [1]], [[1.0, 1.0], [0.5, 0.0]]).is_neutral
    with pytest.raises(NeutralSystemError, match="advanced"):
        QuasiPolynomial([[0], [1]], [[1.0, 1.0], [0.5, 0.0, 0.0]])


@pytest.mark.parametrize("A0,delayed,msg", [
    ([[1.0, 2.0]], [[[1.0]]], "square"),
    ([[np.nan]], [[[1.0]]], "NaN"),
    ([[1.0]], [[[np.inf]]], "NaN or inf"),
    ([[1.0]], [[[1.0, 2.0]]], "shape"),
    ([[1.0]], [], "shape"),
    ([[1j]], [[[1.0]]], "real"),
])
def test_bad_delay_systems(A0, delayed, msg):
    with pytest.raises(ValueError, match=msg):
        DelaySystem(A0, delayed)


def test_bad_quasi_polynomials():
    with pytest.raises(ValueError, match="non-negative"):
        QuasiPolynomial([[0], [-1]], [[1.0, 1.0], [1.0]])
    with pytest.raises(ValueError, match="delay-free"):
        QuasiPolynomial([[1]], [[1.0, 1.0]])
    with pytest.raises(ValueError, match="integers"):
        QuasiPolynomial([[0.0], [0.5]], [[1.0, 1.0], [1.0]])
    with pytest.raises(ValueError, match="one coefficient list"):
        QuasiPolynomial([[0], [1]], [[1.0, 1.0]])


def test_system_file_roundtrip(tmp_path, rig):
    for sys_ in (rig, rig.to_quasi_polynomial(), random_system(2, 3)):
        path = tmp_path / "sys.json"
        path.write_text(json.dumps(sys_.to_json()))
        back = jaxctcr.load_system(path)
        assert type(back).__name__ in ("DelaySystem", "QuasiPolynomial")
        s, tau = 0.3 + 2.0j, np.linspace(0.01, 0.05, sys_.n_delays)
        a = jaxctcr.to_quasi_polynomial(sys_)(s, tau)
        b = jaxctcr.to_quasi_polynomial(back)(s, tau)
        assert abs(a - b) <= 1e-12 * abs(a)


@pytest.mark.parametrize("content,msg", [
    ("{not json", "not valid JSON"),
    ("[1, 2]", "JSON object"),
    ('{"kind": "foo"}', "'kind' must be"),
    ('{"kind": "state-space", "A0": [[1]]}', "missing field 'delayed'"),
    ('{"kind": "state-space", "A0": [[1, 2]], "delayed": [[[1]]]}', "square"),
    ('{"kind": "state-space", "A0": [[1]], "delayed": [[[1, 2]]]}', "delayed"),
    ('{"kind": "state-space", "A0": "x", "delayed": [[[1]]]}', "A0"),
    ('{"kind": "quasi-polynomial"}', "terms"),
    ('{"kind": "quasi-polynomial", "terms": [{"exponents": [0]}]}', r"terms\[0\]"),
    ('{"kind": "quasi-polynomial", "terms": [{"exponents": [0.5], "coeffs": [1, 1]}]}', "exponents"),
    ('{"kind": "quasi-polynomial", "terms": [{"exponents": [0], "coeffs": ["a"]}]}', "coeffs"),
    ('{"kind": "quasi-polynomial", "terms": [{"exponents": [0], "coeffs": [1, 1]}, {"exponents": [1, 0], "coeffs": [1]}]}', "same length"),
    ('{"kind": "quasi-polynomial", "terms": [{"exponents": [0], "coeffs": [1, 1]}, {"exponents": [1], "coeffs": [2, 1, 0]}]}', "advanced"),
])
def test_malformed_system_files(tmp_path, content, msg):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(SystemFileError, match=msg):
        jaxctcr.load_system(path)


def test_missing_system_file(tmp_path):
    with pytest.raises(SystemFileError, match="no such file"):
        jaxctcr.load_system(tmp_path / "nope.json")


@pytest.mark.parametrize("text,ok", [("0:0.18:181", True), ("0.01:0.01:1", True), ("0:1", False),
                                     ("0:-1:3", False), ("1:0:3", False), ("0:1:0", False),
                                     ("a:1:3", False), ("nan:1:3", False)])
def test_parse_grid(text, ok):
    if ok:
        g = jaxctcr.parse_grid(text)
        start, stop, num = text.split(":")
        np.testing.assert_allclose(g, np.linspace(float(start), float(stop), int(num)))
    else:
        with pytest.raises(ValueError):
            jaxctcr.parse_grid(text)


# ---------------------------------------------------------------------------------------------
# Strict parsing: one line naming the field, never a traceback; unknown fields warn
# ---------------------------------------------------------------------------------------------

_SS = '"kind": "state-space", "A0": [[-1.0]], "delayed": [[[0.5]]]'


@pytest.mark.parametrize("content,msg", [
    ('{"kind": "state-space", "A0": [[-1]], "A0": [[1]], "delayed": [[[0.5]]]}', "'A0' appears more than once"),
    ('{"kind": "quasi-polynomial", "terms": [{"exponents": [0], "exponents": [1], "coeffs": [1, 1]}]}',
     "'exponents' appears more than once"),
    ('{"kind": "state-space", "A0": [["1.5"]], "delayed": [[[0.5]]]}', r"A0\[0\]\[0\] must be a number; got the string \"1.5\" \(write numbers without quotes\)"),
    ('{"kind": "state-space", "A0": [[-1]], "delayed": [[[true]]]}', r"delayed\[0\]\[0\]\[0\] must be a number; got the boolean true"),
    ('{"kind": "state-space", "A0": [[null]], "delayed": [[[0.5]]]}', r"A0\[0\]\[0\] must be a number; got null"),
    ('{"kind": "state-space", "A0": [[1' + "0" * 400 + ']], "delayed": [[[0.5]]]}', r"A0\[0\]\[0\] is an integer of 401 digits, beyond the float range"),
    ('{"kind": "state-space", "A0": [[1' + "0" * 5000 + ']], "delayed": [[[0.5]]]}', r"A0\[0\]\[0\] is an integer of 5001 digits"),
    ('{"kind": "state-space", "A0": [[1e400]], "delayed": [[[0.5]]]}', r"A0\[0\]\[0\] must be a finite number"),
    ('{"kind": "state-space", "A0": [[NaN]], "delayed": [[[0.5]]]}', "NaN is not a number"),
    ('{"kind": "state-space", "A0": [[-Infinity]], "delayed": [[[0.5]]]}', "-Infinity is not a number"),
    ('{"kind": "state-space", "A0": ' + "[" * 100000 + "]" * 100000 + ', "delayed": [[[0.5]]]}',
     "field 'A0' is nested far deeper"),
    ("[" * 100000 + "]" * 100000, "the file is nested far deeper"),
    ('{"kind": "state-space", "A0": [[[-1]]], "delayed": [[[0.5]]]}', r"A0\[0\]\[0\] must be a number; got a list"),
    ('{"kind": "state-space", "A0": [[-1, 0]], "delayed": [[[0.5]]]}', r"A0\[0\] must have 1 entries"),
    ('{"kind": "state-space", "A0": [[-1]], "delayed": [[[0.5, 1]]]}', r"delayed\[0\]\[0\] must have 1 entries"),
    ('{"kind": "state-space", "A0": [[-1]], "delayed": []}', "'delayed' must be a non-empty list"),
    ('{"kind": ["state-space"], "A0": [[-1]], "delayed": [[[0.5]]]}', "'kind' must be"),
    ('{"kind": "quasi-polynomial", "terms": [{"exponents": [0], "coeffs": [1, "2"]}]}', r"terms\[0\]\.coeffs\[1\] must be a number"),
    ('{"kind": "quasi-polynomial", "terms": [{"exponents": [true], "coeffs": [1, 2]}]}', r"terms\[0\]\.exponents\[0\] must be an integer"),
    ('{"kind": "quasi-polynomial", "terms": [{"exponents": [0], "coeffs": [1, 2]}, {"exponents": [10000000000000000000000], "coeffs": [1]}]}',
     r"terms\[1\]\.exponents\[0\] must be an integer in 0\.\.1000000"),
])
def test_strict_system_files(tmp_path, content, msg):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(SystemFileError, match=msg) as e:
        jaxctcr.load_system(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)


def test_unknown_fields_warn_naming_them(tmp_path):
    from jaxctcr._core.system import SystemFileWarning

    path = tmp_path / "s.json"
    path.write_text('{' + _SS + ', "delays": [0.1], "name": "mine"}')
    with pytest.warns(SystemFileWarning, match="unknown field 'delays'") as rec:
        sys_ = jaxctcr.load_system(path)
    assert len(rec) == 1 and sys_.n_delays == 1
    path.write_text('{"kind": "quasi-polynomial", "terms": [{"exponents": [0], "coeffs": [1, 1], "coef": 2}]}')
    with pytest.warns(SystemFileWarning, match=r"unknown field 'terms\[0\]\.coef'"):
        jaxctcr.load_system(path)


def test_system_file_that_is_not_a_file(tmp_path):
    with pytest.raises(SystemFileError, match="not a regular file"):
        jaxctcr.load_system(tmp_path)


def test_the_system_is_prepared_once_and_shared_by_every_layer(monkeypatch, tmp_path):
    """as_linear_dde is the one normalisation: the same LinearDDE for the same system object (a
    LinearDDE passes through), the expansion and the kernel arrays made once; a certified tiled
    map with its CTCR regions builds one LinearDDE and expands the determinant once (
    it was re-derived 16 times)."""
    import jaxctcr
    from jaxctcr._charfun import quasipoly as _charfun
    from jaxctcr._core import system as _system

    rig = jaxctcr.cart_pendulum()
    d = _system.as_linear_dde(rig)
    assert _system.as_linear_dde(rig) is d and _system.as_linear_dde(d) is d
    other = jaxctcr.DelaySystem(rig.A0, rig.delayed)
    assert _system.as_linear_dde(other) is not d
    with _charfun.x64():
        assert _charfun.qp_arrays(d.qp) is _charfun.qp_arrays(rig)

    built, expanded = [], []
    init, expand = _system.LinearDDE.__init__, _system._expand
    monkeypatch.setattr(_system.LinearDDE, "__init__", lambda self, *a, **k: (built.append(1), init(self, *a, **k))[1])
    monkeypatch.setattr(_system, "_expand", lambda s: (expanded.append(1), expand(s))[1])
    fresh = jaxctcr.DelaySystem(rig.A0, rig.delayed)
    jaxctcr.run_tiled_map(fresh, np.linspace(0, 0.18, 12), np.linspace(0, 0.17, 10), tmp_path / "m.h5",
                          mode="certified", progress=False)
    assert len(built) == 1 and len(expanded) == 1
    # a later call on the same object: the LinearDDE (a cheap view, held weakly beside the system) may
    # be rebuilt, the expansion is not
    jaxctcr.stability_map(fresh, np.linspace(0, 0.18, 12), np.linspace(0, 0.17, 10))
    assert len(built) <= 2 and len(expanded) == 1


def _fields(obj) -> set:
    return {f.name for f in dataclasses.fields(obj)}


def test_nothing_is_stored_on_the_users_objects_and_memos_go_with_them(monkeypatch):
    """The conversions (expansion, prepared LinearDDE, kernel arrays) are kept beside the user's
    object, never on it: ``vars`` holds exactly the dataclass fields after the public calls, the
    expansion is made once per object, and the memo entries go when the object is collected."""
    import gc
    import weakref

    from jaxctcr._charfun import quasipoly as _charfun
    from jaxctcr._core import system as _system

    expanded = []
    expand = _system._expand
    monkeypatch.setattr(_system, "_expand", lambda s: (expanded.append(1), expand(s))[1])
    # x' = -3 x + 0.5 x(t - tau1) + 0.5 x(t - tau2): root -2 at zero delay, stable for all delays
    # (3 > 0.5 + 0.5); the quasi-polynomial s + 2 + 0.5 e^{-s tau1} + 0.5 e^{-s tau2}: root -3, likewise
    ds = jaxctcr.DelaySystem([[-3.0]], [[[0.5]], [[0.5]]])
    qp = jaxctcr.QuasiPolynomial([[0, 0], [1, 0], [0, 1]], [[1.0, 2.0], [0.5], [0.5]])
    grid = np.linspace(0.0, 2.0, 4)
    for obj, root in ((ds, -2.0), (qp, -3.0)):
        r = jaxctcr.rightmost_roots(obj, [0.0, 0.0], 1)
        assert bool(r.verified) and abs(r.roots[0] - root) < 1e-10
        assert _charfun.qp_arrays(obj) is _charfun.qp_arrays(obj)
        m = jaxctcr.stability_map(obj, grid, grid)
        assert np.all(m.nu == 0)
        assert set(vars(obj)) == _fields(obj), set(vars(obj)) - _fields(obj)
    assert len(expanded) == 1                              # the DelaySystem's, once

    refs = [weakref.ref(ds), weakref.ref(qp), weakref.ref(_system.to_quasi_polynomial(ds))]
    assert ds in _system._EXPANDED and qp in _charfun._ARRAYS
    del ds, qp, r, m, obj
    gc.collect()
    assert [w() for w in refs] == [None, None, None]       # nothing kept them alive (memo entries gone)


def test_a_misspelt_field_is_named_with_the_right_one():
    with pytest.raises(jaxctcr.SystemFileError, match=r"missing field 'delayed'.*'delay' is there: did you mean 'delayed'\?"):
        jaxctcr.system_from_json({"kind": "state-space", "A0": [[0.0]], "delay": [[[1.0]]]})
    with pytest.warns(jaxctcr.SystemFileWarning, match=r"unknown field 'nuetral' \(did you mean 'neutral'\?\)"):
        jaxctcr.system_from_json({"kind": "state-space", "A0": [[0.0]], "delayed": [[[-1.0]]], "nuetral": 1})
    with pytest.warns(jaxctcr.SystemFileWarning) as rec:              # nothing close: no suggestion
        jaxctcr.system_from_json({"kind": "state-space", "A0": [[0.0]], "delayed": [[[-1.0]]], "zzz": 1})
    assert "did you mean" not in str(rec[0].message)
