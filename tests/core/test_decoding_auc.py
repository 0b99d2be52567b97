import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from errloop.core.decoding.auc import roc_auc


@pytest.mark.parametrize("seed", range(40))
def test_the_auc_is_roc_auc_score_ties_counted_half(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 300))
    y = rng.random(n) < rng.uniform(0.05, 0.95)
    y[:2] = [True, False]
    s = rng.normal(size=n) + y * rng.uniform(0, 2)
    if seed % 2:  # coarse scores: many ties, across the classes too
        s = np.round(s, 1)
    assert roc_auc(y.astype(int), s) == pytest.approx(roc_auc_score(y, s), abs=1e-15)


def test_one_class_has_no_auc_and_mismatched_inputs_are_named():
    assert np.isnan(roc_auc(np.ones(5), np.arange(5.0)))
    with pytest.raises(ValueError, match="equal-length"):
        roc_auc(np.array([0, 1, 1]), np.array([0.1, 0.2]))
