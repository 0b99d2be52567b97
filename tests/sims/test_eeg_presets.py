"""The eight synthetic subjects against the paper's Tables I/II, with the paper's pipeline."""

from __future__ import annotations

import pytest
from joblib import Parallel, delayed

from errloop.sims.subjects.calibrate_presets import check_preset, consistent
from errloop.sims.subjects.presets import PRESETS


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_presets_on_one_offline_seed_match_the_papers_subjects():
    # The presets are tuned on closed-loop sessions over three seeds (benchmarks fidelity);
    # one offline seed checks AUCs and the conditions' delay order, not every best delay.
    checks = Parallel(n_jobs=2)(delayed(check_preset)(name) for name in sorted(PRESETS))
    report = "\n".join(
        f"{c.name}: AUC {c.auc:.3f} (paper {PRESETS[c.name].published.train_auc:.2f}), "
        f"delay {c.best_delay:.1f} (paper {PRESETS[c.name].published.delay_s:.1f})"
        for c in checks)
    assert consistent(checks) == [], report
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
    assert consistent(checks)  # S01's 0.70 is 0.15 below the paper's


def test_consistency_names_each_problem():
    from errloop.sims.subjects.calibrate_presets import PresetCheck

    flat = tuple(0.6 for _ in range(11))

    def check(name, auc, delay):
        return PresetCheck(name, 0.0, 0.5, auc, delay, flat)

    good = [check(n, PRESETS[n].published.train_auc, PRESETS[n].published.delay_s)
            for n in sorted(PRESETS)]
    assert consistent(good) == []
    late_vt = [check(c.name, c.auc, 1.0 if PRESETS[c.name].condition == "VT" else 0.1)
               for c in good]
    assert consistent(late_vt) == ["VT's mean best delay 1.00 s is not earlier than V's 0.10 s"]
    low = [check(c.name, c.auc - 0.055, c.best_delay) for c in good]
    assert consistent(low) == ["V: mean AUC 0.670, paper 0.725", "VT: mean AUC 0.635, paper 0.690"]
