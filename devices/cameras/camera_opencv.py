"""Cameras through OpenCV's ``VideoCapture``: USB/V4L2 devices, video files, RTSP, GStreamer.

URLs::

    opencv://0                                  device index 0 (e.g. /dev/video0)
    opencv:///data/session.mp4?loop=1           a video file, played at its frame rate
    opencv://?source=rtsp://10.0.0.5/stream     anything VideoCapture opens (URL, pipeline)
    opencv://?source=v4l2src ! videoconvert ! appsink&api=gstreamer

Parameters: ``width``, ``height``, ``fps`` (requested from live devices), ``api`` (``any``,
``ffmpeg``, ``gstreamer``, ``v4l2``), ``loop`` (files: start again at the end), ``pace``
(files: deliver at the file's frame rate, default 1), ``latency_s`` (subtracted from the
grab time of live sources: the capture-to-driver delay), ``queue`` (frames kept for a
slow reader; older ones are dropped and counted in ``Frame.meta["dropped"]``).

A grabber thread reads continuously so the device's own buffer never fills with stale
frames; each frame is stamped on the session clock when it was grabbed (live) or at its
place in the file (paced playback). Needs the ``camera`` extra (``opencv-python-headless``).
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any, Self

import numpy as np

from errloop.devices.base import Camera, DeviceContext, DeviceError, Frame
from errloop.devices.cameras.frame_queue import FrameQueue, start_grabber, stop_grabber
from errloop.devices.url import DeviceURL

__all__ = ["OpenCVCamera"]

_APIS = {"any": "CAP_ANY", "ffmpeg": "CAP_FFMPEG", "gstreamer": "CAP_GSTREAMER",
         "v4l2": "CAP_V4L2"}


def _cv2() -> Any:
    try:
        import cv2
    except ImportError as exc:
        raise DeviceError(
            "the OpenCV camera needs OpenCV: pip install 'errloop[camera]'"
        ) from exc
    return cv2


class OpenCVCamera(Camera):
    scheme = "opencv"
    summary = "OpenCV VideoCapture: opencv://0, opencv:///file.mp4, opencv://?source=rtsp://..."

    def __init__(
        self,
        context: DeviceContext,
        source: int | str,
        *,
        api: str = "any",
        size: tuple[int, int] | None = None,
        fps: float | None = None,
        loop: bool = False,
        pace: bool = True,
        latency_s: float = 0.0,
        queue: int = 4,
        name: str = "",
    ) -> None:
        super().__init__(context, name or f"camera:opencv({source})")
        if api not in _APIS:
            raise ValueError(f"api {api!r}: expected one of {sorted(_APIS)}")
        self.source, self.api, self.size, self.fps = source, api, size, fps
        self.loop, self.pace, self.latency_s = loop, pace, latency_s
        self.is_file = isinstance(source, str) and Path(source).is_file()
        self._queue = FrameQueue(self.name, queue)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._cap: Any = None
        self._resolution = (0, 0)
        self._rate = 0.0
        self._index = 0

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"source", "api", "width", "height", "fps", "loop", "pace",
                          "latency_s", "queue"})
        source: int | str
        if "source" in url.params:
            source = url.params["source"]
        elif url.host and not url.path.strip("/"):
            try:
                source = int(url.host)
            except ValueError:
                raise url.error(f"device index {url.host!r}: expected an integer, e.g. "
                                "opencv://0") from None
        elif url.path:
            source = url.path
            if not Path(source).is_file():
                raise url.error(f"video file {source} does not exist")
        else:
            raise url.error("expected a device index (opencv://0), a file (opencv:///x.mp4) "
                            "or ?source=")
        api = url.param("api", str, "any")
        if api not in _APIS:
            raise url.error(f"parameter 'api'={api!r}: expected one of {sorted(_APIS)}")
        width, height = url.param("width", int, 0), url.param("height", int, 0)
        if (width > 0) != (height > 0) or width < 0 or height < 0:
            raise url.error("give both 'width' and 'height' (> 0), or neither")
        fps = url.param("fps", float, 0.0)
        queue = url.param("queue", int, 4)
        if queue < 1:
            raise url.error(f"parameter 'queue'={queue}: expected >= 1")
        return cls(context, source, api=api, size=(width, height) if width else None,
                   fps=fps or None, loop=url.param("loop", bool, False),
                   pace=url.param("pace", bool, True),
                   latency_s=url.param("latency_s", float, 0.0), queue=queue)

    # ----------------------------------------------------------------- lifecycle

    def _open(self, timeout: float) -> None:
        cv2 = _cv2()
        cap = cv2.VideoCapture(self.source, getattr(cv2, _APIS[self.api]))
        if not cap.isOpened():
            cap.release()
            raise DeviceError(f"{self.name}: OpenCV cannot open {self.source!r} "
                              f"(api={self.api})")
        if self.size is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size[1])
        if self.fps is not None and not self.is_file:
            cap.set(cv2.CAP_PROP_FPS, self.fps)
        self._cap = cap
        self._rate = float(self.fps or cap.get(cv2.CAP_PROP_FPS) or 30.0)
        self._resolution = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                            int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        self._index = 0
        self._thread = start_grabber(self._grab_loop, f"{self.name}-grab", self._stop,
                                     self._queue)
        try:
            self._queue.wait_first(timeout)
        except DeviceError:
            self._shutdown()
            raise

    def _shutdown(self) -> None:
        stop_grabber(self._thread, self._stop)
        self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _close(self) -> None:
        self._shutdown()

    # ------------------------------------------------------------------- frames

    @property
    def resolution(self) -> tuple[int, int]:
        return self._resolution

    @property
    def frame_rate(self) -> float:
        return self._rate

    def _grab_loop(self) -> None:
        cv2 = _cv2()
        clock = self.context.clock
        t0 = clock.now()
        file_index = 0
        try:
            while not self._stop.is_set():
                if self.is_file and self.pace:
                    due = t0 + file_index / self._rate
                    if self._stop.wait(max(0.0, due - clock.now())):
                        return
                ok, bgr = self._cap.read()
                grabbed = clock.now()
                if not ok:
                    if self.is_file and self.loop and file_index > 0:
                        self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                        t0, file_index = t0 + file_index / self._rate, 0
                        continue
                    self._queue.end(f"end of video ({self._index} frames)")
                    return
                t = (t0 + file_index / self._rate if self.is_file and self.pace
                     else grabbed - self.latency_s)
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if bgr.ndim == 3 else np.repeat(
                    bgr[:, :, None], 3, axis=2)
                if self._index == 0:  # what the device really delivers
                    self._resolution = (rgb.shape[1], rgb.shape[0])
                self._queue.put(Frame(image=rgb, t=t, index=self._index,
                                      meta={"source": str(self.source), "file_frame": file_index}))
                self._index += 1
                file_index += 1
        except Exception as exc:  # noqa: BLE001 - re-raised by read()
            self._queue.fail(exc)

    @property
    def dropped(self) -> int:
        """Frames a slow reader lost (the oldest go first)."""
        return self._queue.dropped

    def read(self, timeout: float) -> Frame:
        """The oldest undelivered frame; ``meta["dropped"]`` counts frames a slow reader lost."""
        self._require_open()
        return self._queue.get(timeout)
