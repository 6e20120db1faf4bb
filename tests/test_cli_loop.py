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
    rc, out, err = run("simulate", PLACE, "--tau", 0.02, 0.03, "--duration", 6, "--step", 1, "--check-roots")
    assert rc == 0 and "certified rightmost root -3.583998" in out and "fitted decay rate -3.58" in out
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


def test_general_simulation_keeps_to_the_limits_before_computing(run, monkeypatch):
    import jaxctcr._sim.linear as linear

    def never(*a, **k):
        raise AssertionError("simulated although the request is over a limit")

    monkeypatch.setattr(linear, "_run", never)
    base = ("simulate", CHAIN, "--tau", 0.2, 0.3, "--duration", 40, "--history", 1.0)
    rc, _, err = run(*base, "--max-samples", 1000)
    assert rc == 2 and "--max-samples" in err and "steps" in err and len(err.strip().splitlines()) == 1, err
    rc, _, err = run(*base, "--max-memory", "1K")
    assert rc == 2 and "--max-memory" in err and "trajectories" in err, err
    monkeypatch.undo()
    rc, out, err = run(*base, "--max-samples", 10 ** 7, "--json")      # within them: it runs
    assert rc == 0, err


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
    return jaxctcr.load_system(path)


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


SYSTEMS = {"rig": (0.05, 0.05), "cart_pendulum_place": (0.02, 0.03), "cross_term": (0.3, 0.45),
           "oscillator_chain": (0.2, 0.3)}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_every_verb_from_a_feedback_file_equals_its_state_space_file(name, run, monkeypatch, tmp_path):
    """Every verb runs from the feedback-form file and
    answers exactly what it answers for the same loop written as a state-space file."""
    fb = os.path.join(EXAMPLES, name + ".json")
    ss = tmp_path / (name + "_ss.json")
    ss.write_text(json.dumps(jaxctcr.load_system(fb).to_json()))
    t1, t2 = SYSTEMS[name]
    verbs = [("roots", "--tau", t1, t2, "--count", 2),
             ("curves", "--window", f"0:{2 * t1}", f"0:{2 * t2}"),
             ("map", "--tau1", f"0:{2 * t1}:5", "--tau2", f"0:{2 * t2}:5", "--out", "OUT"),
             ("simulate", "--tau", t1, t2, "--duration", 2, "--history", 1.0),    # (--step J: the loop's input)
             ("intervals", "--tau-range", f"0:{3 * t1}", "--fix", f"2={t2}"),
             ("margin", "--at", t1, t2, "--direction", 1, 1)]
    if name in ("rig", "cart_pendulum_place"):         # the scheduler's general path is minutes on the others
        verbs.append(("schedule", "--inherent", t1, t2, "--window", f"{t1}:{2 * t1}", f"{t2}:{2 * t2}"))
    for verb, *rest in verbs:
        answers = []
        for k, path in enumerate((fb, ss)):
            out = str(tmp_path / f"{verb}{k}.h5")
            rc, text, err = run(verb, path, *[out if a == "OUT" else a for a in rest], "--json")
            assert rc == 0, (verb, err)
            info = json.loads(text)
            if isinstance(info, dict):
                info.pop("out", None)
                info.pop("system", None)
            answers.append(info)
        assert answers[0] == answers[1], verb
    rc, text, err = run("info", str(tmp_path / "map0.h5"), "--json")
    assert rc == 0 and json.loads(text)["kind"] == "map"


def test_building_the_parsers_loads_no_numerics():
    import subprocess
    import sys

    code = ("import sys\n"
            "from jaxctcr.cli import build_parser\n"
            "build_parser()\n"
            "print(sorted(m for m in ('numpy', 'jax', 'scipy') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
