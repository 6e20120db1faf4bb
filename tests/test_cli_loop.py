"""The verbs of the loop modules through the command line's main(): `simulate` of a general system,
`intervals` and `margin`, from feedback-form files, and the cart-pendulum's own `simulate` beside them."""

import json
import os

import numpy as np
import pytest

import jaxctcr
from jaxctcr import cli

EXAMPLES = os.path.join(os.path.dirname(jaxctcr.__file__), "_examples", "feedback")
RIG = os.path.join(EXAMPLES, "rig.json")
CROSS = os.path.join(EXAMPLES, "cross_term.json")
CHAIN = os.path.join(EXAMPLES, "oscillator_chain.json")
PLACE = os.path.join(EXAMPLES, "cart_pendulum_place.json")


@pytest.fixture
def run(capsys):
    def go(*argv):
        capsys.readouterr()
        rc = cli.main([str(a) for a in argv])
        out = capsys.readouterr()
        return rc, out.out, out.err
    return go


def test_simulate_a_feedback_file_json_and_files(run, tmp_path):
    h5, png = tmp_path / "s.h5", tmp_path / "s.png"
    rc, out, err = run("simulate", CHAIN, "--tau", 0.2, 0.3, "--tau", 0.1, 0.1, "--duration", 40, "--history", 1.0,
                       "--out", h5, "--plot", png, "--json")
    assert rc == 0, err
    info = json.loads(out)
    assert len(info["points"]) == 2 and info["settings"]["history"] == [1.0] * 8
    sim = cli_simulate_read(h5)
    assert sim.x.shape[0] == 2 and png.stat().st_size > 1000
    # the decay rate printed against the certified rightmost root (same fit as the library's)
    rr = jaxctcr.rightmost_roots(sim.system, sim.taus, count=1)
    np.testing.assert_allclose([p["decay_rate_fit"] for p in info["points"]], rr.roots[:, 0].real, rtol=1e-3)
    rc, out, err = run("simulate", CHAIN, "--tau", 0.2, 0.3, "--duration", 1, "--history", 1.0, "--out", h5)
    assert rc == 2 and "--overwrite" in err and "Traceback" not in err
    js = tmp_path / "s.json"
    rc, out, err = run("simulate", CROSS, "--tau", 0.1, 0.2, "--duration", 1, "--step", 2, "--out", js)
    assert rc == 0 and "step on input 2" in out and json.loads(js.read_text())["settings"]["input"] == 2


def cli_simulate_read(path):
    from jaxctcr._sim.linear import read_linear_simulation
    return read_linear_simulation(path)


@pytest.mark.parametrize("argv, match", [
    (("simulate", CROSS, "--tau", 0.1, "--duration", 1, "--step", 1), "needs 2 delays"),
    (("simulate", CROSS, "--tau", 0.1, 0.2, "--duration", 1), "nothing to simulate"),
    (("simulate", CROSS, "--tau", 0.1, 0.2, "--step", 3), "2 input channels"),
    (("simulate", CROSS, "--tau", 0.1, 0.2, "--step", 1, "--linear"), "--linear is the cart-pendulum's"),
    (("simulate", CROSS, "--tau", 0.1, 0.2, "--step", 1, "--out", "x.txt"), "FILE.h5"),
    (("intervals", CROSS, "--tau-range", "0:1"), "exactly one free delay"),
    (("intervals", CROSS, "--tau-range", "1:0", "--fix", "2=0.4"), "LO < HI"),
    (("margin", CROSS, "--at", 0.1, "--direction", 1, 0), "--at needs 2 values"),
    (("margin", CROSS, "--at", 0.1, 0.1, "--direction", 0, 0), "all zeros"),
])
def test_bad_requests_exit_2_in_one_line(run, argv, match):
    rc, out, err = run(*argv)
    assert rc == 2 and match in err and len(err.strip().splitlines()) == 1, err


def test_cart_pendulum_simulation_unchanged(run):
    """The rig's nonlinear sampled simulation, beside the general one in the same verb: the summary
    of jaxctcr.simulate (the library) for the one --tau pair; the general flags refused for it."""
    from jaxctcr._sim.simulate import simulate

    rc, out, err = run("simulate", "cart-pendulum", "--tau", 0.05, 0.05, "--duration", 0.5, "--json")
    assert rc == 0, err
    ref = json.loads(json.dumps(simulate([0.05, 0.05], 0.5).summary()))
    assert json.loads(out) == ref and ref["tau"] == [0.05, 0.05]
    rc, out, err = run("simulate", "cart-pendulum", "--tau", 0.05, 0.05, "--linear", "--duration", 0.5, "--json")
    lin = json.loads(json.dumps(simulate([0.05, 0.05], 0.5, linear=True).summary()))
    assert rc == 0 and json.loads(out) == lin != ref
    for argv, match in ((("--tau", 0.05, 0.05, "--tau", 0.06, 0.06), "one pair"), (("--tau", 0.05), "one pair"),
                        (("--tau", 0.05, 0.05, "--step", 1), "--step is not a flag"),
                        (("--tau", 0.05, 0.05, "--history", 1.0), "--history is not a flag")):
        rc, out, err = run("simulate", "cart-pendulum", *argv, "--duration", 0.5)
        assert rc == 2 and match in err and len(err.strip().splitlines()) == 1, err


def test_intervals_from_a_feedback_file(run, tmp_path):
    png = tmp_path / "iv.png"
    rc, out, err = run("intervals", CROSS, "--tau-range", "0:3", "--fix", "2=1.5", "--json", "--plot", png)
    assert rc == 0, err
    info = json.loads(out)
    ref = jaxctcr.stability_intervals(_sys(CROSS), (0.0, 3.0), fix={2: 1.5})
    assert info["delay_margin"] == pytest.approx(ref.delay_margin) and info["nu"] == ref.nu.tolist()
    assert png.stat().st_size > 1000
    rc, out, err = run("intervals", CROSS, "--tau-range", "0:3", "--fix", "2=1.5")
    assert rc == 0 and f"delay margin: {ref.delay_margin:.8g} s" in out and "switch at tau1" in out


def _sys(path):
    from jaxctcr._core.feedback import load_system
    return load_system(path)


def test_margin_from_a_feedback_file(run, tmp_path):
    rc, out, err = run("margin", RIG, "--at", 0.02, 0.02, "--direction", 1, 0.5, "--json")
    assert rc == 0, err
    info = json.loads(out)
    from jaxctcr._ctcr.margin import delay_margin
    ref = delay_margin(jaxctcr.cart_pendulum(), [0.02, 0.02], [1.0, 0.5])        # the catalog's rig
    assert info["margin"] == pytest.approx(ref.margin, rel=1e-12) and info["stable_at_start"] is True
    png = tmp_path / "m.png"
    rc, out, err = run("margin", PLACE, "--at", 0.01, 0.0, "--direction", 0, 1, "--plot", png)
    assert rc == 0 and "delay margin t* =" in out and png.stat().st_size > 1000
