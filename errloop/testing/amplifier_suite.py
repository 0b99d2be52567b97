"""Amplifier checks: montage, samples on the session clock, bounded reads, loss and recovery."""

from __future__ import annotations

import math

import numpy as np
import pytest

from errloop.devices.base import Amplifier, SampleChunk, StreamState
from errloop.testing.bench import Bench
from errloop.testing.device_suite import DeviceSuite

__all__ = ["AmplifierSuite"]

#: Read timeouts tried against a silent stream.
SILENT_READS_S = (0.05, 0.3)
#: How much of a second of samples the sample checks read.
SAMPLE_S = 0.5


class AmplifierSuite(DeviceSuite):
    kind = "amplifier"

    def use(self, bench: Bench) -> SampleChunk:
        return bench.device.read(0.1)

    @staticmethod
    def read_samples(bench: Bench, n: int) -> list[SampleChunk]:
        """Non-empty chunks until ``n`` samples arrived; fails if they do not come in time."""
        amp: Amplifier = bench.device  # type: ignore[assignment]
        chunks: list[SampleChunk] = []
        deadline = bench.clock.now() + bench.rig.detect_s + n / amp.sampling_rate
        while sum(map(len, chunks)) < n:
            assert bench.clock.now() < deadline, (
                f"only {sum(map(len, chunks))} of {n} samples before the deadline")
            with bench.timed(0.2, "read(timeout=0.2)"):
                chunk = amp.read(0.2)
            if len(chunk):
                chunks.append(chunk)
        return chunks

    @staticmethod
    def drain(bench: Bench) -> None:
        """Read what is still in flight until nothing came for the rig's ``call_timeout_s``."""
        deadline = bench.clock.now() + bench.rig.detect_s + bench.rig.call_timeout_s
        while len(bench.device.read(bench.rig.call_timeout_s)):
            assert bench.clock.now() < deadline, "the amplifier kept delivering samples"

    def test_names_its_channels_and_rate(self, errloop_bench):
        amp = self.opened(errloop_bench).device
        names = amp.channel_names
        assert names and all(isinstance(n, str) and n for n in names), names
        assert len(set(names)) == len(names), f"duplicate channel names: {names}"
        assert math.isfinite(amp.sampling_rate) and amp.sampling_rate > 0
        assert isinstance(amp.units, str) and amp.units

    def test_samples_are_stamped_on_the_session_clock(self, errloop_bench):
        bench = self.opened(errloop_bench)
        amp = bench.device
        n = max(16, int(SAMPLE_S * amp.sampling_rate))
        chunks = self.read_samples(bench, n)
        bench.assert_near_now(float(chunks[-1].timestamps[-1]), "the newest sample")
        data = np.concatenate([c.data for c in chunks])
        stamps = np.concatenate([c.timestamps for c in chunks])
        assert data.shape == (len(stamps), len(amp.channel_names))
        assert np.all(np.isfinite(stamps)), "timestamps must be finite"
        steps = np.diff(stamps)
        assert np.all(steps > 0), f"timestamps go back or repeat: {steps[steps <= 0][:5]}"
        period = 1.0 / amp.sampling_rate
        assert np.median(steps) == pytest.approx(period, rel=0.1), (
            f"samples {np.median(steps):.5f} s apart, not 1/{amp.sampling_rate} Hz")

    def test_read_returns_within_its_timeout_when_the_stream_is_silent(self, errloop_bench):
        bench = errloop_bench
        self.need(bench.rig, "silence", "resume")
        self.opened(bench)
        self.read_samples(bench, 1)
        bench.rig.silence(bench.device)
        self.drain(bench)
        for timeout in SILENT_READS_S:
            with bench.timed(timeout, f"read(timeout={timeout}) on a silent stream"):
                chunk = bench.device.read(timeout)
            assert len(chunk) == 0, f"a silent stream gave {len(chunk)} samples"
        bench.rig.resume(bench.device)
        self.read_samples(bench, 1)

    def test_loss_and_recovery_are_published_and_the_gap_marked(self, errloop_bench):
        bench = errloop_bench
        self.need(bench.rig, "lose", "restore")
        amp = self.opened(bench).device
        self.read_samples(bench, 1)
        mark = bench.mark()
        bench.rig.lose(amp)
        deadline = bench.clock.now() + bench.rig.detect_s
        while amp.stream_state is StreamState.OK:
            assert bench.clock.now() < deadline, "stream_state stayed OK after the loss"
            with bench.timed(0.05, "read(timeout=0.05) during a loss"):
                amp.read(0.05)
        lost = bench.wait_for_condition(healthy=False, since=mark)
        bench.assert_near_now(lost.t, "the loss condition")
        self.drain(bench)  # samples that arrived before the loss
        self.restore_far_side(bench, lost)
        first = self.read_samples(bench, 1)[0]
        assert first.gap_before, "the first samples after a loss must say gap_before"
        assert amp.stream_state is StreamState.OK
