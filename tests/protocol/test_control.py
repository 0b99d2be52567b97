import pytest

from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import EventBus, EventLog, PhaseChanged
from errloop.protocol.control import ControlState, SessionAborted, SessionControl


def test_pause_resume_abort():
    clock, bus = VirtualClock(), EventBus()
    log = EventLog(bus)
    control = SessionControl(clock, bus)
    with clock.participant():
        control.checkpoint()
        control.pause("check electrodes")
        clock.call_at(3.0, control.resume)
        control.checkpoint()
        assert clock.now() >= 3.0 and control.state is ControlState.RUNNING
        control.pause()
        with pytest.raises(TimeoutError, match="still paused"):
            control.checkpoint(max_wait=1.0)
        control.abort("cap off")
        control.resume()  # an abort is final
        with pytest.raises(SessionAborted, match="cap off"):
            control.checkpoint()
    phases = [e.phase for e in log.of_type(PhaseChanged)]
    assert phases == [ControlState.PAUSED, ControlState.RUNNING, ControlState.PAUSED,
                      ControlState.ABORTED]
