"""The GUI's models and its WebSocket protocol, without a browser (aiohttp client on loopback)."""

from __future__ import annotations

import asyncio
import json

import aiohttp
import numpy as np
import pytest

from errloop.core.decoding.buffer import SampleRingBuffer
from errloop.core.learning.grids import diamond_grid
from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import (
    CursorShown,
    EventBus,
    EventLog,
    MoveCommanded,
    MovementOnset,
    PhaseChanged,
)
from errloop.core.runtime.phases import ControlState, Machine, MachineState, SessionPhase
from errloop.protocol.control import SessionControl
from errloop.ui.dashboard import Dashboard, RunningAverages
from errloop.ui.scene import PersonScene, grid_layout
from errloop.ui.server import UiServer, is_loopback

pytestmark = pytest.mark.timeout(60)


def _move(t, trial, frm, to, target, phase, direction):
    return MoveCommanded(t=t, phase=phase, trial=trial, from_cell=frm, to_cell=to,
                         direction=direction, target=target, is_error=False)


def test_scene_follows_the_protocol():
    scene = PersonScene()
    assert scene.state.grid.name == "line7-horizontal" and scene.state.cursor == (0, 0)
    scene.apply(PhaseChanged(t=0.0, phase=MachineState(Machine.TRAINING, "ready")))
    scene.apply(_move(1.0, 1, (0, 0), (0, 1), (0, 3), "training", "up"))
    assert scene.state.grid.name == "line7-vertical" and scene.state.target == (0, 3)
    state = scene.apply(CursorShown(t=1.0, trial=1, cell=(0, 1)))
    assert state.cursor == (0, 1) and state.cursor_seq == 1 and state.trial == 1
    assert scene.apply(CursorShown(t=1.1, trial=1, cell=(0, 1), source="display")) is None
    back = scene.apply(MovementOnset(t=2.0, trial=0, cell=(0, 0)))  # the return: not a trial
    assert back.cursor == (0, 0) and back.cursor_seq == 1
    scene.apply(PhaseChanged(t=3.0, phase=SessionPhase.ROUTE_LEARNING))
    assert scene.state.grid.name == "diamond3" and scene.state.target_visible
    scene.apply(PhaseChanged(t=4.0, phase=ControlState.PAUSED))  # control states: no change
    assert scene.state.phase == "route_learning"
    scene.apply(PhaseChanged(t=5.0, phase=SessionPhase.TARGET_LEARNING))
    msg = scene.state.to_message()
    assert msg["target"] is None and scene.state.target == (0, 3)  # hidden, not forgotten


def test_layout_has_the_diamond_edges():
    from errloop.core.robot.overlay import default_homography

    layout = grid_layout(diamond_grid(3), default_homography())
    assert len(layout["cells"]) == 25 and len(layout["edges"]) == 36
    assert layout["pixels"][layout["cells"].index([0, 0])] == [320.0, 240.0]


def test_running_averages_recover_the_locked_response():
    rate = 256.0
    t = np.arange(0, 30, 1 / rate)
    rng = np.random.default_rng(1)
    onsets = np.arange(1.0, 28.0, 1.5)
    errors = [k % 3 == 0 for k in range(len(onsets))]
    signal = rng.normal(0, 1.0, len(t))
    for t0, err in zip(onsets, errors, strict=True):
        shape = -8.0 * np.exp(-((t - t0 - 0.3) ** 2) / 0.005) if err else 0.0
        signal = signal + shape
    buf = SampleRingBuffer(int(rate * 3), 1)
    avg = RunningAverages(rate)
    for t0, err in zip(onsets, errors, strict=True):
        avg.command(t0, err)
    for i in range(0, len(t), 32):
        buf.append(signal[i:i + 32, None], t[i:i + 32])
        avg.feed(buf, 0)
    assert avg.counts == {True: sum(errors), False: len(errors) - sum(errors)}
    msg = avg.to_message("FCz")
    err, cor = np.array(msg["error"]), np.array(msg["correct"])
    peak = np.argmin(err)
    assert abs(msg["axis"][peak] - 0.3) < 0.02 and err[peak] < -6
    assert np.abs(cor).max() < 2.0


def test_qmaps_are_checked_and_summarised():
    grid = diamond_grid(3)
    dash = Dashboard()
    q = np.zeros((25, 25))
    i = grid.index
    q[i[(0, 0)], i[(0, 1)]] = 5.0
    dash.set_qmaps({(0, 3): q}, grid)
    m = dash.qmaps_message()["maps"][0]
    assert m["values"][i[(0, 0)]] == 5.0 and m["greedy"][i[(0, 0)]] == [0, 1]
    with pytest.raises(ValueError, match="shape"):
        dash.set_qmaps({(0, 3): np.zeros((7, 7))}, grid)


def test_loopback_detection():
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("203.0.113.5")


async def _exchange(url, messages, n_replies):
    replies = []
    async with aiohttp.ClientSession() as session, session.ws_connect(url) as ws:
        for m in messages:
            await ws.send_str(m if isinstance(m, str) else json.dumps(m))
        while len(replies) < n_replies:
            msg = await asyncio.wait_for(ws.receive(), 5.0)
            data = json.loads(msg.data)
            if data["type"] in ("error", "control", "recorded", "sync"):
                replies.append(data)
    return replies


def test_operator_socket_only_controls_the_session():
    clock, bus = WallClock(), EventBus()
    control = SessionControl(clock, bus)
    with UiServer(bus, control, clock, port=0, announce=lambda s: None) as ui:
        url = ui.url.replace("http", "ws") + f"/ws/operator?token={ui.token}"
        replies = asyncio.run(_exchange(url, [
            {"type": "move", "cell": [1, 0]},
            {"type": "control", "action": "move_to_cell", "confirmed": True},
            {"type": "control", "action": "pause"},
            {"type": "control", "action": "pause", "confirmed": True},
        ], 4))
    assert "only controls the session" in replies[0]["error"]
    assert "only controls the session" in replies[1]["error"]
    assert "confirmed" in replies[2]["error"]
    assert replies[3] == {"type": "control", "action": "pause", "state": "paused", "ok": True}
    assert control.state is ControlState.PAUSED
    assert not hasattr(ui, "manipulator")


def test_draw_reports_are_checked_before_they_are_recorded():
    clock, bus = WallClock(), EventBus()
    log = EventLog(bus, CursorShown)
    with UiServer(bus, SessionControl(clock, bus), clock, port=0,
                  announce=lambda s: None) as ui:
        url = ui.url.replace("http", "ws") + f"/ws/person?token={ui.display_token}"

        async def run():
            async with aiohttp.ClientSession() as session, session.ws_connect(url) as ws:
                await ws.receive()  # hello
                t = clock.now()
                bus.publish(CursorShown(t=t, trial=7, cell=(1, 0)))
                while True:  # the scene with the new cursor
                    m = json.loads((await asyncio.wait_for(ws.receive(), 5.0)).data)
                    if m["type"] == "scene" and m["cursor_seq"] == 1:
                        break
                out = []
                for report in ({"type": "drawn", "seq": 1, "t": clock.now() + 60},
                               {"type": "drawn", "seq": 0, "t": clock.now()},
                               {"type": "drawn", "seq": 1, "t": clock.now()},
                               {"type": "drawn", "seq": 1, "t": clock.now()},
                               {"type": "sync", "id": 3, "client_t": 1.0}):
                    await ws.send_str(json.dumps(report))
                while len(out) < 3:
                    m = json.loads((await asyncio.wait_for(ws.receive(), 5.0)).data)
                    if m["type"] in ("error", "recorded", "sync"):
                        out.append(m)
                return t, out

        t_cmd, out = asyncio.run(run())
    assert "not within" in out[0]["error"]
    assert out[1]["type"] == "recorded" and out[1]["seq"] == 1
    assert out[2]["type"] == "sync" and out[2]["id"] == 3 and out[2]["server_t"] >= t_cmd
    shown = [e for e in log.of_type(CursorShown) if e.source == "display"]
    assert len(shown) == 1 and shown[0].trial == 7 and shown[0].cell == (1, 0)


def test_health_counts_cuff_acks_and_arm_onsets():
    from errloop.core.runtime.events import DeviceCondition, VibrationStarted

    dash = Dashboard()
    dash.apply(_move(10.0, 1, (0, 0), (1, 0), (3, 0), "training", "right"))
    dash.apply(VibrationStarted(t=10.004, trial=1, sites=("right_wrist",), duration=1.0,
                                sent_t=10.001))
    dash.apply(MovementOnset(t=10.06, trial=1, cell=(1, 0)))
    dash.apply(DeviceCondition(t=11.0, device="amplifier:lsl", condition="stream_lost",
                               detail="no samples for 0.5 s"))
    devices = dash.health_message()["devices"]
    assert devices["cuffs"] == {"acks": 1, "ack_ms": 3.0}
    assert devices["arm"] == {"moves": 1, "onset_ms": 60.0}
    assert devices["amplifier:lsl"]["condition"] == "stream_lost"


def test_the_gui_refuses_a_virtual_clock():
    from errloop.core.runtime.clock import VirtualClock

    clock, bus = VirtualClock(), EventBus()
    with pytest.raises(ValueError, match="--realtime"):
        UiServer(bus, SessionControl(clock, bus), clock, port=0)


def test_stop_closes_connected_clients_and_frees_the_port():
    import socket

    clock, bus = WallClock(), EventBus()
    ui = UiServer(bus, SessionControl(clock, bus), clock, port=0, announce=lambda s: None)
    ui.start()
    url = ui.url.replace("http", "ws") + "/ws/person"

    async def client():
        async with aiohttp.ClientSession() as session, session.ws_connect(url) as ws:
            await ws.receive()  # hello: connected
            await asyncio.get_running_loop().run_in_executor(None, ui.stop)
            msg = await asyncio.wait_for(ws.receive(), 5.0)
            while msg.type == aiohttp.WSMsgType.TEXT:  # the greeting, then the close
                msg = await asyncio.wait_for(ws.receive(), 5.0)
            return msg.type

    assert asyncio.run(client()) in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
    with socket.socket() as s:  # nothing listens there any more
        assert s.connect_ex(("127.0.0.1", ui.port)) != 0
    ui.stop()  # idempotent
