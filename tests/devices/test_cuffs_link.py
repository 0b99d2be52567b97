"""The real cuff drivers against the controller emulator, over a pty and over a CAN bus."""

from __future__ import annotations

import threading

import pytest
from cuffs_harness import WAIT_S, rig

from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import DeviceCondition, EventBus, VibrationStarted
from errloop.devices.base import DEFAULT_DIRECTION_SITES, DeviceContext, DeviceError
from errloop.devices.cuffs.cuff_link import CuffCommandError, CuffsUnavailable
from errloop.devices.cuffs.cuff_protocol import ErrorCode
from errloop.devices.registry import create_device

pytestmark = [pytest.mark.timeout(60), pytest.mark.parametrize("transport", ["serial", "can"])]


def test_every_command_round_trip(transport, tmp_path):
    with rig(transport, tmp_path) as r:
        cuffs, ctl = r.cuffs, r.controller
        assert cuffs.version() == (1, 0) == cuffs.firmware_version
        rtt = cuffs.ping()
        assert 0 < rtt < 1.0
        start = cuffs.vibrate(["left_ankle"], 0.5, intensity=0.6, trial=7)
        status = cuffs.status()
        assert status.active_sites == ("left_ankle",) and status.faulty_sites == ()
        assert start <= status.t
        cuffs.stop_all()
        assert cuffs.status().active_sites == ()
        (felt,) = ctl.felt.entries
        assert felt.site == "left_ankle" and felt.intensity == pytest.approx(0.6, abs=1 / 255)
        assert felt.duration < 0.5  # cut short by stop-all
        (event,) = r.log.of_type(VibrationStarted)
        assert (event.trial, event.sites, event.duration) == (7, ("left_ankle",), 0.5)
        assert event.sent_t <= event.t == start
        assert cuffs.stats.timeouts == 0


def test_direction_to_sites_map(transport, tmp_path):
    with rig(transport, tmp_path) as r:
        for direction, sites in DEFAULT_DIRECTION_SITES.items():
            r.cuffs.vibrate_direction(direction, 0.05, trial=1)
            r.cuffs.stop_all()
            last = r.log.of_type(VibrationStarted)[-1]
            assert set(last.sites) == set(sites), direction
            felt = [f for f in r.controller.felt if f.t == max(g.t for g in r.controller.felt)]
            assert {f.site for f in felt} == set(sites), direction
        assert DEFAULT_DIRECTION_SITES["up"] == ("left_wrist", "right_wrist")
        assert DEFAULT_DIRECTION_SITES["down"] == ("left_ankle", "right_ankle")
        with pytest.raises(ValueError, match="no sites configured for direction 'forward'"):
            r.cuffs.vibrate_direction("forward", 1.0)


def test_acknowledged_start_is_on_the_session_clock(transport, tmp_path):
    """The controller's own clock (offset, 150 ppm drift) is mapped onto the session clock.

    Its 32-bit µs counter wraps (at 4294.967 s) while the test runs.
    """
    with rig(transport, tmp_path, start_latency_s=0.004, clock_offset_s=4294.93) as r:
        for trial in range(1, 6):
            r.cuffs.vibrate_direction("right", 0.02, trial=trial)
            r.clock.sleep(0.02)
        assert r.controller.controller_us(r.clock.now()) > 2**32  # it did wrap
        events = r.log.of_type(VibrationStarted)
        felt = r.controller.felt.entries
        assert len(events) == len(felt) == 5
        bound = r.cuffs.clock_map.uncertainty + 0.002
        for event, f in zip(events, felt, strict=True):
            assert abs(event.t - f.t) < bound
            assert event.t - event.sent_t > 0.003  # the board's start latency is visible


def test_overlapping_vibrations(transport, tmp_path):
    with rig(transport, tmp_path) as r:
        cuffs, felt = r.cuffs, r.controller.felt
        first = cuffs.vibrate(["left_wrist"], 2.0, trial=1)
        second = cuffs.vibrate(["right_wrist", "left_ankle"], 2.0, trial=2)
        assert cuffs.status().active_sites == ("right_wrist", "left_wrist", "left_ankle")
        again = cuffs.vibrate(["left_wrist"], 2.0, intensity=0.5, trial=3)  # restarts it
        assert first < second < again
        left = felt.for_site("left_wrist")
        assert len(left) == 2
        assert left[0].end == pytest.approx(left[1].t)  # the first was replaced, not doubled
        assert left[1].intensity == pytest.approx(0.5, abs=1 / 255)
        assert sorted(felt.active(r.clock.now())) == ["left_ankle", "left_wrist", "right_wrist"]


def test_dropped_acks_are_retried_without_vibrating_twice(transport, tmp_path):
    quiet = "timeout_s=0.1&retries=3&keepalive_s=30"  # no keep-alive ping takes a dropped ack
    with rig(transport, tmp_path, params=quiet) as r:
        r.controller.faults.drop_acks = 2
        start = r.cuffs.vibrate(["right_ankle"], 0.3, trial=4)
        assert r.cuffs.stats.retries >= 2
        assert r.controller.stats.duplicates == r.cuffs.stats.retries
        assert r.controller.stats.vibrations == 1
        (felt,) = r.controller.felt.entries
        (event,) = r.log.of_type(VibrationStarted)
        assert event.t == start and abs(event.t - felt.t) < 0.005  # the original start


def test_no_ack_at_all_is_an_error(transport, tmp_path):
    with rig(transport, tmp_path, params="timeout_s=0.05&retries=3&keepalive_s=30") as r:
        r.controller.faults.drop_acks = 10_000
        with pytest.raises(DeviceError, match="VIBRATE .* not acknowledged after 4 attempts"):
            r.cuffs.vibrate(["left_wrist"], 0.1)
        r.controller.faults.drop_acks = 0
        r.cuffs.ping()  # answered after the last retry was handled (one ordered link)
        assert r.controller.stats.vibrations == 1  # retries never doubled it
        assert r.cuffs.stats.retries >= 3  # the ping may have needed one, too
        assert r.controller.stats.duplicates == r.cuffs.stats.retries


def test_silent_controller_is_lost_then_found(transport, tmp_path):
    with rig(transport, tmp_path) as r:
        r.controller.faults.drop_acks = 10_000
        lost = r.conditions.wait_for("link_lost")
        assert "unanswered" in lost.detail and lost.device == r.cuffs.name
        with pytest.raises(CuffsUnavailable):
            r.cuffs.vibrate(["left_wrist"], 0.1)
        r.controller.faults.drop_acks = 0
        r.conditions.wait_for("ok")
        r.cuffs.vibrate(["left_wrist"], 0.1)


def test_disconnect_condition_reconnect(transport, tmp_path):
    with rig(transport, tmp_path) as r:
        r.cuffs.vibrate(["left_wrist"], 0.05)
        r.emulator.disconnect()
        lost = r.conditions.wait_for("link_lost")
        assert lost.t <= r.clock.now()
        with pytest.raises(CuffsUnavailable, match="link to the controller lost"):
            r.cuffs.vibrate(["left_wrist"], 0.05)
        r.emulator.reconnect()  # the board rebooted: its clock starts again from 0
        restored = r.conditions.wait_for("ok")
        assert "restored" in restored.detail and restored.t > lost.t
        assert r.cuffs.link_state == "ok"
        r.cuffs.vibrate(["right_wrist"], 0.05, trial=9)
        event = r.log.of_type(VibrationStarted)[-1]
        felt = r.controller.felt.for_site("right_wrist")[-1]
        assert abs(event.t - felt.t) < r.cuffs.clock_map.uncertainty + 0.002
        assert r.cuffs.stats.link_losses == 1


def test_motor_fault(transport, tmp_path):
    with rig(transport, tmp_path) as r:
        r.controller.faults.stuck.add("left_ankle")
        r.cuffs.vibrate_direction("down", 0.2, trial=2)
        fault = r.conditions.wait_for("motor_fault")
        assert "left_ankle" in fault.detail
        assert r.log.of_type(VibrationStarted)[-1].sites == ("right_ankle",)
        assert r.cuffs.status().faulty_sites == ("left_ankle",)
        with pytest.raises(CuffCommandError, match="MOTOR_FAULT") as info:
            r.cuffs.vibrate(["left_ankle"], 0.2)
        assert info.value.code == ErrorCode.MOTOR_FAULT
        assert [f.site for f in r.controller.felt] == ["right_ankle"]


def test_stop_all_on_close(transport, tmp_path):
    with rig(transport, tmp_path) as r:
        r.cuffs.vibrate(["left_wrist", "right_ankle"], 10.0)
        r.cuffs.close()
        closed_at = r.clock.now()
        assert r.controller.felt.active(closed_at) == ()
        assert all(f.end <= closed_at for f in r.controller.felt)
        threads = [t.name for t in threading.enumerate()]
        assert not any(name.endswith("-reader") and r.cuffs.name in name for name in threads)
        r.cuffs.close()  # idempotent
        with pytest.raises(DeviceError, match="not open"):
            r.cuffs.vibrate(["left_wrist"], 1.0)


def test_reader_failure_surfaces(transport, tmp_path):
    """A failure in the reader thread is raised by the next call and by close()."""
    with rig(transport, tmp_path) as r:
        def broken_handler(event: DeviceCondition) -> None:
            if event.condition == "link_lost":
                raise RuntimeError("handler bug")

        r.bus.subscribe(DeviceCondition, broken_handler)
        r.emulator.disconnect()
        failed = r.conditions.wait_for("failed", timeout=WAIT_S)
        assert "handler bug" in failed.detail
        with pytest.raises(DeviceError, match="reader thread failed"):
            r.cuffs.ping()
        with pytest.raises(DeviceError, match="reader thread failed"):
            r.cuffs.close()
        assert not r.cuffs.is_open


def test_bad_arguments_are_refused_before_sending(transport, tmp_path):
    with rig(transport, tmp_path) as r:
        sent = r.cuffs.stats.requests
        with pytest.raises(ValueError, match="unknown site 'nose'"):
            r.cuffs.vibrate(["nose"], 1.0)
        with pytest.raises(ValueError, match="duration"):
            r.cuffs.vibrate(["left_wrist"], 0.0)
        with pytest.raises(ValueError, match="intensity"):
            r.cuffs.vibrate(["left_wrist"], 1.0, intensity=1.5)
        assert r.cuffs.stats.requests == sent


def test_needs_the_wall_clock(transport, tmp_path):
    url = "serial:///dev/null" if transport == "serial" else "can://virtual/x"
    context = DeviceContext(VirtualClock(), EventBus())
    with pytest.raises(DeviceError, match="needs the wall clock"):
        create_device("vibrotactile", url, context)


def test_motor_stuck_on_is_found_by_stop_all(transport, tmp_path):
    with rig(transport, tmp_path) as r:
        r.controller.faults.stuck_on.add("right_wrist")
        r.cuffs.vibrate_direction("up", 10.0)
        with pytest.raises(DeviceError, match="right_wrist still running after stop-all"):
            r.cuffs.stop_all()
        assert r.conditions.wait_for("motor_fault").detail.startswith("right_wrist")
        assert r.controller.felt.active(r.clock.now()) == ("right_wrist",)
        with pytest.raises(DeviceError, match="stop-all on close failed: .*right_wrist"):
            r.cuffs.close()
        assert not r.cuffs.is_open
        r.controller.faults.stuck_on.clear()


def test_close_while_the_link_is_lost(transport, tmp_path):
    with rig(transport, tmp_path) as r:
        r.emulator.disconnect()
        r.conditions.wait_for("link_lost")
        r.cuffs.close()  # nothing to stop through; returns without hanging or raising
        assert r.cuffs.link_state == "closed"
        assert not any(t.name == f"{r.cuffs.name}-reader" for t in threading.enumerate())
        r.emulator.reconnect()
