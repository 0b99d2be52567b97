"""Session runner: config -> devices -> protocol phases -> recording in a run folder.

The same code runs against simulators on the virtual clock (as fast as the CPU allows)
or against hardware on the wall clock (``realtime=True``).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.clock import Clock, VirtualClock, WallClock
from errloop.core.config import SessionConfig
from errloop.core.events import Event, EventBus
from errloop.core.recording import RunRecorder, write_json_atomic
from errloop.devices.base import DeviceContext
from errloop.devices.lsl_outlet import EventMarkerOutlet
from errloop.sims.wiring import attach_simulations

from .devices import DeviceSet
from .training import TrainingProtocol, TrainingTrial

__all__ = ["RunResult", "make_run_dir", "run_session"]

ACQUISITION_PERIOD_S = 0.1


@dataclass(frozen=True)
class RunResult:
    run_dir: Path
    summary: dict[str, Any]


def make_run_dir(config: SessionConfig) -> Path:
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(config.session.output_dir) / f"{config.session.name}-{stamp}"
    run_dir, n = base, 1
    while run_dir.exists():
        n += 1
        run_dir = base.with_name(f"{base.name}-{n}")
    return run_dir


def _acquire(devices: DeviceSet, recorder: RunRecorder, clock: Clock, stop: Any) -> None:
    """Move EEG from the amplifier into the recording until ``stop`` is set."""
    amplifier = devices.amplifier
    while True:
        stopped = clock.wait(stop, ACQUISITION_PERIOD_S)
        chunk = amplifier.read(timeout=0.0)
        if len(chunk):
            if not np.all(np.isfinite(chunk.data)):
                raise ValueError(f"{amplifier.name} delivered NaN or infinite samples")
            recorder.samples(chunk.data, chunk.timestamps)
        if stopped:
            return


def run_session(
    config: SessionConfig,
    *,
    realtime: bool = False,
    run_dir: Path | None = None,
    on_trial: Callable[[TrainingTrial], None] | None = None,
) -> RunResult:
    """Run the session the config describes; everything lands in ``run_dir``."""
    clock: Clock = WallClock() if realtime else VirtualClock()
    bus = EventBus()
    run_dir = run_dir or make_run_dir(config)
    context = DeviceContext(clock=clock, bus=bus, config=config)
    devices = DeviceSet.from_config(config.devices, context)
    rng = np.random.default_rng(config.session.seed)
    # On the wall clock event times are LSL times: any LSL recorder gets the markers.
    markers = EventMarkerOutlet(bus, f"errloop-{config.session.name}-markers") if realtime else None
    with clock.participant():
        devices.open()
        recorder = RunRecorder(run_dir, devices.amplifier.channel_names,
                               devices.amplifier.sampling_rate)
        unsubscribe = bus.subscribe(Event, recorder.event)
        detach = attach_simulations(devices.amplifier, bus)
        write_json_atomic(run_dir / "config.json", config.to_dict())
        stop = clock.new_event()
        acquisition = clock.spawn(lambda: _acquire(devices, recorder, clock, stop), "acquisition")
        try:
            training = TrainingProtocol(config.training, config.feedback,
                                        config.session.condition, devices, clock, bus, rng,
                                        on_trial=on_trial)
            trials = training.run()
            clock.sleep(config.calibration.window_s + max(config.calibration.delays_s))
        finally:
            stop.set()
            try:
                clock.join(acquisition, timeout=10.0)
            finally:
                for d in detach:
                    d()
                unsubscribe()
                if markers is not None:
                    markers.close()
                recorder.close()
                devices.close()
    summary = {
        "run_dir": str(run_dir),
        "session_seconds": clock.now(),
        "training_trials": len(trials),
        "training_errors": sum(t.is_error for t in trials),
        "eeg_samples": recorder.n_samples,
    }
    write_json_atomic(run_dir / "summary.json", summary)
    return RunResult(run_dir=run_dir, summary=summary)
