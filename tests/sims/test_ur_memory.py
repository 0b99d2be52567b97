"""The simulated UR controller served on an in-memory network at a lab's address, in virtual
time (as the virtual rehearsal serves it): the real RTDE client and dashboard calls reach it
there, its cycles are the clock's, and a stall freezes it as a stopped process. The lab's
address (192.168.1.20) exists only on the in-memory network: no socket is opened."""

from __future__ import annotations

import threading

import pytest

from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.config import parse_config
from errloop.devices.transport import MemoryNetwork
from errloop.devices.ur.rtde import RTDEClient
from errloop.devices.ur.ur5_rtde import URProgramLink
from errloop.devices.url import DeviceURL
from errloop.sims.rehearsal.memory_lab import memory_controller

pytestmark = pytest.mark.timeout(60)
LAB = "ur5+rtde://192.168.1.20"


def _lab(url: str = LAB):
    clock = VirtualClock()
    net = MemoryNetwork(clock, latency_s=0.0003)
    ctrl = memory_controller(DeviceURL.parse(url), parse_config(""), clock, net)
    return clock, net, ctrl


def test_the_rtde_stream_and_the_dashboard_are_served_at_the_lab_address_at_125_hz():
    clock, net, ctrl = _lab()
    stamps: list[float] = []
    with clock.participant():
        ctrl.start()
        client = RTDEClient("192.168.1.20", outputs=["timestamp"], clock=clock, network=net,
                            on_state=lambda v, t: stamps.append(v["timestamp"]))
        client.connect()
        assert client.controller_version[0] == 3 and client.frequency == 125.0
        clock.sleep(2.0)
        link = URProgramLink("192.168.1.20", clock=clock, network=net)
        assert link.dashboard("robotmode") == "Robotmode: RUNNING"
        assert link.dashboard("programState") == "PLAYING errloop_rtde.urp"
        client.close()
        ctrl.close()
    steps = {round(b - a, 9) for a, b in zip(stamps, stamps[1:], strict=False)}
    assert steps == {0.008} and 245 <= len(stamps) <= 251
    assert ctrl.late_cycles == 0


def test_a_url_asking_for_more_than_125_hz_gets_an_e_series():
    clock, net, ctrl = _lab(f"{LAB}?frequency=500")
    with clock.participant():
        ctrl.start()
        client = RTDEClient("192.168.1.20", outputs=["timestamp"], clock=clock, network=net,
                            frequency=500.0)
        client.connect()
        assert client.controller_version[0] == 5 and client.frequency == 500.0
        client.close()
        ctrl.close()


def test_a_stall_freezes_cycles_and_replies_and_time_resumes_on_the_clock():
    clock, net, ctrl = _lab()
    arrivals: list[tuple[float, float]] = []  # (clock time, controller timestamp)
    with clock.participant():
        ctrl.start()
        client = RTDEClient("192.168.1.20", outputs=["timestamp"], clock=clock, network=net,
                            stall_timeout=1.0,
                            on_state=lambda v, t: arrivals.append((t, v["timestamp"])))
        client.connect()
        clock.sleep(1.0)
        stalled_at = clock.now()
        ctrl.stall(0.4)
        link = URProgramLink("192.168.1.20", clock=clock, network=net)
        assert link.dashboard("robotmode") == "Robotmode: RUNNING"
        answered = clock.now()  # the command waited for the controller, then was read
        clock.sleep(1.0)
        client.close()
        ctrl.close()
    assert stalled_at + 0.4 <= answered < stalled_at + 0.41
    during = [t for t, _ in arrivals if stalled_at + 0.001 < t < stalled_at + 0.4]
    assert during == []
    # of the 50 cycles the stall spans, the one due first runs at its end, the next 48 are
    # missed (counted, never burst) and the step to the 50th spans them
    assert ctrl.late_cycles == 48
    # the controller's time keeps to the clock: once the cycle it was sleeping to and the
    # step spanning the missed ones have run, each package again arrives one network
    # latency after its stamp, as before the stall
    def offsets(start: float, end: float) -> set[float]:
        return {round(t - stamp, 6) for t, stamp in arrivals if start <= t < end}

    assert offsets(0.0, stalled_at) == offsets(stalled_at + 0.41, answered + 1.0) == {0.0003}


def test_a_stop_from_another_participant_while_a_command_waits_for_its_ack_waits_its_turn():
    """The session's fault handler stops the arm while the session's own move is still
    waiting for the program to take it: the STOP waits (a clock wait, so in virtual time
    the move's wait runs on and ends) and then goes out; neither hangs nor fails."""
    clock, net, ctrl = _lab()
    took: list[tuple[str, int, float]] = []

    def session() -> None:
        with clock.participant():
            ctrl.start()
            link = URProgramLink("192.168.1.20", clock=clock, network=net)
            link.open()
            home = [float(v) for v in link.state()["actual_q"]]
            handlers = []

            def fault_handler() -> None:
                took.append(("stop", link.command(2), clock.now()))

            def on_seq(seq: int) -> None:  # the move is about to go out: the fault comes now
                handlers.append(clock.spawn(fault_handler, "faults"))

            took.append(("move", link.command(1, home, 1.0, on_seq=on_seq), clock.now()))
            clock.join(handlers[0], 5.0)
            link.close()
            ctrl.close()

    runner = threading.Thread(target=session, daemon=True)
    runner.start()
    runner.join(30.0)  # real seconds: a participant blocked outside the clock stops time
    assert not runner.is_alive(), "the two commands hung (the STOP blocked the clock)"
    (first, move_seq, move_t), (second, stop_seq, stop_t) = took
    assert (first, second) == ("move", "stop") and stop_seq == move_seq + 1
    assert move_t <= stop_t < move_t + 0.1
