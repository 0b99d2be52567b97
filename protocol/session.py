"""Session runner: config -> devices -> training -> calibration -> testing -> one XDF file.

The orchestration of a run: the devices from the one assembler
(:mod:`errloop.protocol.assembly`), the acquisition in its own task
(:mod:`errloop.protocol.acquisition`), the phases in order, the summary at the end. The
same code runs against simulators on the virtual clock (as fast as the CPU allows) or
against hardware on the wall clock (``realtime=True``). After every trial the protocol
state and the learners are snapshotted into the recording, so :func:`resume_session`
continues an interrupted run from its last completed trial, appending to the same file
(:mod:`errloop.protocol.resume`).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.decoding.adaptation import FeatureAdaptation, tracked_offsets
from errloop.core.decoding.calibration import CalibrationResult
from errloop.core.decoding.calibration_worker import CalibrationWorker, worth_a_worker
from errloop.core.decoding.model import ErrPModel
from errloop.core.decoding.model_io import load_model
from errloop.core.decoding.online_decoder import OnlineDecoder
from errloop.core.recording.session_recording import (
    RECORDING_NAME,
    Recording,
    SessionRecorder,
    write_json_atomic,
)
from errloop.core.runtime.clock import Clock
from errloop.core.runtime.config import SessionConfig
from errloop.core.runtime.events import (
    Event,
    EventBus,
    MoveCommanded,
    PhaseChanged,
)
from errloop.core.runtime.phases import Machine, SessionPhase
from errloop.devices.lsl.lsl_outlet import EventMarkerOutlet
from errloop.devices.transport import Network
from errloop.protocol.acquisition import ACQUISITION_PERIOD_S, acquire
from errloop.protocol.assembly import assemble
from errloop.protocol.calibration_phase import (
    CALIBRATION_NAME,
    MODEL_NAME,
    count_rerun,
    run_calibration,
)
from errloop.protocol.control import SessionControl
from errloop.protocol.errp import FilteredSignal
from errloop.protocol.faults import FaultMonitor
from errloop.protocol.link_stats import LinkMonitor
from errloop.protocol.model_reuse import install_given_model, load_given_model
from errloop.protocol.observer import SessionObserver
from errloop.protocol.resume import ResumeError, load_resumable, parse_config_dict, prepare_resume
from errloop.protocol.run_state import Progress, RunState
from errloop.protocol.testing import LEARNING_PHASES, TestingProtocol, TestingStep
from errloop.protocol.training import TrainingProtocol, TrainingState, TrainingTrial

__all__ = ["Progress", "ResumeError", "RunResult", "make_run_dir", "parse_config_dict",
           "resume_session", "run_session"]

@dataclass(frozen=True)
class RunResult:
    run_dir: Path
    summary: dict[str, Any]


def _software_version() -> str:
    try:
        return version("errloop")
    except PackageNotFoundError:
        return "unknown"


def make_run_dir(config: SessionConfig) -> Path:
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(config.session.output_dir) / f"{config.session.name}-{stamp}"
    run_dir, n = base, 1
    while run_dir.exists():
        n += 1
        run_dir = base.with_name(f"{base.name}-{n}")
    return run_dir


# ---------------------------------------------------------------------------------- phases


def _snapshot(s: RunState, phase: Machine, training: TrainingState | None,
              testing: TestingProtocol | None) -> None:
    data = {"phase": phase, "rng": s.rng.bit_generator.state,
            "training": training.to_dict() if training else None,
            "testing": testing.snapshot() if testing else None,
            "reruns": s.reruns, "decoder": [s.decoder_hits, s.decoder_total]}
    s.recorder.snapshot(s.clock.now(), data)


def _run_training(s: RunState, state: TrainingState | None) -> list[TrainingTrial]:
    cfg = s.config.training
    s.bus.publish(PhaseChanged(t=s.clock.now(), phase=SessionPhase.TRAINING))

    def on_trial(trial: TrainingTrial, st: TrainingState) -> None:
        _snapshot(s, Machine.TRAINING, st, None)
        if s.on_progress:
            s.on_progress(Progress(SessionPhase.TRAINING, st.trials_done, cfg.trials,
                                   s.clock.now() - s.started))

    protocol = TrainingProtocol(cfg, s.ctx, s.rng, state=state, on_trial=on_trial)
    return protocol.run()


def _run_testing(s: RunState, model: ErrPModel, snap: dict[str, Any] | None) -> TestingProtocol:
    cfg = s.config.testing
    seed = s.config.session.seed
    amp = s.devices.amplifier
    d = s.config.decoding
    adaptation = (None if d.adaptation == "none" else
                  FeatureAdaptation(model.decoder, d.adaptation, d.forgetting, d.aggressiveness,
                                    tracked_offsets(model, d.adaptation, d.latency_tracking_s)))
    decoder = OnlineDecoder(model, s.bus, s.clock, amp.channel_names, amp.sampling_rate,
                            adaptation=adaptation,
                            dtype=np.float32)  # the windows as the calibration epochs were
    with s.feed_lock:  # the decoder continues the session's filter: warm from the first window
        decoder.warm_start(s.signal.preprocessor, *s.signal.latest(s.signal.n))
        s.decoder = decoder
    protocol = TestingProtocol(cfg, s.config.learning, s.ctx, model,
                               rng=np.random.default_rng([seed, 2]),
                               learner_rng=np.random.default_rng([seed, 3]), adaptive=decoder)
    if snap is not None:
        protocol.restore(snap, snap.get("decoder_history", ()))
    # no snapshot before the first step: one stamped with the time of the first command
    # could not tell the calibration's events (kept) from the first move's (redone); a stop
    # before the first step resumes after the last training trial and calibrates again

    def on_step(step: TestingStep, p: TestingProtocol) -> None:
        if step.decision is not None:
            s.decoder_total += 1
            s.decoder_hits += int(step.decision == step.is_error)
        _snapshot(s, Machine.TESTING, None, p)
        if s.observer is not None:
            learner = p.target_learner
            guessed = learner.guess if learner.g is not None and step.mode == "target" else None
            s.observer.learners({t: p.route.q[k] for k, t in enumerate(p.targets)}, p.grid,
                                guessed)
        if s.on_progress:
            acc = s.decoder_hits / s.decoder_total if s.decoder_total else None
            s.on_progress(Progress(LEARNING_PHASES[step.mode], p.state.trials_done, cfg.trials,
                                   s.clock.now() - s.started, acc))

    protocol.on_step = on_step
    try:
        protocol.run()
    finally:
        s.decoder = None
        decoder.close()
        protocol.close()
    return protocol


def _phases(s: RunState, phase: Machine, training_state: TrainingState | None,
            testing_snap: dict[str, Any] | None) -> TestingProtocol | None:
    """Training (re-run while the calibration review rejects), calibration, testing."""
    model: ErrPModel | None = None
    if phase == Machine.TRAINING and s.given_model is not None:
        install_given_model(s.given_model, s.run_dir, MODEL_NAME)
        model = s.given_model.model
    elif phase == Machine.TRAINING:
        while model is None:
            _run_training(s, training_state)
            if not s.config.testing.trials:
                return None  # a training-only session: calibration data for later
            result = run_calibration(s)
            if result is None:
                count_rerun(s)
                training_state = None
                continue
            model = result.model
        if s.calibration_worker is not None:  # its work is done
            s.calibration_worker.close()
            s.calibration_worker = None
    else:
        amp = s.devices.amplifier
        model = load_model(s.run_dir / MODEL_NAME, amp.channel_names, amp.sampling_rate)
    return _run_testing(s, model, testing_snap)


# ---------------------------------------------------------------------------------- runner


class _SessionListeners:
    """The run's own listeners on the bus: the recording and the training moves.

    They subscribe before the devices open, so the recording holds each event before what
    it causes in a simulation (a simulated person subscribes as its amplifier opens)."""

    def __init__(self, bus: EventBus) -> None:
        self.state: RunState | None = None  # set once the devices are open
        self._unsubscribe = [bus.subscribe(Event, self._record),
                             bus.subscribe(MoveCommanded, self._training_move)]

    def _record(self, event: Event) -> None:
        if self.state is not None and self.state.recorder is not None:
            self.state.recorder.event(event)

    def _training_move(self, event: MoveCommanded) -> None:
        if self.state is not None and event.phase == Machine.TRAINING:
            self.state.training_moves.append((event.t, event.is_error))

    def close(self) -> None:
        for unsubscribe in self._unsubscribe:
            unsubscribe()


def _execute(config: SessionConfig, run_dir: Path, *, realtime: bool,
             on_progress: Callable[[Progress], None] | None,
             review: Callable[[CalibrationResult], bool] | None,
             control_hook: Callable[[SessionControl], None] | None,
             resume: Recording | None,
             observer: SessionObserver | None = None,
             network: Callable[[Clock], Network] | None = None) -> dict[str, Any]:
    if config.calibration.review == "operator":
        if review is None:
            raise ValueError("calibration.review = 'operator' needs a review callback "
                             "(errloop run asks on the terminal)")
    else:
        review = None
    rig = assemble(config, realtime=realtime, network=network)
    clock, bus, devices = rig.clock, rig.bus, rig.devices
    links = LinkMonitor(bus, devices)
    if control_hook is not None:
        control_hook(rig.control)
    ctx = rig.step_context()
    rng = np.random.default_rng(config.session.seed)
    snap = resume.snapshots[-1] if resume is not None and resume.snapshots else None
    with clock.participant():
        listeners = _SessionListeners(bus)
        # on the wall clock event times are LSL times: any LSL recorder gets the markers
        markers = (EventMarkerOutlet(bus, f"errloop-{config.session.name}-markers")
                   if realtime else None)
        try:
            devices.open()
            amp = devices.amplifier
            try:  # a model that does not fit the amplifier is refused before anything is recorded
                given = load_given_model(config, amp, run_dir / MODEL_NAME if resume else None)
            except BaseException:
                devices.close()
                raise
        except BaseException:
            listeners.close()
            if markers is not None:
                markers.close()
            raise
        header = {"software": f"errloop {_software_version()}", "created": dt.datetime.now(
            dt.UTC).isoformat(), "subject": config.session.subject,
            "condition": config.session.condition, "config": json.dumps(config.to_dict())}
        if given is not None:
            header["model"] = json.dumps(given.provenance)

        def open_recorder() -> SessionRecorder:
            return SessionRecorder(run_dir / RECORDING_NAME, amp.channel_names,
                                   amp.sampling_rate, clock.now(), header,
                                   source_xml=amp.source_header_xml, resume=resume)

        # a resume writes nothing until it is ready to continue: one that fails before
        # (a device, the reposition) leaves the run folder exactly as it was
        s = RunState(config, run_dir, clock, bus, devices, ctx,
                     open_recorder() if resume is None else None,
                     FilteredSignal(len(amp.channel_names), amp.sampling_rate), rng,
                     on_progress, review, started=clock.now(), given_model=given)
        listeners.state = s
        faults = FaultMonitor(config.faults, ctx)
        watching = False
        stop = clock.new_event()
        acquisition = None
        finished = False
        try:
            if observer is not None:
                observer.started(rig)
                watching = True
                s.observer = observer
            training_state = testing_snap = None
            phase = Machine.TRAINING
            if resume is not None:
                phase, training_state, testing_snap, resumed = prepare_resume(s, resume, snap)
                s.recorder = open_recorder()
                bus.publish(resumed)
            if (phase == Machine.TRAINING and given is None and config.testing.trials
                    and worth_a_worker(config.training.trials)):
                s.calibration_worker = CalibrationWorker.start()
            acquisition = acquire(s, stop)
            testing = _phases(s, phase, training_state, testing_snap)
            clock.sleep(2 * ACQUISITION_PERIOD_S)
            bus.publish(PhaseChanged(t=clock.now(), phase=SessionPhase.DONE))
            finished = True
        finally:
            stop.set()
            try:
                if acquisition is not None:
                    clock.join(acquisition, timeout=10.0)
            finally:
                if markers is not None:
                    markers.close()
                if watching:
                    observer.stopped()
                faults.close()
                if s.calibration_worker is not None:
                    s.calibration_worker.close()
                if ctx.tactile is not None:
                    ctx.tactile.close()
                listeners.close()
                links.close()
                if s.recorder is not None:
                    # only a finished session gets the stream footers: any stop before
                    # (signal, abort, device failure) leaves a file to resume
                    s.recorder.close(finished=finished)
                try:
                    devices.close()
                finally:
                    rig.network.close()
    calibration = run_dir / CALIBRATION_NAME
    summary = {
        "run_dir": str(run_dir),
        "session_seconds": clock.now(),
        "training_trials": len(s.training_moves),
        "training_errors": int(sum(e for _, e in s.training_moves)),
        "testing_trials": testing.state.trials_done if testing is not None else 0,
        "calibration": (json.loads(calibration.read_text())["best"] if calibration.exists()
                        else None),
        # testing steps without a decision (EEG window lost): the learners got "no decision"
        "windows_lost": testing.state.windows_lost if testing is not None else 0,
        # counted over the whole run: a resumed run restores the counts of the interrupted one
        "decoder_accuracy": s.decoder_hits / s.decoder_total if s.decoder_total else None,
        "route_iterations": list(testing.route.iterations) if testing is not None else [],
        "eeg_samples": s.recorder.n_samples,
        "final_learner": testing.snapshot(full=True) if testing is not None else None,
        # the URL each driver drove, and what its link went through
        "devices": {kind: url for kind, url in dataclasses.asdict(config.devices).items() if url},
        "links": links.summary(),
    }
    write_json_atomic(run_dir / "summary.json", summary)
    return summary


def run_session(
    config: SessionConfig,
    *,
    realtime: bool = False,
    run_dir: Path | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    review: Callable[[CalibrationResult], bool] | None = None,
    control_hook: Callable[[SessionControl], None] | None = None,
    observer: SessionObserver | None = None,
    network: Callable[[Clock], Network] | None = None,
) -> RunResult:
    """Run the session the config describes; everything lands in ``run_dir``.

    ``observer`` watches it run (the GUI: :class:`errloop.ui.session_gui.SessionGui`).
    ``network`` gives the drivers their transports on the session's clock (default: the
    real ones), e.g. a :class:`~errloop.devices.transport.MemoryNetwork` with emulators.
    """
    run_dir = run_dir or make_run_dir(config)
    if (run_dir / RECORDING_NAME).exists():
        raise FileExistsError(f"{run_dir} already holds a recording; use resume to continue it")
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_dir / "config.json", config.to_dict())
    try:
        summary = _execute(config, run_dir, realtime=realtime, on_progress=on_progress,
                           review=review, control_hook=control_hook, resume=None,
                           observer=observer, network=network)
    except BaseException:
        if not (run_dir / RECORDING_NAME).exists():  # it never started: leave nothing behind
            (run_dir / "config.json").unlink(missing_ok=True)
            if created and not any(run_dir.iterdir()):
                run_dir.rmdir()
        raise
    return RunResult(run_dir=run_dir, summary=summary)


def resume_session(
    run_dir: Path,
    *,
    realtime: bool = False,
    on_progress: Callable[[Progress], None] | None = None,
    review: Callable[[CalibrationResult], bool] | None = None,
    control_hook: Callable[[SessionControl], None] | None = None,
    observer: SessionObserver | None = None,
) -> RunResult:
    """Continue an interrupted session from its last completed trial (see
    :mod:`errloop.protocol.resume`)."""
    rec, config = load_resumable(Path(run_dir))
    summary = _execute(config, Path(run_dir), realtime=realtime, on_progress=on_progress,
                       review=review, control_hook=control_hook, resume=rec,
                       observer=observer)
    return RunResult(run_dir=Path(run_dir), summary=summary)
