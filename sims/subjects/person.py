"""Simulated person: watches the task through events and produces brain responses.

The person learns of each move from :class:`MoveCommanded` (from, to, their own target),
judges it against that target, and when the first stimulus of the trial reaches them
(the cursor jump or the vibration, whichever comes first) the EEG source gets a response
time-locked to that perception: an ErrP when the move is judged wrong and attended, the
smaller evoked response otherwise. Each perception is published as
:class:`StimulusPerceived`, so an oracle decoder can use the judgement directly.

Options (:class:`PersonModel`):

* ``accuracy=None`` - "as the EEG allows": the judgement is the truth; what a decoder
  gets out of it depends on the synthetic EEG (preset difficulty, lapses).
* ``accuracy=p`` - a fixed detection accuracy (the simulation study's 1.0 / 0.8 / 0.6):
  the judgement is flipped with probability ``1 - p`` on every move, independently;
  lapses are then off unless set explicitly.
* The paper's drop from training to testing AUC (0.73 -> 0.60 V, 0.69 -> 0.59 VT), which
  the paper puts down to the transfer from the 1-D training line to the 2-D diamond (and the
  training context lost), has two causes here, both from the first move outside
  ``steady_phases`` (training) on:

  - the task change (``task_change``, default :data:`TESTING_TASK_CHANGE`): the ErrP comes
    40 ms later, at 0.9 of its amplitude and centred 0.1 head-map units further back
    (``eeg.TaskChange``), then drifts by -30 % amplitude and +0.1 s latency per hour. It
    carries 80-85 % of the static decoder's drop (8 subjects x 3 seeds: training AUC
    0.732 / 0.691 V / VT, the frozen decoder's on the attended testing moves,
    ``attended_auc``, 0.621 / 0.594);
  - attention lapses (no ErrP on an error): ``lapse_start`` (default: the preset's rate,
    which the presets were calibrated with) in training, then linear to ``lapse_end``
    (0.3) over ``drift_s`` (900 s): 15-20 % of the drop (online AUC 0.591 / 0.577),
    which no decoder can recover.

  The static decoder then meets the paper's testing AUCs (``python -m benchmarks
  fidelity``); what an adaptive decoder gains (``errloop replicate --adaptations``) is
  conditional on this model. ``steady_phases=()`` changes from the first move;
  ``lapse_end=None`` keeps the lapse rate constant, ``task_change=None`` the ErrP.
* ``seed=None`` (default): the person's draws (lapses, flipped judgements) come from the
  session's seed (:func:`errloop.sims.devices.amplifier.session_seed`), as the synthetic EEG's do,
  on a stream of their own (``[seed, 11]``): every session gets its own lapses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from errloop.core.learning.grids import manhattan
from errloop.core.runtime.events import (
    CursorShown,
    EventBus,
    MoveCommanded,
    StimulusPerceived,
    VibrationStarted,
)
from errloop.sims.devices.amplifier import SimAmplifier, session_seed
from errloop.sims.subjects.eeg import TaskChange

__all__ = ["TESTING_TASK_CHANGE", "PersonModel", "SimulatedPerson"]


#: The 1-D -> 2-D change of the person's ErrP at the first testing move (the module
#: docstring says which share of the drop it carries). Assumed rates: a harder, 2-D judgement
#: delays and weakens the ErrP a little and moves it towards the centro-parietal positivity.
TESTING_TASK_CHANGE = TaskChange(latency_shift_s=0.04, amplitude_factor=0.9,
                                 topography_shift=(0.0, -0.10), amplitude_drift_per_h=-0.3,
                                 latency_drift_s_per_h=0.1)


@dataclass(frozen=True)
class PersonModel:
    accuracy: float | None = None  # None: as the EEG allows
    lapse_start: float | None = None  # None: the EEG preset's lapse rate (0 with accuracy)
    lapse_end: float | None = 0.3  # None: no drift
    drift_s: float = 900.0  # session time over which the lapse rate drifts
    steady_phases: tuple[str, ...] = ("training",)  # no drift during these phases
    #: how the ErrP changes at the first move outside ``steady_phases`` (None: it does not)
    task_change: TaskChange | None = TESTING_TASK_CHANGE
    perception_delay_s: float = 0.0  # from the stimulus to the brain's time zero
    seed: int | None = None  # None: the session's seed

    def __post_init__(self) -> None:
        if self.accuracy is not None and not 0.0 <= self.accuracy <= 1.0:
            raise ValueError(f"accuracy must be within 0-1 or None, got {self.accuracy}")
        for name in ("lapse_start", "lapse_end"):
            value = getattr(self, name)
            if value is not None and not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be within 0-1 or None, got {value}")
        if self.drift_s <= 0 or self.perception_delay_s < 0:
            raise ValueError("need drift_s > 0 and perception_delay_s >= 0")


class SimulatedPerson:
    def __init__(
        self, bus: EventBus, amplifier: SimAmplifier, model: PersonModel | None = None
    ) -> None:
        self.bus = bus
        self.amplifier = amplifier
        self.model = model or PersonModel()
        m = self.model
        if m.accuracy is not None and m.lapse_start is None:
            self._lapse0 = self._lapse1 = 0.0  # a fixed accuracy already says it all
        else:
            preset_rate = amplifier.generator.response.lapse_rate
            self._lapse0 = preset_rate if m.lapse_start is None else m.lapse_start
            self._lapse1 = self._lapse0 if m.lapse_end is None else m.lapse_end
        seed = session_seed(amplifier.context) if m.seed is None else m.seed
        self._rng = np.random.default_rng([seed, 11])
        self._t_first: float | None = None
        self._pending: dict[int, MoveCommanded] = {}
        self.perceived: list[StimulusPerceived] = []
        self._unsubscribe = [
            bus.subscribe(MoveCommanded, self._on_move),
            bus.subscribe(CursorShown, self._on_stimulus),
            bus.subscribe(VibrationStarted, self._on_stimulus),
        ]

    def lapse_rate(self, t: float) -> float:
        """The attention-lapse probability at session time ``t``."""
        if self._t_first is None:
            return self._lapse0
        progress = min(1.0, max(0.0, (t - self._t_first) / self.model.drift_s))
        return self._lapse0 + (self._lapse1 - self._lapse0) * progress

    def _on_move(self, event: MoveCommanded) -> None:
        self._pending[event.trial] = event

    def _on_stimulus(self, event: CursorShown | VibrationStarted) -> None:
        move = self._pending.pop(event.trial, None)
        if move is None:  # not a trial, or this trial was already perceived
            return
        t = event.t + self.model.perception_delay_s
        if self._t_first is None and move.phase not in self.model.steady_phases:
            self._t_first = t  # the drift starts here, and the new task's ErrP
            if self.model.task_change is not None:
                self.amplifier.change_task(t, self.model.task_change)
        is_error = manhattan(move.to_cell, move.target) > manhattan(move.from_cell, move.target)
        flip, lapse = self._rng.random(2)
        judged = is_error
        if self.model.accuracy is not None and flip >= self.model.accuracy:
            judged = not is_error
        attended = not (judged and lapse < self.lapse_rate(t))
        self.amplifier.add_response(t, judged, attended)
        perceived = StimulusPerceived(t=t, trial=event.trial, is_error=is_error,
                                      judged_error=judged, attended=attended)
        self.perceived.append(perceived)
        self.bus.publish(perceived)

    def close(self) -> None:
        for unsubscribe in self._unsubscribe:
            unsubscribe()
