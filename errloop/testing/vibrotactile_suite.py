"""Vibrotactile checks: acknowledged starts on the session clock, site maps, silence and loss."""

from __future__ import annotations

import random

import pytest

from errloop.core.runtime.events import Condition, DeviceCondition, VibrationStarted
from errloop.devices.base import DeviceError, Vibrotactile
from errloop.testing.bench import Bench
from errloop.testing.device_suite import DeviceSuite

__all__ = ["VibrotactileSuite"]

#: Random vibrations per timing check, and their durations.
VIBRATIONS = 8
DURATIONS_S = (0.01, 0.05)


class VibrotactileSuite(DeviceSuite):
    kind = "vibrotactile"

    def use(self, bench: Bench) -> float:
        return bench.device.vibrate([bench.device.sites[0]], DURATIONS_S[0])

    @staticmethod
    def started(bench: Bench, trial: int, since: int) -> VibrationStarted:
        return bench.wait_for(VibrationStarted, lambda e: e.trial == trial, since=since,
                              timeout=bench.rig.max_ack_latency_s + bench.rig.slack_s)

    def test_vibrations_are_acknowledged_on_the_session_clock(self, errloop_bench):
        bench = self.opened(errloop_bench)
        cuffs: Vibrotactile = bench.device  # type: ignore[assignment]
        rng = random.Random(19)
        for trial in range(1, VIBRATIONS + 1):
            sites = tuple(sorted(rng.sample(cuffs.sites, rng.randint(1, len(cuffs.sites)))))
            duration = rng.uniform(*DURATIONS_S)
            mark, sent = bench.mark(), bench.clock.now()
            with bench.timed(bench.rig.call_timeout_s, "vibrate"):
                start = cuffs.vibrate(sites, duration, trial=trial)
            event = self.started(bench, trial, mark)
            assert event.t == pytest.approx(start, abs=1e-9), "vibrate() returns the start time"
            assert tuple(sorted(event.sites)) == sites
            assert event.duration == pytest.approx(duration, abs=1e-3)
            assert sent <= event.sent_t <= event.t, (
                f"called {sent:.4f}, sent {event.sent_t:.4f}, started {event.t:.4f}")
            assert event.t - event.sent_t <= bench.rig.max_ack_latency_s
            bench.assert_near_now(event.t, "the acknowledged start")
            assert len(bench.events(VibrationStarted, since=mark)) == 1
            bench.clock.sleep(duration)

    def test_directions_map_to_their_sites(self, errloop_bench):
        bench = self.opened(errloop_bench)
        cuffs: Vibrotactile = bench.device  # type: ignore[assignment]
        for trial, (direction, sites) in enumerate(sorted(cuffs.direction_sites.items()), 1):
            mark = bench.mark()
            cuffs.vibrate_direction(direction, DURATIONS_S[0], trial=trial)
            assert set(self.started(bench, trial, mark).sites) == set(sites), direction
        with pytest.raises(ValueError, match="sideways"):
            cuffs.vibrate_direction("sideways", DURATIONS_S[0])

    def test_an_unknown_site_is_refused_before_sending(self, errloop_bench):
        bench = self.opened(errloop_bench)
        mark = bench.mark()
        with pytest.raises((ValueError, DeviceError), match="elbow"):
            bench.device.vibrate(["elbow"], DURATIONS_S[0])
        assert not bench.events(VibrationStarted, since=mark)

    def test_vibrate_fails_within_its_timeout_when_the_controller_is_silent(self, errloop_bench):
        bench = errloop_bench
        self.need(bench.rig, "silence", "resume")
        cuffs = self.opened(bench).device
        mark = bench.mark()
        bench.rig.silence(cuffs)
        with bench.refuses(bench.rig.call_timeout_s, "vibrate to a silent controller"):
            cuffs.vibrate([cuffs.sites[0]], DURATIONS_S[0])
        bench.rig.resume(cuffs)
        lost = bench.find(DeviceCondition, lambda e: e.condition is not Condition.OK, since=mark)
        if lost is not None:  # the silence was long enough to count as a lost link
            bench.wait_for_condition(healthy=True, since=bench.after(lost))
        bench.poll_until(lambda: self._vibrates(bench), "vibrate works again")

    @staticmethod
    def _vibrates(bench: Bench) -> bool:
        try:
            bench.device.vibrate([bench.device.sites[0]], DURATIONS_S[0])
        except DeviceError:
            return False
        return True

    def test_loss_and_recovery_are_published(self, errloop_bench):
        bench = errloop_bench
        self.need(bench.rig, "lose", "restore")
        cuffs = self.opened(bench).device
        lost = self.lose_far_side(bench)
        with bench.refuses(bench.rig.call_timeout_s, "vibrate on a lost link"):
            cuffs.vibrate([cuffs.sites[0]], DURATIONS_S[0])
        self.restore_far_side(bench, lost)
        mark = bench.mark()
        cuffs.vibrate([cuffs.sites[0]], DURATIONS_S[0], trial=7)
        self.started(bench, 7, mark)

    def test_stop_all_returns_within_its_timeout(self, errloop_bench):
        bench = self.opened(errloop_bench)
        bench.device.vibrate(list(bench.device.sites), 10.0)
        with bench.timed(bench.rig.call_timeout_s, "stop_all"):
            bench.device.stop_all()
