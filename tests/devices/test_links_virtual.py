"""The real link drivers in virtual time: ur5+udp against the robot server, the cuff links
against the controller firmware, all over the in-memory network at a lab's addresses."""

from __future__ import annotations

import contextlib
import itertools

import pytest

from errloop.core.robot.task_space import session_cells
from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.config import SessionConfig
from errloop.core.runtime.events import (
    ArrivalEvent,
    DeviceCondition,
    EventBus,
    EventLog,
    MovementOnset,
    VibrationStarted,
)
from errloop.devices.base import DeviceContext, DeviceError, SafetyState
from errloop.devices.cuffs.cuff_link import CuffsUnavailable
from errloop.devices.cuffs.cuff_protocol import Command
from errloop.devices.registry import create_device
from errloop.devices.transport import MemoryNetwork
from errloop.devices.ur.robot_server import RobotServer
from errloop.firmware import cuff_core
from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend
from errloop.sims.emulators.cuff_controller import CuffController
from errloop.sims.emulators.cuff_emulator import MemoryCanCuffEmulator, MemorySerialCuffEmulator

pytestmark = pytest.mark.timeout(120)
KEY = "lab-shared-secret"
CELLS = [(1, 0), (2, 0), (2, 1), (1, 1), (0, 1), (0, 0)]


@contextlib.contextmanager
def robot_link(loss: float = 0.0):
    """ur5+udp://192.168.1.10 served in memory, inside a participant of a virtual clock:
    (clock, event log, server, opened driver)."""
    clock, bus = VirtualClock(), EventBus()
    log = EventLog(bus)
    with clock.participant():
        net = MemoryNetwork(clock, latency_s=0.0004, loss=loss, seed=5)
        backend = MujocoUR5Backend(tool_noise_m=1e-5, seed=3)
        server = RobotServer(backend, backend.space, session_cells(SessionConfig()),
                             KEY.encode(), host="192.168.1.10", port=30010, clock=clock,
                             network=net)
        server.start()
        driver = create_device("manipulator", f"ur5+udp://192.168.1.10:30010?key={KEY}"
                               "&move_s=0.3", DeviceContext(clock, bus, network=net))
        driver.open(3.0)
        try:
            yield clock, log, server, driver
        finally:
            driver.close()
            server.close()


def robot_session(loss: float = 0.0, stall: float | None = None):
    """Moves through the in-memory robot link; (events, server, driver)."""
    with robot_link(loss) as (clock, log, server, driver):
        for trial, cell in enumerate(CELLS, start=1):
            driver.move_to_cell(cell, trial)
            if stall is not None and trial == 3:
                server.stall(stall)  # the server process freezes, then carries on
            arrived = driver.wait_until_arrived(5.0)
            assert arrived or stall is not None, cell
            if not arrived:
                clock.sleep(0.5)
                driver.rearm()
                driver.move_to_cell(cell, trial)
                assert driver.wait_until_arrived(5.0), cell
    return log.events, server, driver


def test_ur5_udp_against_the_robot_server_in_virtual_time():
    events, server, driver = robot_session()
    arrivals = [e for e in events if isinstance(e, ArrivalEvent)]
    onsets = [e for e in events if isinstance(e, MovementOnset)]
    assert [a.cell for a in arrivals] == CELLS and len(onsets) == len(CELLS)
    assert all(o.t < a.t for o, a in zip(onsets, arrivals, strict=True))
    assert server.watchdog_stops == 0 and driver.retransmissions == 0
    assert abs(driver.clock_offset) < 1e-9  # one clock: the map finds offset 0
    assert not [e for e in events if isinstance(e, DeviceCondition) and e.condition != "ok"]


def test_same_seed_same_link_events_even_through_loss():
    first, server, driver = robot_session(loss=0.2)
    second, _, _ = robot_session(loss=0.2)
    assert first == second  # deterministic per seed, retransmissions and all
    assert driver.retransmissions > 0 and server.accepted["duplicate"] >= 0
    assert [e.cell for e in first if isinstance(e, ArrivalEvent)] == CELLS


def test_a_stalled_server_is_link_lost_then_restored():
    events, server, _ = robot_session(stall=0.8)
    conditions = [e.condition for e in events if isinstance(e, DeviceCondition)]
    assert "link_lost" in conditions and conditions[-1] == "ok"
    assert [e.cell for e in events if isinstance(e, ArrivalEvent)][-1] == CELLS[-1]


def test_a_watchdog_stop_none_of_whose_states_arrived_is_still_reported():
    """The server's watchdog stops the arm and hears the driver again between two of the
    STATEs that reach the driver (the ones showing it were lost): the move's end without an
    arrival tells the driver, which reports the fault (the session pauses and moves again)."""
    with robot_link() as (clock, log, server, driver):
        driver.move_to_cell((1, 0), 1)
        clock.sleep(0.1)
        server.backend.stop()  # the watchdog's stop, and its recovery, unseen
        server._cancel_move()
        assert not driver.wait_until_arrived(5.0)
        conditions = [e.condition for e in log.of_type(DeviceCondition)]
        assert conditions == ["link_lost", "ok"]
        driver.move_to_cell((1, 0), 1)
        assert driver.wait_until_arrived(5.0) and driver.state().cell == (1, 0)


def test_the_server_reports_every_tick_in_motion_at_25_hz_at_rest_and_at_once_on_a_change():
    """STATE goes every control tick while the arm moves (the onset detector's samples),
    every 40 ms while it rests, and on the very tick its condition changes (here a
    protective stop at rest) and the three after it (one lost datagram is repeated a tick
    later, as when every tick reported)."""
    with robot_link() as (clock, log, server, driver):
        sent: list[tuple[float, bool]] = []
        state = server._state_datagram
        server._state_datagram = lambda peer: (
            sent.append((clock.now(), server.backend.is_moving())), state(peer))[1]
        clock.sleep(0.1)  # past the reports repeated after the driver's first one
        sent.clear()
        clock.sleep(1.0)
        rest = [t for t, _ in sent]
        assert 24 <= len(rest) <= 26
        assert {round(b - a, 9) for a, b in itertools.pairwise(rest)} == {0.04}
        sent.clear()
        driver.move_to_cell((1, 0), 1)
        assert driver.wait_until_arrived(5.0)
        moving = [t for t, m in sent if m]
        assert len(moving) > 30
        assert {round(b - a, 9) for a, b in itertools.pairwise(moving)} == {server.period_s}
        clock.sleep(0.5)
        reports = len(sent)
        while len(sent) == reports:  # until a rest report; the next one is due 40 ms later
            clock.sleep(server.period_s / 2)
        last = sent[-1][0]
        clock.sleep(last + 0.012 - clock.now())
        stopped = clock.now()
        server.backend.protective_stop()
        clock.sleep(0.1)
        after = [t for t, _ in sent if t > stopped]
        assert after[0] <= stopped + server.period_s + 1e-9 < last + 0.04  # the next tick
        assert [round(b - a, 9) for a, b in itertools.pairwise(after[:5])] == (
            [server.period_s] * 3 + [0.04])  # then three repeats, then the rest rate
        assert driver.state().safety is SafetyState.PROTECTIVE_STOP


@pytest.mark.parametrize("stall_s", [0.0, 0.05, 0.3])
def test_the_server_ticks_on_its_grid_in_virtual_time_once_per_period_across_restarts(stall_s):
    clock = VirtualClock()
    with clock.participant():
        net = MemoryNetwork(clock, latency_s=0.0003)
        backend = MujocoUR5Backend(seed=1)
        server = RobotServer(backend, backend.space, session_cells(SessionConfig()),
                             KEY.encode(), host="192.168.1.10", port=30010, clock=clock,
                             network=net)
        ticks: list[float] = []
        tick = server._tick
        server._tick = lambda now: (ticks.append(now), tick(now))
        driver = create_device("manipulator", f"ur5+udp://192.168.1.10:30010?key={KEY}",
                               DeviceContext(clock, EventBus(), network=net))
        for run in range(2):  # a restarted server runs one tick timer, not two
            server.start()
            if run == 0:
                driver.open(3.0)
            first = len(ticks)
            clock.sleep(0.5)
            if stall_s:
                server.stall(stall_s)
            clock.sleep(0.5 + stall_s)
            server.close()
            gaps = sorted(round(b - a, 9) for a, b in itertools.pairwise(ticks[first:]))
            assert len(gaps) >= 120 and gaps[-1] <= round(stall_s + server.period_s, 9)
            odd = 1 if stall_s else 0  # the tick at the stall's end
            assert gaps[:len(gaps) - odd] == [round(server.period_s, 9)] * (len(gaps) - odd)
        driver.close()
    assert server.watchdog_stops == 0


@pytest.mark.parametrize(("kind", "url"), [
    ("manipulator", f"ur5+udp://127.0.0.1:30010?key={KEY}"),
    ("manipulator", "ur5+rtde://127.0.0.1"),
    ("amplifier", "lsl://?name=gUSBamp"),
])
def test_a_real_network_driver_refuses_virtual_time(kind, url):
    clock = VirtualClock()
    driver = create_device(kind, url, DeviceContext(clock, EventBus()))
    with clock.participant(), pytest.raises(DeviceError, match="in-memory network"):
        driver.open(1.0)


def test_ur5_rtde_connects_through_the_in_memory_network_in_virtual_time():
    """The RTDE client asks the session's network for its TCP connection: nobody serving
    192.168.1.20:30004 in memory is a refused connection, said at once, in session time."""
    clock = VirtualClock()
    net = MemoryNetwork(clock)
    driver = create_device("manipulator", "ur5+rtde://192.168.1.20",
                           DeviceContext(clock, EventBus(), network=net))
    with clock.participant(), pytest.raises(DeviceError, match="192.168.1.20:30004.*refused"):
        driver.open(1.0)
    assert clock.now() == 0.0


def cuff_session(transport: str, unplug: bool = False):
    """A few commands through serial:// or can:// to the firmware in memory; (events,
    felt vibrations, link stats)."""
    clock, bus = VirtualClock(), EventBus()
    log = EventLog(bus)
    with clock.participant():
        net = MemoryNetwork(clock, latency_s=0.0002)
        controller = CuffController(clock, clock_offset_s=4294.9, drift_ppm=80.0,
                                    start_latency_s=0.003)
        if transport == "serial":
            board = MemorySerialCuffEmulator(controller, net, "/dev/ttyUSB0")
            url = "serial:///dev/serial/by-id/usb-cuffs?port=/dev/ttyUSB0"
        else:
            board = MemoryCanCuffEmulator(controller, net, "can0", node=3,
                                          interface="socketcan")
            url = "can://socketcan/can0?node=3"
        board.start()
        cuffs = create_device("vibrotactile", url, DeviceContext(clock, bus, network=net))
        cuffs.open(2.0)
        try:
            for trial in range(1, 6):
                clock.sleep(0.5)
                cuffs.vibrate_direction("right", 0.2, trial=trial)
            if unplug:
                board.disconnect()
                clock.sleep(3.0)
                with pytest.raises(CuffsUnavailable):
                    cuffs.vibrate_direction("left", 0.2, trial=6)
                board.reconnect()
                clock.sleep(3.0)
                cuffs.vibrate_direction("right", 0.2, trial=7)
            clock.sleep(0.05)
            assert cuffs.status().active_sites  # the last one runs
            cuffs.stop_all()
        finally:
            cuffs.close()
            board.close()
    return log.events, controller.felt.entries, cuffs.stats


@pytest.mark.parametrize("transport", ["serial", "can"])
def test_cuff_links_against_the_firmware_in_virtual_time(transport):
    events, felt, stats = cuff_session(transport)
    started = [e for e in events if isinstance(e, VibrationStarted)]
    assert [e.trial for e in started] == [1, 2, 3, 4, 5]
    # the controller's drifting, wrapping clock is mapped onto the session clock
    right = [f for f in felt if f.site == "right_wrist"]
    assert len(right) == 5
    for event, f in zip(started, right, strict=True):
        assert abs(event.t - f.t) < 0.001 and event.t - event.sent_t > 0.0029
    assert stats.timeouts == stats.retries == 0
    assert cuff_session(transport) == (events, felt, stats)  # deterministic


def test_in_virtual_time_the_idle_cuff_reader_wakes_for_its_pings_not_every_slice():
    clock, bus = VirtualClock(), EventBus()
    with clock.participant():
        net = MemoryNetwork(clock, latency_s=0.0002)
        board = MemorySerialCuffEmulator(CuffController(clock), net, "/dev/ttyUSB0")
        board.start()
        cuffs = create_device("vibrotactile", "serial:///dev/ttyUSB0?keepalive_s=0.5",
                              DeviceContext(clock, bus, network=net))
        cuffs.open(2.0)
        reads, pings = [], []
        receive, send = cuffs.transport.receive, cuffs.transport.send
        cuffs.transport.receive = lambda timeout: (reads.append(clock.now()),
                                                   receive(timeout))[1]
        cuffs.transport.send = lambda message, timeout: (
            pings.append(clock.now()) if message.command == Command.PING else None,
            send(message, timeout))[1]
        clock.sleep(10.0)
        pinged = len(pings)
        assert cuffs.stats.timeouts == 0 and cuffs.stats.link_losses == 0
        cuffs.close()
        board.close()
    assert 19 <= pinged <= 21  # one keep-alive every 0.5 s, answered
    assert len(reads) <= 4 * pinged  # a wake-up per ping, its answer, at most a few more


def counting_polls(controller: CuffController, clock: VirtualClock) -> list[float]:
    polls: list[float] = []
    poll = controller.poll
    controller.poll = lambda: (polls.append(clock.now()), poll())[1]
    return polls


def test_in_virtual_time_the_board_wakes_for_the_hosts_traffic_and_its_vibrations_ends():
    clock, bus = VirtualClock(), EventBus()
    with clock.participant():
        net = MemoryNetwork(clock, latency_s=0.0002)
        controller = CuffController(clock, drift_ppm=-80.0, start_latency_s=0.002)
        polls = counting_polls(controller, clock)
        board = MemorySerialCuffEmulator(controller, net, "/dev/ttyUSB0")
        board.start()
        cuffs = create_device("vibrotactile", "serial:///dev/ttyUSB0?keepalive_s=0.5",
                              DeviceContext(clock, bus, network=net))
        cuffs.open(2.0)
        opened = len(polls)
        clock.sleep(1.0)
        cuffs.vibrate_direction("right", 0.3, trial=1)
        clock.sleep(9.0)
        woken = polls[opened:]
        cuffs.close()
        board.close()
    (felt,) = controller.felt.entries
    assert felt.duration == pytest.approx(0.3, abs=1e-3)
    # a wake-up per keep-alive ping (one each 0.5 s) or command, one as the vibration ends;
    # polling every 50 ms would be 200
    assert 18 <= len(woken) <= 22, woken
    assert any(abs(t - felt.end) < 0.002 for t in woken)


def test_a_board_whose_host_falls_silent_stops_its_motors_at_the_link_timeout():
    clock = VirtualClock()
    with clock.participant():
        net = MemoryNetwork(clock)
        controller = CuffController(clock, clock_offset_s=4294.9, drift_ppm=-80.0)
        polls = counting_polls(controller, clock)
        board = MemorySerialCuffEmulator(controller, net, "/dev/ttyUSB0")
        board.start()
        host = net.serial("/dev/ttyUSB0")
        clock.sleep(0.25)
        sent = clock.now()
        ten_s = (10_000).to_bytes(2, "little")
        host.write(cuff_core.encode_frame(1, cuff_core.VIBRATE, bytes((0b1, 255)) + ten_s), 1.0)
        assert host.read(64, 1.0)  # the ack; then the host says nothing more
        clock.sleep(5.0)
        board.close()
        host.close()
    (felt,) = controller.felt.entries
    assert felt.t - sent == pytest.approx(0.0, abs=1e-3)
    assert felt.end - sent == pytest.approx(cuff_core.LINK_TIMEOUT_MS / 1000, abs=2e-3)
    assert controller.stats.link_timeouts == 1
    assert len(polls) < 20  # woken by the deadline, not spinning on it


@pytest.mark.parametrize("transport", ["serial", "can"])
def test_an_unplugged_cuff_board_is_link_lost_then_restored(transport):
    events, _, stats = cuff_session(transport, unplug=True)
    conditions = [e.condition for e in events if isinstance(e, DeviceCondition)]
    assert conditions.count("link_lost") == 1 and conditions[-1] == "ok"
    assert [e.trial for e in events if isinstance(e, VibrationStarted)][-1] == 7
    assert stats.link_losses == 1


@pytest.mark.parametrize("loss", [0.0, 0.2])
def test_the_link_loops_as_clock_callbacks_keep_the_tasks_timeline(monkeypatch, loss):
    """In virtual time the driver's and the server's receive loops run without a thread
    (:class:`ArrivalLoop`); as tasks they give the very same events at the very same
    times, retransmissions and a stall included."""
    from errloop.devices.transport import ArrivalLoop

    def timeline(stall):
        events, server, driver = robot_session(loss=loss, stall=stall)
        return events, dict(server.accepted), dict(driver.sent), driver.retransmissions

    callbacks = [timeline(None), timeline(0.8)]
    monkeypatch.setattr(ArrivalLoop, "start", lambda self, endpoint: False)
    assert [timeline(None), timeline(0.8)] == callbacks
