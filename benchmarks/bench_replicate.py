"""``errloop replicate``: the eight subjects' whole closed-loop sessions on two workers.

Wall time of the eight paper sessions (600 training + 600 testing trials each, virtual time)
with ``--jobs 2`` against the three-minute budget, and the CPU seconds one session costs.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from errloop.protocol.replicate import plan_runs, replicate
from errloop.sims.subjects.presets import PRESETS

BUDGET_S = 180.0


def main() -> None:
    runs = plan_runs(sorted(PRESETS), "paper", 1)
    with tempfile.TemporaryDirectory() as tmp:
        cpu = time.process_time()
        start = time.perf_counter()
        replicate(runs[:1], Path(tmp) / "one", n_jobs=1)
        one_wall, one_cpu = time.perf_counter() - start, time.process_time() - cpu
        start = time.perf_counter()
        rows, _ = replicate(runs, Path(tmp) / "all", n_jobs=2)
        wall = time.perf_counter() - start
    print("| measure | value |")
    print("|---|---|")
    print(f"| one session + its analysis, 1 worker | {one_wall:.1f} s wall, {one_cpu:.1f} s CPU |")
    print(f"| eight subjects, --jobs 2 (runs + tables + report) | {wall:.1f} s wall |")
    print(f"| budget {BUDGET_S:.0f} s | {'met' if wall <= BUDGET_S else 'NOT met'} "
          f"({wall / BUDGET_S:.2f} of it) |")
    print(f"| runs complete | {sum(r['status'] == 'complete' for r in rows)}/{len(rows)} |")


if __name__ == "__main__":
    main()
