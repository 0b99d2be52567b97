"""A second process for the calibration, started early so that it is ready when needed.

The calibration's cross-validation (the paper's: 11 delays x 10 folds of a linear SVM) is
the one long computation of a session, while the rest of a session keeps one core busy.
A process started with the session imports the decoding stack while the training runs;
the calibration then scores every other delay there
(:func:`~errloop.core.decoding.calibration.calibrate`'s ``executor``), to the same digits,
in about half the time.
"""

from __future__ import annotations

import logging
import os
import signal
from concurrent.futures import Executor
from types import TracebackType

from joblib.externals.loky import ProcessPoolExecutor

__all__ = ["IDLE_EXIT_S", "MIN_TRIALS", "CalibrationWorker", "worth_a_worker"]

log = logging.getLogger(__name__)

#: Training trials from which a session starts a calibration worker: below, the whole
#: cross-validation takes less than the worker's start.
MIN_TRIALS = 200


#: An idle worker exits after this long: one whose session was killed (``kill -9``) is gone
#: within this and loky's 30 s wait for its parent. A worker that timed out before the
#: calibration (a session on the wall clock trains for many minutes) is started again by
#: it, which then takes about as long as on its own.
IDLE_EXIT_S = 120.0


def worth_a_worker(trials: int, cpus: int | None = None) -> bool:
    """Whether a calibration of ``trials`` training trials gains from a second process."""
    cpus = os.cpu_count() if cpus is None else cpus
    return trials >= MIN_TRIALS and (cpus or 1) > 1


def _quiet_worker() -> None:
    # Ctrl-C is the session's to handle: it shuts the pool down
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _warm_up() -> int:
    import errloop.core.decoding.calibration  # noqa: F401 - the imports are the warm-up

    return os.getpid()


class CalibrationWorker:
    """One process, warming up at once: loky's (joblib's), which starts a fresh interpreter
    (never a fork: the session has threads) and, unlike multiprocessing's spawn, does not
    run the caller's script again in it (a script without a ``__main__`` guard works)."""

    def __init__(self) -> None:
        self._pool = ProcessPoolExecutor(max_workers=1, timeout=IDLE_EXIT_S,
                                         initializer=_quiet_worker)
        self._pool.submit(_warm_up)

    @classmethod
    def start(cls) -> CalibrationWorker | None:
        """A worker, or None (logged) if no process can be started: the calibration then
        runs in the session's process alone, as it would without one."""
        try:
            return cls()
        except Exception as exc:  # e.g. no process left to the user (EAGAIN)
            log.warning("no calibration worker (%r): the calibration runs in one process", exc)
            return None

    @property
    def executor(self) -> Executor:
        return self._pool

    def close(self) -> None:
        """Stop the process (without waiting for it: a task it still runs is dropped)."""
        self._pool.shutdown(wait=False, kill_workers=True)

    def __enter__(self) -> CalibrationWorker:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
