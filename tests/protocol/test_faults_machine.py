"""The fault monitor by itself: conditions in, safe state and pause/resume/abort out.

The monitor pauses at once on the publishing task and does the rest on its own ``faults``
task, so each test runs as a participant of the rig's virtual clock and gives that task its
turn after every report."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.core.runtime.config import FaultsConfig
from errloop.core.runtime.errors import DeviceError
from errloop.core.runtime.events import Condition, DeviceCondition
from errloop.core.runtime.phases import ControlState
from errloop.protocol.faults import FaultMonitor
from tests.protocol.machine_fakes import Rig

DEVICES = ("arm", "amp")


@contextmanager
def _watching(**config) -> Iterator[tuple[Rig, FaultMonitor]]:
    """A fresh rig and its fault monitor (closed afterwards)."""
    rig = Rig.build()
    with rig.clock.participant():
        monitor = FaultMonitor(FaultsConfig(**config), rig.ctx)
        try:
            yield rig, monitor
        finally:
            monitor.close()


#: Virtual time a report is given to be handled (the faults task's turn).
_HANDLED_S = 1e-3


def _report(rig: Rig, device: str, condition: Condition, detail: str = "") -> None:
    rig.bus.publish(DeviceCondition(t=rig.clock.now(), device=device, condition=condition,
                                    detail=detail))
    rig.clock.sleep(_HANDLED_S)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(DEVICES), st.sampled_from(list(Condition))),
                max_size=25))
def test_paused_exactly_while_a_device_is_faulted(reports):
    with _watching() as (rig, monitor):
        faulted: dict[str, Condition] = {}
        for device, condition in reports:
            _report(rig, device, condition)
            if condition is Condition.OK:
                faulted.pop(device, None)
            else:
                faulted[device] = condition
            assert monitor.faulted == faulted
            assert (rig.control.state is ControlState.RUNNING) == (not faulted)
        stops = sum(c is not Condition.OK for _, c in reports)
        assert rig.arm.stops == stops  # every fault puts the arm in its safe state


def test_a_fault_pauses_with_its_reason_and_recovery_resumes():
    with _watching() as (rig, monitor):
        _report(rig, "amp", Condition.STREAM_LOST, "no samples for 1 s")
        assert rig.control.state is ControlState.PAUSED
        assert rig.control.reason == "amp: stream_lost (no samples for 1 s)"
        _report(rig, "arm", Condition.OK)  # a device that was never faulted changes nothing
        assert rig.control.state is ControlState.PAUSED
        _report(rig, "amp", Condition.OK)
        assert rig.control.state is ControlState.RUNNING and monitor.faulted == {}


def test_operator_recovery_waits_for_the_operator():
    with _watching(recovery="operator") as (rig, monitor):
        _report(rig, "arm", Condition.PROTECTIVE_STOP)
        _report(rig, "arm", Condition.OK)
        assert rig.control.state is ControlState.PAUSED and monitor.faulted == {}


def test_the_abort_policy_aborts_on_the_first_fault():
    with _watching(policy="abort") as (rig, monitor):
        _report(rig, "arm", Condition.LINK_LOST, "no datagram for 0.5 s")
        assert rig.control.state is ControlState.ABORTED
        assert "arm: link_lost" in rig.control.reason and rig.arm.stops == 1


def test_a_fault_longer_than_the_pause_limit_aborts():
    with _watching(max_pause_s=30.0) as (rig, monitor):
        _report(rig, "amp", Condition.STREAM_LOST)
        rig.clock.sleep(29.0)
        assert rig.control.state is ControlState.PAUSED
        rig.clock.sleep(2.0)
        assert rig.control.state is ControlState.ABORTED
        assert rig.control.reason == "amp still faulted (stream_lost) after 30.0 s"


def test_a_recovered_fault_does_not_abort_later():
    with _watching(max_pause_s=30.0) as (rig, monitor):
        _report(rig, "amp", Condition.STREAM_LOST)
        rig.clock.sleep(10.0)
        _report(rig, "amp", Condition.OK)
        rig.clock.sleep(60.0)
        assert rig.control.state is ControlState.RUNNING


def test_a_failing_safe_state_is_logged_and_the_session_stays_paused(caplog):
    # the link to the arm is down: its own side stops it (the robot server's watchdog); the
    # session waits, paused, until the arm reports back
    with _watching() as (rig, monitor):

        def refuse() -> None:
            raise DeviceError("arm: stop refused")

        rig.arm.stop = refuse  # type: ignore[method-assign]
        with caplog.at_level("WARNING", logger="errloop.faults"):
            _report(rig, "arm", Condition.FEEDBACK_LOST)
        assert "stop refused" in caplog.text
        assert rig.control.state is ControlState.PAUSED
        assert monitor.faulted == {"arm": Condition.FEEDBACK_LOST}
        _report(rig, "arm", Condition.OK)
        assert rig.control.state is ControlState.RUNNING


class _LostCuffs:
    """Cuffs whose link is down (unplugged): every command refused, nothing sent."""

    name, is_open = "cuffs", True

    def stop_all(self) -> None:
        raise DeviceError("cuffs: link to the controller lost, nothing sent")


def test_a_fault_while_the_cuffs_are_unplugged_pauses_and_recovers(caplog):
    """The arm faults while the cuffs' link is down: their controller stops its own motors
    at its link timeout, so the safe state logs the refused stop and goes on; the faults
    task lives on (it used to die with the cuffs' error, and the session with it)."""
    with _watching() as (rig, monitor):
        rig.ctx.devices.vibrotactile = _LostCuffs()  # type: ignore[assignment]
        with caplog.at_level("WARNING", logger="errloop.faults"):
            _report(rig, "arm", Condition.LINK_LOST, "the robot server's watchdog stopped")
        assert "nothing sent" in caplog.text and rig.arm.stops == 1
        assert rig.control.state is ControlState.PAUSED
        _report(rig, "arm", Condition.OK)
        assert rig.control.state is ControlState.RUNNING
        _report(rig, "amp", Condition.STREAM_LOST)  # the task still handles what comes
        assert rig.control.state is ControlState.PAUSED
