"""The paper's published rows: every subject once, in its condition, matching the spec's means."""

import numpy as np
import pytest

from errloop.core.decoding.paper_results import PUBLISHED, published


def test_every_subject_in_its_condition():
    assert sorted(PUBLISHED) == [f"S0{i}" for i in range(1, 9)]
    for name, row in PUBLISHED.items():
        assert row.condition == ("V" if int(name[1:]) % 2 else "VT")  # odd V, even VT


@pytest.mark.parametrize(("condition", "train", "test"), [("V", 0.73, 0.60), ("VT", 0.69, 0.59)])
def test_condition_means_are_the_papers(condition, train, test):
    rows = [r for r in PUBLISHED.values() if r.condition == condition]
    rounding = 0.005 + 1e-9  # the paper prints two decimals
    assert np.mean([r.train_auc for r in rows]) == pytest.approx(train, abs=rounding)
    assert np.mean([r.test_auc for r in rows]) == pytest.approx(test, abs=rounding)


def test_lookup_ignores_case_and_knows_who_is_missing():
    assert published("s02") is PUBLISHED["S02"]
    assert published("S09") is None
