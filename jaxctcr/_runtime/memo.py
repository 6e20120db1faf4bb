"""One bounded memo for the CTCR stages' results (crossing sets, kernel loops, offspring pieces,
finished curves): a dict keyed by the reduced problem's coefficients and the stage's settings,
emptied as a whole when it reaches its size (a session that maps many systems does not grow
without bound; entries are large and reused within one map, so recency is not tracked)."""

from __future__ import annotations


class Memo(dict):
    """A dict with a size bound: :meth:`get_or_make` computes a missing entry, emptying the memo
    first when it holds ``maxsize`` entries (then ``on_full``, e.g. a dependent memo's clear)."""

    def __init__(self, maxsize: int, on_full=None):
        super().__init__()
        self.maxsize = int(maxsize)
        self.on_full = on_full

    def get_or_make(self, key, make):
        if key not in self:
            if len(self) >= self.maxsize:
                self.clear()
                if self.on_full is not None:
                    self.on_full()
            self[key] = make()
        return self[key]
