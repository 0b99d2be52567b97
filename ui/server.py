"""The session's web GUI: the person's view and the operator's view, over HTTP + WebSocket.

:class:`UiServer` runs an aiohttp server on its own thread and event loop. It listens on
the session's :class:`~errloop.core.runtime.events.EventBus` (the person's scene and the operator's
dashboard follow the events) and takes pushed data the bus does not carry: EEG chunks
(:meth:`UiServer.push_eeg`), Q-maps (:meth:`UiServer.push_qmaps`), device figures
(:meth:`UiServer.set_health`) and camera frames (a :class:`~errloop.devices.base.Camera`).

- ``/`` — the person's view: video, grid, green target, red cursor; read-only. The browser
  reports when it drew each cursor change (its ``requestAnimationFrame`` time mapped to the
  session clock through a clock-sync handshake); the server publishes those as
  ``CursorShown(source="display")``.
- ``/operator`` — phase, trial, controls (start/pause/resume/abort through
  :class:`~errloop.protocol.control.SessionControl`), health, EEG, averages, decoder outputs,
  Q-maps, learning curves.

Every request must name the server by a loopback name (``localhost``, ``127.x.x.x``,
``[::1]``), its bind address or one of ``allowed_hosts`` in its ``Host`` header, and any
``Origin`` must be the server itself: a page from elsewhere in the operator's browser
(cross-origin WebSocket) and a DNS-rebound name get 403. The operator's page, its
WebSocket and every control need the operator token, on loopback too; a person's view
records display times only with the display token. Both tokens are in the URLs printed at
start-up. The server holds no reference to the manipulator: nothing in the UI can move
the robot.

The jobs live in their own modules: :mod:`.transport` (HTTP, WebSockets, the request
guard), :mod:`.person_channel` (scene, video, display times), :mod:`.operator_channel`
(dashboard, controls); this module wires them to the session.
"""

from __future__ import annotations

import secrets
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Self

import numpy as np

from errloop.core.learning.grids import Cell, Grid
from errloop.core.robot.overlay import Homography, default_homography
from errloop.core.runtime.clock import Clock
from errloop.core.runtime.config import SessionConfig
from errloop.core.runtime.events import ArrivalEvent, Event, EventBus, MovementOnset
from errloop.devices.base import Camera
from errloop.protocol.control import SessionControl
from errloop.protocol.devices import DeviceSet
from errloop.ui.dashboard import Dashboard
from errloop.ui.operator_channel import OperatorChannel
from errloop.ui.overlay_check import OverlayCheck
from errloop.ui.person_channel import FRAME_HEADER, PersonChannel
from errloop.ui.scene import PersonScene
from errloop.ui.transport import WebTransport, is_loopback

__all__ = ["FRAME_HEADER", "UiServer", "is_loopback"]


class UiServer:
    """The GUI of one session; ``start()`` serves it, ``stop()`` shuts it down (idempotent).

    ``clock`` must run in real time (a WallClock): display times are mapped onto it.
    ``port=0`` picks a free port (see :attr:`url`).
    """

    def __init__(
        self,
        bus: EventBus,
        control: SessionControl,
        clock: Clock,
        host: str = "127.0.0.1",
        port: int = 8765,
        *,
        token: str | None = None,
        display_token: str | None = None,
        allowed_hosts: Sequence[str] = (),
        camera: Camera | None = None,
        homography: Homography | None = None,
        line_length: int = 7,
        diamond_radius: int = 3,
        jpeg_quality: int = 80,
        eeg_seconds: float = 5.0,
        average_channel: str = "FCz",
        marker_colour: Sequence[int] | None = (230, 13, 13),
        announce: Callable[[str], None] | None = None,
    ) -> None:
        if not clock.realtime:
            raise ValueError("the GUI needs a real-time session clock (display times are "
                             "mapped onto it): run the session with --realtime")
        self.bus, self.control, self.clock = bus, control, clock
        token = token or secrets.token_urlsafe(18)
        #: Lets a person's view record display times (the URL the person's screen opens).
        self.display_token = display_token or secrets.token_urlsafe(18)
        if self.display_token == token:
            raise ValueError("the display token must differ from the operator's token")
        self.transport = WebTransport(host, port, token, allowed_hosts)
        self.camera = camera
        size = camera.resolution if camera is not None else (640, 480)
        self.homography = homography or default_homography(size, diamond_radius)
        #: Live overlay-vs-marker check on the video (None: no camera or no marker colour).
        self.overlay_check = (OverlayCheck(self.homography, marker_colour)
                              if camera is not None and marker_colour is not None else None)
        self.scene = PersonScene(line_length, diamond_radius)
        self.dashboard = Dashboard(eeg_seconds=eeg_seconds, average_channel=average_channel)
        self._announce = announce or (lambda line: print(line, file=sys.stderr, flush=True))
        self.errors: list[BaseException] = []  # failures of background work, newest last
        self.operators = OperatorChannel(self.transport, self.dashboard, control, self._hello)
        self.persons = PersonChannel(
            self.transport, self.scene, self.homography, clock, bus, self.display_token,
            self._hello, self.operators.set_health, self.errors, camera=camera,
            jpeg_quality=jpeg_quality, overlay_check=self.overlay_check)
        self._unsubscribe: Callable[[], None] | None = None

    @classmethod
    def for_session(cls, config: SessionConfig, bus: EventBus, control: SessionControl,
                    clock: Clock, devices: DeviceSet, **kwargs: Any) -> UiServer:
        """The GUI as the config's ``[gui]`` section describes it, on the session's devices
        (overlay: ``gui.overlay``, else the simulated camera's projection, else a plain
        layout). ``kwargs`` override (``token=``, ``announce=``...)."""
        from errloop.ui.calibrate import session_overlay

        options: dict[str, Any] = {
            "camera": devices.camera,
            "homography": session_overlay(config, devices.camera, devices.manipulator),
            "line_length": config.training.grid_length,
            "diamond_radius": config.testing.grid_radius,
            "eeg_seconds": config.gui.eeg_seconds,
        }
        options.update(kwargs)
        options.setdefault("allowed_hosts", config.gui.allowed_hosts)
        host = options.pop("host", config.gui.host)
        port = options.pop("port", config.gui.port)
        return cls(bus, control, clock, host, port, **options)

    # ----------------------------------------------------------------- lifecycle

    @property
    def host(self) -> str:
        return self.transport.host

    @property
    def port(self) -> int:
        return self.transport.port

    @property
    def token(self) -> str:
        """Needed by the operator's page, its WebSocket and every control."""
        return self.transport.token

    @property
    def allowed_hosts(self) -> frozenset[str]:
        return self.transport.allowed_hosts

    @property
    def frames_sent(self) -> int:
        return self.persons.frames_sent

    @property
    def url(self) -> str:
        return self.transport.url

    def operator_url(self) -> str:
        return f"{self.url}/operator?token={self.token}"

    def person_url(self) -> str:
        """The person's view that records display times (open it on the person's screen)."""
        return f"{self.url}/?token={self.display_token}"

    def start(self, timeout: float = 10.0) -> None:
        if self.transport.started:
            return
        self.transport.start(timeout)
        self._unsubscribe = self.bus.subscribe(Event, self._on_event)
        self.persons.start_video()
        self._announce(f"person's view:   {self.person_url()}")
        self._announce(f"operator's view: {self.operator_url()}")

    def stop(self, timeout: float = 10.0) -> None:
        if not self.transport.started:
            return
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        self.persons.stop_video(timeout)
        self.transport.stop(timeout)

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def check(self) -> None:
        """Re-raise the first failure of the server's background work, if any."""
        if self.errors:
            raise RuntimeError(f"GUI server failed: {self.errors[0]!r}") from self.errors[0]

    # ------------------------------------------------------------ pushed data API

    def push_eeg(self, data: np.ndarray, timestamps: np.ndarray,
                 channel_names: Sequence[str], rate: float) -> None:
        """Hand the GUI the EEG the session just read (any thread; cheap, non-blocking)."""
        self.dashboard.push_eeg(data, timestamps, channel_names, rate)

    def push_qmaps(self, qmaps: Mapping[Cell, np.ndarray], grid: Grid,
                   guessed: Cell | None = None) -> None:
        """The learner's route maps (target cell -> Q[state, next state]) after a step."""
        self.dashboard.set_qmaps(qmaps, grid, guessed)
        self.operators.send(self.dashboard.qmaps_message())

    def set_health(self, device: str, **fields: Any) -> None:
        """Device figures shown to the operator: ``rate_hz=``, ``lost_samples=``, ``link=``..."""
        self.operators.set_health(device, **fields)

    def show(self, grid: Grid | None = None, target: Cell | None = None,
             target_visible: bool | None = None) -> None:
        """Set the person's grid/target explicitly (otherwise they follow the events)."""
        self.persons.send_scene(self.scene.show(grid, target, target_visible))

    def wait_for_start(self, timeout: float) -> bool:
        """Block the session until the operator presses Start (True) or ``timeout`` (False)."""
        return self.operators.wait_for_start(timeout)

    # ------------------------------------------------------------- event handling

    def _on_event(self, event: Event) -> None:
        """Runs in the publisher's thread: update the models, hand sending to the loop."""
        if self.overlay_check is not None:
            if isinstance(event, ArrivalEvent):
                self.overlay_check.arrived(event.cell, event.t)
            elif isinstance(event, MovementOnset):
                self.overlay_check.moving()
        new_scene = self.scene.apply(event)
        if new_scene is not None:
            self.persons.send_scene(new_scene)
        self.operators.dashboard_changed(self.dashboard.apply(event))

    def _hello(self, role: str) -> dict[str, Any]:
        return {"type": "hello", "role": role, "server_t": self.clock.now(),
                "video": self.camera is not None, "size": list(self.homography.size)}
