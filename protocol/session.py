"""Session runner: config -> devices -> training -> calibration -> testing -> one XDF file.

The same code runs against simulators on the virtual clock (as fast as the CPU allows)
or against hardware on the wall clock (``realtime=True``). After every trial the protocol
state and the learners are snapshotted into the recording, so :func:`resume_session`
continues an interrupted run from its last completed trial, appending to the same file.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.adaptation import FeatureAdaptation
from errloop.core.calibration import CalibrationResult
from errloop.core.clock import Clock, ClockEvent, VirtualClock, WallClock
from errloop.core.config import SessionConfig, parse_config, to_toml
from errloop.core.events import (
    CalibrationFinished,
    DeviceCondition,
    Event,
    EventBus,
    MoveCommanded,
    MovementOnset,
    PhaseChanged,
    SessionResumed,
)
from errloop.core.model import ErrPModel
from errloop.core.model_io import load_model, save_model
from errloop.core.online_decoder import OnlineDecoder
from errloop.core.recording import (
    RECORDING_NAME,
    Recording,
    SessionRecorder,
    load_recording,
    write_json_atomic,
)
from errloop.devices.base import Amplifier, DeviceContext, SampleChunk, StreamState
from errloop.devices.lsl_outlet import EventMarkerOutlet

from .control import SessionControl
from .devices import DeviceSet
from .errp import FilteredSignal, calibrate_session
from .faults import FaultMonitor
from .model_reuse import GivenModel, install_given_model, load_given_model
from .simlink import SimulationLink
from .steps import StepContext, reposition
from .tactile import TactileFeedback
from .testing import TestingProtocol, TestingStep
from .training import TrainingProtocol, TrainingState, TrainingTrial

__all__ = ["Progress", "ResumeError", "RunResult", "make_run_dir", "resume_session",
           "run_session"]

ACQUISITION_PERIOD_S = 0.1
MODEL_NAME = "decoder.npz"
#: Calibration re-runs of the training phase allowed in ``review = "auto"``.
MAX_AUTO_RERUNS = 1


class ResumeError(RuntimeError):
    """The run folder cannot be resumed (finished, or not a session recording)."""


@dataclass(frozen=True)
class RunResult:
    run_dir: Path
    summary: dict[str, Any]


@dataclass(frozen=True)
class Progress:
    """What the progress line shows; ``accuracy`` is the decoder's so far (testing only)."""

    phase: str
    done: int
    total: int
    session_t: float  # seconds of session time since this run started
    accuracy: float | None = None


@dataclass
class _Session:
    config: SessionConfig
    run_dir: Path
    clock: Clock
    bus: EventBus
    devices: DeviceSet
    ctx: StepContext
    recorder: SessionRecorder | None  # None while a resume prepares (nothing on record yet)
    signal: FilteredSignal
    rng: np.random.Generator
    on_progress: Callable[[Progress], None] | None
    review: Callable[[CalibrationResult], bool] | None
    training_moves: list[tuple[float, bool]] = field(default_factory=list)
    fed_until: float = -np.inf  # the filter holds the EEG up to this timestamp
    #: A resumed run checks once that the live EEG continues the recorded one without a gap.
    check_seam: bool = False
    #: The filter and the decoder take each chunk together (and a decoder starts between two).
    feed_lock: threading.Lock = field(default_factory=threading.Lock)
    decoder_hits: int = 0
    decoder_total: int = 0
    reruns: int = 0  # calibration re-runs of the training so far
    gui: Any = None  # errloop.ui.server.UiServer when the session runs with its GUI
    decoder: OnlineDecoder | None = None  # fed by the acquisition once testing starts
    started: float = 0.0  # session-clock time this run started (LSL time on the wall clock)
    given_model: GivenModel | None = None  # [calibration] model: test with it, no training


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


# ----------------------------------------------------------------------------- acquisition


def _acquire(s: _Session, stop: ClockEvent) -> None:
    """Move EEG into the recording and the filter; sample the robot; watch the stream.

    The robot is sampled every period while it moves (from its onset event until a sample
    shows it still) and once a second otherwise: its state is costly to read on a simulated
    arm and does not change at rest.
    """
    amplifier, clock = s.devices.amplifier, s.clock
    state = StreamState.OK
    moving = [True]
    unsubscribe = s.bus.subscribe(MovementOnset, lambda e: moving.__setitem__(0, True))
    last_robot_t = -np.inf
    try:
        _acquire_loop(s, stop, amplifier, clock, state, moving, last_robot_t)
    except BaseException as exc:
        # without EEG no trial can be completed: stop the protocol before its next step
        s.ctx.control.abort(f"acquisition failed: {exc!r}")
        raise
    finally:
        unsubscribe()


def _tick_index(t: float) -> int:
    """The first acquisition tick after ``t``: ticks lie at ``(k + 0.5) * period`` of session
    time, the same in an interrupted and in a resumed run, and between the protocol's own
    instants (a simulated session's are multiples of 0.5 s), so no tie decides who runs first."""
    return math.floor(t / ACQUISITION_PERIOD_S - 0.5) + 1


def _take_eeg(s: _Session, amplifier: Amplifier, chunk: SampleChunk) -> None:
    """One chunk into the recording, the filter and the decoder (each sample once)."""
    if not np.all(np.isfinite(chunk.data)):
        raise ValueError(f"{amplifier.name} delivered NaN or infinite samples")
    # the recording holds float32: the filter and the decoder see exactly what it holds,
    # so a resume that re-reads it continues them bit for bit
    data = chunk.data.astype(np.float32)
    s.recorder.eeg(data, chunk.timestamps)
    keep = chunk.timestamps > s.fed_until  # a resumed run's filter already holds the rest
    if keep.any():
        data, stamps = data[keep], chunk.timestamps[keep]
        gap = chunk.gap_before and bool(keep[0])
        if s.check_seam:
            gap = gap or stamps[0] - s.fed_until > 1.5 / amplifier.sampling_rate
            s.check_seam = False
        with s.feed_lock:
            s.signal.feed(data, stamps, gap)
            if s.decoder is not None:
                s.decoder.feed(data, stamps, gap)
        s.fed_until = float(stamps[-1])
    if s.gui is not None:
        s.gui.push_eeg(chunk.data, chunk.timestamps, amplifier.channel_names,
                       amplifier.sampling_rate)
        s.gui.set_health(amplifier.name, stream=amplifier.stream_state.value,
                         samples=s.recorder.n_samples, gap=bool(chunk.gap_before))


def _acquire_loop(s: _Session, stop: ClockEvent, amplifier: Any, clock: Clock,
                  state: StreamState, moving: list[bool], last_robot_t: float) -> None:
    # first everything the amplifier holds (after a resume: the EEG since the interruption)
    while len(chunk := amplifier.read(timeout=0.0)):
        _take_eeg(s, amplifier, chunk)
    tick = _tick_index(clock.now())
    while True:
        stopped = clock.wait(stop, max(0.0, (tick + 0.5) * ACQUISITION_PERIOD_S - clock.now()))
        tick = max(tick + 1, _tick_index(clock.now()))  # on the wall clock, skip missed ticks
        chunk = amplifier.read(timeout=0.0)
        if len(chunk):
            _take_eeg(s, amplifier, chunk)
        if moving[0] or clock.now() - last_robot_t >= 1.0:
            robot = s.devices.manipulator.state()
            s.recorder.robot(robot.t, robot.tool_position, robot.moving, robot.cell,
                             robot.safety.value)
            moving[0], last_robot_t = robot.moving, robot.t
        s.recorder.flush_due(clock.now())
        if amplifier.stream_state is not state:
            state = amplifier.stream_state
            s.bus.publish(DeviceCondition(t=clock.now(), device=amplifier.name,
                                          condition=state.value))
        if stopped:
            return


# ---------------------------------------------------------------------------------- phases


def _snapshot(s: _Session, phase: str, training: TrainingState | None,
              testing: TestingProtocol | None) -> None:
    data = {"phase": phase, "rng": s.rng.bit_generator.state,
            "training": training.to_dict() if training else None,
            "testing": testing.snapshot() if testing else None,
            "reruns": s.reruns, "decoder": [s.decoder_hits, s.decoder_total]}
    s.recorder.snapshot(s.clock.now(), data)


def _run_training(s: _Session, state: TrainingState | None) -> list[TrainingTrial]:
    cfg = s.config.training
    s.bus.publish(PhaseChanged(t=s.clock.now(), phase="training"))

    def on_trial(trial: TrainingTrial, st: TrainingState) -> None:
        _snapshot(s, "training", st, None)
        if s.on_progress:
            s.on_progress(Progress("training", st.trials_done, cfg.trials,
                                   s.clock.now() - s.started))

    protocol = TrainingProtocol(cfg, s.ctx, s.rng, state=state, on_trial=on_trial)
    return protocol.run()


def _run_calibration(s: _Session) -> CalibrationResult | None:
    """Train the decoder on the training moves; None when the review asks for a re-run."""
    c = s.config.calibration
    s.bus.publish(PhaseChanged(t=s.clock.now(), phase="calibration", previous="training"))
    # the last epoch must be complete before calibrating
    s.clock.sleep(c.window_s + max(c.delays_s) + 2 * ACQUISITION_PERIOD_S)
    onsets = np.array([t for t, _ in s.training_moves])
    labels = np.array([e for _, e in s.training_moves])
    if labels.all() or not labels.any():
        raise RuntimeError("calibration needs both error and correct training moves")
    result = calibrate_session(s.signal, onsets, labels, c.delays_s, c.window_s, c.folds,
                               c.decoder, s.devices.amplifier.channel_names,
                               s.config.session.seed)
    best = {"delay": result.best_delay, "auc": result.auc, "c": result.c, "e": result.e}
    accepted = s.review(result) if s.review is not None else best["auc"] >= c.min_auc
    s.bus.publish(CalibrationFinished(t=s.clock.now(), delay=best["delay"], auc=best["auc"],
                                      c=best["c"], e=best["e"], accepted=accepted))
    table = [{"delay": float(d), "auc": float(a), "c": float(cc), "e": float(e)}
             for d, a, cc, e in zip(result.delays, result.auc_per_delay, result.c_per_delay,
                                    result.e_per_delay, strict=True)]
    write_json_atomic(s.run_dir / "calibration.json",
                      {"table": table, "best": best, "n_trials": result.n_trials,
                       "n_errors": result.n_errors, "accepted": accepted,
                       "calibration": result.to_dict()})
    if not accepted:
        return None
    save_model(result.model, s.run_dir / MODEL_NAME)
    return result


def _run_testing(s: _Session, model: ErrPModel, snap: dict[str, Any] | None) -> TestingProtocol:
    cfg = s.config.testing
    seed = s.config.session.seed
    amp = s.devices.amplifier
    d = s.config.decoding
    adaptation = (None if d.adaptation == "none" else
                  FeatureAdaptation(model.decoder, d.adaptation, d.forgetting, d.aggressiveness))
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
        _snapshot(s, "testing", None, p)
        if s.gui is not None:
            learner = p.target_learner
            guessed = learner.guess if learner.g is not None and step.mode == "target" else None
            s.gui.push_qmaps({t: p.route.q[k] for k, t in enumerate(p.targets)}, p.grid,
                             guessed)
        if s.on_progress:
            acc = s.decoder_hits / s.decoder_total if s.decoder_total else None
            s.on_progress(Progress(f"{step.mode}_learning", p.state.trials_done, cfg.trials,
                                   s.clock.now() - s.started, acc))

    protocol.on_step = on_step
    try:
        protocol.run()
    finally:
        s.decoder = None
        decoder.close()
        protocol.close()
    return protocol


def _phases(s: _Session, phase: str, training_state: TrainingState | None,
            testing_snap: dict[str, Any] | None) -> TestingProtocol | None:
    """Training (re-run while the calibration review rejects), calibration, testing."""
    model: ErrPModel | None = None
    if phase == "training" and s.given_model is not None:
        install_given_model(s.given_model, s.run_dir, MODEL_NAME)
        model = s.given_model.model
    elif phase == "training":
        while model is None:
            _run_training(s, training_state)
            if not s.config.testing.trials:
                return None  # a training-only session: calibration data for later
            result = _run_calibration(s)
            if result is None:
                s.reruns += 1
                if s.review is None and s.reruns > MAX_AUTO_RERUNS:
                    raise RuntimeError("calibration rejected after a re-run of training")
                s.training_moves.clear()
                training_state = None
                continue
            model = result.model
    else:
        amp = s.devices.amplifier
        model = load_model(s.run_dir / MODEL_NAME, amp.channel_names, amp.sampling_rate)
    return _run_testing(s, model, testing_snap)


# ---------------------------------------------------------------------------------- runner


def _execute(config: SessionConfig, run_dir: Path, *, realtime: bool,
             on_progress: Callable[[Progress], None] | None,
             review: Callable[[CalibrationResult], bool] | None,
             control_hook: Callable[[SessionControl], None] | None,
             resume: Recording | None, ui: bool = False) -> dict[str, Any]:
    if config.calibration.review == "operator":
        if review is None:
            raise ValueError("calibration.review = 'operator' needs a review callback "
                             "(errloop run asks on the terminal)")
    else:
        review = None
    clock: Clock = WallClock() if realtime else VirtualClock()
    bus = EventBus()
    devices = DeviceSet.from_config(config.devices,
                                    DeviceContext(clock=clock, bus=bus, config=config))
    control = SessionControl(clock, bus)
    if control_hook is not None:
        control_hook(control)
    ctx = StepContext(devices, clock, bus, control, config.feedback, config.session.condition)
    if config.session.condition == "VT" and devices.vibrotactile is not None:
        ctx.tactile = TactileFeedback(devices.vibrotactile, config.feedback, clock, bus, control)
    rng = np.random.default_rng(config.session.seed)
    snap = resume.snapshots[-1] if resume is not None and resume.snapshots else None
    with clock.participant():
        devices.open()
        amp = devices.amplifier
        try:  # a model that does not fit the amplifier is refused before anything is recorded
            given = load_given_model(config, amp, run_dir / MODEL_NAME if resume else None)
        except BaseException:
            devices.close()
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
        s = _Session(config, run_dir, clock, bus, devices, ctx,
                     open_recorder() if resume is None else None,
                     FilteredSignal(len(amp.channel_names), amp.sampling_rate), rng,
                     on_progress, review, started=clock.now(), given_model=given)
        unsubscribe = [bus.subscribe(Event, lambda e: s.recorder.event(e)
                                     if s.recorder is not None else None),
                       bus.subscribe(MoveCommanded, lambda e: s.training_moves.append(
                           (e.t, e.is_error)) if e.phase == "training" else None)]
        faults = FaultMonitor(config.faults, ctx)
        # on the wall clock event times are LSL times: any LSL recorder gets the markers
        markers = (EventMarkerOutlet(bus, f"errloop-{config.session.name}-markers")
                   if realtime else None)
        if ui:
            from errloop.sims.wiring import attach_camera
            from errloop.ui.server import UiServer

            attach_camera(devices.camera, devices.manipulator)
            s.gui = UiServer.for_session(config, bus, control, clock, devices)
            s.gui.start()
        sims = SimulationLink(amp, bus)
        stop = clock.new_event()
        acquisition = None
        finished = False
        try:
            training_state = testing_snap = None
            phase = "training"
            if resume is not None:
                phase, training_state, testing_snap, resumed = _prepare_resume(
                    s, resume, snap, sims)
                s.recorder = open_recorder()
                bus.publish(resumed)
            acquisition = clock.spawn(lambda: _acquire(s, stop), "acquisition")
            testing = _phases(s, phase, training_state, testing_snap)
            clock.sleep(2 * ACQUISITION_PERIOD_S)
            bus.publish(PhaseChanged(t=clock.now(), phase="done"))
            finished = True
        finally:
            stop.set()
            try:
                if acquisition is not None:
                    clock.join(acquisition, timeout=10.0)
            finally:
                sims.close()
                if markers is not None:
                    markers.close()
                if s.gui is not None:
                    s.gui.stop()
                faults.close()
                if ctx.tactile is not None:
                    ctx.tactile.close()
                for u in unsubscribe:
                    u()
                if s.recorder is not None:
                    # only a finished session gets the stream footers: any stop before
                    # (signal, abort, device failure) leaves a file to resume
                    s.recorder.close(finished=finished)
                devices.close()
    calibration = run_dir / "calibration.json"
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
    }
    write_json_atomic(run_dir / "summary.json", summary)
    return summary


def _prepare_resume(
    s: _Session, rec: Recording, snap: dict[str, Any] | None, sims: SimulationLink
) -> tuple[str, TrainingState | None, dict[str, Any] | None, SessionResumed]:
    """Restore counters, random state and EEG history; put the robot where it was.

    Returns where to continue and the :class:`SessionResumed` event to publish once the
    recording is open again.
    """
    if snap is None:
        phase, training, testing, from_t, cell = "training", None, None, 0.0, (0, 0)
    else:
        s.rng.bit_generator.state = snap["rng"]
        s.reruns = snap.get("reruns", 0)
        s.decoder_hits, s.decoder_total = snap.get("decoder", (0, 0))
        phase = snap["phase"]
        training = TrainingState.from_dict(snap["training"]) if snap["training"] else None
        testing = snap["testing"]
        if testing is not None:  # an adaptive decoder replays the updates of every snapshot
            testing = {**testing, "decoder_history": [
                r["testing"]["decoder"] for r in rec.snapshots
                if r.get("testing") and r["testing"].get("decoder")]}
        if training is not None:
            from_t, cell = training.next_t, training.cell
        else:
            from_t, cell = testing["state"]["next_t"], tuple(testing["state"]["cell"])
    # the filter runs over the recorded EEG up to where the session continues; what comes
    # after arrives live, tick by tick as it did (a simulation delivers it again), so every
    # window completes at the moment it did in the interrupted run
    history = rec.eeg_t < from_t
    s.signal.feed(rec.eeg[history], rec.eeg_t[history])
    if history.any():
        s.fed_until, s.check_seam = float(rec.eeg_t[history][-1]), True
    # the training moves since the last rejected calibration (a rejection re-runs training)
    since = max((e["t"] for e in rec.events if e["type"] == "CalibrationFinished"
                 and not e["accepted"] and e["t"] < from_t), default=-np.inf)
    s.training_moves.extend((e["t"], e["is_error"]) for e in rec.events
                            if e["type"] == "MoveCommanded" and e["phase"] == "training"
                            and since <= e["t"] < from_t)
    robot = s.devices.manipulator.state()
    if robot.cell != cell or robot.moving:
        reposition(s.ctx, cell, s.config.training.inter_move_s + 5.0)
    # simulations re-live the recorded stimuli, so they continue as the interrupted run would
    sims.replay(e for e in rec.events if e["t"] < from_t)
    s.clock.sleep_until(from_t)
    trial = (training.trials_done if training is not None
             else testing["state"]["trials_done"] if testing else 0)
    return phase, training, testing, SessionResumed(t=s.clock.now(), from_t=from_t,
                                                    phase=phase, trial=trial)


def run_session(
    config: SessionConfig,
    *,
    realtime: bool = False,
    run_dir: Path | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    review: Callable[[CalibrationResult], bool] | None = None,
    control_hook: Callable[[SessionControl], None] | None = None,
    ui: bool = False,
) -> RunResult:
    """Run the session the config describes; everything lands in ``run_dir``.

    ``ui`` serves the GUI (person's and operator's views, see ``[gui]``) while it runs.
    """
    run_dir = run_dir or make_run_dir(config)
    if (run_dir / RECORDING_NAME).exists():
        raise FileExistsError(f"{run_dir} already holds a recording; use resume to continue it")
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_dir / "config.json", config.to_dict())
    try:
        summary = _execute(config, run_dir, realtime=realtime, on_progress=on_progress,
                           review=review, control_hook=control_hook, resume=None, ui=ui)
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
    ui: bool = False,
) -> RunResult:
    """Continue an interrupted session from its last completed trial."""
    path = Path(run_dir) / RECORDING_NAME
    if not path.exists():
        raise ResumeError(f"{run_dir}: no {RECORDING_NAME} to resume")
    if (Path(run_dir) / "summary.json").exists():
        raise ResumeError(f"{run_dir}: the session finished; nothing to resume")
    rec = load_recording(path)
    config = parse_config_dict(rec.config, source=str(path))
    summary = _execute(config, Path(run_dir), realtime=realtime, on_progress=on_progress,
                       review=review, control_hook=control_hook, resume=rec, ui=ui)
    return RunResult(run_dir=Path(run_dir), summary=summary)


def parse_config_dict(data: dict[str, Any], source: str) -> SessionConfig:
    """The config stored in a recording, validated like a TOML file."""
    return parse_config(to_toml(data), source)
