"""GenICam / GigE Vision cameras (e.g. the paper's Allied Vision Prosilica GT1910) via Harvesters.

URL::

    genicam://?cti=/opt/VimbaX/cti/VimbaGigETL.cti&serial=02-2110A-06001
    genicam://?serial=...&pixel_format=BayerRG8&exposure_us=8000&width=1920&height=1080

``cti`` is the GenTL producer (the vendor's transport-layer library); without it the
producers listed in ``GENICAM_GENTL64_PATH`` are used, as GenTL specifies. ``serial`` (or
``index``, default 0) picks the camera; ``pixel_format``, ``exposure_us``, ``width``,
``height`` and ``fps`` are written to the camera's node map when given.

Timestamps: the camera stamps each frame with its own clock (``timestamp_ns``); the
driver maps it onto the session clock with the one device-clock mapper
(:class:`~errloop.devices.clock_sync.DeviceClockMap`, from arrivals: the least-delayed
recent frame), so a frame's time is its
exposure, not its arrival after the network and the producer's queue.

Needs the ``genicam`` extra (``pip install 'errloop[genicam]'``, which installs
``harvesters``) and the camera vendor's GenTL producer.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any, Self

import numpy as np

from errloop.devices.base import Camera, DeviceContext, DeviceError, Frame
from errloop.devices.cameras.frame_queue import FrameQueue, start_grabber, stop_grabber
from errloop.devices.clock_sync import DeviceClockMap
from errloop.devices.url import DeviceURL

__all__ = ["GenICamCamera", "to_rgb"]

GENTL_PATH_VARIABLE = "GENICAM_GENTL64_PATH"
#: Bayer layouts: position of (red, blue) in the 2x2 tile as (row, col).
_BAYER = {"BayerRG8": ((0, 0), (1, 1)), "BayerBG8": ((1, 1), (0, 0)),
          "BayerGR8": ((0, 1), (1, 0)), "BayerGB8": ((1, 0), (0, 1))}
_OPENCV_BAYER = {"BayerRG8": "BG", "BayerBG8": "RG", "BayerGR8": "GB", "BayerGB8": "GR"}


def to_rgb(data: np.ndarray, width: int, height: int, pixel_format: str) -> np.ndarray:
    """A GenICam buffer (flat array) as (height, width, 3) uint8 RGB.

    Mono8/Mono10/Mono12/Mono16, RGB8, BGR8 and the 8-bit Bayer formats; Bayer tiles are
    demosaiced by OpenCV when available, else each 2x2 tile becomes one colour.
    """
    flat = np.asarray(data).reshape(-1)
    n = width * height
    if pixel_format == "Mono8":
        mono = flat[:n].reshape(height, width).astype(np.uint8)
        return np.repeat(mono[:, :, None], 3, axis=2)
    if pixel_format in ("Mono10", "Mono12", "Mono16"):
        bits = int(pixel_format[4:])
        mono = (flat[:n].reshape(height, width).astype(np.uint32) >> (bits - 8)).astype(np.uint8)
        return np.repeat(mono[:, :, None], 3, axis=2)
    if pixel_format in ("RGB8", "BGR8"):
        img = flat[: 3 * n].reshape(height, width, 3).astype(np.uint8)
        return img if pixel_format == "RGB8" else img[:, :, ::-1].copy()
    if pixel_format in _BAYER:
        if width % 2 or height % 2:
            raise DeviceError(f"{pixel_format} image needs even width and height, got "
                              f"{width}x{height}")
        raw = flat[:n].reshape(height, width).astype(np.uint8)
        try:
            import cv2
        except ImportError:
            return _bayer_tiles(raw, pixel_format)
        # OpenCV names a Bayer layout after its second row: GenICam's RG is OpenCV's BG
        code = getattr(cv2, f"COLOR_Bayer{_OPENCV_BAYER[pixel_format]}2RGB")
        return cv2.cvtColor(raw, code)
    raise DeviceError(f"pixel format {pixel_format!r} is not supported; set pixel_format= to "
                      "one of Mono8, Mono10, Mono12, Mono16, RGB8, BGR8, " + ", ".join(_BAYER))


def _bayer_tiles(raw: np.ndarray, pixel_format: str) -> np.ndarray:
    (rr, rc), (br, bc) = _BAYER[pixel_format]
    gr, gc = (rr, 1 - rc)
    g2r, g2c = (1 - rr, rc)
    red = raw[rr::2, rc::2].astype(np.uint16)
    blue = raw[br::2, bc::2].astype(np.uint16)
    green = (raw[gr::2, gc::2].astype(np.uint16) + raw[g2r::2, g2c::2]) // 2
    tiles = np.stack([red, green, blue], axis=2).astype(np.uint8)
    return np.repeat(np.repeat(tiles, 2, axis=0), 2, axis=1)


def _harvester_class() -> Any:
    try:
        from harvesters.core import Harvester
    except ImportError as exc:
        raise DeviceError(
            "GenICam cameras need Harvesters: pip install 'errloop[genicam]' "
            "(and the camera vendor's GenTL producer, a .cti file)"
        ) from exc
    return Harvester


def producer_files(cti: str | None) -> list[Path]:
    """The GenTL producers to load: ``cti`` or those on ``GENICAM_GENTL64_PATH``."""
    if cti:
        return [Path(cti)]
    found: list[Path] = []
    for folder in os.environ.get(GENTL_PATH_VARIABLE, "").split(os.pathsep):
        if folder and Path(folder).is_dir():
            found.extend(sorted(Path(folder).glob("*.cti")))
    if not found:
        raise DeviceError(
            f"no GenTL producer: give ?cti=/path/to/producer.cti or set {GENTL_PATH_VARIABLE} "
            "to the folder of the vendor's .cti (e.g. Vimba X's VimbaGigETL.cti)")
    return found


class GenICamCamera(Camera):
    scheme = "genicam"
    summary = "GenICam/GigE Vision via Harvesters (genicam://?cti=...&serial=...)"

    def __init__(
        self,
        context: DeviceContext,
        cti: str | None = None,
        serial: str | None = None,
        index: int = 0,
        features: dict[str, Any] | None = None,
        queue: int = 4,
        name: str = "",
    ) -> None:
        super().__init__(context, name or f"camera:genicam({serial or index})")
        self.cti, self.serial, self.index = cti, serial, index
        self.features = dict(features or {})
        self._queue = FrameQueue(self.name, queue)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._harvester: Any = None
        self._acquirer: Any = None
        self._resolution = (0, 0)
        self._rate = 0.0
        #: frames are stamped by the camera; the transfer delay drops out (one-way map)
        self.clock_map = DeviceClockMap(window=300)

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"cti", "serial", "index", "pixel_format", "exposure_us", "width",
                          "height", "fps", "queue"})
        cti = url.params.get("cti")
        if cti is not None and not Path(cti).is_file():
            raise url.error(f"GenTL producer {cti} does not exist")
        features: dict[str, Any] = {}
        if "pixel_format" in url.params:
            features["PixelFormat"] = url.params["pixel_format"]
        for key, node, kind in (("width", "Width", int), ("height", "Height", int),
                                ("exposure_us", "ExposureTime", float),
                                ("fps", "AcquisitionFrameRate", float)):
            if key in url.params:
                value = url.param(key, kind)
                if value <= 0:
                    raise url.error(f"parameter {key!r}={value}: expected > 0")
                features[node] = value
        return cls(context, cti=cti, serial=url.params.get("serial"),
                   index=url.param("index", int, 0), features=features,
                   queue=url.param("queue", int, 4))

    @property
    def resolution(self) -> tuple[int, int]:
        return self._resolution

    @property
    def frame_rate(self) -> float:
        return self._rate

    def _open(self, timeout: float) -> None:
        harvester_class = _harvester_class()
        files = producer_files(self.cti)
        harvester = harvester_class()
        try:
            for path in files:
                try:
                    harvester.add_file(str(path), check_existence=True, check_validity=True)
                except Exception as exc:  # Harvesters raises several types
                    raise DeviceError(f"{self.name}: {path} is not a usable GenTL producer "
                                      f"(the vendor's .cti library): {exc}") from exc
            harvester.update()
            devices = list(harvester.device_info_list)
            if not devices:
                raise DeviceError(f"{self.name}: no camera found by {[str(f) for f in files]} "
                                  "(check the cable, power, and that the camera's IP is on "
                                  "this PC's subnet)")
            key: Any = {"serial_number": self.serial} if self.serial else self.index
            try:
                acquirer = harvester.create(key)
            except (IndexError, ValueError) as exc:
                listed = [getattr(d, "serial_number", "?") for d in devices]
                raise DeviceError(f"{self.name}: camera {key!r} not found; cameras: {listed}"
                                  ) from exc
            nodes = acquirer.remote_device.node_map
            for node, value in self.features.items():
                try:
                    getattr(nodes, node).value = value
                except Exception as exc:  # name the feature that failed
                    acquirer.destroy()
                    raise DeviceError(f"{self.name}: cannot set {node}={value!r}: {exc}") from exc
            self._resolution = (int(nodes.Width.value), int(nodes.Height.value))
            rate = getattr(nodes, "AcquisitionFrameRate", None)
            self._rate = float(rate.value) if rate is not None else 0.0
            acquirer.start()
        except BaseException:
            harvester.reset()
            raise
        self._harvester, self._acquirer = harvester, acquirer
        self._thread = start_grabber(self._fetch_loop, f"{self.name}-fetch", self._stop,
                                     self._queue)
        try:
            self._queue.wait_first(timeout)
        except DeviceError:
            self._close()
            raise

    def _close(self) -> None:
        thread, self._thread = self._thread, None
        stop_grabber(thread, self._stop)
        if self._acquirer is not None:
            self._acquirer.stop()
            self._acquirer.destroy()
            self._acquirer = None
        if self._harvester is not None:
            self._harvester.reset()
            self._harvester = None

    def _fetch_loop(self) -> None:
        clock, index = self.context.clock, 0
        try:
            while not self._stop.is_set():
                try:
                    buffer = self._acquirer.fetch(timeout=0.5)
                except Exception as exc:  # the producer's timeout exception type varies
                    if "timeout" in type(exc).__name__.lower():
                        continue
                    raise
                with buffer:
                    host_t = clock.now()
                    component = buffer.payload.components[0]
                    image = to_rgb(component.data, component.width, component.height,
                                   str(component.data_format))
                    device_t = _device_time(buffer)
                t = self.clock_map.add_arrival(device_t, host_t) if device_t > 0 else host_t
                self._queue.put(Frame(image=image, t=t, index=index,
                                      meta={"device_t": device_t, "received_t": host_t}))
                index += 1
        except Exception as exc:  # noqa: BLE001 - re-raised by read()
            self._queue.fail(exc)

    def read(self, timeout: float) -> Frame:
        self._require_open()
        return self._queue.get(timeout)


def _device_time(buffer: Any) -> float:
    """The buffer's device timestamp in s; 0 when the producer has none (then: arrival time).

    Producers without timestamps raise GenTL's NotAvailable on reading it, not AttributeError.
    """
    try:
        return float(buffer.timestamp_ns) * 1e-9
    except Exception:  # noqa: BLE001 - the producer's exception types vary
        return 0.0
