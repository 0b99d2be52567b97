"""A lab's session rehearsed: its config's drivers against the emulators, faults on cue.

:func:`rehearse` starts :class:`~errloop.sims.rehearsal.lab.LabEmulators` for the config,
runs the ordinary session (:func:`~errloop.protocol.session.run_session`) with the drivers
pointed at them, fires the ``--faults`` at their session times on the emulators' side — on
the wall clock or in virtual time, as the session runs — (the session's fault policy must
then cope, as it would on the day) and adds what the rehearsal did to ``summary.json``
under ``rehearsal``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import tempfile
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

from errloop.core.recording.session_recording import write_json_atomic
from errloop.core.runtime.clock import Clock, ClockEvent, Task
from errloop.core.runtime.config import SessionConfig
from errloop.core.runtime.events import PhaseChanged
from errloop.protocol.control import SessionControl
from errloop.protocol.session import Progress, RunResult, make_run_dir, run_session
from errloop.sims.rehearsal.fault_spec import LOSS_KIND, ScheduledFault
from errloop.sims.rehearsal.lab import LabEmulators

__all__ = ["FaultSchedule", "rehearse", "with_trials"]

log = logging.getLogger("errloop.rehearse")
_END_TIMEOUT_S = 15.0  # a fault under way ends at once when told; this bounds the wait


def with_trials(config: SessionConfig, trials: int) -> SessionConfig:
    """``trials`` training and ``trials`` testing trials; route learning keeps its share."""
    testing = config.testing
    share = testing.route_trials / testing.trials if testing.trials else 0.0
    return dataclasses.replace(
        config, training=dataclasses.replace(config.training, trials=trials),
        testing=dataclasses.replace(testing, trials=trials, route_trials=round(trials * share)))


class FaultSchedule:
    """Fires the timed faults on the emulators at session times (from the training's
    start), each as a task of the session clock so that a long one never delays the next.

    The clock decides how: on the wall clock each task is a thread waiting in real time
    while the emulator processes run; in virtual time a participant of the virtual clock,
    so a fault lands at exactly its session time and a seed gives the same rehearsal.
    The schedule ends with the session (:meth:`LabEmulators.on_session_end`) or at
    :meth:`close`; a fault under way then ends early.
    """

    def __init__(self, faults: list[ScheduledFault], lab: LabEmulators) -> None:
        self.faults = [f for f in faults if f.kind != LOSS_KIND]
        self.lab = lab
        self.fired: list[dict[str, Any]] = []
        self._tasks: list[Task] = []
        self._clock: Clock | None = None
        self._ending: ClockEvent | None = None
        self._unsubscribe: Callable[[], None] | None = None

    def attach(self, control: SessionControl) -> None:
        """Start the schedule when the session's training starts (its session time 0)."""
        clock = self._clock = control.clock
        self._ending = clock.new_event()

        def on_phase(event: PhaseChanged) -> None:
            if event.phase == "training" and not self._tasks and self.faults:
                self.lab.on_session_end(self._end)
                for fault in self.faults:
                    self._tasks.append(clock.spawn(partial(self._fire, fault, event.t),
                                                   f"rehearsal-{fault.kind}"))

        self._unsubscribe = control.bus.subscribe(PhaseChanged, on_phase)

    def _fire(self, fault: ScheduledFault, t0: float) -> None:
        clock, ending = self._clock, self._ending
        assert clock is not None and ending is not None
        if clock.wait(ending, max(0.0, t0 + fault.at_s - clock.now())):
            return
        started = clock.now() - t0
        log.info("rehearsal: %s at session time %.1f s", fault.describe(), started)
        action = {"robot-stall": self.lab.stall_robot, "lsl-restart": self.lab.restart_eeg,
                  "cuffs-unplug": self.lab.unplug_cuffs}[fault.kind]
        action(fault.length_s, partial(clock.wait, ending))
        self.fired.append({"fault": fault.describe(), "started_s": round(started, 3),
                           "ended_s": round(clock.now() - t0, 3)})

    def _end(self) -> None:
        """End what is still waiting or under way, and wait for it (on the session clock)."""
        clock, ending = self._clock, self._ending
        assert clock is not None and ending is not None
        ending.set()
        for task in self._tasks:
            if not task.done:
                clock.wait(task.done_event, _END_TIMEOUT_S)

    def close(self) -> None:
        """End the schedule; a fault that failed on the emulator side, or hung, is raised."""
        if self._unsubscribe is not None:
            self._unsubscribe()
        if self._clock is None:
            return
        self._end()
        for task in self._tasks:
            if not task.done:
                raise RuntimeError(f"the rehearsal's {task.name} did not end within "
                                   f"{_END_TIMEOUT_S:g} s")
            if task.error is not None:
                raise RuntimeError(f"a rehearsal fault failed: {task.error!r}") from task.error


def _folds_note(config: SessionConfig, run_dir: Path) -> dict[str, Any] | None:
    """How many cross-validation folds the calibration used, against the configured."""
    path = run_dir / "calibration.json"
    if not path.exists():
        return None
    data = json.loads(path.read_text())
    used = data["calibration"].get("folds", config.calibration.folds)
    note = {"configured": config.calibration.folds, "used": used,
            "errors": data["n_errors"], "trials": data["n_trials"]}
    if used != config.calibration.folds:
        log.warning("calibration: %d-fold cross-validation instead of %d: only %d error "
                    "trials of %d", used, config.calibration.folds, data["n_errors"],
                    data["n_trials"])
    return note


def rehearse(
    config: SessionConfig,
    *,
    realtime: bool = False,
    run_dir: Path | None = None,
    faults: list[ScheduledFault] = (),
    on_progress: Callable[[Progress], None] | None = None,
    control_hook: Callable[[SessionControl], None] | None = None,
) -> RunResult:
    """Run ``config``'s session through its drivers against the emulators of its devices."""
    faults = list(faults)
    run_dir = run_dir or make_run_dir(config)
    with tempfile.TemporaryDirectory(prefix="errloop-rehearsal-") as workdir:
        lab = LabEmulators.for_config(config, Path(workdir), realtime, faults)
        schedule = FaultSchedule(faults, lab)
        with lab:
            session = dataclasses.replace(config, devices=lab.devices)

            def hook(control: SessionControl) -> None:
                lab.watch(control.bus)
                schedule.attach(control)
                if control_hook is not None:
                    control_hook(control)

            try:
                result = run_session(session, realtime=realtime, run_dir=run_dir,
                                     on_progress=on_progress, control_hook=hook,
                                     network=lab.network)
            finally:
                schedule.close()
            lab.check()
    summary = dict(result.summary)
    summary["rehearsal"] = {
        "clock": "wall" if realtime else "virtual",
        "lab_devices": {k: v for k, v in dataclasses.asdict(config.devices).items() if v},
        "faults": schedule.fired
        + [{"fault": f.describe(), "dropped": lab.dropped_datagrams()}
           for f in faults if f.kind == LOSS_KIND],
        "calibration_folds": _folds_note(config, result.run_dir),
    }
    write_json_atomic(result.run_dir / "summary.json", summary)
    return RunResult(result.run_dir, summary)
