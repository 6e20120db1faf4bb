"""One field vocabulary for the results: the attribute is named as the files name it (``fixed``), the
older name (``fix``) is a property that warns DeprecationWarning and returns the same object."""

import numpy as np
import pytest

import jaxctcr

# x' = -3 x + 0.5 x(t - tau1) + 0.5 x(t - tau2): |i w + 3| >= 3 > 0.5 + 0.5 for every w, so no root ever
# crosses the imaginary axis: NU = 0 at every delay and there is no crossing curve (closed form)
SYS = jaxctcr.DelaySystem([[-3.0]], [[[0.5]], [[0.5]]])


def _alias_is_the_field(res, cls_name):
    with pytest.warns(DeprecationWarning, match=rf"{cls_name}\.fix is deprecated; use \.fixed"):
        old = res.fix
    assert old is res.fixed


def test_stability_map_fixed_and_its_alias():
    grid = np.linspace(0.0, 1.0, 3)
    sm = jaxctcr.stability_map(SYS, grid, grid)
    assert sm.fixed == {} and np.all(sm.nu == 0)
    assert sm.to_json()["fixed"] == {}                       # the JSON key is the attribute's name
    _alias_is_the_field(sm, "StabilityMap")
    _alias_is_the_field(sm.curves, "CrossingCurves")
    assert sm.curves.curves == []


def test_stability_intervals_fixed_and_its_alias():
    si = jaxctcr.stability_intervals(SYS, (0.0, 1.0), fix={2: 0.25})   # the keyword stays `fix`
    assert si.fixed == {2: 0.25} and list(si.nu) == [0]
    assert si.to_json()["fixed"] == {"2": 0.25}
    _alias_is_the_field(si, "StabilityIntervals")


def test_the_new_name_does_not_warn(recwarn):
    grid = np.linspace(0.0, 1.0, 2)
    sm = jaxctcr.stability_map(SYS, grid, grid)
    assert sm.fixed == {} and sm.curves.fixed == {}
    assert not [w for w in recwarn if issubclass(w.category, DeprecationWarning) and "fix" in str(w.message)]
