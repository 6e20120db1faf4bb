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
