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
