"""RTDE codec, the simulated controller's protocol behaviour, and fuzzing from both sides."""

from __future__ import annotations

import random
import re
import socket
import struct
import threading

import numpy as np
import pytest
from rtde_support import controller

from errloop.devices.ur import rtde_protocol as rp
from errloop.devices.ur import ur5_program as prog
from errloop.devices.ur.rtde import RTDEClient, RTDEError
from errloop.devices.ur.rtde_protocol import FrameReader, Recipe, RTDEProtocolError

pytestmark = pytest.mark.timeout(120)

V, v, O, I, S, P, U, M = (ord(c) for c in "VvOISPUM")


class Raw:
    """A bare RTDE socket for speaking (and mis-speaking) the protocol to the controller."""

    def __init__(self, sim, rcvbuf: int | None = None) -> None:
        self.sock = socket.socket()
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(2.0)
        self.sock.connect((sim.host, sim.port))
        self.reader = FrameReader()
        self.queue: list[rp.Packet] = []

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def packet(self, skip_data: bool = True) -> rp.Packet:
        while True:
            while self.queue:
                packet = self.queue.pop(0)
                if not (skip_data and packet.type == U):
                    return packet
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("closed by the controller")
            self.queue.extend(self.reader.feed(data))

    def request(self, data: bytes) -> rp.Packet:
        self.send(data)
        return self.packet()

    def hello(self) -> None:
        assert rp.decode_accepted(self.request(rp.encode_packet(V, struct.pack(">H", 2))))

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def sim():
    ctrl = controller()
    yield ctrl
    ctrl.close()


# ----------------------------------------------------------------------------- codec


def test_recipe_round_trip_of_every_type():
    values = {
        "BOOL": True,
        "UINT8": 200,
        "UINT32": 2**32 - 1,
        "UINT64": 2**64 - 1,
        "INT32": -(2**31),
        "DOUBLE": -1.5e300,
        "VECTOR3D": (1.0, -2.0, 3.5),
        "VECTOR6D": (0.1, 0.2, 0.3, 0.4, 0.5, 0.6),
        "VECTOR6INT32": (1, -2, 3, -4, 5, -6),
        "VECTOR6UINT32": (1, 2, 3, 4, 5, 2**32 - 1),
    }
    names = tuple(f"v{i}" for i in range(len(values)))
    recipe = Recipe(7, names, tuple(values))
    payload = recipe.pack(dict(zip(names, values.values(), strict=True)))
    assert payload[0] == 7 and len(payload) == 1 + recipe.size
    assert recipe.unpack(payload) == dict(zip(names, values.values(), strict=True))
    with pytest.raises(RTDEProtocolError, match="expected 7"):
        recipe.unpack(b"\x08" + payload[1:])
    with pytest.raises(RTDEProtocolError, match="bytes, expected"):
        recipe.unpack(payload[:-1])
    with pytest.raises(RTDEProtocolError, match="cannot pack"):
        Recipe(1, ("a",), ("UINT8",)).pack({"a": 300})


def test_frames_split_anywhere_and_bad_headers_are_named():
    stream = (
        rp.encode_packet(V, b"\x00\x02") + rp.encode_packet(S) + rp.encode_packet(M, b"x" * 100)
    )
    reader = FrameReader()
    packets = [p for i in range(len(stream)) for p in reader.feed(stream[i : i + 1])]
    assert [p.type for p in packets] == [V, S, M] and packets[2].payload == b"x" * 100
    assert reader.pending == 0
    with pytest.raises(RTDEProtocolError, match="smaller than the 3-byte header"):
        list(FrameReader().feed(b"\x00\x02V"))
    with pytest.raises(RTDEProtocolError, match="more than 100"):
        list(FrameReader(max_size=100).feed(b"\x01\x00V"))
    with pytest.raises(RTDEProtocolError, match="unknown packet type 0x51"):
        list(FrameReader().feed(b"\x00\x03Q"))
    with pytest.raises(RTDEProtocolError, match="exceeds"):
        rp.encode_packet(M, b"x" * 70000)


def test_names_and_replies():
    assert rp.parse_names("actual_q,timestamp,") == ["actual_q", "timestamp"]
    for bad in ("", ",", "a,,b", " a"):
        with pytest.raises(RTDEProtocolError):
            rp.parse_names(bad)
    reply = rp.Packet(O, b"\x01DOUBLE,NOT_FOUND")
    assert rp.decode_setup_reply(reply) == (1, ["DOUBLE", "NOT_FOUND"])
    with pytest.raises(RTDEProtocolError, match="unknown type"):
        rp.decode_setup_reply(rp.Packet(O, b"\x01FLOAT"))
    text = rp.encode_text_message("hello", "RTDE", 2)
    assert rp.decode_text_message(text) == ("hello", "RTDE", 2)
    with pytest.raises(RTDEProtocolError, match="truncated"):
        rp.decode_text_message(text[:-1])
    with pytest.raises(RTDEProtocolError, match="frequency"):
        rp.decode_setup_outputs_request(rp.Packet(O, struct.pack(">d", -5) + b"actual_q"))


def test_script_uses_the_register_map_of_the_client():
    script = prog.script_text()
    registers = {
        prog.CMD_SEQ: r"read_input_integer_register\((\d+)\)",
        prog.OUT_ACK: r"write_output_integer_register\((\d+), seq\)",
        prog.OUT_DONE: r"write_output_integer_register\((\d+), move_seq\)",
        prog.HEARTBEAT: r"now_beat = read_input_integer_register\((\d+)\)",
        prog.CMD_KIND: r"kind = read_input_integer_register\((\d+)\)",
        prog.DURATION: r"move_t = read_input_float_register\((\d+)\)",
    }
    for name, pattern in registers.items():
        numbers = set(re.findall(pattern, script))
        assert name.endswith(f"_{min(numbers)}") or f"_{min(numbers)}" in name, (name, numbers)
    assert f"WATCHDOG_S = {prog.WATCHDOG_S}" in script
    assert (
        f"kind == {prog.Command.MOVE_JOINTS}" in script and f"kind == {prog.Command.STOP}" in script
    )
    assert f"read_input_float_register({prog.TARGET[0].rsplit('_', 1)[1]} + i)" in script
    assert "write_output_integer_register(26, status)" in script  # the only status writes
    assert "write_output_integer_register(26," not in script.replace(
        "write_output_integer_register(26, status)", "")
    for status in ("IDLE", "WATCHDOG_STOPPED", "STOPPED", "MOVING", "REJECTED"):
        assert f"status = {getattr(prog.Status, status)}" in script


# ------------------------------------------------------------------ fuzz the codec


def _valid_stream(rng: random.Random) -> bytes:
    recipe = Recipe(1, ("a", "b"), ("VECTOR6D", "INT32"))
    choices = [
        rp.encode_packet(V, struct.pack(">H", 2)),
        rp.encode_packet(v, struct.pack(">IIII", 5, 11, 0, 1)),
        rp.encode_setup_outputs_request(500.0, ["actual_q", "timestamp"]),
        rp.encode_setup_inputs_request(["input_int_register_24"]),
        rp.encode_setup_reply(O, 1, ["VECTOR6D", "INT32"]),
        rp.encode_packet(U, recipe.pack({"a": (1.0,) * 6, "b": 3})),
        rp.encode_packet(M, rp.encode_text_message("m", "s", 1)),
        rp.encode_accepted(S, True),
    ]
    return b"".join(rng.choice(choices) for _ in range(rng.randint(1, 4)))


def _mutate(rng: random.Random, data: bytes) -> bytes:
    buf = bytearray(data)
    for _ in range(rng.randint(1, 6)):
        op = rng.randrange(4)
        if op == 0 and buf:
            buf[rng.randrange(len(buf))] = rng.randrange(256)
        elif op == 1 and buf:
            del buf[rng.randrange(len(buf)) :]
        elif op == 2:
            buf[rng.randrange(len(buf) + 1) : 0] = rng.randbytes(rng.randint(1, 8))
        elif buf:
            i = rng.randrange(len(buf))
            buf[i : i + 2] = struct.pack(
                ">H", rng.choice([0, 1, 2, 3, 4, 0xFFFF, rng.randrange(65536)])
            )
    return bytes(buf)


def _decode_everything(packet: rp.Packet) -> None:
    """Every decoder that could see this packet type, on either side of the link."""
    decoders = {
        V: (rp.decode_protocol_request, rp.decode_accepted),
        v: (rp.decode_version_reply,),
        O: (rp.decode_setup_outputs_request, rp.decode_setup_reply),
        I: (rp.decode_setup_inputs_request, rp.decode_setup_reply),
        S: (rp.decode_accepted,),
        P: (rp.decode_accepted,),
        M: (lambda p: rp.decode_text_message(p.payload),),
        U: (lambda p: Recipe(1, ("a", "b"), ("VECTOR6D", "INT32")).unpack(p.payload),),
    }
    for decode in decoders[packet.type]:
        try:
            decode(packet)
        except RTDEProtocolError:
            pass


def test_fuzz_the_codec_with_100k_inputs():
    rng = random.Random(1234)
    outcomes = {"packets": 0, "errors": 0}
    for i in range(100_000):
        data = rng.randbytes(rng.randint(0, 40)) if i % 4 == 0 else _mutate(rng, _valid_stream(rng))
        reader = FrameReader(max_size=4096)
        try:
            for packet in reader.feed(data):
                outcomes["packets"] += 1
                _decode_everything(packet)
        except RTDEProtocolError as exc:
            assert str(exc)
            outcomes["errors"] += 1
    assert outcomes["packets"] > 50_000 and outcomes["errors"] > 10_000


# ------------------------------------------------------- the controller's behaviour


def test_unknown_names_answer_not_found_and_trailing_commas_are_fine(sim):
    raw = Raw(sim)
    try:
        raw.hello()
        reply = raw.request(
            rp.encode_packet(O, struct.pack(">d", 125) + b"actual_q,bogus,timestamp")
        )
        assert rp.decode_setup_reply(reply) == (0, ["VECTOR6D", "NOT_FOUND", "DOUBLE"])
        reply = raw.request(rp.encode_packet(O, struct.pack(">d", 125) + b"actual_q,timestamp,"))
        assert rp.decode_setup_reply(reply) == (1, ["VECTOR6D", "DOUBLE"])
    finally:
        raw.close()


def test_input_recipes_number_from_one_and_inputs_in_use_are_refused(sim):
    a, b = Raw(sim), Raw(sim)
    try:
        a.hello()
        b.hello()
        ids = [
            rp.decode_setup_reply(a.request(rp.encode_setup_inputs_request([name])))[0]
            for name in ("input_int_register_40", "input_double_register_40", "speed_slider_mask")
        ]
        assert ids == [1, 2, 3]
        reply = rp.decode_setup_reply(
            b.request(
                rp.encode_setup_inputs_request(["input_int_register_41", "input_int_register_40"])
            )
        )
        assert reply == (0, ["INT32", "IN_USE"])
        a.close()  # the owner leaves: its inputs are free again, once the controller noticed
        replies = []
        while len(replies) < 200 and (not replies or replies[-1][0] == 0):
            request = rp.encode_setup_inputs_request(["input_int_register_40"])
            replies.append(rp.decode_setup_reply(b.request(request)))
        assert replies[-1] == (1, ["INT32"])
    finally:
        a.close()
        b.close()


def test_exactly_one_reply_per_request_in_order(sim):
    raw = Raw(sim)
    try:
        burst = [
            rp.encode_packet(V, struct.pack(">H", 2)),
            rp.encode_packet(v),
            rp.encode_setup_outputs_request(500, ["timestamp"]),
            rp.encode_setup_inputs_request(["input_int_register_45"]),
            rp.encode_packet(S),
            rp.encode_packet(P),
            rp.encode_packet(v),
        ]
        raw.send(b"".join(burst))
        replies = [raw.packet().type for _ in burst]
        assert replies == [V, v, O, I, S, P, v]
        raw.sock.settimeout(0.2)
        with pytest.raises(TimeoutError):
            raw.packet()
    finally:
        raw.close()


def test_output_rate_follows_the_recipe_and_the_series_cap():
    for series, requested, step in (("e", 250.0, 0.004), ("e", 500.0, 0.002), ("cb", 500.0, 0.008)):
        sim = controller(series=series)
        raw = Raw(sim)
        try:
            raw.hello()
            raw.request(rp.encode_setup_outputs_request(requested, ["timestamp"]))
            raw.request(rp.encode_packet(S))
            recipe = Recipe(1, ("timestamp",), ("DOUBLE",))
            stamps = [
                recipe.unpack(raw.packet(skip_data=False).payload)["timestamp"] for _ in range(60)
            ]
            steps = np.diff(stamps)  # a loaded machine may skip cycles, never add any
            assert steps.min() > step - 1e-9, steps
            assert np.mean(np.isclose(steps, step)) > 0.5, steps
        finally:
            raw.close()
            sim.close()


def test_a_client_that_stops_reading_is_dropped():
    sim = controller(max_pending=16 * 1024)
    raw = Raw(sim, rcvbuf=4096)
    try:
        raw.hello()
        names = ["actual_q", "actual_qd", "actual_TCP_pose", "target_q", "joint_temperatures"] * 8
        raw.request(rp.encode_setup_outputs_request(500, names))
        raw.request(rp.encode_packet(S))
        assert sim.wait_dropped(10)
        assert sim.clients == 0
        client = RTDEClient(sim.host, sim.port, outputs=["timestamp"])  # others still served
        with client:
            client.wait_for(lambda s: s["timestamp"] > 0, 2)
    finally:
        raw.close()
        sim.close()


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\x00\x01V", "smaller than the 3-byte header"),
        (b"\xff\xffO", "more than 8192"),
        (b"\x00\x03Z", "unknown packet type"),
        (rp.encode_packet(V, b"\x00"), "expected 2"),
        (rp.encode_packet(U, b"\x09abc"), "unknown input recipe 9"),
        (rp.encode_packet(O, b"\x00" * 4), "expected a frequency"),
        (rp.encode_packet(I, b"input_int_register_\xff"), "not ASCII"),
        (rp.encode_accepted(S, True), "1-byte payload, expected 0"),
    ],
)
def test_malformed_requests_get_a_clear_text_message_and_the_link_closed(sim, data, message):
    raw = Raw(sim)
    try:
        raw.hello()
        raw.send(data)
        packet = raw.packet()
        assert packet.type == M
        text, source, level = rp.decode_text_message(packet.payload)
        assert message in text and level == 0 and source == "RTDE"
        with pytest.raises(ConnectionError):
            raw.packet()
    finally:
        raw.close()
    sim.check()


def test_requests_before_the_protocol_version_are_refused(sim):
    raw = Raw(sim)
    try:
        raw.send(rp.encode_setup_outputs_request(500, ["timestamp"]))
        text, _, _ = rp.decode_text_message(raw.packet().payload)
        assert "before protocol version 2" in text
        raw2 = Raw(sim)
        assert not rp.decode_accepted(raw2.request(rp.encode_packet(V, struct.pack(">H", 1))))
        raw2.close()
    finally:
        raw.close()


def test_fuzz_the_controller_over_the_socket(sim):
    rng = random.Random(99)
    prefix = rp.encode_packet(V, struct.pack(">H", 2))
    for _ in range(300):
        raw = Raw(sim)
        try:
            raw.send(prefix + _mutate(rng, _valid_stream(rng)))
            raw.sock.shutdown(socket.SHUT_WR)
            raw.sock.settimeout(2.0)
            while raw.sock.recv(65536):  # replies, a text message, then the close
                pass
        finally:
            raw.close()
    sim.check()
    with RTDEClient(sim.host, sim.port, outputs=["timestamp", "actual_q"]) as client:
        client.wait_for(lambda s: s["timestamp"] > 0, 2)
    assert sim.clients <= 1


# ------------------------------------------------------------------- the client side


def test_client_names_refused_variables(sim):
    client = RTDEClient(sim.host, sim.port, outputs=["actual_q", "actual_bogus"])
    with pytest.raises(RTDEError, match=r"actual_bogus \(NOT_FOUND\)"):
        client.connect()
    cb = controller(series="cb")
    try:
        with pytest.raises(RTDEError, match="at most 125 Hz"):
            RTDEClient(cb.host, cb.port, outputs=["timestamp"], frequency=500).connect()
    finally:
        cb.close()


class _EvilServer:
    """Answers a client's requests with what ``reply(request)`` returns, on loopback."""

    def __init__(self, reply) -> None:
        self.listener = socket.socket()
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(4)
        self.listener.settimeout(5)
        self.port = self.listener.getsockname()[1]
        self.reply = reply
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        try:
            conn, _ = self.listener.accept()
        except OSError:
            return
        with conn:
            conn.settimeout(3)
            reader = FrameReader()
            try:
                while data := conn.recv(65536):
                    for packet in reader.feed(data):
                        conn.sendall(self.reply(packet))
            except OSError:
                pass

    def close(self) -> None:
        self.listener.close()
        self.thread.join(5)


def _honest_reply(packet: rp.Packet) -> bytes:
    if packet.type == V:
        return rp.encode_accepted(V, True)
    if packet.type == v:
        return rp.encode_version_reply((5, 11, 0, 0))
    if packet.type == O:
        _, names = rp.decode_setup_outputs_request(packet)
        return rp.encode_setup_reply(O, 1, rp.types_for(names, rp.OUTPUT_VARIABLES))
    if packet.type == S:
        recipe = Recipe(1, ("timestamp", "actual_q"), ("DOUBLE", "VECTOR6D"))
        data = rp.encode_packet(U, recipe.pack({"timestamp": 1.0, "actual_q": (0.0,) * 6}))
        return rp.encode_accepted(S, True) + data
    return b""


def test_fuzz_the_client_with_broken_controllers():
    rng = random.Random(5)
    failures = 0
    for i in range(150):
        target = i % 5  # which reply of the handshake gets mangled

        def reply(packet: rp.Packet, target=target) -> bytes:
            honest = _honest_reply(packet)
            order = [V, v, O, S, U]
            return _mutate(rng, honest) if packet.type == order[target] else honest

        server = _EvilServer(reply)
        client = RTDEClient(
            "127.0.0.1",
            server.port,
            outputs=["timestamp", "actual_q"],
            timeout=0.1,
            reconnect=False,
        )
        try:
            client.connect()
            client.wait_for(lambda s: True, 0.1)
        except (RTDEError, TimeoutError) as exc:
            assert str(exc)
            failures += 1
        finally:
            try:
                client.close()
            except RTDEError as exc:  # the receive thread's failure, surfaced on close
                assert isinstance(exc.__cause__, (RTDEProtocolError, OSError))
            server.close()
    assert failures > 75


def test_client_times_out_on_a_silent_controller():
    server = _EvilServer(lambda packet: b"")
    try:
        with pytest.raises(RTDEError, match="no reply|in time"):
            RTDEClient("127.0.0.1", server.port, outputs=["timestamp"], timeout=0.3).connect()
    finally:
        server.close()
