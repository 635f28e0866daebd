"""Scopes: all drawpoints, a list, or a polygon in plan."""

from __future__ import annotations

import numpy as np
import pytest

from caveflow.core.plugin.scope import Scope, points_in_polygon


def test_points_in_polygon_even_odd():
    square = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    inside = points_in_polygon(np.array([5, 15, 0.5, 9.9]), np.array([5, 5, 9.5, 0.1]), square)
    assert list(inside) == [True, False, True, True]
    # a concave L shape: the notch is outside
    ell = np.array([[0, 0], [10, 0], [10, 4], [4, 4], [4, 10], [0, 10]], float)
    assert list(points_in_polygon(np.array([2, 8, 8]), np.array([8, 2, 8]), ell)) == [True, True, False]


@pytest.mark.parametrize("value, kind", [("all", "all"), (None, "all"), (["A", "B"], "drawpoints"),
                                         ({"drawpoints": ["A"]}, "drawpoints"),
                                         ({"polygon": [[0, 0], [1, 0], [1, 1]]}, "polygon")])
def test_scope_forms(value, kind):
    assert Scope.parse(value).kind == kind


@pytest.mark.parametrize("value", ["some", [], [1, 2], {"polygon": [[0, 0], [1, 1]]}, {"side": "west"}])
def test_bad_scopes_say_what_is_expected(value):
    with pytest.raises(ValueError, match="scope|polygon"):
        Scope.parse(value)
