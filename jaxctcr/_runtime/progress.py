"""The one progress-bar helper: ``progress=None`` shows a bar for large jobs only (each caller says
what large is), True / False force it. tqdm is imported only when a bar is shown; otherwise the
caller gets a stand-in with the same ``update`` / ``close`` / ``write`` / ``stage`` /
context-manager surface.

Where a bar shows: in a terminal, tqdm's bar (rate and ETA); in a notebook (ipykernel loaded, no
TTY), tqdm's notebook widget when ipywidgets can be imported, else :class:`TextBar`, plain lines at
10 % steps (each with its rate and ETA, at most ~11 lines a bar; tqdm's console bar in a notebook
prints a line per refresh, and its notebook form without ipywidgets warns "IProgress not found").

Two more messages go through here: :func:`compile_notice`, the line said once before the first
kernel that is not in the persistent cache compiles, and :func:`tile_text`, a tiled map's
"tile k/K done" line with its elapsed time and ETA.
"""

from __future__ import annotations

import os
import sys
import threading
import time


class _NoBar:
    """What :func:`progress_bar` returns when no bar is shown: every call does nothing."""

    def update(self, n=1) -> None:
        pass

    def close(self) -> None:
        pass

    def write(self, text: str) -> None:
        pass

    def stage(self, name: str) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


def show_progress(progress: bool | None, large: bool) -> bool:
    """Whether to show a bar: ``progress`` when given, else whether the job is ``large``."""
    return bool(large) if progress is None else bool(progress)


def duration_text(seconds: float) -> str:
    """A duration as people say it: "14 s", "3 min", "1.5 h" (whole units, no false precision)."""
    s = max(0.0, float(seconds))
    if s < 90:
        return f"{s:.0f} s"
    if s < 90 * 60:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.1f} h"


class TextBar:
    """Progress as plain lines, one each time another 10 % (``steps``) is done: "desc: 40 %
    (4000/10000 pt), 812 pt/s, 5 s elapsed, about 7 s left". At most ``steps`` lines and one for a
    stage change or a :meth:`write`; tqdm's keyword arguments it has no use for are ignored."""

    def __init__(self, total=None, desc: str = "", unit: str = "it", initial: int = 0, file=None,
                 clock=time.monotonic, steps: int = 10, **_ignored):
        self.total = float(total) if total else None
        self.desc, self.unit, self.n = desc or "progress", unit, float(initial)
        self.initial, self.file, self.clock, self.steps = float(initial), file, clock, int(steps)
        self.start = clock()
        self.shown = self._step()
        self.closed = False

    def _out(self):
        return self.file if self.file is not None else sys.stderr

    def _step(self) -> int:
        if not self.total:
            return 0
        return int(min(self.n, self.total) / self.total * self.steps + 1e-9)

    def line(self) -> str:
        elapsed = self.clock() - self.start
        ran = self.n - self.initial
        head = f"{self.desc}: "
        if self.total:
            head += f"{100 * min(self.n, self.total) / self.total:.0f} % ({self.n:g}/{self.total:g} {self.unit})"
        else:
            head += f"{self.n:g} {self.unit}"
        parts = [head]
        if ran > 0 and elapsed > 0:
            parts.append(f"{ran / elapsed:.3g} {self.unit}/s")
        parts.append(f"{duration_text(elapsed)} elapsed")
        if self.total and ran > 0 and self.n < self.total:
            parts.append(f"about {duration_text(elapsed / ran * (self.total - self.n))} left")
        return ", ".join(parts)

    def update(self, n=1) -> None:
        self.n += n
        step = self._step()
        if step > self.shown:
            self.shown = step
            self.write(self.line())

    def write(self, text: str) -> None:
        print(text, file=self._out(), flush=True)

    def stage(self, name: str) -> None:
        base = self.desc.split(" [", 1)[0]
        self.desc = f"{base} [{name}]"

    def close(self) -> None:
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def in_notebook() -> bool:
    """A Jupyter kernel runs this process (ipykernel imported) and stderr is no terminal."""
    if "ipykernel" not in sys.modules:
        return False
    try:
        return not sys.stderr.isatty()
    except (AttributeError, ValueError):
        return True


def have_widgets() -> bool:
    """ipywidgets imports (tqdm's notebook bar needs it)."""
    try:
        import ipywidgets  # noqa: F401
    except Exception:
        return False
    return True


def _staged(bar):
    """A tqdm bar given :meth:`TextBar.stage` (its description gets the stage's name)."""
    base = bar.desc

    def stage(name: str) -> None:
        bar.set_description_str(f"{base} [{name}]")

    bar.stage = stage
    return bar


def stage_start(bar, name: str) -> float:
    """Tell ``bar`` the stage ``name`` starts now (its description shows it); returns
    ``time.perf_counter()``, the stage's start for its timing."""
    bar.stage(name)
    return time.perf_counter()


def progress_bar(progress: bool | None, large: bool, **tqdm_kwargs):
    """A bar (``tqdm_kwargs``: total, desc, unit, ...) when :func:`show_progress` says so, else a
    do-nothing stand-in: tqdm's in a terminal, its notebook form or :class:`TextBar` in a notebook
    (see the module's text). Use it as a context manager or close it."""
    if not show_progress(progress, large):
        return _NoBar()
    if in_notebook():
        if not have_widgets():
            return _register(TextBar(**tqdm_kwargs))
        from tqdm.notebook import tqdm as notebook_tqdm

        return _register(_staged(notebook_tqdm(**tqdm_kwargs)))
    from tqdm import tqdm

    return _register(_staged(tqdm(**tqdm_kwargs)))


# --------------------------------------------------------------------------------------------
# The compile notice: said once per process, before the first kernel missing from the cache
# --------------------------------------------------------------------------------------------

_LOCK = threading.Lock()
_BARS: list = []                 # bars shown now (the API's notice goes to the newest)
_NOTICED = False
_ANNOUNCE: bool | None = None    # None: as the program (the CLI) only


def _register(bar):
    close = bar.close

    def closed():
        with _LOCK:
            if bar in _BARS:
                _BARS.remove(bar)
        close()

    bar.close = closed
    with _LOCK:
        _BARS.append(bar)
    return bar


def announce_compiles(on: bool | None = True) -> None:
    """Say the compile notice on stderr (True), never (False), or as the program only (None, the
    default: when ``jaxctcr`` / ``python -m jaxctcr.cli`` runs)."""
    global _ANNOUNCE
    _ANNOUNCE = on


def _as_program() -> bool:
    main = sys.modules.get("__main__")
    name = getattr(getattr(main, "__spec__", None), "name", None) or ""
    argv0 = os.path.basename(sys.argv[0]) if sys.argv else ""
    return name.startswith("jaxctcr.cli") or argv0 == "jaxctcr"


def compile_notice(estimate: str) -> bool:
    """Say "compiling the kernels for this system: first run, <estimate>; cached afterwards" once
    per process: when the program runs (see :func:`announce_compiles`) or a progress bar is shown;
    through the newest bar shown (above a tqdm bar, not inside it), else on stderr. True when it
    was said now."""
    global _NOTICED
    with _LOCK:
        if _NOTICED or _ANNOUNCE is False:
            return False
        stderr = _as_program() if _ANNOUNCE is None else True
        bar = _BARS[-1] if _BARS else None
        if not stderr and bar is None:
            return False
        _NOTICED = True
    text = f"compiling the kernels for this system: first run, {estimate}; cached afterwards"
    if bar is None:
        print(text, file=sys.stderr, flush=True)
    elif hasattr(bar, "fp"):                 # a tqdm bar: above it (not through it), on its stream
        bar.write(text, file=bar.fp)
    else:
        bar.write(text)
    return True


# --------------------------------------------------------------------------------------------
# A tiled map's clock: "tile 2/9 done, 14 s elapsed, about 49 s left"
# --------------------------------------------------------------------------------------------

class TileClock:
    """Elapsed time and ETA of a sweep of ``total`` tiles, ``initial`` of them done before it
    started (a resumed checkpoint: the rate counts only the tiles this run computed)."""

    def __init__(self, total: int, initial: int = 0, clock=time.monotonic):
        self.total, self.initial, self.clock = int(total), int(initial), clock
        self.start = clock()

    def text(self, done: int) -> str:
        elapsed = self.clock() - self.start
        out = f"tile {int(done)}/{self.total} done, {duration_text(elapsed)} elapsed"
        ran = int(done) - self.initial
        if ran > 0 and done < self.total:
            out += f", about {duration_text(elapsed / ran * (self.total - int(done)))} left"
        return out


_TILES: TileClock | None = None


class tile_clock:
    """``with tile_clock(total, initial):`` around a sweep: :func:`tile_text` then reads its clock."""

    def __init__(self, total: int, initial: int = 0, clock=time.monotonic):
        self.clock = TileClock(total, initial, clock)

    def __enter__(self) -> TileClock:
        global _TILES
        self.prev, _TILES = _TILES, self.clock
        return self.clock

    def __exit__(self, *exc) -> None:
        global _TILES
        _TILES = self.prev


def tile_text(done: int, total: int) -> str:
    """The line for ``on_tile(done, total)``: with the running sweep's elapsed time and ETA, else
    plain "tile k/K done"."""
    c = _TILES
    if c is not None and c.total == int(total):
        return c.text(done)
    return f"tile {int(done)}/{int(total)} done"
