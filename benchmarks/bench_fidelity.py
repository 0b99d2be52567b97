"""How close the closed-loop replication comes to the paper: ``errloop replicate`` over
three base seeds (24 whole sessions), then the figures of issue 17 from its outputs.

Mean training / online testing AUC per condition, per-subject best delay (mean over seeds)
against Tables I/II, the grand average E - C at FCz over all sessions (zero-phase: its
negativities), and the 5-10 Hz power change 1-1.5 s after the command per condition.
``measure(DIR)`` prints the same for an existing replicate output folder.
"""

from __future__ import annotations

import csv
import tempfile
from pathlib import Path

import numpy as np
from scipy.signal import find_peaks

from errloop.protocol.replicate import plan_runs, replicate
from errloop.sims.subjects.presets import PRESETS

SEEDS = 3


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _negativities(t: np.ndarray, d: np.ndarray) -> list[tuple[float, float]]:
    """Troughs of E - C between 0.15 and 1.0 s, deeper than a quarter of the deepest."""
    window = (t > 0.15) & (t < 1.0)
    peaks, _ = find_peaks(-d)
    peaks = [p for p in peaks if window[p]]
    deepest = max((-d[p] for p in peaks), default=0.0)
    return [(float(t[p]), float(d[p])) for p in peaks if -d[p] >= 0.25 * deepest]


def measure(out_dir: Path) -> None:
    table = _rows(out_dir / "tables.csv")
    print("| figure | ours | paper | within |")
    print("|---|---|---|---|")
    for cond, train, test in (("V", 0.73, 0.60), ("VT", 0.69, 0.59)):
        group = [r for r in table if r["condition"] == cond]
        seeds = len({r["base_seed"] for r in group})
        for name, paper in (("train_auc", train), ("test_auc", test)):
            ours = np.mean([float(r[name]) for r in group])
            print(f"| {cond} mean {name.replace('_', ' ')} ({seeds} seeds) | {ours:.3f} | "
                  f"{paper:.2f} | {'yes' if abs(ours - paper) <= 0.03 else 'no'} (±0.03) |")
    hits, delays = 0, {"V": [], "VT": []}
    for name in sorted({r["subject"] for r in table}):
        mine = [float(r["delay"]) for r in table if r["subject"] == name]
        paper = PRESETS[name].published.delay_s
        ok = abs(np.mean(mine) - paper) <= 0.1 + 1e-9
        hits += ok
        delays[PRESETS[name].condition].append(np.mean(mine))
        print(f"| {name} best delay (mean of {len(mine)}) | {np.mean(mine):.2f} s "
              f"({', '.join(f'{d:.1f}' for d in mine)}) | {paper:.1f} s | "
              f"{'yes' if ok else 'no'} (±0.1) |")
    n = len(delays["V"]) + len(delays["VT"])
    print(f"| subjects with the delay within ±0.1 s | {hits}/{n} | ≥ 7 of 8 | "
          f"{'yes' if hits >= 7 else 'no'} |")
    v, vt = np.mean(delays["V"]), np.mean(delays["VT"])
    print(f"| mean delay VT vs V | {vt:.2f} vs {v:.2f} s | 0.30 vs 0.53 s | "
          f"{'yes' if vt < v else 'no'} (VT earlier) |")
    ga = _rows(out_dir / "report" / "fig5_grand_average.csv")
    for cond in ("all", "V", "VT"):
        pts = [r for r in ga if r["condition"] == cond]
        if not pts:
            continue
        t = np.array([float(r["time_s"]) for r in pts])
        d = np.array([float(r["diff_uv"]) for r in pts])
        found = _negativities(t, d)
        troughs = ", ".join(f"{1000 * a:.0f} ms ({b:.2f} µV)" for a, b in found)
        first = [b for a, b in found if abs(a - 0.27) <= 0.05]
        second = [b for a, b in found if abs(a - 0.65) <= 0.06]
        ok = bool(first and second and min(second) < min(first))
        print(f"| grand average E − C at FCz, {cond}: negativities | {troughs} | ~270 and "
              f"~650 ms (larger) | {'yes' if ok else 'no'} (270 ± 50, 650 ± 60 ms) |")
    tf = _rows(out_dir / "report" / "fig5_time_frequency.csv")
    means = {}
    for cond in ("V", "VT"):
        box = [float(r["diff_pct"]) for r in tf if r["condition"] == cond
               and 5 <= float(r["freq_hz"]) <= 10 and 1.0 <= float(r["time_s"]) <= 1.5]
        if box:
            means[cond] = np.mean(box)
            print(f"| {cond} 5–10 Hz, 1–1.5 s: E − C power | mean {np.mean(box):+.0f} %, max "
                  f"{np.max(box):+.0f} % | up to +30 %, stronger in VT | |")
    if len(means) == 2:
        ratio = means["VT"] / means["V"] if means["V"] > 0 else float("nan")
        print(f"| 5–10 Hz box, VT / V | {ratio:.2f} | ~1.5 | "
              f"{'yes' if ratio >= 1.3 else 'no'} (≥ 1.3) |")


def main() -> None:
    runs = plan_runs(sorted(PRESETS), "paper", SEEDS)
    with tempfile.TemporaryDirectory() as tmp:
        replicate(runs, Path(tmp), n_jobs=2)
        measure(Path(tmp))


if __name__ == "__main__":
    main()
