"""The OpenCV VideoCapture driver on a generated video file (real decoding, real thread)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext, DeviceError
from errloop.devices.cameras.camera_opencv import OpenCVCamera
from errloop.devices.registry import create_device
from errloop.devices.url import DeviceURL, DeviceURLError

N_FRAMES, FPS, W, H = 30, 30.0, 160, 120


def _frame(i: int) -> np.ndarray:
    """Frame i: a white square whose x position encodes the index (decodable after MJPEG)."""
    img = np.zeros((H, W, 3), np.uint8)
    x = 4 + 5 * i
    img[40:60, x:x + 4] = 255
    return img


def _index_of(rgb: np.ndarray) -> int:
    cols = np.nonzero(rgb[40:60].mean(axis=(0, 2)) > 128)[0]
    return round((cols.mean() - 1.5 - 4) / 5)


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    assert writer.isOpened()
    for i in range(N_FRAMES):
        writer.write(_frame(i))
    writer.release()
    return path


@pytest.fixture
def ctx():
    return DeviceContext(clock=WallClock(), bus=EventBus())


@pytest.mark.timeout(60)
def test_file_plays_every_frame_in_order_paced_on_the_session_clock(video, ctx):
    cam = create_device("camera", f"opencv://{video}?queue=64", ctx)
    assert isinstance(cam, OpenCVCamera)
    with cam:
        assert cam.resolution == (W, H) and cam.frame_rate == pytest.approx(FPS)
        frames = [cam.read(timeout=5.0) for _ in range(N_FRAMES)]
        with pytest.raises(DeviceError, match="end of video"):
            cam.read(timeout=5.0)
    assert [f.index for f in frames] == list(range(N_FRAMES))
    assert [_index_of(f.image) for f in frames] == list(range(N_FRAMES))
    assert frames[0].image.shape == (H, W, 3) and frames[0].image.dtype == np.uint8
    stamps = np.array([f.t for f in frames])
    np.testing.assert_allclose(np.diff(stamps), 1 / FPS, atol=1e-9)
    assert frames[-1].meta["dropped"] == 0


@pytest.mark.timeout(60)
def test_colour_order_is_rgb(tmp_path, ctx):
    path = tmp_path / "red.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    bgr = np.zeros((H, W, 3), np.uint8)
    bgr[:, :, 2] = 255  # red in OpenCV's BGR
    for _ in range(3):
        writer.write(bgr)
    writer.release()
    with OpenCVCamera(ctx, str(path), pace=False) as cam:
        frame = cam.read(timeout=5.0)
    r, g, b = frame.image.reshape(-1, 3).mean(axis=0)
    assert r > 200 and g < 40 and b < 40


@pytest.mark.timeout(60)
def test_loop_restarts_the_file_with_increasing_timestamps(video, ctx):
    with create_device("camera", f"opencv://{video}?loop=1&queue=128", ctx) as cam:
        frames = [cam.read(timeout=5.0) for _ in range(N_FRAMES + 5)]
    assert [_index_of(f.image) for f in frames[N_FRAMES:]] == list(range(5))
    assert np.all(np.diff([f.t for f in frames]) > 0)


@pytest.mark.timeout(60)
def test_slow_reader_drops_oldest_frames_and_says_so(video, ctx):
    with OpenCVCamera(ctx, str(video), pace=False, queue=2) as cam:
        ctx.clock.sleep(0.5)  # the grabber decodes the whole file meanwhile
        first = cam.read(timeout=5.0)
    assert first.meta["dropped"] == N_FRAMES - 2
    assert first.index == N_FRAMES - 2


def test_bad_sources_fail_clearly(tmp_path, ctx):
    with pytest.raises(DeviceURLError, match="does not exist"):
        create_device("camera", f"opencv://{tmp_path}/missing.mp4", ctx)
    with pytest.raises(DeviceURLError, match="device index"):
        create_device("camera", "opencv://cam0", ctx)
    with pytest.raises(DeviceURLError, match="unknown parameter"):
        create_device("camera", "opencv://0?widht=3", ctx)
    with pytest.raises(DeviceURLError, match="api"):
        create_device("camera", "opencv://0?api=quicktime", ctx)
    with pytest.raises(DeviceURLError, match="width"):
        create_device("camera", "opencv://0?width=640", ctx)
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(b"not a video" * 100)
    cam = OpenCVCamera.from_url(DeviceURL.parse(f"opencv://{garbage}"), ctx)
    with pytest.raises(DeviceError, match="cannot open|no frame|end of video"):
        cam.open(timeout=5.0)
    assert not cam.is_open
