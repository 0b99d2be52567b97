"""The simulated camera (offscreen MuJoCo), marker detection and Kalman tracking on its frames."""

from __future__ import annotations

import numpy as np
import pytest

from errloop.core.learning.grids import diamond_grid
from errloop.core.robot.tracking import MarkerTracker, detect_marker
from errloop.core.runtime.clock import VirtualClock, WallClock
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext, DeviceError
from errloop.devices.registry import create_device
from errloop.devices.url import DeviceURLError
from errloop.sims.devices.camera import SimCamera
from errloop.sims.devices.manipulator import SimManipulator

pytestmark = [pytest.mark.timeout(120),
              pytest.mark.system_packages("libegl1", "libgl1-mesa-dri")]


def test_frames_are_rgb_640x480_and_stamped_on_the_session_clock():
    clock = WallClock()
    ctx = DeviceContext(clock=clock, bus=EventBus())
    cam = create_device("camera", "sim://?fps=15&queue=64", ctx)
    assert isinstance(cam, SimCamera)
    t_open = clock.now()
    with cam:
        frames = [cam.read(timeout=5.0) for _ in range(10)]
        t_end = clock.now()
    assert cam.resolution == (640, 480) and cam.frame_rate == 15
    for f in frames:
        assert f.image.shape == (480, 640, 3) and f.image.dtype == np.uint8
        assert t_open <= f.t <= t_end
    stamps = np.array([f.t for f in frames])
    # on the 15 Hz schedule (a slow machine skips frame times, it never bunches them);
    # each stamp is when the pose was sampled, so it carries the thread's wake-up jitter
    assert np.all(np.diff(stamps) > 0)
    assert stamps[-1] - stamps[0] >= (len(stamps) - 2) / 15
    assert [f.index for f in frames] == list(range(10))
    assert frames[-1].meta["dropped"] == 0
    assert frames[0].image.std() > 10  # a scene, not a blank buffer


def test_virtual_clock_gives_exact_frame_times_and_identical_frames():
    def run() -> tuple[list[float], list[np.ndarray]]:
        clock = VirtualClock()
        ctx = DeviceContext(clock=clock, bus=EventBus())
        with clock.participant():
            arm = SimManipulator(ctx, move_duration=0.5)
            arm.open()
            cam = SimCamera(ctx, size=(320, 240), fps=20.0, queue=100)
            cam.follow(arm)
            with cam:
                arm.move_to_cell((1, 0))
                frames = [cam.read(timeout=1.0) for _ in range(15)]
            arm.close()
        return [f.t for f in frames], [f.image for f in frames]

    t1, img1 = run()
    t2, img2 = run()
    np.testing.assert_allclose(np.diff(t1), 1 / 20, atol=1e-9)
    assert t1 == t2
    assert all(np.array_equal(a, b) for a, b in zip(img1, img2, strict=True))
    assert not np.array_equal(img1[0], img1[-1])  # the arm moved


def test_marker_detection_and_kalman_tracking_on_rendered_frames():
    """The arm moves across cells; detection and the filter stay within a few pixels of the
    marker's projection."""
    clock = VirtualClock()
    ctx = DeviceContext(clock=clock, bus=EventBus())
    truth: dict[float, tuple[float, float]] = {}
    with clock.participant():
        arm = SimManipulator(ctx, move_duration=0.6, onset_latency=0.0)
        arm.open()
        cam = SimCamera(ctx, fps=25.0, queue=200)

        def joints() -> np.ndarray:
            q = cam._joints_of(arm)
            truth[clock.now()] = cam.marker_pixel(q)
            return q

        cam.follow(joints)
        tracker = MarkerTracker(measurement_std=1.0, accel_std=2000.0)
        det_err, track_err, hidden_err = [], [], []
        with cam:
            for k, cell in enumerate([(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0)]):
                arm.move_to_cell(cell)
                for i in range(20):  # 0.8 s: the move and a rest
                    frame = cam.read(timeout=1.0)
                    u, v = truth[frame.t]
                    det = detect_marker(frame.image)
                    assert det is not None, f"marker not found in frame {frame.index}"
                    det_err.append(np.hypot(det.x - u, det.y - v))
                    hide = k == 2 and 5 <= i < 9  # the marker is occluded for four frames
                    state = tracker.update(frame.t, None if hide else det)
                    err = np.hypot(state.x - u, state.y - v)
                    (hidden_err if hide else track_err).append(err)
        arm.close()
    assert np.median(det_err) < 1.5 and max(det_err) < 3.0
    assert np.median(track_err) < 1.5 and max(track_err) < 4.0
    assert max(hidden_err) < 8.0  # predicted through the occlusion


def test_tracker_rejects_an_outlier_and_needs_time_order():
    tracker = MarkerTracker(measurement_std=1.0, accel_std=100.0)
    from errloop.core.robot.tracking import Detection

    for k in range(10):
        tracker.update(k * 0.04, Detection(100.0 + k, 50.0, 30))
    state = tracker.update(0.40, Detection(400.0, 300.0, 30))  # a glint far away
    assert not state.detected and tracker.rejected == 1
    assert abs(state.x - 110.0) < 1.0 and abs(state.y - 50.0) < 1.0
    assert abs(state.vx - 25.0) < 2.0  # 1 px per 40 ms
    with pytest.raises(ValueError, match="before"):
        tracker.update(0.1, None)


def test_overlay_homography_matches_the_rendered_marker_at_every_cell():
    clock = VirtualClock()
    ctx = DeviceContext(clock=clock, bus=EventBus())
    grid = diamond_grid(3)
    with clock.participant():
        cam = SimCamera(ctx, fps=10.0, queue=100)
        homography = cam.overlay_homography()
        target = {"cell": (0, 0)}
        cam.follow(lambda: cam.space.joints_for_position(cam.space.cell_position(target["cell"])))
        errors = []
        with cam:
            cam.read(timeout=1.0)
            for cell in grid.cells:
                target["cell"] = cell
                cam.read(timeout=1.0)  # a frame may have been rendered before the change
                frame = cam.read(timeout=1.0)
                det = detect_marker(frame.image)
                assert det is not None, cell
                u, v = homography.project_cell(cell)
                errors.append(np.hypot(det.x - u, det.y - v))
    assert max(errors) < 3.0, errors
    # the drawn overlay is spread over the image, not a point
    px = homography.project(grid.cells)
    assert np.ptp(px[:, 0]) > 100 and np.ptp(px[:, 1]) > 50


def test_bad_camera_urls_and_names():
    ctx = DeviceContext(clock=WallClock(), bus=EventBus())
    with pytest.raises(DeviceURLError, match="fps"):
        create_device("camera", "sim://?fps=0", ctx)
    with pytest.raises(DeviceURLError, match="unknown parameter"):
        create_device("camera", "sim://?colour=1", ctx)
    with pytest.raises(DeviceURLError, match="size"):
        create_device("camera", "sim://?width=5000", ctx)
    with pytest.raises(ValueError, match="no camera 'side'"):
        SimCamera(ctx, camera="side")
    cam = SimCamera(ctx)
    with pytest.raises(DeviceError, match="not open"):
        cam.read(timeout=0.1)
