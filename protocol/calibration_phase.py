"""The calibration phase, between training and testing: the decoder trained on the training
moves' epochs (spec §3), the review that accepts it or asks for a re-run of the training,
and what it leaves in the run folder (``calibration.json`` always, the model when accepted;
both written atomically, so a stop never leaves half a file).
"""

from __future__ import annotations

import numpy as np

from errloop.core.decoding.calibration import CalibrationResult
from errloop.core.decoding.model_io import save_model
from errloop.core.recording.session_recording import write_json_atomic
from errloop.core.runtime.events import CalibrationFinished, PhaseChanged
from errloop.core.runtime.phases import SessionPhase
from errloop.protocol.acquisition import ACQUISITION_PERIOD_S
from errloop.protocol.errp import calibrate_session
from errloop.protocol.machine import Transition
from errloop.protocol.run_state import RunState

__all__ = ["CALIBRATION_NAME", "CALIBRATION_TRANSITIONS", "MAX_AUTO_RERUNS", "MODEL_NAME",
           "count_rerun", "run_calibration"]

#: The accepted model in the run folder (the testing phase and a resume load it).
MODEL_NAME = "decoder.npz"
#: Every calibration's table, best delay and review outcome in the run folder.
CALIBRATION_NAME = "calibration.json"
#: Calibration re-runs of the training phase allowed in ``review = "auto"``.
MAX_AUTO_RERUNS = 1

#: The phase as :func:`run_calibration` and the session runner drive it (docs/protocol.md).
CALIBRATION_TRANSITIONS = (
    Transition("training_done", "last_epoch_complete", "calibrating", "EEG up to the last window"),
    Transition("calibrating", "cv_done", "review", "per-delay AUC table, best delay"),
    Transition("review", "accept", "accepted", "model saved; testing starts"),
    Transition("review", "rerun", "training", "operator (or min_auc) asks for new training data"),
)


def run_calibration(s: RunState) -> CalibrationResult | None:
    """Train the decoder on the training moves; None when the review asks for a re-run."""
    c = s.config.calibration
    s.bus.publish(PhaseChanged(t=s.clock.now(), phase=SessionPhase.CALIBRATION,
                               previous=SessionPhase.TRAINING))
    # the last epoch must be complete before calibrating
    s.clock.sleep(c.window_s + max(c.delays_s) + 2 * ACQUISITION_PERIOD_S)
    onsets = np.array([t for t, _ in s.training_moves])
    labels = np.array([e for _, e in s.training_moves])
    if labels.all() or not labels.any():
        raise RuntimeError("calibration needs both error and correct training moves")
    worker = s.calibration_worker
    result = calibrate_session(s.signal, onsets, labels, c.delays_s, c.window_s, c.folds,
                               c.decoder, s.devices.amplifier.channel_names,
                               s.config.session.seed,
                               executor=worker.executor if worker is not None else None)
    best = {"delay": result.best_delay, "auc": result.auc, "c": result.c, "e": result.e}
    accepted = s.review(result) if s.review is not None else best["auc"] >= c.min_auc
    s.bus.publish(CalibrationFinished(t=s.clock.now(), delay=best["delay"], auc=best["auc"],
                                      c=best["c"], e=best["e"], accepted=accepted))
    table = [{"delay": float(d), "auc": float(a), "c": float(cc), "e": float(e)}
             for d, a, cc, e in zip(result.delays, result.auc_per_delay, result.c_per_delay,
                                    result.e_per_delay, strict=True)]
    write_json_atomic(s.run_dir / CALIBRATION_NAME,
                      {"table": table, "best": best, "n_trials": result.n_trials,
                       "n_errors": result.n_errors, "accepted": accepted,
                       "calibration": result.to_dict()})
    if not accepted:
        return None
    save_model(result.model, s.run_dir / MODEL_NAME)
    return result


def count_rerun(s: RunState) -> None:
    """A rejected calibration: the training runs again from its start. The operator may
    reject as often as they like; the automatic review allows :data:`MAX_AUTO_RERUNS`."""
    s.reruns += 1
    if s.review is None and s.reruns > MAX_AUTO_RERUNS:
        raise RuntimeError("calibration rejected after a re-run of training")
    s.training_moves.clear()
