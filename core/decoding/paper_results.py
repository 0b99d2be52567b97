"""The paper's published per-subject decoding results (Schiatti et al., ICRA 2018, Tables I/II;
spec §3): what the replication tables compare every run with and what the synthetic subjects
are calibrated against. Numbers as printed in the paper; AUC from 10-fold CV on the training
phase, testing = online.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PUBLISHED", "Published", "published"]


@dataclass(frozen=True)
class Published:
    """One subject's row of the paper's results table."""

    condition: str  # "V" (visual) or "VT" (visual + vibrotactile)
    delay_s: float
    train_c: float
    train_e: float
    train_auc: float
    test_c: float
    test_e: float
    test_auc: float


#: Every subject of the paper by name (odd subjects had V, even subjects VT).
PUBLISHED: dict[str, Published] = {
    "S01": Published("V", 0.5, 0.82, 0.74, 0.85, 0.61, 0.64, 0.68),
    "S03": Published("V", 0.6, 0.59, 0.61, 0.62, 0.52, 0.49, 0.52),
    "S05": Published("V", 0.4, 0.65, 0.60, 0.68, 0.63, 0.51, 0.59),
    "S07": Published("V", 0.6, 0.67, 0.71, 0.75, 0.60, 0.59, 0.62),
    "S02": Published("VT", 0.5, 0.70, 0.69, 0.74, 0.63, 0.42, 0.55),
    "S04": Published("VT", 0.2, 0.55, 0.62, 0.61, 0.51, 0.62, 0.57),
    "S06": Published("VT", 0.2, 0.73, 0.57, 0.72, 0.62, 0.64, 0.66),
    "S08": Published("VT", 0.3, 0.65, 0.67, 0.69, 0.58, 0.51, 0.59),
}


def published(subject: str) -> Published | None:
    """``subject``'s published row (any case), None for a subject not in the paper."""
    return PUBLISHED.get(subject.upper())
