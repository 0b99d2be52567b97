"""One session, twice in one run: through a lab's real drivers in virtual time, and on sim://.

(a) ``errloop rehearse`` of ``configs/lab-udp.toml`` without its camera, in virtual time:
the ``lsl://``, ``ur5+udp://`` and ``serial://`` drivers, URLs as written, talk over the
in-memory network to the simulated person's EEG outlet, the robot server (kinematic UR5)
and the cuff firmware. (b) the same config, seed and trials with ``sim://`` amplifier,
manipulator and cuffs. Both have ``configs/sim.toml``'s timing; the default is the full
paper session (600 training + calibration + 600 testing trials). ``--trials N`` runs N
training and N testing.

A short untimed sim:// session first pays the imports both would otherwise leave to the
first. Wall time, CPU time and the voluntary context switches (each a thread hand-off that
slept) are shown per run: on a busy machine the wall time also counts the waits for a core.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from errloop.cli.rehearsal import rehearse, with_trials
from errloop.core.runtime.config import SessionConfig, load_config
from errloop.protocol.session import Progress

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "lab-udp.toml"
WARM_UP_TRIALS = 20


def configs(trials: int | None) -> dict[str, SessionConfig]:
    """The lab config as rehearsed (no camera, the calibration reviewed by its AUC) and its
    sim:// counterpart."""
    lab = load_config(CONFIG)
    if trials is not None:
        lab = with_trials(lab, trials)
    lab = dataclasses.replace(
        lab, devices=dataclasses.replace(lab.devices, camera=""),
        calibration=dataclasses.replace(lab.calibration, review="auto"))
    sim = dataclasses.replace(lab, devices=dataclasses.replace(
        lab.devices, amplifier="sim://", manipulator="sim://", vibrotactile="sim://"))
    return {"real drivers (lsl, ur5+udp, serial)": lab, "sim:// devices": sim}


def measure(config: SessionConfig, run_dir: Path) -> dict[str, Any]:
    marks: dict[str, float] = {}

    def on_progress(p: Progress) -> None:
        group = "training" if p.phase == "training" else "testing"
        marks.setdefault(f"{group}_start", time.perf_counter())
        marks[f"{group}_end"] = time.perf_counter()

    usage = resource.getrusage(resource.RUSAGE_SELF)
    start, cpu = time.perf_counter(), time.process_time()
    result = rehearse(config, run_dir=run_dir, on_progress=on_progress)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    s = result.summary
    return {
        "summary": s, "wall": wall, "cpu": cpu,
        "switches": resource.getrusage(resource.RUSAGE_SELF).ru_nvcsw - usage.ru_nvcsw,
        "training": marks["training_end"] - start,
        "calibration": marks["testing_start"] - marks["training_end"],
        "testing": marks["testing_end"] - marks["testing_start"],
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, metavar="N",
                        help="N training and N testing trials (default: the paper's 600 + 600)")
    args = parser.parse_args(argv if argv is not None else [])
    sessions = configs(args.trials)
    runs: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        # untimed: what both sessions import on first use (decoding, MuJoCo, ...)
        rehearse(configs(WARM_UP_TRIALS)["sim:// devices"], run_dir=Path(tmp) / "warm-up")
        for i, (name, config) in enumerate(sessions.items()):
            runs[name] = measure(config, Path(tmp) / f"run{i}")
    first = next(iter(runs.values()))["summary"]
    seed = next(iter(sessions.values())).session.seed
    print(f"{first['training_trials']} training + {first['testing_trials']} testing trials, "
          f"seed {seed}; {CONFIG.name} without its camera\n")
    print("| devices | session | wall | speed-up | CPU (speed-up) | training / calibration / "
          "testing wall | voluntary switches | decoder accuracy |")
    print("|---|---|---|---|---|---|---|---|")
    for name, r in runs.items():
        s = r["summary"]
        session = s["session_seconds"]
        print(f"| {name} | {session:.0f} s | {r['wall']:.2f} s | {session / r['wall']:,.0f}x | "
              f"{r['cpu']:.2f} s ({session / r['cpu']:,.0f}x) | {r['training']:.2f} / "
              f"{r['calibration']:.2f} / {r['testing']:.2f} s | {r['switches']:,} | "
              f"{s['decoder_accuracy']:.3f} |")
    real, sim = runs.values()
    ratio = (sim["summary"]["session_seconds"] / sim["wall"]) / (
        real["summary"]["session_seconds"] / real["wall"])
    print(f"\nspeed-up ratio sim:// / real drivers: {ratio:.2f}")


if __name__ == "__main__":
    main(sys.argv[1:])
