"""Checks every device kind passes: lifecycle, idempotent close, bounded open, no stray threads."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, ClassVar

import pytest

from errloop.core.runtime.events import DeviceCondition
from errloop.devices.base import DeviceClosedError, DeviceError
from errloop.testing.bench import Bench
from errloop.testing.rig import Rig

__all__ = ["DeviceSuite"]

#: ``open`` timeout used where the far side is lost: short, so that its bound is tested.
SHORT_OPEN_S = 0.5


class DeviceSuite:
    """Base of the per-kind suites; a subclass names its kind and one use of the device."""

    kind: ClassVar[str] = ""

    @pytest.fixture
    def errloop_bench(self, errloop_rig: Rig) -> Iterator[Bench]:
        """The rig's far side started and its device built (not open), torn down after."""
        rig = errloop_rig
        if rig.kind != self.kind:
            pytest.fail(f"{rig!r} is a {rig.kind or '(no kind)'} rig; "
                        f"{type(self).__name__} checks a {self.kind}")
        rig.start()
        try:
            bench = Bench(rig)
            with bench.clock.participant():
                try:
                    yield bench
                finally:
                    bench.close()
        finally:
            rig.stop()

    @staticmethod
    def need(rig: Rig, *hooks: str) -> None:
        """Skip, saying which hook is missing, when the rig cannot provoke what a check needs."""
        reason = rig.missing(*hooks)
        if reason:
            pytest.skip(reason)

    def use(self, bench: Bench) -> Any:
        """One ordinary call of the device (a read, a move, a vibration)."""
        raise NotImplementedError

    def lose_far_side(self, bench: Bench) -> DeviceCondition:
        """Take the far side away; the loss condition the device publishes, on the clock."""
        self.need(bench.rig, "lose", "restore")
        mark = bench.mark()
        bench.rig.lose(bench.device)
        lost = bench.wait_for_condition(healthy=False, since=mark)
        bench.assert_near_now(lost.t, "the loss condition")
        return lost

    def restore_far_side(self, bench: Bench, lost: DeviceCondition) -> DeviceCondition:
        """Bring the far side back; the "ok" the device publishes after ``lost``."""
        bench.rig.restore(bench.device)
        restored = bench.wait_for_condition(healthy=True, since=bench.after(lost))
        assert restored.t >= lost.t
        return restored

    def opened(self, bench: Bench) -> Bench:
        with bench.timed(bench.rig.open_timeout_s, "open"):
            bench.device.open(timeout=bench.rig.open_timeout_s)
        return bench

    # ---------------------------------------------------------------------- checks

    def test_construction_opens_nothing_and_use_before_open_is_refused(self, errloop_bench):
        bench = errloop_bench
        assert not bench.device.is_open
        assert bench.device.kind == self.kind and bench.device.name
        with pytest.raises(DeviceClosedError):
            self.use(bench)

    def test_open_and_close_are_idempotent(self, errloop_bench):
        bench = self.opened(errloop_bench)
        device = bench.device
        device.open(timeout=bench.rig.open_timeout_s)  # already open: nothing happens
        assert device.is_open
        self.use(bench)
        device.close()
        device.close()
        assert not device.is_open
        with pytest.raises(DeviceClosedError):
            self.use(bench)

    def test_reopens_after_close(self, errloop_bench):
        bench = errloop_bench
        if not bench.rig.reopens:
            pytest.skip(f"{bench.rig!r} says its device does not reopen (Rig.reopens)")
        for _ in range(3):
            self.opened(bench)
            self.use(bench)
            bench.device.close()

    def test_close_stops_every_thread_it_started(self, errloop_bench):
        bench = self.opened(errloop_bench)
        self.use(bench)
        bench.device.close()
        bench.poll_until(lambda: not bench.leftover_threads(),
                         f"threads left running after close: {bench.leftover_threads()}",
                         timeout=bench.rig.call_timeout_s)

    def test_open_fails_within_its_timeout_when_the_far_side_is_lost(self, errloop_bench):
        bench = errloop_bench
        self.need(bench.rig, "lose", "restore")
        bench.rig.lose(bench.device)
        with bench.timed(SHORT_OPEN_S, f"open(timeout={SHORT_OPEN_S})"), \
                pytest.raises((DeviceError, TimeoutError)):
            bench.device.open(timeout=SHORT_OPEN_S)
        assert not bench.device.is_open
        bench.rig.restore(bench.device)
        self.opened(bench)
        self.use(bench)
