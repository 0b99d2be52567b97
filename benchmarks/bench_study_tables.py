"""Writing a 12,000-simulation sweep's per-iteration tables: the previous row-by-row CSV
writer against the column-wise pyarrow tables as Parquet and as CSV, side by side.

The sweep is synthetic (random outcomes in the shape of ``errloop study --accuracies
0.5:1:0.05 --sims 1000``: 11 accuracies + simple Q-learning, 20 route iterations per target,
20 target iterations): writing time does not depend on the values.
"""

from __future__ import annotations

import csv
import io
import tempfile
import time
from pathlib import Path

import numpy as np

from errloop.sims.study.simulation import Condition, SimResults, StudyResult, StudySettings
from errloop.sims.study.study_report import route_table, target_table, write_table

SIMS = 1000


def _sweep() -> StudyResult:
    conditions = [Condition.accuracy(round(0.5 + 0.05 * k, 2)) for k in range(11)]
    conditions.append(Condition.baseline())
    settings = StudySettings(sims=SIMS)
    rng = np.random.default_rng(0)
    condition = np.repeat(np.arange(len(conditions)), SIMS)
    out = SimResults.empty(condition, 2, settings)
    out.route_steps[:] = rng.integers(3, 200, out.route_steps.shape)
    out.route_best[:] = np.where(rng.random(out.route_best.shape) < 0.2, np.nan,
                                 rng.uniform(3, 20, out.route_best.shape))
    errp = condition < len(conditions) - 1
    out.target_steps[errp] = rng.integers(3, 40, out.target_steps[errp].shape)
    out.target_correct[errp] = out.target_steps[errp] // 2
    out.target_person[errp] = rng.integers(0, 2, out.target_person[errp].shape)
    return StudyResult(settings, conditions, 0, out, np.tile(np.arange(SIMS), len(conditions)))


def _rowwise_csv(result: StudyResult) -> tuple[str, str]:
    """The writer before the columnar tables: Python rows through the csv module."""
    r, grid = result.results, result.settings.grid()
    targets = grid.targets(result.settings.targets)
    route, target = [], []
    for k in range(len(r.condition)):
        cond = result.conditions[r.condition[k]]
        for t, cell in enumerate(targets):
            for i in range(r.route_steps.shape[2]):
                if r.route_steps[k, t, i] >= 0:
                    best = r.route_best[k, t, i]
                    route.append([cond.name, cond.correct_rate, cond.error_rate,
                                  int(result.sim[k]), grid.number(cell), i + 1,
                                  int(r.route_steps[k, t, i]),
                                  "" if np.isnan(best) else f"{best:.4f}"])
        for i in range(r.target_steps.shape[1]):
            if r.target_steps[k, i] >= 0:
                target.append([cond.name, cond.correct_rate, cond.error_rate,
                               int(result.sim[k]), i + 1,
                               grid.number(targets[r.target_person[k, i]]),
                               int(r.target_steps[k, i]), int(r.target_correct[k, i])])
    texts = []
    for rows in (route, target):
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(rows)
        texts.append(buf.getvalue())
    return texts[0], texts[1]


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    result = _sweep()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)

        def before() -> None:
            route, target = _rowwise_csv(result)
            (out / "old_route.csv").write_text(route)
            (out / "old_target.csv").write_text(target)

        def columnar(fmt: str) -> None:
            write_table(route_table(result), out / f"route_runs.{fmt}")
            write_table(target_table(result), out / f"target_runs.{fmt}")

        rows = route_table(result).num_rows + target_table(result).num_rows
        old = _timed(before)
        parquet = _timed(lambda: columnar("parquet"))
        new_csv = _timed(lambda: columnar("csv"))
        size = {name: sum(p.stat().st_size for p in out.glob(pattern)) / 1e6
                for name, pattern in (("old", "old_*.csv"), ("parquet", "*_runs.parquet"),
                                      ("csv", "*_runs.csv"))}
    print(f"{len(result.results.condition):,} simulations, {rows:,} rows")
    print("| writer | time | size | speed-up |")
    print("|---|---|---|---|")
    print(f"| row-by-row CSV (before) | {old:.2f} s | {size['old']:.1f} MB | 1x |")
    print(f"| columnar Parquet (default) | {parquet:.2f} s | {size['parquet']:.1f} MB | "
          f"{old / parquet:.0f}x |")
    print(f"| columnar CSV (--format csv) | {new_csv:.2f} s | {size['csv']:.1f} MB | "
          f"{old / new_csv:.0f}x |")


if __name__ == "__main__":
    main()
