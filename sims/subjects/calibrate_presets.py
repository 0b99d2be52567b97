"""Check (and re-derive) the subject presets against the paper's decoding pipeline.

``python -m errloop.sims.subjects.calibrate_presets`` prints, for every preset, the 10-fold CV AUC
and best delay that :func:`errloop.core.decoding.calibration.calibrate` finds on a simulated
600-trial training phase next to the paper's values. ``--tune`` searches each preset's
latency and difficulty again (bisection on the difficulty for a few latencies) and
prints the values to put into :mod:`errloop.sims.subjects.presets`.

The presets are tuned on the closed-loop sessions over three seeds (``python -m benchmarks
fidelity``); on one seed offline, a best delay scatters by ±0.2 s, so the exit status
follows :func:`consistent`: every AUC within ±0.06 of its subject's, each condition's mean
within ±0.05 of the paper's, VT's mean best delay earlier than V's.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from errloop.core.decoding.calibration import calibrate
from errloop.core.decoding.preprocessing import preprocess_offline
from errloop.sims.subjects.eeg import RESPONSE_END_S, simulate_training
from errloop.sims.subjects.presets import CALIBRATION_SEED, PRESETS, preset, subject_eeg

__all__ = ["PresetCheck", "check_preset", "consistent", "main", "training_epochs", "tune_preset"]

AUC_TOLERANCE = 0.05
#: One subject's AUC on one seed (the session's 10-fold CV AUC scatters by ±0.03 over seeds).
SUBJECT_AUC_TOLERANCE = 0.06
DELAY_TOLERANCE_S = 0.1


@dataclass(frozen=True)
class PresetCheck:
    name: str
    latency_s: float
    difficulty: float
    auc: float
    best_delay: float
    auc_per_delay: tuple[float, ...]

    @property
    def auc_error(self) -> float:
        return self.auc - preset(self.name).published.train_auc

    @property
    def delay_error(self) -> float:
        return self.best_delay - preset(self.name).published.delay_s

    @property
    def ok(self) -> bool:
        return (abs(self.auc_error) <= AUC_TOLERANCE
                and abs(self.delay_error) <= DELAY_TOLERANCE_S + 1e-9)


def training_epochs(name: str, seed: int = CALIBRATION_SEED, **changes: object):
    """Pre-processed onset-locked epochs (trials, channels, 1.8 s) and labels of a
    simulated 600-trial training phase of preset ``name``."""
    rec = simulate_training(subject_eeg(name, seed, **changes), seed=seed)
    x = preprocess_offline(rec.data, rec.sampling_rate)
    length = round(RESPONSE_END_S * rec.sampling_rate) + 1
    epochs = np.stack([x[o : o + length].T for o in rec.onsets])
    return epochs, rec.labels, rec.sampling_rate


def check_preset(name: str, seed: int = CALIBRATION_SEED, **changes: object) -> PresetCheck:
    """Calibrate the paper's decoder on the preset's synthetic training phase."""
    p = dataclasses.replace(preset(name), **changes)  # type: ignore[arg-type]
    epochs, labels, fs = training_epochs(name, seed, latency_s=p.latency_s,
                                         difficulty=p.difficulty)
    result = calibrate(epochs, labels, fs, window_s=0.8, folds=10, decoder="paper", seed=0)
    return PresetCheck(name, p.latency_s, p.difficulty, float(result.auc),
                       float(result.best_delay), tuple(float(a) for a in result.auc_per_delay))


def consistent(checks: Sequence[PresetCheck]) -> list[str]:
    """What keeps one offline run of all presets from matching the paper (empty: nothing)."""
    problems = [f"{c.name}: AUC {c.auc:.3f}, paper {preset(c.name).published.train_auc:.2f}"
                for c in checks if abs(c.auc_error) > SUBJECT_AUC_TOLERANCE]
    by_condition: dict[str, list[PresetCheck]] = {}
    for c in checks:
        by_condition.setdefault(preset(c.name).condition, []).append(c)
    for cond, group in sorted(by_condition.items()):
        ours = float(np.mean([c.auc for c in group]))
        paper = float(np.mean([preset(c.name).published.train_auc for c in group]))
        if abs(ours - paper) > AUC_TOLERANCE:
            problems.append(f"{cond}: mean AUC {ours:.3f}, paper {paper:.3f}")
    if {"V", "VT"} <= by_condition.keys():
        v, vt = (float(np.mean([c.best_delay for c in by_condition[k]])) for k in ("V", "VT"))
        if not vt < v:
            problems.append(f"VT's mean best delay {vt:.2f} s is not earlier than V's {v:.2f} s")
    return problems


def tune_preset(name: str, seed: int = CALIBRATION_SEED, steps: int = 6) -> PresetCheck:
    """Search latency (around the preset's) and difficulty (bisection) to fit the paper."""
    p = preset(name)
    target = p.published.train_auc
    best: PresetCheck | None = None

    def cost(c: PresetCheck) -> float:
        return abs(c.auc_error) / AUC_TOLERANCE + abs(c.delay_error) / DELAY_TOLERANCE_S

    for shift in (0.0, 0.1, -0.1, 0.2, -0.2):
        latency = round(p.latency_s + shift, 2)
        lo, hi = 0.0, 0.95
        for _ in range(steps):
            mid = round((lo + hi) / 2, 4)
            c = check_preset(name, seed, latency_s=latency, difficulty=mid)
            if best is None or cost(c) < cost(best):
                best = c
            if abs(c.auc_error) <= AUC_TOLERANCE / 2 and abs(c.delay_error) <= (
                    DELAY_TOLERANCE_S + 1e-9):
                return c
            lo, hi = (mid, hi) if c.auc > target else (lo, mid)
    assert best is not None
    return best


def _table(checks: Sequence[PresetCheck]) -> str:
    lines = ["| subject | cond | latency s | difficulty | AUC (paper) | delay s (paper) | ok |",
             "|---|---|---|---|---|---|---|"]
    for c in checks:
        p = preset(c.name)
        lines.append(f"| {c.name} | {p.condition} | {c.latency_s:.2f} | {c.difficulty:.3f} | "
                     f"{c.auc:.3f} ({p.published.train_auc:.2f}) | {c.best_delay:.1f} "
                     f"({p.published.delay_s:.1f}) | {'yes' if c.ok else 'NO'} |")
    return "\n".join(lines)


def plot_checks(checks: Sequence[PresetCheck], path: str) -> None:
    """AUC per delay of every preset, with the paper's best delay and AUC marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from errloop.core.decoding.calibration import DEFAULT_DELAYS

    fig, axes = plt.subplots(2, 4, figsize=(13, 5.5), sharex=True, sharey=True)
    for ax, c in zip(axes.flat, sorted(checks, key=lambda c: c.name), strict=False):
        pub = preset(c.name).published
        ax.plot(DEFAULT_DELAYS, c.auc_per_delay, "o-", label="synthetic")
        ax.plot([pub.delay_s], [pub.train_auc], "r*", markersize=12, label="paper")
        ax.axhspan(pub.train_auc - AUC_TOLERANCE, pub.train_auc + AUC_TOLERANCE,
                   color="r", alpha=0.08)
        ax.set_title(f"{c.name} ({preset(c.name).condition})")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("delay (s)")
    for ax in axes[:, 0]:
        ax.set_ylabel("10-fold CV AUC")
    axes.flat[0].legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m errloop.sims.subjects.calibrate_presets",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--tune", action="store_true", help="search the preset values again")
    parser.add_argument("--seed", type=int, default=CALIBRATION_SEED)
    parser.add_argument("--jobs", type=int, default=2, help="parallel processes")
    parser.add_argument("--plot", metavar="PNG", help="also draw AUC per delay per preset")
    parser.add_argument("subjects", nargs="*", default=sorted(PRESETS))
    args = parser.parse_args(argv)
    from joblib import Parallel, delayed

    func = tune_preset if args.tune else check_preset
    checks = Parallel(n_jobs=args.jobs)(delayed(func)(s, args.seed) for s in args.subjects)
    print(_table(checks))
    if args.plot:
        plot_checks(checks, args.plot)
    problems = consistent(checks)
    for problem in problems:
        print(problem)
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
