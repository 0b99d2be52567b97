"""The simulation study: vectorised engine vs the one-step-at-a-time reference learners.

Both run the same study (default: 4 conditions x 50 simulations, route and target learning)
with the same seed, side by side in this process; then a larger accuracy sweep on one
worker vs all cores through joblib.
"""

from __future__ import annotations

import os
import time

from errloop.sims.study.simulation import Condition, StudySettings, run_study


def _timed(fn, repeat: int = 1) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    settings = StudySettings()
    vec = _timed(lambda: run_study(settings, seed=0), repeat=5)
    vec_cpu_start = time.process_time()
    run_study(settings, seed=0)
    vec_cpu = time.process_time() - vec_cpu_start
    scalar = _timed(lambda: run_study(settings, seed=0, engine="scalar"))
    sweep = [Condition.accuracy(round(0.5 + 0.05 * k, 2)) for k in range(11)]
    sweep.append(Condition.baseline())
    big = StudySettings(sims=200)
    one = _timed(lambda: run_study(big, sweep, seed=0, chunk=50, n_jobs=1))
    cores = os.cpu_count() or 1
    many = _timed(lambda: run_study(big, sweep, seed=0, chunk=50, n_jobs=-1))
    print("| measure | value |")
    print("|---|---|")
    print(f"| default study (4 x 50 sims, 20+20 route iterations, 20 target), vectorised "
          f"| {vec:.3f} s (best of 5; CPU {vec_cpu:.3f} s) |")
    print(f"| same study, scalar reference learners | {scalar:.3f} s |")
    print(f"| speed-up vectorised / scalar | {scalar / vec:.1f}x |")
    print(f"| sweep 12 conditions x 200 sims, 1 worker | {one:.2f} s |")
    print(f"| same sweep, joblib on {cores} cores | {many:.2f} s |")
    print(f"| speed-up all cores / 1 worker | {one / many:.2f}x |")
