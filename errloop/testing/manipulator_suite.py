"""Manipulator checks: moves stamped on the session clock, protective stop and re-arm, link loss."""

from __future__ import annotations

import math

import pytest

from errloop.core.runtime.events import ArrivalEvent, Condition, DeviceCondition, MovementOnset
from errloop.devices.base import DeviceError, Manipulator, SafetyState
from errloop.testing.bench import Bench
from errloop.testing.device_suite import DeviceSuite

__all__ = ["ManipulatorSuite"]

#: A wait for arrival tried where no arrival can come.
SHORT_WAIT_S = 0.3


class ManipulatorSuite(DeviceSuite):
    kind = "manipulator"

    def use(self, bench: Bench) -> None:
        bench.device.move_to_cell(bench.rig.cells[0])

    @staticmethod
    def move(bench: Bench, cell: tuple[int, int], trial: int) -> None:
        """Move to ``cell`` and wait, within the rig's bound, until it arrived."""
        arm: Manipulator = bench.device  # type: ignore[assignment]
        arm.move_to_cell(cell, trial)
        with bench.timed(bench.rig.move_timeout_s, f"the move to {cell}"):
            assert arm.wait_until_arrived(bench.rig.move_timeout_s), f"{cell} not reached"

    def test_moves_publish_onset_and_arrival_on_the_session_clock(self, errloop_bench):
        bench = self.opened(errloop_bench)
        arm, tol = bench.device, bench.rig.clock_tolerance_s
        for trial, cell in enumerate(bench.rig.cells, start=1):
            mark, sent = bench.mark(), bench.clock.now()
            self.move(bench, cell, trial)
            onset = bench.wait_for(MovementOnset, lambda e, k=trial: e.trial == k, since=mark)
            arrival = bench.wait_for(ArrivalEvent, lambda e, k=trial: e.trial == k, since=mark)
            assert onset.cell == arrival.cell == cell
            assert sent - tol <= onset.t < arrival.t <= bench.clock.now() + tol, (
                f"sent {sent:.4f}, onset {onset.t:.4f}, arrival {arrival.t:.4f}")
            state = arm.state()
            assert state.cell == cell and not state.moving
            assert state.safety is SafetyState.NORMAL
            bench.assert_near_now(state.t, "state().t")
            assert len(state.tool_position) == 3 and all(map(math.isfinite, state.tool_position))
        assert len(bench.events(MovementOnset)) == len(bench.events(ArrivalEvent))

    def test_wait_until_arrived_after_arrival_returns_at_once(self, errloop_bench):
        bench = self.opened(errloop_bench)
        self.move(bench, bench.rig.cells[0], 1)
        with bench.timed(0.0, "wait_until_arrived once arrived"):
            assert bench.device.wait_until_arrived(SHORT_WAIT_S)

    def test_a_cell_off_the_grid_is_refused(self, errloop_bench):
        bench = self.opened(errloop_bench)
        mark = bench.mark()
        with bench.timed(bench.rig.call_timeout_s, "a refused move"), \
                pytest.raises(DeviceError, match=r"cell|grid|range"):
            bench.device.move_to_cell(bench.rig.off_grid_cell, 1)
        assert not bench.events(MovementOnset, since=mark)

    def test_protective_stop_needs_rearm(self, errloop_bench):
        bench = errloop_bench
        self.need(bench.rig, "protective_stop")
        arm: Manipulator = self.opened(bench).device  # type: ignore[assignment]
        cell, other = bench.rig.cells[0], bench.rig.cells[-1]
        mark = bench.mark()
        arm.move_to_cell(cell, 1)
        bench.rig.protective_stop(arm)
        stopped = bench.wait_for(
            DeviceCondition, lambda e: e.condition is Condition.PROTECTIVE_STOP, since=mark)
        bench.assert_near_now(stopped.t, "the protective_stop condition")
        bench.poll_until(lambda: arm.state().safety is SafetyState.PROTECTIVE_STOP,
                         "state().safety is PROTECTIVE_STOP")
        with bench.timed(SHORT_WAIT_S, "wait_until_arrived after a protective stop"):
            arm.wait_until_arrived(SHORT_WAIT_S)
        assert not bench.events(ArrivalEvent, since=mark), "a stopped move must not arrive"
        with bench.refuses(bench.rig.call_timeout_s, "a move while protective-stopped"):
            arm.move_to_cell(other, 2)
        arm.rearm()
        bench.poll_until(lambda: arm.state().safety is SafetyState.NORMAL,
                         "state().safety is NORMAL after rearm()")
        bench.wait_for_condition(healthy=True, since=bench.after(stopped))
        self.move(bench, other, 3)

    def test_link_loss_and_recovery_are_published(self, errloop_bench):
        bench = errloop_bench
        self.need(bench.rig, "lose", "restore")
        arm: Manipulator = self.opened(bench).device  # type: ignore[assignment]
        lost = self.lose_far_side(bench)
        bench.poll_until(lambda: arm.state().safety is SafetyState.LINK_LOST,
                         "state().safety is LINK_LOST while the link is down")
        with bench.timed(SHORT_WAIT_S, "wait_until_arrived on a lost link"):
            arm.wait_until_arrived(SHORT_WAIT_S)
        with bench.refuses(bench.rig.call_timeout_s, "a move on a lost link"):
            arm.move_to_cell(bench.rig.cells[0], 1)
        self.restore_far_side(bench, lost)
        bench.poll_until(lambda: arm.state().safety is SafetyState.NORMAL,
                         "state().safety is NORMAL after the link came back")
        self.move(bench, bench.rig.cells[0], 1)
