"""Virtual clock throughput: participant hand-offs per second and a simulated session's speed."""

from __future__ import annotations

import time

from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.config import parse_config
from errloop.protocol.session import run_session


def _handoffs(n: int) -> float:
    clock = VirtualClock()
    with clock.participant():
        task = clock.spawn(lambda: [clock.sleep(0.001) for _ in range(n)], "ticker")
        start = time.perf_counter()
        for _ in range(n):
            clock.sleep(0.001)
        clock.join(task, timeout=60)
    return 2 * n / (time.perf_counter() - start)


def main() -> None:
    import tempfile
    from pathlib import Path

    rate = _handoffs(20000)
    config = parse_config("[training]\ntrials = 600\n")
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        result = run_session(config, run_dir=Path(tmp) / "run")
        wall = time.perf_counter() - start
    session = result.summary["session_seconds"]
    print("| measure | value |")
    print("|---|---|")
    print(f"| virtual-clock waits/s (2 participants) | {rate:,.0f} |")
    print(f"| 600 training trials: session time | {session:.0f} s |")
    print(f"| 600 training trials: wall time | {wall:.2f} s |")
    print(f"| speed-up over real time | {session / wall:,.0f}x |")
