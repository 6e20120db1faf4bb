"""The one progress-bar helper: ``progress=None`` shows a bar for large jobs only (each caller says
what large is), True / False force it. tqdm is imported only when a bar is shown; otherwise the
caller gets a stand-in with the same ``update`` / ``close`` / context-manager surface."""

from __future__ import annotations


class _NoBar:
    """What :func:`progress_bar` returns when no bar is shown: every call does nothing."""

    def update(self, n=1) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


def show_progress(progress: bool | None, large: bool) -> bool:
    """Whether to show a bar: ``progress`` when given, else whether the job is ``large``."""
    return bool(large) if progress is None else bool(progress)


def progress_bar(progress: bool | None, large: bool, **tqdm_kwargs):
    """A ``tqdm.auto`` bar (``tqdm_kwargs``: total, desc, unit, ...) when :func:`show_progress` says
    so, else a do-nothing stand-in. Use it as a context manager or close it."""
    if not show_progress(progress, large):
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(**tqdm_kwargs)
