"""The GenICam path without a camera: pixel formats, the device-clock map, and clear errors."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext, DeviceError
from errloop.devices.cameras.camera_genicam import (
    GENTL_PATH_VARIABLE,
    GenICamCamera,
    producer_files,
    to_rgb,
)
from errloop.devices.clock_sync import DeviceClockMap
from errloop.devices.registry import create_device
from errloop.devices.url import DeviceURLError

COLOUR = (200, 100, 50)


def _mosaic(pattern: str, h: int = 8, w: int = 12) -> np.ndarray:
    """A uniform COLOUR seen through a Bayer filter ``pattern`` (e.g. "RG": R at (0, 0))."""
    letters = {"RG": "RGGB", "BG": "BGGR", "GR": "GRBG", "GB": "GBRG"}[pattern]
    value = dict(zip("RGB", COLOUR, strict=True))
    tile = np.array([[value[letters[0]], value[letters[1]]],
                     [value[letters[2]], value[letters[3]]]], np.uint8)
    return np.tile(tile, (h // 2, w // 2))


@pytest.fixture
def ctx():
    return DeviceContext(clock=WallClock(), bus=EventBus())


@pytest.mark.parametrize("pattern", ["RG", "BG", "GR", "GB"])
@pytest.mark.parametrize("opencv", [True, False])
def test_bayer_formats_give_the_true_colour(pattern, opencv, monkeypatch):
    if not opencv:
        monkeypatch.setitem(sys.modules, "cv2", None)  # the numpy fallback
    rgb = to_rgb(_mosaic(pattern).reshape(-1), 12, 8, f"Bayer{pattern}8")
    assert rgb.shape == (8, 12, 3) and rgb.dtype == np.uint8
    centre = rgb[2:6, 2:10].reshape(-1, 3)
    np.testing.assert_allclose(centre.mean(axis=0), COLOUR, atol=2)


def test_mono_and_packed_colour_formats():
    mono = np.arange(12, dtype=np.uint8)
    out = to_rgb(mono, 4, 3, "Mono8")
    assert out.shape == (3, 4, 3) and np.array_equal(out[:, :, 0], mono.reshape(3, 4))
    assert np.array_equal(out[:, :, 0], out[:, :, 2])
    mono12 = np.array([0, 4095, 2048, 16], dtype=np.uint16)
    assert to_rgb(mono12, 2, 2, "Mono12")[:, :, 0].tolist() == [[0, 255], [128, 1]]
    rgb = np.array([1, 2, 3, 4, 5, 6], dtype=np.uint8)
    assert to_rgb(rgb, 2, 1, "RGB8").tolist() == [[[1, 2, 3], [4, 5, 6]]]
    assert to_rgb(rgb, 2, 1, "BGR8").tolist() == [[[3, 2, 1], [6, 5, 4]]]
    with pytest.raises(DeviceError, match="YUV422.*not supported"):
        to_rgb(rgb, 2, 1, "YUV422_8")
    with pytest.raises(DeviceError, match="even"):
        to_rgb(np.zeros(9, np.uint8), 3, 3, "BayerRG8")


def test_device_clock_map_recovers_exposure_times():
    rng = np.random.default_rng(0)
    offset = 1234.5  # host clock minus camera clock
    device_t = np.arange(200) / 30.0
    delay = 0.004 + rng.exponential(0.003, 200)  # transfer + producer queue
    mapping = DeviceClockMap(window=100)
    mapped = np.array([mapping.add_arrival(d, d + offset + dl)
                       for d, dl in zip(device_t, delay, strict=True)])
    truth = device_t + offset
    # after a few frames the error is the smallest delay seen, not the frame's own delay
    assert np.all(np.abs(mapped[20:] - truth[20:]) < 0.0045)
    assert np.all(mapped <= truth + delay + 1e-12)
    # what remains is the constant part of the delay: frame-to-frame jitter is gone
    error = mapped[20:] - truth[20:]
    assert np.std(error) < np.std(delay) / 5


def test_missing_harvesters_names_the_extra(ctx, monkeypatch):
    monkeypatch.setitem(sys.modules, "harvesters", None)
    monkeypatch.setitem(sys.modules, "harvesters.core", None)
    cam = GenICamCamera(ctx)
    with pytest.raises(DeviceError, match=r"errloop\[genicam\]"):
        cam.open(timeout=1.0)
    assert not cam.is_open


def test_no_producer_is_a_clear_error(ctx, monkeypatch, tmp_path):
    monkeypatch.setenv(GENTL_PATH_VARIABLE, str(tmp_path))
    with pytest.raises(DeviceError, match=GENTL_PATH_VARIABLE):
        producer_files(None)
    (tmp_path / "vendor.cti").write_bytes(b"\0")
    assert producer_files(None) == [tmp_path / "vendor.cti"]


def test_an_invalid_producer_is_refused_by_harvesters(ctx, tmp_path):
    pytest.importorskip("harvesters.core", reason="the genicam extra is part of the test set")
    fake = tmp_path / "fake.cti"
    fake.write_text("not a shared library")
    cam = create_device("camera", f"genicam://?cti={fake}", ctx)
    with pytest.raises(DeviceError, match="not a usable GenTL producer"):
        cam.open(timeout=2.0)
    assert not cam.is_open


def test_url_errors(ctx, tmp_path):
    with pytest.raises(DeviceURLError, match="does not exist"):
        create_device("camera", f"genicam://?cti={tmp_path}/none.cti", ctx)
    with pytest.raises(DeviceURLError, match="exposure_us"):
        create_device("camera", "genicam://?exposure_us=-5", ctx)
    with pytest.raises(DeviceURLError, match="unknown parameter"):
        create_device("camera", "genicam://?gain=3", ctx)
    cam = create_device("camera", "genicam://?serial=02-2110A&pixel_format=BayerRG8&width=1920"
                        "&height=1080", ctx)
    assert isinstance(cam, GenICamCamera)
    assert cam.serial == "02-2110A"
    assert cam.features == {"PixelFormat": "BayerRG8", "Width": 1920, "Height": 1080}
