"""The lost-cuffs policy: pause the session, or go on visual-only, marked in the events."""

from __future__ import annotations

import pytest
from cuffs_harness import rig

from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.config import ConfigError, FeedbackConfig, parse_config
from errloop.core.runtime.events import EventBus, EventLog, FeedbackModeChanged, PhaseChanged
from errloop.devices.base import DeviceContext
from errloop.protocol.control import ControlState, SessionControl
from errloop.protocol.tactile import TactileFeedback
from errloop.sims.devices.cuffs import SimCuffs

pytestmark = pytest.mark.timeout(60)


def test_config_field():
    assert FeedbackConfig().on_cuffs_lost == "pause"
    config = parse_config('[feedback]\non_cuffs_lost = "visual_only"\n')
    assert config.feedback.on_cuffs_lost == "visual_only"
    with pytest.raises(ConfigError, match="'stop' is not one of 'pause', 'visual_only'"):
        parse_config('[feedback]\non_cuffs_lost = "stop"\n')


@pytest.mark.parametrize("transport", ["serial", "can"])
def test_visual_only_goes_on_and_marks_the_recording(transport, tmp_path):
    with rig(transport, tmp_path) as r:
        feedback = FeedbackConfig(vibration_s=0.05, on_cuffs_lost="visual_only")
        tactile = TactileFeedback(r.cuffs, feedback, r.clock, r.bus)
        assert tactile.on_command("left", trial=1) is not None
        r.emulator.disconnect()
        lost = r.conditions.wait_for("link_lost")
        assert not tactile.tactile
        assert tactile.on_command("right", trial=2) is None  # no exception, no vibration
        r.emulator.reconnect()
        r.conditions.wait_for("ok")
        assert tactile.tactile
        assert tactile.on_command("up", trial=3) is not None
        modes = r.log.of_type(FeedbackModeChanged)
        assert [m.mode for m in modes] == ["visual", "visuotactile"]
        assert modes[0].t >= lost.t
        assert {f.site for f in r.controller.felt} == {"left_wrist", "right_wrist"}
        tactile.close()


def test_pause_policy_pauses_until_the_cuffs_return(tmp_path):
    with rig("serial", tmp_path) as r:
        control = SessionControl(r.clock, r.bus)
        tactile = TactileFeedback(r.cuffs, FeedbackConfig(vibration_s=0.05), r.clock, r.bus,
                                  control)
        r.emulator.disconnect()
        r.conditions.wait_for("link_lost")
        assert control.state is ControlState.PAUSED
        assert r.cuffs.name in control.reason
        r.emulator.reconnect()
        r.conditions.wait_for("ok")
        assert control.state is ControlState.RUNNING
        control.checkpoint(max_wait=0.0)
        assert tactile.on_command("down", trial=1) is not None
        phases = [e.phase for e in r.log.of_type(PhaseChanged)]
        assert phases == [ControlState.PAUSED, ControlState.RUNNING]
        tactile.close()


def test_a_failing_vibration_applies_the_policy_too():
    clock, bus = VirtualClock(), EventBus()
    log = EventLog(bus)
    cuffs = SimCuffs(DeviceContext(clock, bus), stuck=("left_wrist",))
    with clock.participant(), cuffs:
        tactile = TactileFeedback(cuffs, FeedbackConfig(on_cuffs_lost="visual_only"), clock, bus)
        assert tactile.on_command("left", trial=4) is None
        (mode,) = log.of_type(FeedbackModeChanged)
        assert mode.mode == "visual" and "trial 4" in mode.reason


def test_pause_needs_a_session_control():
    clock, bus = VirtualClock(), EventBus()
    with pytest.raises(ValueError, match="needs the session's SessionControl"):
        TactileFeedback(SimCuffs(DeviceContext(clock, bus)), FeedbackConfig(), clock, bus)
