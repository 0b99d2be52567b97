"""The operator's channel: the dashboard pushed to every operator's WebSocket, and the
session controls (start/pause/resume/abort) taken from it — nothing else."""

from __future__ import annotations

import asyncio
import json
import threading
import weakref
from collections.abc import Callable, Iterable
from typing import Any

from aiohttp import WSMsgType, web

from errloop.protocol.control import ControlState, SessionControl
from errloop.ui.dashboard import Dashboard
from errloop.ui.transport import WebTransport

__all__ = ["CONTROL_ACTIONS", "EEG_PUSH_PERIOD_S", "OperatorChannel"]

#: Operator push period for EEG and averages (seconds).
EEG_PUSH_PERIOD_S = 0.2
CONTROL_ACTIONS = ("start", "pause", "resume", "abort")


class OperatorChannel:
    """Every operator's socket (the operator's token required), fed from the dashboard."""

    def __init__(self, transport: WebTransport, dashboard: Dashboard, control: SessionControl,
                 hello: Callable[[str], dict[str, Any]]) -> None:
        self.transport, self.dashboard, self.control = transport, dashboard, control
        self._hello = hello
        self._operators: weakref.WeakSet[web.WebSocketResponse] = weakref.WeakSet()
        self._start_gate = threading.Event()
        transport.add_channel([web.get("/ws/operator", self._ws)], self._close_all,
                              self._push_periodic)

    def send(self, message: dict[str, Any] | None) -> None:
        """A message to every operator (any thread)."""
        if message is not None:
            self.transport.call(self._broadcast, json.dumps(message))

    def dashboard_changed(self, names: Iterable[str]) -> None:
        """Send the dashboard messages the last event changed (``state``, ``health``, ...)."""
        for name in names:
            self.send(self.dashboard.message(name))

    def set_health(self, device: str, **fields: Any) -> None:
        self.dashboard.set_health(device, **fields)
        self.send(self.dashboard.health_message())

    def wait_for_start(self, timeout: float) -> bool:
        self.dashboard.awaiting_start = True
        self.send(self.dashboard.state_message())
        started = self._start_gate.wait(timeout)
        self.dashboard.awaiting_start = False
        self.send(self.dashboard.state_message())
        return started

    def _broadcast(self, text: str) -> None:
        """Runs on the loop, which owns the socket set."""
        for ws in list(self._operators):
            if not ws.closed:
                asyncio.ensure_future(self.transport.safe_send(ws, text))

    async def _push_periodic(self) -> None:
        while True:
            await asyncio.sleep(EEG_PUSH_PERIOD_S)
            if not self._operators:
                continue
            for msg in (self.dashboard.eeg_message(), self.dashboard.averages_message()):
                if msg is not None:
                    self._broadcast(json.dumps(msg))

    async def _close_all(self) -> None:
        for ws in list(self._operators):
            await ws.close()

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        if not self.transport.authorised(request):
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
                    await ws.send_json(self.message(msg.data))
        finally:
            self._operators.discard(ws)
        return ws

    def message(self, text: str) -> dict[str, Any]:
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
            {"pause": self.control.pause, "resume": self.control.resume,
             "abort": self.control.abort}[action]("operator (GUI)")
        return {"type": "control", "action": action, "state": self.control.state.value,
                "ok": action != "resume" or self.control.state is ControlState.RUNNING}
