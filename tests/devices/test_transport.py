"""The transport seam: in-memory transports on both clocks, real ones on loopback."""

from __future__ import annotations

import uuid

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.core.runtime.clock import VirtualClock, WallClock
from errloop.devices.transport import ArrivalLoop, MemoryNetwork, RealNetwork, TransportError

pytestmark = pytest.mark.timeout(60)


def run_virtual(main, *tasks):
    """Run ``tasks`` as participants and ``main`` on the calling thread, in virtual time."""
    clock = VirtualClock()
    with clock.participant():
        handles = [clock.spawn(lambda t=t: t(clock), f"task{i}") for i, t in enumerate(tasks)]
        result = main(clock)
        for h in handles:
            clock.join(h, 60.0)
    return result


def test_datagram_waits_in_virtual_time_and_arrives_after_the_latency():
    def main(clock):
        net = MemoryNetwork(clock, latency_s=0.003)
        server = net.datagram(("192.168.1.10", 30010))  # a lab address, served in memory
        client = net.datagram(("0.0.0.0", 0))
        assert client.recv(0.5) is None and clock.now() == pytest.approx(0.5)  # waited
        client.send(b"hello", ("192.168.1.10", 30010))
        data, peer = server.recv(1.0)
        assert data == b"hello" and peer == client.address
        assert clock.now() == pytest.approx(0.503)
        server.send(b"back", peer)
        assert client.recv(1.0) == (b"back", server.address)
        client.send(b"nobody", ("192.168.1.10", 1))  # nobody bound there: lost
        assert net.lost_datagrams == 1 and net.dropped_datagrams == 0  # lost, not by loss
        server.close()
        with pytest.raises(TransportError, match="closed"):
            server.recv(0.1)
    run_virtual(main)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 0.05), st.binary(min_size=1, max_size=40)),
                min_size=1, max_size=30), st.floats(0, 0.01))
def test_a_stream_delivers_every_byte_in_order_at_its_time(writes, latency):
    """Property: whatever the pauses between writes, the reader gets the bytes in order,
    none before it was written + the latency."""
    expected = b"".join(data for _, data in writes)

    def writer(clock, stream_box):
        while not stream_box:
            clock.sleep(0.001)
        for pause, data in writes:
            clock.sleep(pause)
            stream_box[0].write(data, 1.0)
            stream_box.append((clock.now(), len(data)))

    box: list = []

    def main(clock):
        net = MemoryNetwork(clock, latency_s=latency)
        listener = net.listen(("10.0.0.2", 30004))
        box.append(net.connect(("10.0.0.2", 30004), 1.0))
        server = listener.accept(1.0)
        got = b""
        while len(got) < len(expected):
            chunk = server.read(7, 1.0)
            assert chunk, "a written byte never arrived"
            got += chunk
            written = 0
            for t, n in box[1:]:
                written += n
                if written >= len(got):
                    assert clock.now() >= t + latency - 1e-9
                    break
        assert got == expected
        box[0].close()
        with pytest.raises(TransportError, match="closed by the peer"):
            server.read(1, 1.0)

    clock = VirtualClock()
    with clock.participant():
        task = clock.spawn(lambda: writer(clock, box), "writer")
        main(clock)
        clock.join(task, 60.0)


def test_serial_line_unplug_and_replug():
    def main(clock):
        net = MemoryNetwork(clock)
        with pytest.raises(TransportError, match="no such device"):
            net.serial("/dev/ttyUSB0")
        board = net.serve_serial("/dev/ttyUSB0")
        host = net.serial("/dev/ttyUSB0")
        with pytest.raises(TransportError, match="exclusive"):
            net.serial("/dev/ttyUSB0")
        host.write(b"\x01\x02", 0.1)
        assert board.read(10, 0.1) == b"\x01\x02"
        board.write(b"ok", 0.1)
        assert host.read(10, 0.1) == b"ok"
        host.close()  # the host closing its port leaves the board plugged in
        board.write(b"lost", 0.1)  # nobody listens: gone, as on a real line
        host = net.serial("/dev/ttyUSB0")
        assert host.read(10, 0.05) == b""
        board.close()  # unplugged
        with pytest.raises(TransportError):
            host.read(10, 0.1)
        with pytest.raises(TransportError, match="no such device"):
            net.serial("/dev/ttyUSB0")
        net.serve_serial("/dev/ttyUSB0")
        net.serial("/dev/ttyUSB0").write(b"x", 0.1)
    run_virtual(main)


def test_can_members_hear_each_other_through_their_filters():
    def main(clock):
        net = MemoryNetwork(clock)
        host = net.can_bus("socketcan", "can0", receive_ids=[0x381])
        node = net.can_bus("socketcan", "can0", receive_ids=[0x301])
        other = net.can_bus("socketcan", "can1")
        host.send(can.Message(arbitration_id=0x301, data=b"\x01\x07", is_extended_id=False), 0.1)
        frame = node.recv(0.1)
        assert frame.arbitration_id == 0x301 and bytes(frame.data) == b"\x01\x07"
        node.send(can.Message(arbitration_id=0x382, data=b"x", is_extended_id=False), 0.1)
        assert host.recv(0.1) is None  # filtered out
        assert other.recv(0.1) is None  # another bus
    run_virtual(main)


def test_memory_network_on_the_wall_clock():
    clock = WallClock()
    net = MemoryNetwork(clock, latency_s=0.001)
    a, b = net.datagram(("127.0.0.1", 5000)), net.datagram(("127.0.0.1", 0))

    def echo():
        data, peer = a.recv(5.0)
        a.send(data.upper(), peer)

    task = clock.spawn(echo, "echo")
    b.send(b"ping", a.address)
    assert b.recv(5.0) == (b"PING", a.address)
    task.join(5.0)
    start = clock.now()
    assert b.recv(0.05) is None and clock.now() - start >= 0.05


def test_real_network_on_loopback():
    net = RealNetwork()
    assert net.wall_clock_only
    a, b = net.datagram(("127.0.0.1", 0)), net.datagram(("127.0.0.1", 0))
    b.send(b"hi", a.address)
    assert a.recv(2.0) == (b"hi", b.address)
    assert a.recv(0.01) is None
    a.close(), b.close()
    listener = net.listen(("127.0.0.1", 0))
    client = net.connect(listener.address, 2.0)
    server = listener.accept(2.0)
    client.write(b"abc", 1.0)
    assert server.read(10, 2.0) == b"abc"
    assert server.read(10, 0.01) == b""
    client.close()
    with pytest.raises(TransportError, match="closed by the peer"):
        server.read(10, 2.0)
    listener.close()
    with pytest.raises(TransportError, match="cannot connect"):
        net.connect(listener.address, 0.5)
    line = net.serial("loop://")  # pyserial's own URL handlers work
    line.write(b"echo", 1.0)
    assert line.read(10, 1.0) == b"echo"
    line.close()
    channel = f"errloop-{uuid.uuid4().hex}"
    host = net.can_bus("virtual", channel, receive_ids=[0x381])
    node = net.can_bus("virtual", channel)
    host.send(can.Message(arbitration_id=0x301, data=b"\x01", is_extended_id=False), 1.0)
    assert node.recv(1.0).arbitration_id == 0x301
    node.send(can.Message(arbitration_id=0x382, data=b"\x01", is_extended_id=False), 1.0)
    assert host.recv(0.05) is None
    host.close(), node.close()


def receive_timeline(seed: int, on_arrival: bool) -> list[tuple]:
    """A receive loop (``while not stopping: got = recv(before(now)); handle(got)``) as a
    task, or as an :class:`ArrivalLoop`, against a sender and a sleeper whose times are
    drawn from ``seed``; everything each side saw, when."""
    import numpy as np

    seen: list[tuple] = []
    timeouts = np.random.default_rng(seed + 1)

    def before(now: float) -> float:
        seen.append(("before", now))
        return float(timeouts.choice([0.0, 0.001, timeouts.uniform(0.0, 0.03), 0.05]))

    def main(clock):
        rng = np.random.default_rng(seed)
        net = MemoryNetwork(clock, latency_s=float(rng.uniform(1e-4, 2e-3)))
        receiver = net.datagram(("10.0.0.2", 7))
        sender = net.datagram(("10.0.0.1", 0))
        stopping = clock.new_event()
        loop = ArrivalLoop(clock, before, lambda data, peer: seen.append(("got", clock.now(),
                                                                           data)), seen.append)
        if not (on_arrival and loop.start(receiver)):
            assert not on_arrival

            def task():
                while not stopping.is_set():
                    got = receiver.recv(before(clock.now()))
                    if got is not None:
                        seen.append(("got", clock.now(), got[0]))

            handle = clock.spawn(task, "receiver")

        def sleeper():
            for _ in range(40):
                clock.sleep(float(rng.choice([0.001, 0.004, rng.uniform(0.0, 0.01)])))
                seen.append(("sleeper", clock.now()))

        other = clock.spawn(sleeper, "sleeper")
        for i in range(60):
            clock.sleep(float(rng.choice([0.0, 0.001, rng.uniform(0.0, 0.01)])))
            sender.send(bytes([i]), receiver.address)
        clock.sleep(float(rng.uniform(0.0, 0.05)))
        stopping.set()
        if on_arrival:
            assert loop.stop(2.0)
        else:
            clock.join(handle, 2.0)
        seen.append(("stopped", clock.now()))
        clock.join(other, 2.0)

    run_virtual(main)
    return seen


@pytest.mark.parametrize("seed", range(12))
def test_an_arrival_loop_keeps_the_timeline_of_the_receive_task(seed):
    """Datagrams handed over on arrival are handled at the moments, in the order and with
    the timeouts a task blocked in recv() would have had, to the last bit, ending where
    joining that task would end."""
    task = receive_timeline(seed, on_arrival=False)
    assert receive_timeline(seed, on_arrival=True) == task
    assert sum(1 for e in task if e[0] == "got") >= 50  # (the last may come after the stop)


def test_an_arrival_loop_runs_only_on_an_in_memory_endpoint_in_virtual_time():
    def nothing(*_):
        return 0.01

    clock = VirtualClock()
    assert not ArrivalLoop(WallClock(), nothing, nothing, nothing).start(
        MemoryNetwork(WallClock()).datagram(("10.0.0.1", 1)))
    real = RealNetwork().datagram(("127.0.0.1", 0))
    try:
        assert not ArrivalLoop(clock, nothing, nothing, nothing).start(real)
    finally:
        real.close()
