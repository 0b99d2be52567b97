"""The person's channel: the scene and the video to every person's view, and the display
times a view reports back (recorded as ``CursorShown(source="display")``).

The person's page is read-only: it may sync clocks, ask for the next frame and — with the
display token — report when it drew a cursor change and whether it is on screen.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from aiohttp import WSMsgType, web

from errloop.core.robot.overlay import Homography
from errloop.core.runtime.clock import Clock
from errloop.core.runtime.events import CursorShown, EventBus
from errloop.devices.base import Camera, Frame
from errloop.ui.overlay_check import OverlayCheck
from errloop.ui.scene import PersonScene, SceneState, grid_layout
from errloop.ui.transport import WebTransport

__all__ = ["FRAME_HEADER", "PersonChannel"]

log = logging.getLogger(__name__)

#: Binary video frames: little-endian float64 session time, uint32 frame index, then JPEG.
FRAME_HEADER = struct.Struct("<dI")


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


class PersonChannel:
    """Every person's socket: scene, layout and frames out; draw times in."""

    def __init__(
        self,
        transport: WebTransport,
        scene: PersonScene,
        homography: Homography,
        clock: Clock,
        bus: EventBus,
        display_token: str,
        hello: Callable[[str], dict[str, Any]],
        set_health: Callable[..., None],
        errors: list[BaseException],
        camera: Camera | None = None,
        jpeg_quality: int = 80,
        overlay_check: OverlayCheck | None = None,
    ) -> None:
        self.transport, self.scene, self.homography = transport, scene, homography
        self.clock, self.bus, self.display_token = clock, bus, display_token
        self._hello, self._set_health, self.errors = hello, set_health, errors
        self.camera, self.jpeg_quality, self.overlay_check = camera, jpeg_quality, overlay_check
        self._layout_sent = scene.state.grid.name  # new clients get it on connecting
        self._persons: dict[web.WebSocketResponse, _PersonClient] = {}
        self._reported_seq = 0  # the last cursor change whose display time was recorded
        self._frame: tuple[bytes, float, int] | None = None
        self._frame_thread: threading.Thread | None = None
        self._frame_stop = threading.Event()
        self._check_pushed = 0.0
        self.frames_sent = 0
        transport.add_channel([web.get("/ws/person", self._ws)], self._close_all)

    # ------------------------------------------------------------------- scene

    def send_scene(self, state: SceneState) -> None:
        """The scene to every person's view, preceded by the layout when the grid changed."""
        msgs = []
        if state.grid.name != self._layout_sent:
            self._layout_sent = state.grid.name
            msgs.append(grid_layout(state.grid, self.homography))
        msgs.append(state.to_message())
        for msg in msgs:
            self.transport.call(self._broadcast, json.dumps(msg))

    def _broadcast(self, text: str) -> None:
        """Runs on the loop, which owns the client set."""
        for ws in list(self._persons):
            if not ws.closed:
                asyncio.ensure_future(self.transport.safe_send(ws, text))

    async def _close_all(self) -> None:
        for ws in list(self._persons):
            await ws.close()

    # ------------------------------------------------------------------- video

    def start_video(self) -> None:
        if self.camera is not None:
            self._frame_thread = threading.Thread(target=self._pump_frames, name="ui-frames",
                                                  daemon=True)
            self._frame_thread.start()

    def stop_video(self, timeout: float) -> None:
        self._frame_stop.set()
        if self._frame_thread is not None:
            self._frame_thread.join(timeout)
            self._frame_thread = None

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
            self.transport.call(self._offer_frame)
            check = self.overlay_check
            if check is not None:
                check.frame(frame)
                if frame.t - self._check_pushed >= 1.0:
                    self._check_pushed = frame.t
                    self._set_health("overlay", **check.health())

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
                asyncio.ensure_future(self.transport.safe_send(client.ws, payload))

    # --------------------------------------------------------------- WebSocket

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        client = _PersonClient(ws, display=self.transport.holds(request, self.display_token),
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
                reply = self.message(client, msg.data)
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
        self._set_health("person's view", condition=link, connected=len(clients),
                         visible=visible, viewers=len(self._persons) - len(clients))

    def message(self, client: _PersonClient, text: str) -> dict[str, Any] | None:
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
