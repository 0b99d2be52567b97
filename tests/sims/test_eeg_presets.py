"""The eight synthetic subjects against the paper's Tables I/II, with the paper's pipeline."""

from __future__ import annotations

import pytest
from joblib import Parallel, delayed

from errloop.sims.subjects.calibrate_presets import check_preset
from errloop.sims.subjects.presets import PRESETS


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_every_preset_lands_on_its_subjects_training_auc_and_delay():
    checks = Parallel(n_jobs=2)(delayed(check_preset)(name) for name in sorted(PRESETS))
    report = "\n".join(
        f"{c.name}: AUC {c.auc:.3f} (paper {PRESETS[c.name].published.train_auc:.2f}), "
        f"delay {c.best_delay:.1f} (paper {PRESETS[c.name].published.delay_s:.1f})"
        for c in checks)
    assert all(c.ok for c in checks), report
    # Harder presets decode worse: the presets order like the paper's subjects.
    by_auc = sorted(checks, key=lambda c: PRESETS[c.name].published.train_auc)
    assert by_auc[0].auc < by_auc[-1].auc


def test_preset_plot(tmp_path):
    from errloop.sims.subjects.calibrate_presets import PresetCheck, plot_checks

    checks = [PresetCheck(name, 0.0, 0.5, 0.7, 0.4, tuple(0.6 + 0.01 * i for i in range(11)))
              for name in sorted(PRESETS)]
    plot_checks(checks, str(tmp_path / "presets.png"))
    assert (tmp_path / "presets.png").read_bytes()[:4] == b"\x89PNG"
    assert checks[0].name == "S01" and not checks[0].ok  # 0.70 vs the paper's 0.85
    assert PresetCheck("S02", 0.0, 0.5, 0.76, 0.6, checks[0].auc_per_delay).ok
    assert not PresetCheck("S02", 0.0, 0.5, 0.76, 0.7, checks[0].auc_per_delay).ok
