"""Memos: the bounded one of the CTCR stages and the one beside each user object.

:class:`Memo`: a dict for the CTCR stages' results (crossing sets, kernel loops, offspring pieces,
finished curves) keyed by the reduced problem's coefficients and the stage's settings, emptied as a
whole when it reaches its size (a session that maps many systems does not grow without bound;
entries are large and reused within one map, so recency is not tracked).
:class:`PerObject`: what is derived once from one user object (a system's expansion, its arrays),
kept beside the object, never on it."""

from __future__ import annotations

import weakref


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


class PerObject:
    """What was derived from an object, kept beside it rather than on it: a memo keyed by the
    object's identity (a weak reference), so the object is never mutated and its entry goes when
    the object is collected. The value must not refer back to the key (it would keep it alive):
    with ``weak_values`` the memo holds the value weakly too, for values that do (the entry lives
    while anybody uses the value)."""

    def __init__(self, weak_values: bool = False):
        self._memo = weakref.WeakKeyDictionary()
        self._weak = bool(weak_values)

    def get(self, obj):
        """The value kept for ``obj``, or None."""
        v = self._memo.get(obj)
        return v() if (self._weak and v is not None) else v

    def __contains__(self, obj) -> bool:
        return self.get(obj) is not None

    def __len__(self) -> int:
        return len(self._memo)

    def put(self, obj, value):
        """Keep ``value`` for ``obj`` (returned)."""
        self._memo[obj] = weakref.ref(value) if self._weak else value
        return value

    def get_or_make(self, obj, make):
        """The value for ``obj``, made by ``make(obj)`` the first time."""
        v = self.get(obj)
        return v if v is not None else self.put(obj, make(obj))
