"""jaxctcr._runtime.memo.Memo: the one bounded memo of the CTCR stages (crossing sets, kernel loops,
offspring pieces, finished curves)."""

from jaxctcr._runtime.memo import Memo


def test_made_once_bounded_and_the_dependent_memo_cleared():
    made, dependent = [], Memo(10)
    m = Memo(3, on_full=dependent.clear)
    dependent["x"] = 1
    for k in (1, 2, 1, 3, 2):
        assert m.get_or_make(k, lambda k=k: made.append(k) or 10 * k) == 10 * k
    assert made == [1, 2, 3] and len(m) == 3 and "x" in dependent      # each made once, no overflow yet
    assert m.get_or_make(4, lambda: 40) == 40
    assert list(m) == [4] and dependent == {}                          # full: emptied, then the new entry
    m.clear()
    assert m.get_or_make(1, lambda: 11) == 11                          # a cleared memo makes again


def test_per_object_keeps_beside_the_object_and_forgets_it_with_the_object():
    import gc
    import weakref

    from jaxctcr._runtime.memo import PerObject

    class Obj:
        pass

    made = []
    strong, weak = PerObject(), PerObject(weak_values=True)
    a = Obj()
    v = strong.get_or_make(a, lambda o: made.append(1) or [1])
    assert strong.get_or_make(a, lambda o: made.append(2) or [2]) is v and made == [1]
    assert vars(a) == {} and a in strong and strong.get(Obj()) is None
    held = weak.get_or_make(a, lambda o: Obj())
    assert weak.get(a) is held                     # while the value is in use
    del held
    gc.collect()
    assert weak.get(a) is None and a not in weak   # a weak value goes when nobody uses it
    ref = weakref.ref(a)
    del a
    gc.collect()
    assert ref() is None and len(strong) == 0      # the key goes with its object
