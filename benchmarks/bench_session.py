"""The full paper session on simulated devices (600 training + calibration + 600 testing, VT):
wall time against session time, and where the wall time goes.

CPU time and the threads' voluntary context switches are shown beside the wall time: on a
busy machine the wall time also counts the waits for a core at every hand-off between
threads, which these two tell apart."""

from __future__ import annotations

import resource
import tempfile
import time
from pathlib import Path

from errloop.core.runtime.config import load_config
from errloop.protocol.session import Progress, run_session

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "sim.toml"


def main() -> None:
    config = load_config(CONFIG)
    marks: dict[str, float] = {}

    def on_progress(p: Progress) -> None:
        group = "training" if p.phase == "training" else "testing"
        marks.setdefault(f"{group}_start", time.perf_counter())
        marks[f"{group}_end"] = time.perf_counter()

    with tempfile.TemporaryDirectory() as tmp:
        usage = resource.getrusage(resource.RUSAGE_SELF)
        start, cpu = time.perf_counter(), time.process_time()
        result = run_session(config, run_dir=Path(tmp) / "run", on_progress=on_progress)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
        switches = resource.getrusage(resource.RUSAGE_SELF).ru_nvcsw - usage.ru_nvcsw
        size = (result.run_dir / "session.xdf").stat().st_size
    s = result.summary
    print("| measure | value |")
    print("|---|---|")
    print(f"| trials (training + testing) | {s['training_trials']} + {s['testing_trials']} |")
    print(f"| session time | {s['session_seconds']:.0f} s |")
    print(f"| wall time, whole session | {wall:.2f} s |")
    print(f"| wall time, training phase | {marks['training_end'] - start:.2f} s |")
    print(f"| wall time, calibration | {marks['testing_start'] - marks['training_end']:.2f} s |")
    print(f"| wall time, testing phase | {marks['testing_end'] - marks['testing_start']:.2f} s |")
    print(f"| speed-up over real time | {s['session_seconds'] / wall:,.0f}x |")
    print(f"| CPU time, whole session (speed-up over it) | {cpu:.2f} s "
          f"({s['session_seconds'] / cpu:,.0f}x) |")
    print(f"| voluntary context switches | {switches:,} |")
    print(f"| XDF file size | {size / 1e6:.1f} MB |")
    print(f"| calibration: delay / CV AUC | {s['calibration']['delay']:.1f} s / "
          f"{s['calibration']['auc']:.2f} |")
    print(f"| decoder accuracy in testing | {s['decoder_accuracy']:.2f} |")


if __name__ == "__main__":
    main()
