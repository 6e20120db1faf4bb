"""Systems, quasi-polynomials, the exact conversion, system files and their errors."""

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


def test_neutral_quasi_polynomial_refused():
    with pytest.raises(NeutralSystemError, match="neutral"):
        QuasiPolynomial([[0], [1]], [[1.0, 1.0], [0.5, 0.0]])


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
    ('{"kind": "quasi-polynomial", "terms": [{"exponents": [0], "coeffs": [1, 1]}, {"exponents": [1], "coeffs": [2, 1]}]}', "neutral"),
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
