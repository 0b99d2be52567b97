import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from errloop.core.learning.grids import diamond_grid, line_grid, manhattan


def test_paper_diamond_numbering_neighbours_and_targets():
    g = diamond_grid(3)
    assert len(g) == 25 and g.n_edges == 36
    assert [g.number(c) for c in [(0, 3), (0, 0), (0, -3), (-3, 0), (3, 0)]] == [1, 13, 25, 10, 16]
    counts = sorted(len(g.neighbours(c)) for c in g.cells)
    assert counts.count(1) == 4 and counts.count(4) == 13 and counts.count(2) == 8
    assert g.targets("vertical") == ((0, 3), (0, -3))
    assert g.targets("horizontal") == ((-3, 0), (3, 0))
    assert g.targets(1) == g.targets("horizontal")
    assert g.neighbours((0, 0)) == ((1, 0), (-1, 0), (0, 1), (0, -1))
    assert g.direction((0, 0), (0, 1)) == "up"


def test_line_grids_of_any_odd_length():
    for n in (3, 7, 11):
        for orientation in ("horizontal", "vertical"):
            g = line_grid(n, orientation)
            assert len(g) == n and g.n_edges == n - 1
            a, b = g.targets(orientation)
            assert manhattan(a, b) == n - 1 and g.start == (0, 0)
    assert line_grid(7, "vertical").targets("vertical") == ((0, 3), (0, -3))
    with pytest.raises(ValueError, match="odd"):
        line_grid(6)
    with pytest.raises(ValueError, match="no horizontal"):
        line_grid(7, "vertical").targets("horizontal")
    with pytest.raises(ValueError, match="'vertical' or 'horizontal'"):
        diamond_grid(3).targets("diagonal")


@given(st.integers(1, 7))
def test_diamond_generalises(n):
    g = diamond_grid(n)
    assert len(g) == 2 * n * n + 2 * n + 1
    assert all(abs(x) + abs(y) <= n for x, y in g.cells)
    table = g.neighbour_table
    for c in g.cells:
        row = [g.cells[j] for j in table[g.index[c]] if j >= 0]
        assert tuple(row) == g.neighbours(c)
    for t in g.targets("vertical") + g.targets("horizontal"):
        d = g.distances(t)
        assert d[g.index[g.start]] == n
        # every move changes the distance to a tip by exactly one: steps = n + 2 x errors
        for c in g.cells:
            for nb in g.neighbours(c):
                assert abs(int(d[g.index[nb]]) - int(d[g.index[c]])) == 1
                assert g.is_error(c, nb, t) == (d[g.index[nb]] > d[g.index[c]])
    assert np.array_equal(g.adjacency, g.adjacency.T)
