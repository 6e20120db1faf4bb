"""Issue 15: the one progress-bar helper (``jaxctcr._progress``) behind every progress= argument."""

from __future__ import annotations

import io

from jaxctcr._progress import progress_bar, show_progress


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
