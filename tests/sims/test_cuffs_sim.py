"""In-process virtual cuffs on the virtual clock, and the felt log they share with the emulator."""

from __future__ import annotations

import numpy as np
import pytest

from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import DeviceCondition, EventBus, EventLog, VibrationStarted
from errloop.devices.base import DEFAULT_DIRECTION_SITES, DeviceContext, DeviceError
from errloop.devices.registry import create_device
from errloop.devices.url import DeviceURLError
from errloop.sims.devices.cuffs import FeltLog, SimCuffs


def make(url="sim://"):
    clock, bus = VirtualClock(), EventBus()
    cuffs = create_device("vibrotactile", url, DeviceContext(clock, bus))
    assert isinstance(cuffs, SimCuffs)
    return clock, bus, EventLog(bus), cuffs


def test_vibration_starts_after_the_latency_in_virtual_time():
    clock, _, log, cuffs = make("sim://?latency_s=0.01")
    with clock.participant(), cuffs:
        clock.sleep(5.0)
        start = cuffs.vibrate_direction("up", 1.0, trial=3)
        assert start == pytest.approx(5.01)
        assert log.of_type(VibrationStarted) == []  # published when it starts, not before
        clock.sleep(0.02)
        (event,) = log.of_type(VibrationStarted)
        # the sites in the cuffs' own order, as a controller's bit mask reports them
        assert (event.t, event.sent_t, event.sites) == (start, 5.0, ("right_wrist", "left_wrist"))
        assert cuffs.felt.active(5.5) == ("left_wrist", "right_wrist")
        assert cuffs.felt.active(6.02) == ()


def test_direction_map():
    clock, _, _, cuffs = make()
    with clock.participant(), cuffs:
        for direction, sites in DEFAULT_DIRECTION_SITES.items():
            start = cuffs.vibrate_direction(direction, 0.5)
            assert set(cuffs.felt.active(start)) == set(sites)
            clock.sleep(1.0)


def test_jitter_is_seeded():
    def starts(seed):
        clock, _, _, cuffs = make(f"sim://?latency_s=0.002&jitter_s=0.004&seed={seed}")
        with clock.participant(), cuffs:
            return [cuffs.vibrate(["left_wrist"], 0.1) - clock.now() for _ in range(5)]

    assert starts(1) == starts(1) != starts(2)
    assert all(0.002 <= s <= 0.006 for s in starts(1))


def test_stuck_motor_is_a_condition():
    clock, _, log, cuffs = make("sim://?stuck=left_ankle")
    with clock.participant(), cuffs:
        cuffs.vibrate_direction("down", 1.0)
        (fault,) = log.of_type(DeviceCondition)
        assert fault.condition == "motor_fault" and "left_ankle" in fault.detail
        assert [f.site for f in cuffs.felt] == ["right_ankle"]
        with pytest.raises(DeviceError, match="motor fault"):
            cuffs.vibrate(["left_ankle"], 1.0)


def test_stop_on_close_and_stop_all():
    clock, _, _, cuffs = make("sim://?latency_s=0")
    with clock.participant():
        with cuffs:
            cuffs.vibrate(["left_wrist"], 10.0)
            clock.sleep(1.0)
            cuffs.stop_all()
            cuffs.vibrate(["right_wrist"], 10.0)
            clock.sleep(2.0)
        (left,) = cuffs.felt.for_site("left_wrist")
        (right,) = cuffs.felt.for_site("right_wrist")
        assert left.duration == pytest.approx(1.0) and right.duration == pytest.approx(2.0)


def test_felt_log_overlap_and_scheduled_entries():
    felt = FeltLog()
    felt.start("a", 0.0, 1.0, 1.0)
    felt.start("b", 0.5, 1.0, 0.5)
    felt.start("a", 0.8, 1.0, 0.2)  # replaces the running vibration of "a"
    assert [(f.site, f.t, round(f.duration, 3), f.intensity) for f in felt] == [
        ("a", 0.0, 0.8, 1.0), ("b", 0.5, 1.0, 0.5), ("a", 0.8, 1.0, 0.2)]
    assert felt.active(0.9) == ("a", "b")
    felt.start("c", 5.0, 1.0, 1.0)
    felt.stop_all(1.0)  # "c" had not started: never felt
    assert {f.site for f in felt} == {"a", "b"}
    assert felt.active(1.0) == ()
    assert [round(f.duration, 3) for f in felt.for_site("a")] == [0.8, 0.2]


def test_felt_log_keeps_what_a_scan_of_every_entry_would():
    """Starts, stops (some sites kept) and queries at random moments, against the rule
    applied to the whole log each time."""
    rng = np.random.default_rng(8)
    felt, log = FeltLog(), []  # log: [site, t, duration, intensity]

    def truncate(t, sites):
        kept = []
        for site, start, duration, intensity in log:
            if (sites is None or site in sites) and start + duration > t:
                if start >= t:
                    continue
                duration = t - start
            kept.append([site, start, duration, intensity])
        log[:] = kept

    t = 0.0
    for _ in range(2000):
        t += float(rng.exponential(0.1)) if rng.random() < 0.7 else 0.0
        site = str(rng.choice(["a", "b", "c"]))
        roll = rng.random()
        if roll < 0.6:
            start, duration = t + float(rng.uniform(0, 0.2)), float(rng.uniform(0.01, 0.6))
            truncate(start, {site})
            log.append([site, start, duration, 0.5])
            felt.start(site, start, duration, 0.5)
        elif roll < 0.8:
            keep = {site} if rng.random() < 0.5 else set()
            sites = None if not keep else {e[0] for e in log} - keep
            truncate(t, sites)
            felt.stop_all(t, keep)
        else:
            at = t + float(rng.uniform(-0.3, 0.3))
            assert felt.active(at) == tuple(sorted(
                {e[0] for e in log if e[1] <= at < e[1] + e[2]}))
        assert [(f.site, f.t, f.duration) for f in felt] == [tuple(e[:3]) for e in log]
    assert len(felt) == len(log)


@pytest.mark.parametrize(("url", "message"), [
    ("sim://?latency_s=2", "latency_s"),
    ("sim://?jitter_s=1", "jitter_s"),
    ("sim://?stuck=nose", "stuck site"),
])
def test_url_errors(url, message):
    with pytest.raises(DeviceURLError, match=message):
        make(url)
