"""ROC AUC as the Mann-Whitney U over mid-ranks.

The same number as scikit-learn's ``roc_auc_score`` (tied scores count half), computed
exactly: the rank sums are multiples of a half, so the only rounding is the final
division. Without ``roc_auc_score``'s per-call validation, which costs ~2 ms a call, more
than the calibration's fold fits on small folds.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import rankdata

__all__ = ["roc_auc"]


def roc_auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """AUC of ``scores`` (higher: more likely 1) against 0/1 ``labels``; NaN when the labels
    hold one class only."""
    y = np.asarray(labels).astype(bool)
    s = np.asarray(scores, dtype=float)
    if y.shape != s.shape or y.ndim != 1:
        raise ValueError(f"labels {y.shape} and scores {s.shape} must be equal-length vectors")
    n_pos = int(y.sum())
    n_neg = len(y) - n_pos
    if not n_pos or not n_neg:
        return float("nan")
    u = rankdata(s)[y].sum() - n_pos * (n_pos + 1) / 2
    return float(u / (n_pos * n_neg))
