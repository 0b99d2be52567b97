"""``errloop run CONFIG`` / ``errloop run --resume RUN_DIR``: run or continue a session."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from errloop.cli.main import CliError
from errloop.cli.progress import Progress
from errloop.core.decoding.calibration import CalibrationResult
from errloop.core.decoding.model import MontageMismatchError
from errloop.core.decoding.model_io import ModelFileError
from errloop.core.runtime.config import load_config
from errloop.core.runtime.phases import SessionPhase
from errloop.protocol.control import SessionAborted, SessionControl, SessionInterrupted
from errloop.protocol.observer import SessionObserver
from errloop.protocol.session import Progress as SessionProgress
from errloop.protocol.session import ResumeError, make_run_dir, resume_session, run_session

__all__ = ["register", "session_progress"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run", help="run a session from a TOML config, or resume an interrupted one",
        description="Run a session. With simulated devices it runs in virtual time "
        "(as fast as possible) unless --realtime is given.",
    )
    p.add_argument("config", type=Path, nargs="?",
                   help="session config (TOML), e.g. configs/sim.toml")
    p.add_argument("--resume", type=Path, metavar="RUN_DIR",
                   help="continue the interrupted session in RUN_DIR from its last trial")
    p.add_argument("--realtime", action="store_true", help="run on the wall clock")
    p.add_argument("--ui", action="store_true",
                   help="serve the GUI (person's and operator's views; implies --realtime)")
    p.add_argument("-o", "--output", type=Path,
                   help="run folder (default: under session.output_dir)")
    p.add_argument("--report", action="store_true", help="write the HTML report at the end")
    p.set_defaults(func=_run)


def session_progress(reporter: Progress) -> Callable[[SessionProgress], None]:
    """The session's progress as the command's: phase, trial n of N, decoder accuracy, ETA."""

    def on_progress(p: SessionProgress) -> None:
        acc = f"  decoder acc {p.accuracy:.2f}" if p.accuracy is not None else ""
        reporter.update(p.done, p.total, f"{p.phase:<16} session t {p.session_t:.0f} s{acc}",
                        group="training" if p.phase == SessionPhase.TRAINING else "testing")

    return on_progress


def _exit_code(stop: SessionAborted) -> int:
    """128 + the signal's number for a signal (130 for Ctrl-C), else 1."""
    if isinstance(stop, SessionInterrupted):
        return 128 + int(getattr(signal.Signals, stop.reason, signal.SIGINT))
    return 1


def ask_operator(result: CalibrationResult, stream=sys.stderr, read=input) -> bool:
    """Show the calibration table on the terminal; the operator accepts or re-runs training."""
    stream.write("\ncalibration (10-fold CV per delay):\n  delay   AUC     C     E\n")
    for d, a, c, e in zip(result.delays, result.auc_per_delay, result.c_per_delay,
                          result.e_per_delay, strict=True):
        mark = "  <- best" if d == result.best_delay else ""
        stream.write(f"  {d:4.1f}  {a:5.2f} {c:5.2f} {e:5.2f}{mark}\n")
    while True:
        answer = read("accept this decoder [a] or re-run the training [r]? ").strip().lower()
        if answer in ("a", "accept", ""):
            return True
        if answer in ("r", "rerun", "re-run"):
            return False


class StopOnSignal:
    """SIGINT and SIGTERM stop the session cleanly: it ends before its next step, with the
    recording left open for ``--resume``. A second signal, or one at the calibration
    prompt, interrupts at once (KeyboardInterrupt)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.control: SessionControl | None = None
        self.received: signal.Signals | None = None
        self._prompting = False
        self._previous: dict[int, Any] = {}

    def hook(self, control: SessionControl) -> None:
        self.control = control

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        first = self.received is None
        self.received = signal.Signals(signum)
        if not first or self.control is None or self._prompting:
            raise KeyboardInterrupt
        self.control.request_stop(self.received.name)

    def review(self, ask: Callable[[CalibrationResult], bool]
               ) -> Callable[[CalibrationResult], bool]:
        """``ask`` at the terminal; its end of input or a signal stops the session (resumable)."""

        def asking(result: CalibrationResult) -> bool:
            self._prompting = True
            try:
                return ask(result)
            except EOFError:
                raise SessionAborted("no answer at the calibration review (end of input)") from None
            except KeyboardInterrupt:
                raise SessionInterrupted((self.received or signal.SIGINT).name) from None
            finally:
                self._prompting = False

        return asking

    def __enter__(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _gui(args: argparse.Namespace) -> SessionObserver | None:
    """``--ui``: the GUI watches the session."""
    if not args.ui:
        return None
    from errloop.ui.session_gui import SessionGui

    return SessionGui()


def _run(args: argparse.Namespace) -> int:
    if (args.config is None) == (args.resume is None):
        raise CliError("give either a CONFIG or --resume RUN_DIR", code=2)
    reporter = Progress.for_args("run", args)
    on_progress = session_progress(reporter)
    realtime = args.realtime or args.ui
    try:
        with StopOnSignal() as stop:
            review = stop.review(ask_operator)
            try:
                if args.resume is not None:
                    run_dir = args.resume
                    try:
                        result = resume_session(run_dir, realtime=realtime,
                                                on_progress=on_progress,
                                                observer=_gui(args),
                                                review=review, control_hook=stop.hook)
                    except ResumeError as exc:
                        raise CliError(str(exc), code=2) from None
                else:
                    config = load_config(args.config)
                    run_dir = args.output or make_run_dir(config)
                    try:
                        result = run_session(config, realtime=realtime, run_dir=run_dir,
                                             on_progress=on_progress, observer=_gui(args),
                                             review=review, control_hook=stop.hook)
                    except (MontageMismatchError, ModelFileError) as exc:  # calibration.model
                        raise CliError(f"calibration.model: {exc}", code=2) from None
            except SessionAborted as exc:
                raise CliError(f"{exc}; continue it with: errloop run --resume {run_dir}",
                               code=_exit_code(exc)) from None
    finally:
        reporter.close()
    s = result.summary
    cal, acc = s["calibration"], s["decoder_accuracy"]
    line = f"training: {s['training_trials']} trials ({s['training_errors']} errors)"
    if cal is not None:
        line += f"; calibration: delay {cal['delay']:.1f} s, AUC {cal['auc']:.2f}"
    line += f"; testing: {s['testing_trials']} trials"
    if acc is not None:
        line += f", decoder accuracy {acc:.2f}"
    print(line)
    print(f"{s['eeg_samples']} EEG samples, {s['session_seconds']:.0f} s of session time")
    print(f"recording: {result.run_dir / 'session.xdf'}")
    if args.report:
        from errloop.protocol.report import write_report

        print(f"report: {write_report([result.run_dir], result.run_dir / 'report')}")
    print(f"results: {result.run_dir}")
    return 0
