"""Camera checks: RGB frames of the stated size, stamped on the session clock, bounded reads."""

from __future__ import annotations

import itertools
import math

import numpy as np

from errloop.devices.base import Camera, Frame
from errloop.testing.bench import Bench
from errloop.testing.device_suite import DeviceSuite

__all__ = ["CameraSuite"]

#: A read timeout tried on a silent camera.
SILENT_READ_S = 0.3


class CameraSuite(DeviceSuite):
    kind = "camera"

    def use(self, bench: Bench) -> Frame:
        return bench.device.read(bench.rig.call_timeout_s)

    def test_frames_are_rgb_and_stamped_on_the_session_clock(self, errloop_bench):
        bench = self.opened(errloop_bench)
        cam: Camera = bench.device  # type: ignore[assignment]
        opened_at = bench.clock.now()
        width, height = cam.resolution
        assert width > 0 and height > 0 and math.isfinite(cam.frame_rate) and cam.frame_rate > 0
        frames = []
        for _ in range(bench.rig.frames):
            with bench.timed(bench.rig.call_timeout_s, "read"):
                frames.append(cam.read(bench.rig.call_timeout_s))
            bench.assert_near_now(frames[-1].t, f"frame {frames[-1].index}",
                                  age=bench.rig.frame_age_s)
        for frame in frames:
            assert frame.image.shape == (height, width, 3) and frame.image.dtype == np.uint8
            assert frame.t >= opened_at - bench.rig.clock_tolerance_s
        assert all(b.index > a.index and b.t > a.t for a, b in itertools.pairwise(frames))

    def test_read_raises_timeout_within_its_timeout_when_the_camera_is_silent(self,
                                                                               errloop_bench):
        bench = errloop_bench
        self.need(bench.rig, "silence", "resume")
        cam = self.opened(bench).device
        cam.read(bench.rig.call_timeout_s)
        bench.rig.silence(cam)
        deadline = bench.clock.now() + bench.rig.detect_s
        while True:  # frames already queued come first
            assert bench.clock.now() < deadline, "the camera kept delivering frames"
            with bench.timed(SILENT_READ_S, f"read(timeout={SILENT_READ_S})"):
                try:
                    cam.read(SILENT_READ_S)
                except TimeoutError:
                    break
        bench.rig.resume(cam)
        cam.read(bench.rig.call_timeout_s)
