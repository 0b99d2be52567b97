"""Testing phase (paper §2, §4-5): online learning on the diamond from decoded ErrPs.

Trials 1..route_trials: route learning, the learner is told the true target; targets
alternate by iteration until each got its share of steps. The rest: target learning, the
person's target is drawn at random per iteration and the learner must infer it. Every step:
command -> cursor/vibration -> robot moves -> EEG window -> decision -> learner update.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from errloop.core.decoding.model import ErrPModel
from errloop.core.decoding.online_decoder import OnlineDecoder
from errloop.core.learning.grids import Cell, diamond_grid
from errloop.core.learning.route_learning import RouteLearner
from errloop.core.learning.target_learning import TargetLearner
from errloop.core.runtime.config import LearningConfig, TestingConfig
from errloop.core.runtime.events import ErrPDecision, ErrPWindowLost, IterationEnded, PhaseChanged
from errloop.core.runtime.phases import Machine, SessionPhase
from errloop.protocol.machine import StateMachine, Transition
from errloop.protocol.steps import StepContext, execute_move, return_to_start

__all__ = ["TESTING_TRANSITIONS", "TestingProtocol", "TestingState", "TestingStep"]

PHASE = Machine.TESTING
#: Testing mode -> the session phase it is.
LEARNING_PHASES = {"route": SessionPhase.ROUTE_LEARNING, "target": SessionPhase.TARGET_LEARNING}

TESTING_TRANSITIONS = (
    Transition("idle", "start", "ready", "route learning begins (or resume)"),
    Transition("ready", "command", "moving", "cursor (and VT vibration) at command time"),
    Transition("moving", "arrived", "listening", "robot reached the commanded cell"),
    Transition("listening", "window_complete", "deciding", "EEG up to command + delay + window"),
    Transition("listening", "window_missing", "learning",
               "ErrPWindowLost (or no EEG in time): no decision, the learner gets None"),
    Transition("deciding", "decision", "learning", "the online decoder's ErrPDecision"),
    Transition("learning", "updated", "waiting", "learner updated (Eq. 2 every step)"),
    Transition("waiting", "interval_elapsed", "ready", "2.5 s after the command: next step"),
    Transition("waiting", "target_reached", "returning", "iteration over: back to the start"),
    Transition("returning", "at_start", "ready", "at the start (not a trial)"),
    Transition("waiting", "trials_done", "done", "all testing trials made"),
    Transition("ready", "return", "returning", "resumed just before a return move"),
    Transition("ready", "trials_done", "done", "resumed with every trial made"),
)


@dataclass(frozen=True)
class TestingStep:
    trial: int
    mode: str  # "route" | "target"
    from_cell: Cell
    to_cell: Cell
    target: Cell  # the person's target
    is_error: bool  # true label from the task logic
    decision: bool | None  # decoded ErrP (None: window missing)
    guess_correct: bool | None  # target learning: the guess after the update is the target
    t: float


@dataclass
class TestingState:
    trials_done: int = 0
    iteration: int = 0
    steps: int = 0  # trials of the current iteration
    correct_guesses: int = 0  # target learning: steps with the right guess
    windows_lost: int = 0  # steps without a decision (ErrPWindowLost or no EEG in time)
    route_steps: list[int] = field(default_factory=lambda: [0, 0])  # per target
    last_route_target: int = 1  # so the first iteration goes to target 0
    cell: Cell = (0, 0)
    target: int | None = None  # index of the person's target; None: a new iteration
    next_t: float = 0.0
    returning: bool = False

    def mode(self, config: TestingConfig) -> str:
        return "route" if self.trials_done < config.route_trials else "target"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TestingState:
        d = dict(data)
        d["cell"] = tuple(d["cell"])
        return cls(**d)


class TestingProtocol:
    """Runs (or continues) the testing phase with the calibrated decoder."""

    #: Seconds of session time to wait for late EEG before a decision is declared missing.
    EEG_GRACE_S = 2.0

    def __init__(
        self,
        config: TestingConfig,
        learning: LearningConfig,
        ctx: StepContext,
        model: ErrPModel,
        rng: np.random.Generator,
        learner_rng: np.random.Generator,
        state: TestingState | None = None,
        on_step: Callable[[TestingStep, TestingProtocol], None] | None = None,
        adaptive: OnlineDecoder | None = None,
    ) -> None:
        self.config, self.ctx, self.model = config, ctx, model
        #: the online decoder when it adapts: told each move's label after its decision
        self.adaptive = adaptive if adaptive is not None and adaptive.adaptation else None
        self.rng, self.on_step = rng, on_step
        # the online decoder answers every testing move with a decision or a lost window
        self._outcomes: dict[int, ErrPDecision | ErrPWindowLost] = {}
        self._outcome = ctx.clock.new_event()
        self._unsubscribe = [ctx.bus.subscribe(ErrPDecision, self._on_outcome),
                             ctx.bus.subscribe(ErrPWindowLost, self._on_outcome)]
        self.grid = diamond_grid(config.grid_radius)
        self.targets: tuple[Cell, Cell] = self.grid.targets(config.targets)
        self.route = RouteLearner(self.grid, self.targets, learning, learner_rng)
        self.target_learner = TargetLearner(self.route)
        self.state = state or TestingState(next_t=ctx.clock.now())
        self.machine = StateMachine(Machine.TESTING, TESTING_TRANSITIONS, "idle", ctx.clock,
                                    ctx.bus)
        self.steps: list[TestingStep] = []

    # -- snapshots ------------------------------------------------------------------------

    def snapshot(self, full: bool = False) -> dict[str, Any]:
        """Protocol state, both learners (the route maps inside the target learner's state),
        the protocol's random state, the last step and an adaptive decoder's state: compact
        (the update since the previous snapshot, see
        :meth:`~errloop.core.decoding.adaptation.FeatureAdaptation.compact_state`) or ``full``."""
        last = asdict(self.steps[-1]) if self.steps else None
        decoder = None
        if self.adaptive is not None:
            adaptation = self.adaptive.adaptation
            decoder = adaptation.state_dict() if full else adaptation.compact_state()
        return {"state": self.state.to_dict(), "learner": self.target_learner.state_dict(),
                "rng": self.rng.bit_generator.state, "last_step": last, "decoder": decoder}

    def restore(self, snap: dict[str, Any], history: Sequence[dict[str, Any]] = ()) -> None:
        """Continue from ``snap``; an adaptive decoder from its full state, or by replaying
        ``history``, the decoder states of every testing snapshot up to ``snap`` in order."""
        self.state = TestingState.from_dict(snap["state"])
        self.target_learner.load_state_dict(snap["learner"])
        self.rng.bit_generator.state = snap["rng"]
        if self.adaptive is not None:
            state = snap.get("decoder")
            if state is None:
                raise ValueError("the snapshot holds no adaptive decoder state to resume")
            if "arrays" in state:  # a full state (recordings before compact snapshots)
                self.adaptive.adaptation.load_state_dict(state)
            else:
                self.adaptive.adaptation.replay(history)

    # -- the phase ------------------------------------------------------------------------

    def _route_share(self) -> int:
        return -(-self.config.route_trials // 2)

    def _new_iteration(self) -> None:
        st = self.state
        st.iteration += 1
        st.steps = st.correct_guesses = 0
        st.cell = self.grid.start
        if st.mode(self.config) == "route":
            k = 1 - st.last_route_target
            if st.route_steps[k] >= self._route_share():
                k = 1 - k
            st.target = st.last_route_target = k
        else:
            st.target = int(self.rng.integers(2))
            self.target_learner.start_iteration()

    def run(self) -> list[TestingStep]:
        st, clock = self.state, self.ctx.clock
        timeout = self.config.inter_move_s + 5.0
        self.machine.fire("start")
        self._announce(None)
        while st.trials_done < self.config.trials:
            clock.sleep_until(st.next_t)
            if st.returning:
                return_to_start(self.ctx, self.machine, st, self.grid.start,
                                self.config.inter_move_s, timeout)
            elif self.machine.state == "waiting":
                self.machine.fire("interval_elapsed")
            previous_mode = st.mode(self.config)
            if st.target is None:
                self._new_iteration()
            self._step(timeout)
            if st.mode(self.config) != previous_mode:
                self._announce(previous_mode)
        clock.sleep_until(st.next_t)
        self.machine.fire("trials_done")
        return self.steps

    def _announce(self, previous: str | None) -> None:
        mode = self.state.mode(self.config)
        if self.state.trials_done < self.config.trials:
            self.ctx.bus.publish(PhaseChanged(
                t=self.ctx.clock.now(), phase=LEARNING_PHASES[mode],
                previous=LEARNING_PHASES[previous] if previous else None))

    def _step(self, timeout: float) -> None:
        st, clock = self.state, self.ctx.clock
        mode = st.mode(self.config)
        assert st.target is not None
        target_cell = self.targets[st.target]
        cell = st.cell
        nxt = (self.route.choose(cell, target_cell) if mode == "route"
               else self.target_learner.choose(cell))
        trial = st.trials_done + 1
        self.machine.fire("command")
        t = execute_move(self.ctx, PHASE, trial, st.iteration, self.grid, cell, nxt,
                         target_cell, timeout)
        self.machine.fire("arrived")
        decision = self._decide(trial, t)  # None: the window was lost, no decision
        is_error = self.grid.is_error(cell, nxt, target_cell)
        if self.adaptive is not None:  # after the decision: the label never decides its move
            self.adaptive.learn(trial, is_error if mode == "route" else None)
        guess_correct: bool | None = None
        st.windows_lost += int(decision is None)
        if mode == "route":
            self.route.update(cell, nxt, target_cell, decision)
            st.route_steps[st.target] += 1
        else:
            guess = self.targets.index(self.target_learner.guess)
            self.target_learner.update(cell, nxt, decision, at_target=nxt == target_cell)
            if self.target_learner.g is not None:
                guess = self.target_learner.g
            guess_correct = guess == st.target
            st.correct_guesses += int(guess_correct)
        self.machine.fire("updated")
        record = TestingStep(trial, mode, cell, nxt, target_cell, is_error, decision, guess_correct,
                             t)
        self.steps.append(record)
        st.trials_done, st.cell, st.steps = trial, nxt, st.steps + 1
        st.next_t = t + self.config.inter_move_s
        switching = st.trials_done == self.config.route_trials
        if nxt == target_cell or switching:
            self.ctx.bus.publish(IterationEnded(t=clock.now(), phase=LEARNING_PHASES[mode],
                                                iteration=st.iteration, steps=st.steps,
                                                target=target_cell))
            st.target = None
            st.returning = st.trials_done < self.config.trials and nxt != self.grid.start
        if self.on_step is not None:
            self.on_step(record, self)

    def _on_outcome(self, event: ErrPDecision | ErrPWindowLost) -> None:
        self._outcomes[event.trial] = event
        self._outcome.set()

    def _decide(self, trial: int, t: float) -> bool | None:
        """Wait for the decoder's answer on this move's window (None when it was lost)."""
        clock, model = self.ctx.clock, self.model
        last_sample_t = t + (model.start_sample + model.window_samples - 1) / model.sampling_rate
        clock.sleep_until(last_sample_t)
        give_up = last_sample_t + self.EEG_GRACE_S
        while trial not in self._outcomes and clock.now() < give_up:
            self._outcome.clear()
            clock.wait(self._outcome, give_up - clock.now())
        outcome = self._outcomes.pop(trial, None)
        # a session stopped meanwhile (the EEG failed, a signal) leaves this trial undone
        # rather than learn from a window that never came
        self.ctx.control.check_aborted()
        if not isinstance(outcome, ErrPDecision):
            self.machine.fire("window_missing")
            return None
        self.machine.fire("window_complete")
        self.machine.fire("decision")
        return outcome.is_error

    def close(self) -> None:
        for unsubscribe in self._unsubscribe:
            unsubscribe()
