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
"""

from __future__ import annotations

import asyncio
import hmac
import io
import ipaddress
import json
import logging
import secrets
import struct
import sys
import threading
import weakref
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from typing import Any, Self
from urllib.parse import urlsplit

import numpy as np
from aiohttp import WSMsgType, web

from errloop.core.learning.grids import Cell, Grid
from errloop.core.robot.overlay import Homography, default_homography
from errloop.core.runtime.clock import Clock
from errloop.core.runtime.config import SessionConfig
from errloop.core.runtime.events import ArrivalEvent, CursorShown, Event, EventBus, MovementOnset
from errloop.devices.base import Camera, Frame
from errloop.protocol.control import ControlState, SessionControl
from errloop.protocol.devices import DeviceSet
from errloop.ui.dashboard import Dashboard
from errloop.ui.overlay_check import OverlayCheck
from errloop.ui.scene import PersonScene, SceneState, grid_layout

__all__ = ["FRAME_HEADER", "UiServer", "is_loopback"]

log = logging.getLogger(__name__)

#: Binary video frames: little-endian float64 session time, uint32 frame index, then JPEG.
FRAME_HEADER = struct.Struct("<dI")
#: Operator push period for EEG and averages (seconds).
EEG_PUSH_PERIOD_S = 0.2
CONTROL_ACTIONS = ("start", "pause", "resume", "abort")
_STATIC_TYPES = {".js": "application/javascript", ".css": "text/css"}
_PAGE_HEADERS = {"Cache-Control": "no-store", "Referrer-Policy": "no-referrer"}


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _hostname(netloc: str) -> str | None:
    """The host name of a ``Host`` header or URL authority (``[::1]:80`` -> ``::1``)."""
    try:
        return urlsplit(f"//{netloc}").hostname
    except ValueError:
        return None


def _jpeg(image: np.ndarray, quality: int) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image[:, :, :3])).save(out, "JPEG", quality=quality)
    return out.getvalue()


@dataclass
class _PersonClient:
    ws: web.WebSocketResponse
    wants_frame: bool = True
    last_frame: int = -1
    display: bool = False  # holds the display token: may report draw times
    since_seq: int = 0  # the cursor change on screen when it connected (not its to report)
    visible: bool = True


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
        self.host, self.port = host, port
        #: Needed by the operator's page, its WebSocket and every control.
        self.token = token or secrets.token_urlsafe(18)
        #: Lets a person's view record display times (the URL the person's screen opens).
        self.display_token = display_token or secrets.token_urlsafe(18)
        if self.display_token == self.token:
            raise ValueError("the display token must differ from the operator's token")
        #: Host names besides loopback's under which browsers may reach the server.
        self.allowed_hosts = frozenset(h.strip("[]").lower() for h in allowed_hosts)
        if host not in ("", "0.0.0.0", "::"):
            self.allowed_hosts |= {host.lower()}
        self._static_names = frozenset(
            p.name for p in resources.files("errloop.ui").joinpath("static").iterdir()
            if p.name[p.name.rfind("."):] in _STATIC_TYPES)
        self.camera = camera
        size = camera.resolution if camera is not None else (640, 480)
        self.homography = homography or default_homography(size, diamond_radius)
        self.jpeg_quality = jpeg_quality
        #: Live overlay-vs-marker check on the video (None: no camera or no marker colour).
        self.overlay_check = (OverlayCheck(self.homography, marker_colour)
                              if camera is not None and marker_colour is not None else None)
        self._check_pushed = 0.0
        self.scene = PersonScene(line_length, diamond_radius)
        self._layout_sent = self.scene.state.grid.name  # new clients get it on connecting
        self.dashboard = Dashboard(eeg_seconds=eeg_seconds, average_channel=average_channel)
        self._announce = announce or (lambda line: print(line, file=sys.stderr, flush=True))
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._runner: web.AppRunner | None = None
        self._ready = threading.Event()
        self._stop_requested = False
        self._start_error: BaseException | None = None
        self._persons: dict[web.WebSocketResponse, _PersonClient] = {}
        self._reported_seq = 0  # the last cursor change whose display time was recorded
        self._operators: weakref.WeakSet[web.WebSocketResponse] = weakref.WeakSet()
        self._unsubscribe: Callable[[], None] | None = None
        self._frame: tuple[bytes, float, int] | None = None
        self._frame_thread: threading.Thread | None = None
        self._frame_stop = threading.Event()
        self._start_gate = threading.Event()
        self.errors: list[BaseException] = []  # failures of background work, newest last
        self.frames_sent = 0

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
    def url(self) -> str:
        host = self.host if ":" not in self.host else f"[{self.host}]"
        return f"http://{host}:{self.port}"

    def operator_url(self) -> str:
        return f"{self.url}/operator?token={self.token}"

    def person_url(self) -> str:
        """The person's view that records display times (open it on the person's screen)."""
        return f"{self.url}/?token={self.display_token}"

    def start(self, timeout: float = 10.0) -> None:
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._serve, name="ui-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise TimeoutError(f"GUI server did not start within {timeout} s")
        if self._start_error is not None:
            self._thread.join(timeout)
            self._thread = None
            raise OSError(f"GUI server cannot listen on {self.host}:{self.port}: "
                          f"{self._start_error}") from self._start_error
        self._unsubscribe = self.bus.subscribe(Event, self._on_event)
        if self.camera is not None:
            self._frame_thread = threading.Thread(target=self._pump_frames, name="ui-frames",
                                                  daemon=True)
            self._frame_thread.start()
        self._announce(f"person's view:   {self.person_url()}")
        self._announce(f"operator's view: {self.operator_url()}")

    def stop(self, timeout: float = 10.0) -> None:
        if self._thread is None:
            return
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        self._frame_stop.set()
        if self._frame_thread is not None:
            self._frame_thread.join(timeout)
            self._frame_thread = None
        loop = self._loop
        if loop is not None and not self._stop_requested:
            self._stop_requested = True
            loop.call_soon_threadsafe(loop.stop)
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError(f"GUI server thread did not stop within {timeout} s")
        self._thread = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def check(self) -> None:
        """Re-raise the first failure of the server's background work, if any."""
        if self.errors:
            raise RuntimeError(f"GUI server failed: {self.errors[0]!r}") from self.errors[0]

    def _serve(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(self._setup())
        except BaseException as exc:  # noqa: BLE001 - reported to start()
            self._start_error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        pusher = loop.create_task(self._push_operator_periodic())
        try:
            loop.run_forever()
        finally:
            pusher.cancel()
            loop.run_until_complete(self._teardown())
            loop.close()

    async def _setup(self) -> None:
        app = web.Application(middlewares=[self._check_host_and_origin])
        app.add_routes([
            web.get("/", self._page("person.html", operator=False)),
            web.get("/operator", self._page("operator.html", operator=True)),
            web.get("/static/{name}", self._static),
            web.get("/favicon.ico", _no_content),
            web.get("/ws/person", self._ws_person),
            web.get("/ws/operator", self._ws_operator),
        ])
        self._runner = web.AppRunner(app, handle_signals=False, access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        await site.start()
        server = getattr(site, "_server", None)
        if server is not None and server.sockets:
            self.port = server.sockets[0].getsockname()[1]

    async def _teardown(self) -> None:
        for ws in list(self._persons) + list(self._operators):
            await ws.close()
        if self._runner is not None:
            await self._runner.cleanup()

    # ------------------------------------------------------------ pushed data API

    def push_eeg(self, data: np.ndarray, timestamps: np.ndarray,
                 channel_names: Sequence[str], rate: float) -> None:
        """Hand the GUI the EEG the session just read (any thread; cheap, non-blocking)."""
        self.dashboard.push_eeg(data, timestamps, channel_names, rate)

    def push_qmaps(self, qmaps: Mapping[Cell, np.ndarray], grid: Grid,
                   guessed: Cell | None = None) -> None:
        """The learner's route maps (target cell -> Q[state, next state]) after a step."""
        self.dashboard.set_qmaps(qmaps, grid, guessed)
        self._send_operators(self.dashboard.qmaps_message())

    def set_health(self, device: str, **fields: Any) -> None:
        """Device figures shown to the operator: ``rate_hz=``, ``lost_samples=``, ``link=``..."""
        self.dashboard.set_health(device, **fields)
        self._send_operators(self.dashboard.health_message())

    def show(self, grid: Grid | None = None, target: Cell | None = None,
             target_visible: bool | None = None) -> None:
        """Set the person's grid/target explicitly (otherwise they follow the events)."""
        self._send_scene(self.scene.show(grid, target, target_visible))

    def wait_for_start(self, timeout: float) -> bool:
        """Block the session until the operator presses Start (True) or ``timeout`` (False)."""
        self.dashboard.awaiting_start = True
        self._send_operators(self.dashboard.state_message())
        started = self._start_gate.wait(timeout)
        self.dashboard.awaiting_start = False
        self._send_operators(self.dashboard.state_message())
        return started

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
            self._send_scene(new_scene)
        for name in self.dashboard.apply(event):
            self._send_operators(getattr(self.dashboard, f"{name}_message")())

    def _call(self, fn: Callable[..., Any], *args: Any) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(fn, *args)
            except RuntimeError:  # the loop closed between the check and the call
                pass

    def _send_scene(self, state: SceneState) -> None:
        """The scene to every person's view, preceded by the layout when the grid changed."""
        msgs = []
        if state.grid.name != self._layout_sent:
            self._layout_sent = state.grid.name
            msgs.append(grid_layout(state.grid, self.homography))
        msgs.append(state.to_message())
        for msg in msgs:
            self._call(self._broadcast, "person", json.dumps(msg))

    def _send_operators(self, message: dict[str, Any] | None) -> None:
        if message is not None:
            self._call(self._broadcast, "operator", json.dumps(message))

    def _broadcast(self, role: str, text: str) -> None:
        """Send to every client of ``role``; runs on the loop, which owns the client sets."""
        sockets = list(self._persons) if role == "person" else list(self._operators)
        for ws in sockets:
            if not ws.closed:
                asyncio.ensure_future(self._safe_send(ws, text))

    async def _safe_send(self, ws: web.WebSocketResponse, payload: str | bytes) -> None:
        try:
            if isinstance(payload, bytes):
                await ws.send_bytes(payload)
            else:
                await ws.send_str(payload)
        except (ConnectionError, RuntimeError) as exc:
            log.debug("GUI client went away: %s", exc)

    async def _push_operator_periodic(self) -> None:
        while True:
            await asyncio.sleep(EEG_PUSH_PERIOD_S)
            if not self._operators:
                continue
            for msg in (self.dashboard.eeg_message(), self.dashboard.averages_message()):
                if msg is not None:
                    self._broadcast("operator", json.dumps(msg))

    # ---------------------------------------------------------------------- video

    def _pump_frames(self) -> None:
        assert self.camera is not None
        while not self._frame_stop.is_set():
            try:
                frame: Frame = self.camera.read(timeout=1.0)
            except TimeoutError:
                continue
            except Exception as exc:  # noqa: BLE001 - surfaced through check()
                self.errors.append(exc)
                log.error("GUI video stopped: %s", exc)
                return
            self._frame = (_jpeg(frame.image, self.jpeg_quality), frame.t, frame.index)
            self._call(self._offer_frame)
            check = self.overlay_check
            if check is not None:
                check.frame(frame)
                if frame.t - self._check_pushed >= 1.0:
                    self._check_pushed = frame.t
                    self.set_health("overlay", **check.health())

    def _offer_frame(self) -> None:
        """Send the newest frame to every person client that drew its previous one."""
        if self._frame is None:
            return
        jpeg, t, index = self._frame
        payload = FRAME_HEADER.pack(t, index) + jpeg
        for client in list(self._persons.values()):
            if client.wants_frame and client.last_frame != index and not client.ws.closed:
                client.wants_frame, client.last_frame = False, index
                self.frames_sent += 1
                asyncio.ensure_future(self._safe_send(client.ws, payload))

    # ---------------------------------------------------------------------- HTTP

    def _host_allowed(self, name: str | None) -> bool:
        return name is not None and (is_loopback(name) or name.lower() in self.allowed_hosts)

    @web.middleware
    async def _check_host_and_origin(self, request: web.Request, handler: Any) -> Any:
        """DNS rebinding and cross-origin pages: refused before any handler runs."""
        host = request.headers.get("Host", "")
        if not self._host_allowed(_hostname(host)):
            raise web.HTTPForbidden(text=f"Host {host[:100]!r} is not a name of this GUI "
                                         "(loopback, or [gui] allowed_hosts)")
        origin = request.headers.get("Origin")
        if origin is not None:
            parts = urlsplit(origin) if origin.isascii() else None
            if (parts is None or parts.scheme not in ("http", "https")
                    or parts.netloc.lower() != host.lower()):
                raise web.HTTPForbidden(text=f"cross-origin request from {origin[:100]!r}")
        return await handler(request)

    @staticmethod
    def _holds(request: web.Request, token: str) -> bool:
        given = request.query.get("token") or request.headers.get("X-Errloop-Token", "")
        return hmac.compare_digest(given.encode(), token.encode())

    def _authorised(self, request: web.Request) -> bool:
        return self._holds(request, self.token)

    def _page(self, name: str, operator: bool) -> Callable[[web.Request], Any]:
        async def handler(request: web.Request) -> web.StreamResponse:
            if operator and not self._authorised(request):
                raise web.HTTPUnauthorized(text="operator's view: add ?token=<the token "
                                                "printed when the session started>")
            return web.Response(text=_read_static(name), content_type="text/html",
                                headers=_PAGE_HEADERS)

        return handler

    async def _static(self, request: web.Request) -> web.StreamResponse:
        name = request.match_info["name"]
        if name not in self._static_names:  # only the shipped files: no path is ever built
            raise web.HTTPNotFound()
        return web.Response(text=_read_static(name),
                            content_type=_STATIC_TYPES[name[name.rfind("."):]],
                            headers=_PAGE_HEADERS)

    # ---------------------------------------------------------------- WebSockets

    def _hello(self, role: str) -> dict[str, Any]:
        return {"type": "hello", "role": role, "server_t": self.clock.now(),
                "video": self.camera is not None, "size": list(self.homography.size)}

    async def _ws_person(self, request: web.Request) -> web.StreamResponse:
        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        client = _PersonClient(ws, display=self._holds(request, self.display_token),
                               since_seq=self.scene.state.cursor_seq)
        # registered first: every change from now on is broadcast to it as well
        self._persons[ws] = client
        self._display_health()
        try:
            await ws.send_json(self._hello("person"))
            await ws.send_json(grid_layout(self.scene.state.grid, self.homography))
            await ws.send_json(self.scene.state.to_message())
            self._offer_frame()
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                reply = self._person_message(client, msg.data)
                if reply is not None:
                    await ws.send_json(reply)
        finally:
            self._persons.pop(ws, None)
            self._display_health()
        return ws

    def _display_health(self) -> None:
        """The operator sees whether a person's view (the display) is connected and on screen;
        ``viewers``: other connections, which see the scene but record nothing."""
        clients = [c for c in self._persons.values() if c.display]
        visible = sum(c.visible for c in clients)
        link = "ok" if visible else ("hidden" if clients else "disconnected")
        self.set_health("person's view", condition=link, connected=len(clients),
                        visible=visible, viewers=len(self._persons) - len(clients))

    def _person_message(self, client: _PersonClient, text: str) -> dict[str, Any] | None:
        """The person's page may only sync clocks, ask for frames and report draw times."""
        try:
            msg = json.loads(text)
            kind = msg["type"]
        except (ValueError, KeyError, TypeError):
            return {"type": "error", "error": "expected a JSON object with a 'type'"}
        if kind == "sync":
            return {"type": "sync", "id": msg.get("id"), "client_t": msg.get("client_t"),
                    "server_t": self.clock.now()}
        if kind == "frame_ack":
            client.wants_frame = True
            self._offer_frame()
            return None
        if kind in ("drawn", "visibility") and not client.display:
            return {"type": "error", "error": f"{kind!r} needs the display token (open the "
                                              "person's view from the URL printed at start)"}
        if kind == "drawn":
            return self._drawn(client, msg)
        if kind == "visibility":
            client.visible = msg.get("visible") is True
            self._display_health()
            return None
        return {"type": "error", "error": f"the person's view is read-only; {kind!r} refused"}

    def _drawn(self, client: _PersonClient, msg: dict[str, Any]) -> dict[str, Any] | None:
        """Record the display time of the cursor change the server last sent: once, from
        the first display that drew it."""
        state = self.scene.state
        try:
            seq, t = int(msg["seq"]), float(msg["t"])
        except (KeyError, TypeError, ValueError):
            return {"type": "error", "error": "'drawn' needs 'seq' and 't'"}
        now = self.clock.now()
        if (seq != state.cursor_seq or seq <= max(self._reported_seq, client.since_seq)
                or state.cursor is None):
            return None  # stale (the cursor moved again since), or recorded already
        if not np.isfinite(t) or t > now + 0.05 or t < now - 10.0:
            return {"type": "error", "error": f"draw time {t} is not within the last 10 s"}
        self._reported_seq = seq
        event = CursorShown(t=t, trial=state.trial, cell=state.cursor, source="display")
        try:
            self.bus.publish(event)
        except Exception as exc:  # noqa: BLE001 - a subscriber failed; keep serving
            self.errors.append(exc)
            log.error("recording a display time failed: %s", exc)
        return {"type": "recorded", "seq": seq, "t": t}

    async def _ws_operator(self, request: web.Request) -> web.StreamResponse:
        if not self._authorised(request):
            raise web.HTTPUnauthorized(text="operator's WebSocket needs ?token=")
        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        self._operators.add(ws)
        try:
            await ws.send_json(self._hello("operator"))
            for m in self.dashboard.all_messages():
                await ws.send_json(m)
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    await ws.send_json(self._operator_message(msg.data))
        finally:
            self._operators.discard(ws)
        return ws

    def _operator_message(self, text: str) -> dict[str, Any]:
        """Operator commands: session control only (start/pause/resume/abort)."""
        try:
            msg = json.loads(text)
            kind, action = msg["type"], msg.get("action")
        except (ValueError, KeyError, TypeError, AttributeError):
            return {"type": "error", "error": "expected a JSON object with a 'type'"}
        if kind != "control" or action not in CONTROL_ACTIONS:
            return {"type": "error",
                    "error": f"unknown request {kind!r}/{action!r}; the GUI only controls the "
                             f"session ({', '.join(CONTROL_ACTIONS)})"}
        if msg.get("confirmed") is not True:
            return {"type": "error", "error": f"{action} needs confirmed=true"}
        if action == "start":
            self._start_gate.set()
        else:
            getattr(self.control, action)("operator (GUI)")
        return {"type": "control", "action": action, "state": self.control.state.value,
                "ok": action != "resume" or self.control.state is ControlState.RUNNING}


async def _no_content(request: web.Request) -> web.Response:
    return web.Response(status=204)


def _read_static(name: str) -> str:
    return resources.files("errloop.ui").joinpath("static", name).read_text(encoding="utf-8")
