"""Overlay calibration: a homography from grid cells to image pixels.

The grid is drawn over the robot video, so the GUI needs to know where each cell appears
in the image. All cells of a session (the 1-D lines and the diamond) lie on one plane, so
one plane-to-image homography covers them. It is fitted from at least four cell/pixel
pairs that are not collinear: the simulated camera projects the manipulator's known cell
positions; in the lab the operator marks where the end effector appears at reference
cells. Stored as JSON (never pickle).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from errloop.core.learning.grids import Cell

__all__ = ["Homography", "default_homography"]



def _normaliser(points: np.ndarray) -> np.ndarray:
    """Hartley normalisation: centroid at 0, mean distance sqrt(2) (conditions the DLT)."""
    centre = points.mean(axis=0)
    scale = np.sqrt(2) / max(np.mean(np.linalg.norm(points - centre, axis=1)), 1e-12)
    return np.array([[scale, 0, -scale * centre[0]], [0, scale, -scale * centre[1]], [0, 0, 1]])


@dataclass(frozen=True)
class Homography:
    """``pixel ~ H @ (x, y, 1)`` for a cell ``(x, y)``; ``size`` is the image (width, height)."""

    matrix: np.ndarray
    size: tuple[int, int]

    @classmethod
    def fit(
        cls, cells: Sequence[Sequence[float]], pixels: Sequence[Sequence[float]],
        size: tuple[int, int],
    ) -> Homography:
        """Least-squares DLT fit; raises ``ValueError`` for too few or degenerate points."""
        src = np.asarray(cells, dtype=float)
        dst = np.asarray(pixels, dtype=float)
        if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2:
            raise ValueError(
                f"homography needs matching (n, 2) cell and pixel arrays, got {src.shape} "
                f"and {dst.shape}"
            )
        if len(src) < 4:
            raise ValueError(f"homography needs at least 4 reference points, got {len(src)}")
        if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
            raise ValueError("homography reference points must be finite")
        centred = src - src.mean(axis=0)
        if np.linalg.matrix_rank(centred, tol=1e-9) < 2:
            raise ValueError(
                "homography reference cells are collinear; mark cells of the 2-D diamond "
                "(e.g. its four tips), not of a 1-D line"
            )
        ts, td = _normaliser(src), _normaliser(dst)
        s = (ts @ np.c_[src, np.ones(len(src))].T).T
        d = (td @ np.c_[dst, np.ones(len(dst))].T).T
        rows = []
        for (x, y, _), (u, v, _) in zip(s, d, strict=True):
            rows.append([-x, -y, -1, 0, 0, 0, u * x, u * y, u])
            rows.append([0, 0, 0, -x, -y, -1, v * x, v * y, v])
        _, _, vt = np.linalg.svd(np.asarray(rows))
        h = vt[-1].reshape(3, 3)
        matrix = np.linalg.inv(td) @ h @ ts
        if abs(matrix[2, 2]) < 1e-12:
            raise ValueError("homography is degenerate (points at infinity)")
        return cls(matrix / matrix[2, 2], (int(size[0]), int(size[1])))

    @classmethod
    def from_pairs(cls, pairs: Mapping[Cell, Sequence[float]], size: tuple[int, int]) -> Homography:
        cells = list(pairs)
        return cls.fit(cells, [pairs[c] for c in cells], size)

    def project(self, cells: Iterable[Sequence[float]]) -> np.ndarray:
        """Pixels (n, 2) of the cells (n, 2)."""
        pts = np.asarray(list(cells), dtype=float).reshape(-1, 2)
        out = (self.matrix @ np.c_[pts, np.ones(len(pts))].T).T
        return out[:, :2] / out[:, 2:3]

    def project_cell(self, cell: Sequence[float]) -> tuple[float, float]:
        u, v = self.project([cell])[0]
        return float(u), float(v)

    def unproject(self, pixels: Iterable[Sequence[float]]) -> np.ndarray:
        """Cell coordinates (n, 2) of image points (n, 2): where on the grid plane they are."""
        pts = np.asarray(list(pixels), dtype=float).reshape(-1, 2)
        out = (np.linalg.inv(self.matrix) @ np.c_[pts, np.ones(len(pts))].T).T
        return out[:, :2] / out[:, 2:3]

    def reprojection_error(
        self, cells: Sequence[Sequence[float]], pixels: Sequence[Sequence[float]]
    ) -> float:
        """Largest distance in pixels between projected cells and the reference pixels."""
        diff = self.project(cells) - np.asarray(pixels, dtype=float)
        return float(np.max(np.linalg.norm(diff, axis=1)))

    def to_dict(self) -> dict[str, object]:
        return {"matrix": self.matrix.tolist(), "size": list(self.size)}

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> Homography:
        try:
            matrix = np.asarray(data["matrix"], dtype=float)
            size = tuple(int(v) for v in data["size"])  # type: ignore[union-attr]
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"homography file: expected 'matrix' (3x3) and 'size': {exc}") from exc
        if matrix.shape != (3, 3) or len(size) != 2 or not np.all(np.isfinite(matrix)):
            raise ValueError(f"homography file: matrix must be finite 3x3, size (w, h); got "
                             f"{matrix.shape} and {size}")
        return cls(matrix, (size[0], size[1]))

    def save(self, path: str | Path) -> None:
        """Write JSON atomically (temp file + rename)."""
        path = Path(path)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            json.dump(self.to_dict(), fh, indent=2)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | Path) -> Homography:
        with open(path) as fh:
            return cls.from_dict(json.load(fh))


def default_homography(size: tuple[int, int] = (640, 480), radius: int = 3) -> Homography:
    """Cells laid out on a plain canvas (no camera): the diamond fills ~80% of the height."""
    w, h = size
    step = 0.4 * h / radius
    cells = [(-radius, 0), (radius, 0), (0, radius), (0, -radius)]
    pixels = [(w / 2 + step * x, h / 2 - step * y) for x, y in cells]
    return Homography.fit(cells, pixels, size)
