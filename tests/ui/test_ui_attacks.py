"""Attacks on the GUI from the operator's own machine (loopback): another web page in the
browser (cross-origin WebSocket), DNS rebinding (a foreign Host), unauthenticated clients
forging display times, and malformed static paths."""

from __future__ import annotations

import asyncio
import json
import logging
import socket
from urllib.parse import parse_qs, urlsplit

import aiohttp
import pytest

from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import CursorShown, EventBus, EventLog
from errloop.protocol.control import ControlState, SessionControl
from errloop.ui.server import UiServer

pytestmark = pytest.mark.timeout(60)

EVIL = "http://evil.example"


@pytest.fixture
def ui():
    clock, bus = WallClock(), EventBus()
    control = SessionControl(clock, bus)
    lines: list[str] = []
    server = UiServer(bus, control, clock, port=0, announce=lines.append)
    server.start()
    server.lines = lines
    yield server
    server.stop()
    server.check()


def _token(url: str) -> str:
    return parse_qs(urlsplit(url).query)["token"][0]


def _ws(ui: UiServer, path: str) -> str:
    return ui.url.replace("http", "ws") + path


async def _control(url: str, **headers: str) -> dict:
    """Connect, ask to abort (confirmed), return the reply (or the refusal's status)."""
    async with aiohttp.ClientSession() as session:
        try:
            async with session.ws_connect(url, headers=headers) as ws:
                await ws.send_str(json.dumps({"type": "control", "action": "abort",
                                              "confirmed": True}))
                while True:
                    msg = json.loads((await asyncio.wait_for(ws.receive(), 5.0)).data)
                    if msg["type"] in ("control", "error"):
                        return msg
        except aiohttp.WSServerHandshakeError as exc:
            return {"type": "refused", "status": exc.status}


def test_the_operator_url_carries_a_token_on_loopback_too(ui):
    operator = next(line for line in ui.lines if "operator's view" in line)
    assert _token(operator) == ui.token and len(ui.token) >= 20
    person = next(line for line in ui.lines if "person's view" in line)
    assert _token(person) == ui.display_token != ui.token


def test_operator_socket_without_the_token_is_refused_on_loopback(ui):
    reply = asyncio.run(_control(_ws(ui, "/ws/operator")))
    assert reply == {"type": "refused", "status": 401}
    assert ui.control.state is ControlState.RUNNING


def test_cross_origin_websocket_cannot_control_the_session(ui):
    """A page on evil.example open in the operator's browser, even holding the token."""
    url = _ws(ui, f"/ws/operator?token={ui.token}")
    reply = asyncio.run(_control(url, Origin=EVIL))
    assert reply == {"type": "refused", "status": 403}
    for origin in ("null", "http://127.0.0.1.evil.example", "file://"):
        assert asyncio.run(_control(url, Origin=origin))["status"] == 403, origin
    assert ui.control.state is ControlState.RUNNING
    ok = asyncio.run(_control(url, Origin=ui.url))  # the page the operator opened
    assert ok["type"] == "control" and ok["state"] == "aborted"


def test_cross_origin_person_socket_is_refused(ui):
    async def connect():
        async with aiohttp.ClientSession() as session:
            with pytest.raises(aiohttp.WSServerHandshakeError) as info:
                await session.ws_connect(_ws(ui, "/ws/person"), headers={"Origin": EVIL})
            return info.value.status

    assert asyncio.run(connect()) == 403


def _raw_get(ui: UiServer, path: str, host: str) -> bytes:
    with socket.create_connection(("127.0.0.1", ui.port), timeout=5) as s:
        s.sendall(f"GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    return data


@pytest.mark.parametrize("host", ["evil.example", "evil.example:8765", "127.0.0.1.nip.io"])
def test_a_foreign_host_header_is_refused(ui, host):
    """DNS rebinding: evil.example resolves to 127.0.0.1, the browser sends Host: evil.example."""
    for path in ("/", f"/operator?token={ui.token}", "/static/person.js"):
        status_line = _raw_get(ui, path, host).split(b"\r\n", 1)[0]
        assert status_line.startswith(b"HTTP/1.1 403"), (path, status_line)
    reply = asyncio.run(_control(_ws(ui, f"/ws/operator?token={ui.token}"), Host=host))
    assert reply == {"type": "refused", "status": 403}
    assert ui.control.state is ControlState.RUNNING


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "[::1]"])
def test_loopback_host_names_are_served(ui, host):
    status_line = _raw_get(ui, "/", f"{host}:{ui.port}").split(b"\r\n", 1)[0]
    assert status_line.startswith(b"HTTP/1.1 200"), status_line


def test_configured_host_names_are_served():
    clock, bus = WallClock(), EventBus()
    with UiServer(bus, SessionControl(clock, bus), clock, port=0, announce=lambda s: None,
                  allowed_hosts=["lab-pc.local"]) as ui:
        assert _raw_get(ui, "/", "lab-pc.local:8765").startswith(b"HTTP/1.1 200")
        assert _raw_get(ui, "/", "evil.example").startswith(b"HTTP/1.1 403")


def test_unauthenticated_person_views_cannot_write_display_times(ui):
    """Five connections without the display token report a draw time for one cursor
    change: none is recorded. The display (with the token) records exactly one."""
    log = EventLog(ui.bus, CursorShown)
    clock = ui.clock

    async def person(session, token: str | None):
        path = "/ws/person" + (f"?token={token}" if token else "")
        ws = await session.ws_connect(_ws(ui, path))
        await ws.receive()  # hello
        return ws

    async def wait_for_cursor(ws, seq):
        while True:
            m = json.loads((await asyncio.wait_for(ws.receive(), 5.0)).data)
            if m["type"] == "scene" and m["cursor_seq"] == seq:
                return

    async def reply(ws):
        while True:
            m = json.loads((await asyncio.wait_for(ws.receive(), 5.0)).data)
            if m["type"] in ("error", "recorded"):
                return m

    async def run():
        async with aiohttp.ClientSession() as session:
            forgers = [await person(session, None) for _ in range(5)]
            wrong = await person(session, ui.token)  # the operator's token is not the display's
            display = await person(session, ui.display_token)
            ui.bus.publish(CursorShown(t=clock.now(), trial=3, cell=(1, 0)))
            for ws in [*forgers, wrong, display]:
                await wait_for_cursor(ws, 1)
            refusals = []
            for ws in [*forgers, wrong]:
                await ws.send_str(json.dumps({"type": "drawn", "seq": 1, "t": clock.now()}))
                refusals.append(await reply(ws))
            await display.send_str(json.dumps({"type": "drawn", "seq": 1, "t": clock.now()}))
            recorded = await reply(display)
            second = await person(session, ui.display_token)  # a second display: one record
            await second.send_str(json.dumps({"type": "drawn", "seq": 1, "t": clock.now()}))
            await second.send_str(json.dumps({"type": "sync", "id": 1, "client_t": 0.0}))
            while json.loads((await asyncio.wait_for(second.receive(), 5.0)).data)[
                    "type"] != "sync":
                pass
            for ws in [*forgers, wrong, display, second]:
                await ws.close()
            return refusals, recorded

    refusals, recorded = asyncio.run(run())
    assert all("display token" in r["error"] for r in refusals), refusals
    assert recorded["type"] == "recorded"
    shown = [e for e in log.of_type(CursorShown) if e.source == "display"]
    assert len(shown) == 1 and shown[0].trial == 3


@pytest.mark.parametrize("path", [
    "/static/%00.js",
    "/static/" + "a" * 8000 + ".js",
    "/static/..%2F..%2F..%2Fetc%2Fpasswd",
    "/static/..%2Fserver.py",
    "/static/%2e%2e%2fserver.py.js",
    "/static/../server.py",
    "/static/person.js%00",
    "/static/nothere.css",
    "/static/.js",
    "/static/%ff%fe.js",
])
def test_bad_static_paths_are_404_without_a_traceback(ui, path, caplog):
    caplog.set_level(logging.DEBUG)
    response = _raw_get(ui, path, f"127.0.0.1:{ui.port}")
    assert response.split(b"\r\n", 1)[0] in (b"HTTP/1.1 404 Not Found",), response[:200]
    assert not [r for r in caplog.records if r.exc_info or r.levelno >= logging.ERROR]
    good = _raw_get(ui, "/static/person.js", f"127.0.0.1:{ui.port}")
    assert good.startswith(b"HTTP/1.1 200")
