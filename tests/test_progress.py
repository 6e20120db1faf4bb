"""The one progress-bar helper (``jaxctcr._runtime.progress``) behind every progress= argument."""

from __future__ import annotations

import io

from jaxctcr._runtime.progress import progress_bar, show_progress


def test_progress_none_follows_the_size_and_a_bool_forces_it():
    assert show_progress(None, True) and not show_progress(None, False)
    assert show_progress(True, False) and not show_progress(False, True)


def test_a_bar_not_shown_is_a_silent_stand_in_and_a_shown_one_is_tqdm():
    with progress_bar(False, True, total=3) as bar:
        bar.update(2)
    bar.close()
    out = io.StringIO()
    with progress_bar(True, False, total=3, desc="x", file=out) as bar:
        bar.update(3)
    assert type(bar).__module__.startswith("tqdm") and "3/3" in out.getvalue()


def test_rightmost_roots_asks_the_helper(monkeypatch, rig):
    import jaxctcr._roots.rightmost as roots

    seen = []
    monkeypatch.setattr(roots, "progress_bar",
                        lambda p, large, **k: seen.append((p, large, k["total"])) or progress_bar(False, False))
    roots.rightmost_roots(rig, [[0.01, 0.02], [0.02, 0.01]], 1, progress=True)
    assert seen == [(True, False, 2)]                       # 1 chunk: large only past 20 chunks


# --------------------------------------------------------------------------------------------
# terminal and notebook
# --------------------------------------------------------------------------------------------

import json  # noqa: E402
import os  # noqa: E402
import re  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import types  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jaxctcr._runtime.progress as P  # noqa: E402


class FakeClock:
    def __init__(self, t=0.0):
        self.t = t

    def __call__(self):
        return self.t


@pytest.fixture
def notebook(monkeypatch, capsys):
    """A Jupyter kernel without ipywidgets: ipykernel imported, stderr no TTY (captured), ipywidgets absent."""
    monkeypatch.setitem(sys.modules, "ipykernel", types.ModuleType("ipykernel"))
    monkeypatch.setitem(sys.modules, "ipywidgets", None)          # `import ipywidgets` raises
    return capsys


def test_notebook_without_widgets_prints_at_most_eleven_lines_and_no_tqdm_warning(notebook):
    assert P.in_notebook() and not P.have_widgets()
    with warnings.catch_warnings():
        warnings.simplefilter("error")                 # a TqdmWarning (IProgress not found) fails
        with P.progress_bar(True, False, total=1000, desc="rightmost roots", unit="pt", unit_scale=True,
                            smoothing=0.1) as bar:
            for _ in range(1000):
                bar.update(1)
    assert isinstance(bar, P.TextBar)
    lines = notebook.readouterr().err.splitlines()
    assert len(lines) == 10                            # one per 10 % step, not one per refresh
    assert [int(re.match(r"rightmost roots: (\d+) %", ln).group(1)) for ln in lines] == list(range(10, 101, 10))
    assert all(" pt/s, " in ln and " elapsed" in ln for ln in lines)
    assert all("left" in ln for ln in lines[:-1]) and "left" not in lines[-1]


def test_text_bar_rate_and_eta_with_a_fake_clock():
    clock, out = FakeClock(), io.StringIO()
    bar = P.TextBar(total=10, desc="x", unit="tile", file=out, clock=clock)
    clock.t = 10.0
    bar.update(4)                                      # 4 in 10 s: 0.4/s, 6 left: 15 s
    bar.update(0)
    clock.t = 30.0
    bar.stage("certificate")
    bar.update(6)
    assert out.getvalue().splitlines() == [
        "x: 40 % (4/10 tile), 0.4 tile/s, 10 s elapsed, about 15 s left",
        "x [certificate]: 100 % (10/10 tile), 0.333 tile/s, 30 s elapsed"]


def test_resumed_text_bar_counts_only_this_runs_rate():
    clock, out = FakeClock(), io.StringIO()
    bar = P.TextBar(total=10, initial=5, desc="t", file=out, clock=clock)
    clock.t = 20.0
    bar.update(1)                                      # 60 %: 1 in 20 s, 4 left: 80 s
    assert out.getvalue() == "t: 60 % (6/10 it), 0.05 it/s, 20 s elapsed, about 80 s left\n"


def test_notebook_with_widgets_uses_tqdms_notebook_bar(monkeypatch):
    import tqdm.notebook

    made = []

    class Widget:
        def __init__(self, **kw):
            made.append(kw)
            self.desc = kw.get("desc", "")

        def close(self):
            pass

        def set_description_str(self, s):
            self.desc = s

    monkeypatch.setitem(sys.modules, "ipykernel", types.ModuleType("ipykernel"))
    monkeypatch.setattr(P, "have_widgets", lambda: True)
    monkeypatch.setattr(tqdm.notebook, "tqdm", Widget)
    bar = P.progress_bar(True, False, total=5, desc="map tiles")
    bar.stage("coarse grid")
    bar.close()
    assert isinstance(bar, Widget) and made == [{"total": 5, "desc": "map tiles"}]
    assert bar.desc == "map tiles [coarse grid]"


def test_terminal_keeps_tqdms_bar_with_rate_and_eta(monkeypatch):
    import tqdm

    monkeypatch.delitem(sys.modules, "ipykernel", raising=False)
    out = io.StringIO()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with P.progress_bar(True, False, total=4, desc="map tiles", unit="tile", file=out, mininterval=0) as bar:
            bar.stage("certificate")
            bar.update(2)
    assert type(bar) is tqdm.std.tqdm
    text = out.getvalue()
    assert "map tiles [certificate]" in text and "tile/s" in text and re.search(r"\[\d\d:\d\d<\d\d:\d\d", text)


# --------------------------------------------------------------------------------------------
# the tiles' clock
# --------------------------------------------------------------------------------------------

def test_tile_text_elapsed_and_eta_with_a_fake_clock():
    clock = FakeClock(100.0)
    with P.tile_clock(9, clock=clock):
        clock.t = 114.0
        assert P.tile_text(2, 9) == "tile 2/9 done, 14 s elapsed, about 49 s left"   # 7 s a tile, 7 left
        clock.t = 100.0 + 63 * 60
        assert P.tile_text(9, 9) == "tile 9/9 done, 63 min elapsed"
        assert P.tile_text(1, 4) == "tile 1/4 done"       # another sweep's count: no clock of it
    assert P.tile_text(2, 9) == "tile 2/9 done"
    resumed = P.TileClock(9, initial=3, clock=clock)      # the rate counts this run's tiles only
    clock.t += 600
    assert resumed.text(5) == "tile 5/9 done, 10 min elapsed, about 20 min left"


def test_duration_text_has_no_false_precision():
    assert [P.duration_text(s) for s in (0.4, 14.4, 89, 90, 125, 5399, 5400, 9000)] == \
        ["0 s", "14 s", "89 s", "2 min", "2 min", "90 min", "1.5 h", "2.5 h"]


def test_a_tiled_map_reports_its_tiles_with_elapsed_time(tmp_path):
    from jaxctcr import DelaySystem
    from jaxctcr._maps.sweep import run_tiled_map

    seen = []
    system = DelaySystem([[-1.0]], [[[0.5]], [[0.3]]])
    run_tiled_map(system, np.linspace(0, 0.2, 3), np.linspace(0, 0.2, 3), str(tmp_path / "m.h5"), tile_rows=1,
                  regions=False, mode="robust", on_tile=lambda d, t: seen.append(P.tile_text(d, t)))
    assert len(seen) == 3
    assert re.fullmatch(r"tile 1/3 done, \d+ s elapsed, about \d+ s left", seen[0]), seen
    assert re.fullmatch(r"tile 3/3 done, \d+ s elapsed", seen[2]), seen


def test_the_certified_grid_reports_its_stages(monkeypatch):
    import jaxctcr._maps.fastgrid as F
    from jaxctcr import DelaySystem

    stages = []

    class Bar(P._NoBar):
        def stage(self, name):
            stages.append(name)

    monkeypatch.setattr(F, "progress_bar", lambda *a, **k: Bar())
    t = np.linspace(0.0, 0.3, 5)
    pts = np.stack(np.meshgrid(t, t, indexing="ij"), axis=-1)
    fg = F.fast_rightmost_grid(DelaySystem([[-1.0]], [[[0.5]], [[0.3]]]), pts, mode="certified",
                               coarse_stride=(2, 2), progress=True)
    assert stages == ["coarse grid", "continuation", "certificate", "recompute"]
    # the rightmost root of s = -1 + 0.5 e^{-s t1} + 0.3 e^{-s t2} at t = 0 is -0.2
    assert abs(fg.rightmost[0, 0].real + 0.2) < 1e-9


# --------------------------------------------------------------------------------------------
# the compile notice
# --------------------------------------------------------------------------------------------

NOTICE = "compiling the kernels for this system: first run, "


@pytest.fixture
def fresh_notice(monkeypatch):
    monkeypatch.setattr(P, "_NOTICED", False)
    monkeypatch.setattr(P, "_ANNOUNCE", None)
    monkeypatch.setattr(P, "_BARS", [])


def test_api_notice_only_through_a_shown_bar_and_once(fresh_notice, capsys):
    assert not P.compile_notice("about 5 s")              # no bar shown, not the program: silent
    with P.progress_bar(False, True, total=3):
        assert not P.compile_notice("about 5 s")
    out = io.StringIO()
    with P.progress_bar(True, False, total=3, file=out):
        assert P.compile_notice("about 5 s")
        assert not P.compile_notice("about 5 s")          # once per process
    assert out.getvalue().count(NOTICE + "about 5 s; cached afterwards") == 1
    assert P._BARS == []                                  # a closed bar is no longer the notice's
    assert capsys.readouterr().err == ""


def test_announce_compiles_prints_on_stderr_or_never(fresh_notice, capsys):
    P.announce_compiles(False)
    with P.progress_bar(True, False, total=3, file=io.StringIO()) as bar:
        assert not P.compile_notice("about 7 s")
    assert bar.fp.getvalue().count("compiling") == 0
    P.announce_compiles(True)
    assert P.compile_notice("about 7 s") and not P.compile_notice("about 7 s")
    assert capsys.readouterr().err == NOTICE + "about 7 s; cached afterwards\n"


def test_estimate_rounds_this_machines_records(tmp_path, monkeypatch):
    import jaxctcr._runtime.cache as C

    rec = tmp_path / C.COMPILE_RECORD
    monkeypatch.setattr(C, "_record_path", lambda: str(rec))
    assert C.compile_estimate() == C.NO_RECORD_ESTIMATE
    rec.write_text(json.dumps({"runs": [{"seconds": 124.3}]}))
    assert C.compile_estimate() == "about 120 s"
    rec.write_text(json.dumps({"runs": [{"seconds": 7.4}, {"seconds": 124.3}]}))
    assert C.compile_estimate() == "about 7 to 120 s"
    rec.write_text("{not json")
    assert C.compile_estimate() == C.NO_RECORD_ESTIMATE


def _roots(tmp_path, cache):
    system = tmp_path / "s.json"
    system.write_text(json.dumps({"kind": "state-space", "A0": [[-1.0]], "delayed": [[[0.5]], [[0.3]]]}))
    env = dict(os.environ, JAX_PLATFORMS="cpu", OPENBLAS_NUM_THREADS="1", JAXCTCR_CACHE_DIR=str(cache),
               PYTHONPATH=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    r = subprocess.run([sys.executable, "-m", "jaxctcr.cli", "roots", str(system), "--tau", "0.1", "0.2"],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    # s = -1 + 0.5 e^{-0.1 s} + 0.3 e^{-0.2 s}: a real root near -0.18 (checked: the residual below)
    s = float(re.search(r"s = (-?\d+\.\d+)", r.stdout).group(1))
    assert abs(-1 - s + 0.5 * np.exp(-0.1 * s) + 0.3 * np.exp(-0.2 * s)) < 1e-8
    return r.stderr


def test_cli_says_the_compile_line_once_on_a_fresh_cache_only(tmp_path):
    import shutil

    import jaxctcr._runtime.cache as C

    cache = tmp_path / "cache"
    first = _roots(tmp_path, cache)
    assert first.count(NOTICE) == 1
    assert NOTICE + C.NO_RECORD_ESTIMATE + "; cached afterwards" in first
    assert NOTICE not in _roots(tmp_path, cache)          # everything cached: nothing said
    # the kernels gone (an upgrade), the record kept: the notice quotes this machine's first run
    rec = json.loads((cache / C.COMPILE_RECORD).read_text())["runs"]
    assert len(rec) == 1 and rec[0]["seconds"] > 0 and rec[0]["kernels"] >= C.FIRST_RUN_KERNELS
    shutil.rmtree(cache / C.EXPORT_SUBDIR)
    third = _roots(tmp_path, cache)
    assert third.count(NOTICE) == 1 and f"first run, about {C._round2(rec[0]['seconds'])} s;" in third
