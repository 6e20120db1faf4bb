"""The feedback form of eq. (19): feedback(A, B, gains, C) and the 'feedback' system-file kind."""

import glob
import json
import os

import numpy as np
import pytest

import jaxctcr
from jaxctcr._core.feedback import FeedbackSystem, feedback, feedback_from_json

EXAMPLES = os.path.join(os.path.dirname(jaxctcr.__file__), "_examples", "feedback")


def _load(name):
    with open(os.path.join(EXAMPLES, name + ".json"), encoding="utf-8") as fh:
        return feedback_from_json(json.load(fh), source=name)


def test_state_feedback_builds_the_delay_system():
    A = np.array([[0.0, 1.0], [-2.0, -0.3]])
    B = np.array([[0.0], [1.0]])
    K1, K2 = np.array([[-1.0, 0.0]]), np.array([[0.0, -0.5]])
    sys = feedback(A, B, [K1, K2])
    assert isinstance(sys, jaxctcr.DelaySystem) and isinstance(sys, FeedbackSystem)
    assert sys.n_delays == 2 and sys.n_states == 2
    np.testing.assert_array_equal(sys.A0, A)
    # delayed[j] = B K_j, written out entry by entry
    np.testing.assert_array_equal(sys.delayed[0], [[0.0, 0.0], [-1.0, 0.0]])
    np.testing.assert_array_equal(sys.delayed[1], [[0.0, 0.0], [0.0, -0.5]])
    # the characteristic quasi-polynomial: s^2 + 0.3 s + 2 + z1 + 0.5 s z2
    qp = jaxctcr.to_quasi_polynomial(sys)
    terms = {tuple(e): np.trim_zeros(c, "f").tolist() for e, c in zip(qp.exponents, qp.coeffs)}
    assert terms == {(0, 0): [1.0, 0.3, 2.0], (1, 0): [1.0], (0, 1): [0.5, 0.0]}


def test_output_feedback_and_vector_shorthands():
    A = np.diag([-1.0, -2.0, -3.0])
    B = np.array([1.0, 0.0, 1.0])                 # one input as a vector
    C = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 2.0]])
    sys = feedback(A, B, [[0.5, -1.0]], C=C)      # one gain row over 2 outputs
    expect = np.outer([1.0, 0.0, 1.0], np.array([0.5, -1.0]) @ C)
    np.testing.assert_allclose(sys.delayed[0], expect, rtol=0, atol=0)
    assert sys.C.shape == (2, 3) and sys.gains[0].shape == (1, 2)
    back = feedback_from_json(json.loads(json.dumps(sys.to_feedback_json())))
    np.testing.assert_array_equal(back.delayed, sys.delayed)
    # a result file keeps the state-space form, which the existing parser reads back
    again = jaxctcr.system_from_json(sys.to_json())
    np.testing.assert_array_equal(again.delayed, sys.delayed)


@pytest.mark.parametrize("args, match", [
    ((np.eye(2), np.ones((3, 1)), [np.ones((1, 2))]), r"B must be an \(2, p\) matrix"),
    ((np.eye(2), np.ones((2, 1)), [np.ones((1, 3))]), r"gains\[0\] .* must be a \(1, 2\) matrix"),
    ((np.eye(2), np.ones((2, 1)), []), "non-empty list"),
    ((np.ones((2, 3)), np.ones((2, 1)), [np.ones((1, 2))]), "square"),
    ((np.array([[np.nan, 0], [0, 1]]), np.ones((2, 1)), [np.ones((1, 2))]), "NaN or inf"),
    ((np.eye(2), np.ones((2, 1)), [np.ones((1, 2)) * 1j]), "must be real"),
])
def test_bad_shapes_are_refused_in_one_line(args, match):
    with pytest.raises(ValueError, match=match) as exc:
        feedback(*args)
    assert "\n" not in str(exc.value) and isinstance(exc.value, jaxctcr.JaxctcrError)


def test_output_feedback_gain_shape_names_outputs():
    with pytest.raises(ValueError, match=r"\(1, 2\) matrix .*outputs"):
        feedback(np.eye(3), np.ones((3, 1)), [np.ones((1, 3))], C=np.ones((2, 3)))


def test_system_file_is_strict():
    good = {"kind": "feedback", "A": [[0.0, 1.0], [-1.0, -1.0]], "B": [[0.0], [1.0]], "gains": [[[-1.0, 0.0]]]}
    assert feedback_from_json(good).n_delays == 1
    with pytest.raises(jaxctcr.SystemFileError, match="unknown field 'gain'.*did you mean 'gains'"):
        feedback_from_json({**good, "gain": 1})
    with pytest.raises(jaxctcr.SystemFileError, match="unknown field 'zzz'") as exc:   # nothing close: no guess
        feedback_from_json({**good, "zzz": 1})
    assert "did you mean" not in str(exc.value) and "the fields are kind, A, B, gains, C" in str(exc.value)
    with pytest.raises(jaxctcr.SystemFileError, match="missing field 'gains'"):
        feedback_from_json({k: v for k, v in good.items() if k != "gains"})
    with pytest.raises(jaxctcr.SystemFileError, match=r"B must have 2 rows"):
        feedback_from_json({**good, "B": [[0.0], [1.0], [2.0]]})
    with pytest.raises(jaxctcr.SystemFileError, match=r"gains\[0\]\[0\] has 3 entries"):
        feedback_from_json({**good, "gains": [[[-1.0, 0.0, 1.0]]]})
    with pytest.raises(jaxctcr.SystemFileError, match=r"gains\[0\]\[0\]\[1\] must be a number.*without quotes"):
        feedback_from_json({**good, "gains": [[[-1.0, "2"]]]})
    with pytest.raises(jaxctcr.SystemFileError, match=r"C must be a \(q, 2\)|C\[0\] has 3 entries"):
        feedback_from_json({**good, "C": [[1.0, 0.0, 0.0]]})
    assert feedback_from_json({**good, "name": "x", "comment": "free text"}).n_delays == 1


def test_examples_load_and_their_zero_delay_roots_match_numpy():
    files = sorted(glob.glob(os.path.join(EXAMPLES, "*.json")))
    assert {os.path.basename(f) for f in files} >= {"cart_pendulum_place.json", "cross_term.json",
                                                    "oscillator_chain.json", "rig.json"}
    for f in files:
        with open(f, encoding="utf-8") as fh:
            data = json.load(fh)
        sys = feedback_from_json(data, source=f)
        A, B = np.array(data["A"]), np.array(data["B"])
        M = A + B @ sum(np.atleast_2d(np.array(K)) for K in data["gains"])
        ours = np.sort_complex(np.linalg.eigvals(jaxctcr.zero_delay_matrix(sys)))
        np.testing.assert_allclose(ours, np.sort_complex(np.linalg.eigvals(M)), rtol=1e-10, atol=1e-10)


def test_pole_placement_example_has_the_placed_poles():
    sys = _load("cart_pendulum_place")
    eig = np.sort(np.linalg.eigvals(sys.A0 + sys.delayed.sum(0)).real)
    np.testing.assert_allclose(eig, [-7.0, -6.0, -5.0, -4.0], rtol=1e-8)
    A, B = jaxctcr.linear_model()
    np.testing.assert_allclose(sys.A, A, rtol=1e-15)


def test_rig_example_is_the_rig():
    sys = _load("rig")
    cp = jaxctcr.cart_pendulum()
    np.testing.assert_allclose(sys.delayed, cp.delayed, rtol=1e-14, atol=1e-12)
    eig = np.linalg.eigvals(jaxctcr.zero_delay_matrix(sys))
    eig = eig[np.lexsort((eig.imag, eig.real))]
    # the published zero-delay eigenvalues (two decimals)
    np.testing.assert_allclose(eig, [-23.07, -9.29, -2.73 - 1.54j, -2.73 + 1.54j], atol=6e-3)


def test_cross_term_example_has_its_cross_term():
    qp = jaxctcr.to_quasi_polynomial(_load("cross_term"))
    terms = {tuple(e): np.trim_zeros(c, "f").tolist() for e, c in zip(qp.exponents, qp.coeffs)}
    assert terms == {(0, 0): [1.0, 1.0, 2.0], (1, 0): [1.0, 1.0], (0, 1): [1.5, 0.0], (1, 1): [1.5]}


def test_python_control_state_space():
    control = pytest.importorskip("control")
    A = np.array([[0.0, 1.0], [-2.0, -0.3]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[1.0, 0.0]])
    plant = control.ss(A, B, C, 0)
    sys = feedback(plant, [[[-0.8]], [[0.2]]])      # u = -0.8 y(t - tau1) + 0.2 y(t - tau2)
    np.testing.assert_allclose(sys.delayed[0], [[0.0, 0.0], [-0.8, 0.0]], atol=0)
    np.testing.assert_allclose(sys.delayed[1], [[0.0, 0.0], [0.2, 0.0]], atol=0)
    # the zero-delay loop against python-control's own feedback (negative feedback of -K)
    closed = control.feedback(plant, -0.6, sign=+1)   # u = +K y, K = -0.8 + 0.2
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(jaxctcr.zero_delay_matrix(sys))),
                               np.sort_complex(np.linalg.eigvals(closed.A)), rtol=1e-12)
    with pytest.raises(ValueError, match="feedthrough D != 0"):
        feedback(control.ss(A, B, C, 1.0), [[[1.0]]])
    with pytest.raises(ValueError, match="discrete-time"):
        feedback(control.ss(A, B, C, 0, 0.01), [[[1.0]]])


def test_feedback_files_load_strictly(tmp_path):
    from jaxctcr import load_system

    sys = load_system(os.path.join(EXAMPLES, "rig.json"))
    assert isinstance(sys, FeedbackSystem) and sys.n_delays == 2
    assert load_system("cart-pendulum").n_states == 4                      # the catalog as before
    bad = tmp_path / "dup.json"
    bad.write_text('{"kind": "feedback", "A": [[0]], "A": [[1]], "B": [[1]], "gains": [[[1]]]}')
    with pytest.raises(jaxctcr.SystemFileError, match="more than once"):
        load_system(bad)
    nan = tmp_path / "nan.json"
    nan.write_text('{"kind": "feedback", "A": [[NaN]], "B": [[1]], "gains": [[[1]]]}')
    with pytest.raises(jaxctcr.SystemFileError, match="NaN is not a number"):
        load_system(nan)
