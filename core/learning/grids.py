"""Task grids: the 1-D line of training and the diamond of testing.

Cells are integer ``(x, y)`` points (y up). A move goes to one of the 4-neighbours that
is in the grid. Cells are numbered 1..N row-major from the top (the paper's numbering:
on the 25-cell diamond (0, 3) = 1, the centre = 13, (0, -3) = 25).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["DIRECTIONS", "Cell", "Grid", "diamond_grid", "line_grid", "manhattan"]

Cell = tuple[int, int]

#: Direction name -> unit step (x right, y up).
DIRECTIONS: dict[str, Cell] = {"right": (1, 0), "left": (-1, 0), "up": (0, 1), "down": (0, -1)}


def manhattan(a: Cell, b: Cell) -> int:
    return abs(a[0] - b[0]) + abs(a[1] - b[1])


@dataclass(frozen=True)
class Grid:
    """A set of cells with 4-neighbour moves, a start cell and candidate target pairs."""

    name: str
    cells: tuple[Cell, ...]  # in numbering order
    start: Cell
    target_pairs: tuple[tuple[Cell, Cell], ...]

    def __post_init__(self) -> None:
        if self.start not in self.cells:
            raise ValueError(f"grid {self.name!r}: start {self.start} is not a cell")
        for pair in self.target_pairs:
            for t in pair:
                if t not in self.cells:
                    raise ValueError(f"grid {self.name!r}: target {t} is not a cell")

    @cached_property
    def index(self) -> dict[Cell, int]:
        """Cell -> 0-based index (the numbering minus one)."""
        return {c: i for i, c in enumerate(self.cells)}

    def __len__(self) -> int:
        return len(self.cells)

    def __contains__(self, cell: object) -> bool:
        return cell in self.index

    def number(self, cell: Cell) -> int:
        """The 1-based number of ``cell`` (row-major from the top)."""
        return self.index[cell] + 1

    def neighbours(self, cell: Cell) -> tuple[Cell, ...]:
        """In-grid 4-neighbours of ``cell``, in the fixed order right, left, up, down."""
        x, y = cell
        out = []
        for dx, dy in DIRECTIONS.values():
            n = (x + dx, y + dy)
            if n in self.index:
                out.append(n)
        return tuple(out)

    @cached_property
    def adjacency(self) -> np.ndarray:
        """Boolean (N, N) matrix: ``adjacency[i, j]`` when j is a neighbour of i."""
        adj = np.zeros((len(self), len(self)), dtype=bool)
        for c in self.cells:
            for n in self.neighbours(c):
                adj[self.index[c], self.index[n]] = True
        return adj

    @cached_property
    def n_edges(self) -> int:
        return int(self.adjacency.sum()) // 2

    @cached_property
    def neighbour_table(self) -> np.ndarray:
        """(N, 4) int array: the neighbour indices of each cell in :meth:`neighbours` order,
        padded with -1 (the form vectorised learners index with)."""
        table = np.full((len(self), len(DIRECTIONS)), -1, dtype=np.int64)
        for c in self.cells:
            for k, n in enumerate(self.neighbours(c)):
                table[self.index[c], k] = self.index[n]
        return table

    @cached_property
    def neighbour_rank(self) -> np.ndarray:
        """(N, N) int: the position of cell j in ``neighbours(cell i)`` (-1: not a neighbour);
        "first maximum" tie-breaking ranks by it."""
        rank = np.full((len(self), len(self)), -1, dtype=np.int64)
        for i, row in enumerate(self.neighbour_table):
            for k, j in enumerate(row[row >= 0]):
                rank[i, j] = k
        return rank

    def distances(self, target: Cell) -> np.ndarray:
        """(N,) Manhattan distance of every cell to ``target``; a move is an error when it
        increases this number."""
        return np.array([manhattan(c, target) for c in self.cells], dtype=np.int64)

    def targets(self, which: str | int = 0) -> tuple[Cell, Cell]:
        """A target pair by position in :attr:`target_pairs` or by name: ``"vertical"`` /
        ``"horizontal"`` pick the pair on that axis (for the diamond: its tips)."""
        if isinstance(which, int):
            if not 0 <= which < len(self.target_pairs):
                raise ValueError(f"grid {self.name!r} has {len(self.target_pairs)} target pairs")
            return self.target_pairs[which]
        axis = {"vertical": 1, "horizontal": 0}.get(which)
        if axis is None:
            raise ValueError(f"target pair must be 'vertical' or 'horizontal', got {which!r}")
        for pair in self.target_pairs:
            if all(t[1 - axis] == 0 and t[axis] != 0 for t in pair):
                return pair
        raise ValueError(f"grid {self.name!r} has no {which} target pair")

    @staticmethod
    def direction(from_cell: Cell, to_cell: Cell) -> str:
        step = (to_cell[0] - from_cell[0], to_cell[1] - from_cell[1])
        for name, d in DIRECTIONS.items():
            if d == step:
                return name
        raise ValueError(f"{from_cell} -> {to_cell} is not a single grid step")

    def is_error(self, from_cell: Cell, to_cell: Cell, target: Cell) -> bool:
        """A move is an error when it increases the Manhattan distance to the target."""
        return manhattan(to_cell, target) > manhattan(from_cell, target)


def line_grid(length: int = 7, orientation: str = "horizontal") -> Grid:
    """A 1-D line of ``length`` (odd) cells centred on (0, 0); the targets are its ends."""
    if length < 3 or length % 2 == 0:
        raise ValueError(f"a line grid needs an odd length >= 3, got {length}")
    if orientation not in ("horizontal", "vertical"):
        raise ValueError(f"orientation must be 'horizontal' or 'vertical', got {orientation!r}")
    h = length // 2
    if orientation == "horizontal":
        cells = tuple((x, 0) for x in range(-h, h + 1))
    else:
        cells = tuple((0, y) for y in range(h, -h - 1, -1))
    return Grid(
        name=f"line{length}-{orientation}",
        cells=cells,
        start=(0, 0),
        target_pairs=((cells[0], cells[-1]),),
    )


def diamond_grid(radius: int = 3) -> Grid:
    """The cells with |x| + |y| <= radius; targets: the vertical or the horizontal tips."""
    if radius < 1:
        raise ValueError(f"a diamond grid needs radius >= 1, got {radius}")
    cells = tuple(
        (x, y)
        for y in range(radius, -radius - 1, -1)
        for x in range(-radius, radius + 1)
        if abs(x) + abs(y) <= radius
    )
    return Grid(
        name=f"diamond{radius}",
        cells=cells,
        start=(0, 0),
        target_pairs=(((0, radius), (0, -radius)), ((-radius, 0), (radius, 0))),
    )
