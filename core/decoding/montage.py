"""Electrode positions of the 10-20 / 10-10 system on a flat head map.

The synthetic EEG needs where each electrode sits: background noise is spatially
correlated by distance, blinks decay from the forehead backwards, the ErrP peaks at
FCz. A flat map (x: left -> right, y: back -> front, unit = nose-to-inion half-span)
is accurate enough for that and needs no montage files.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

__all__ = ["PAPER_MONTAGE", "electrode_positions"]

#: The paper's 16 electrodes (§1).
PAPER_MONTAGE: tuple[str, ...] = (
    "Fz", "FC3", "FC1", "FCz", "FC2", "FC4", "C3", "C1",
    "Cz", "C2", "C4", "CP3", "CP1", "CPz", "CP2", "CP4",
)

# Row prefix -> front/back coordinate y.
_ROWS = {
    "FP": 0.92, "AF": 0.72, "F": 0.5, "FC": 0.25, "FT": 0.25, "C": 0.0, "T": 0.0,
    "CP": -0.25, "TP": -0.25, "P": -0.5, "PO": -0.72, "O": -0.92, "I": -1.05,
}
_COLUMN_STEP = 0.13  # x distance between neighbouring electrodes of a row
_NAME = re.compile(r"^(FP|AF|FC|FT|CP|TP|PO|F|C|T|P|O|I)(Z|\d{1,2})$")


def electrode_positions(names: Sequence[str]) -> np.ndarray:
    """(n, 2) flat positions for 10-10 names like ``Fz``, ``FC3``, ``CPz``, ``T8``."""
    out = np.empty((len(names), 2))
    for i, name in enumerate(names):
        match = _NAME.match(name.upper())
        if match is None:
            raise ValueError(
                f"electrode {name!r} is not a 10-10 name (row Fp/AF/F/FC/FT/C/T/CP/TP/P/PO/O "
                "followed by z or a number, e.g. FCz, C3)"
            )
        row, column = match.groups()
        y = _ROWS[row]
        if column == "Z":
            x = 0.0
        else:
            k = int(column)
            if not 1 <= k <= 10:
                raise ValueError(f"electrode {name!r}: column number must be 1-10")
            x = _COLUMN_STEP * ((k + 1) // 2) * (-1 if k % 2 else 1)
        out[i] = (x, y)
    return out
