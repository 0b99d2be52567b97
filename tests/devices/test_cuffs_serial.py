"""Serial-only cuff behaviour over a real pty: garbage, corruption, fuzzing, URLs."""

from __future__ import annotations

import numpy as np
import pytest
import serial
from cuffs_harness import rig

from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import EventBus, VibrationStarted
from errloop.devices.base import DeviceContext, DeviceError
from errloop.devices.cuffs.cuff_protocol import (
    ACK_FLAG,
    START,
    Command,
    ErrorCode,
    FrameDecoder,
    Message,
    decode_ack,
    encode_frame,
    encode_vibrate,
)
from errloop.devices.cuffs.serial_cuffs import SerialCuffs
from errloop.devices.registry import create_device
from errloop.devices.url import DeviceURLError
from errloop.sims.emulators.cuff_controller import CuffController
from errloop.sims.emulators.cuff_emulator import PtyCuffEmulator

pytestmark = pytest.mark.timeout(120)


def test_resync_after_garbage_on_the_line(tmp_path):
    with rig("serial", tmp_path) as r:
        decoder = r.cuffs.serial_transport.decoder
        half_frame = encode_frame(Message(200, Command.PING | ACK_FLAG, b"\0\0\0\0"))[:5]
        r.emulator.inject(b"\x00\xff garbage \xa5\xa5\x07" + half_frame)
        r.cuffs.vibrate(["left_wrist"], 0.05, trial=1)
        r.emulator.inject(bytes([START, 3, 1, 2, 3]))  # a frame that never completes...
        r.cuffs.vibrate(["right_wrist"], 0.05, trial=2)  # ...costs nothing but its bytes
        assert decoder.stats.discarded_bytes > 10
        assert [e.trial for e in r.log.of_type(VibrationStarted)] == [1, 2]
        assert r.controller.stats.vibrations == 2


def test_corrupted_replies_are_retried_once_felt_once(tmp_path):
    with rig("serial", tmp_path, params="timeout_s=0.1&retries=3&keepalive_s=30") as r:
        r.controller.faults.corrupt_replies = 2
        r.cuffs.vibrate(["left_ankle"], 0.2)
        decoder = r.cuffs.serial_transport.decoder
        assert decoder.stats.crc_errors + decoder.stats.bad_lengths >= 1
        assert r.cuffs.stats.retries >= 2
        assert r.controller.stats.duplicates == r.cuffs.stats.retries
        assert len(r.controller.felt) == 1


def test_fuzz_the_driver_over_the_pty(tmp_path):
    """Random bytes between real commands: the driver keeps working and never vibrates twice."""
    rng = np.random.default_rng(5)
    with rig("serial", tmp_path, params="timeout_s=0.1&retries=5&keepalive_s=0.05") as r:
        for trial in range(1, 301):
            noise = rng.integers(0, 256, size=int(rng.integers(1, 40)), dtype=np.uint8).tobytes()
            r.emulator.inject(noise)
            if trial % 10 == 0:
                r.cuffs.vibrate(["left_wrist"], 0.01, trial=trial)
        assert r.controller.stats.vibrations == 30 == len(r.log.of_type(VibrationStarted))
        assert r.cuffs.link_state == "ok"


def test_fuzz_the_controller_over_the_pty(tmp_path):
    """Random bytes at the emulator from a plain pyserial port; it still answers after."""
    rng = np.random.default_rng(6)
    controller = CuffController(WallClock())
    with PtyCuffEmulator(controller, tmp_path) as emulator:
        with serial.Serial(emulator.port, 115200, timeout=2.0) as port:
            for _ in range(300):
                port.write(rng.integers(0, 256, size=int(rng.integers(1, 40)),
                                        dtype=np.uint8).tobytes())
            port.write(b"\x00" * 16 + encode_frame(Message(77, Command.VERSION)))
            decoder = FrameDecoder()
            replies: list[Message] = []
            while not any(m.seq == 77 for m in replies):
                data = port.read(max(1, port.in_waiting))
                assert data, "no VERSION reply from the emulator after the fuzzing"
                replies.extend(decoder.feed(data))
            version = next(m for m in replies if m.seq == 77)
            assert decode_ack(version.payload, 2).data == b"\x01\x00"
        emulator.check()


def test_malformed_requests_get_error_replies_over_the_pty(tmp_path):
    controller = CuffController(WallClock())
    cases = [
        (Message(1, 0x42), ErrorCode.UNKNOWN_COMMAND),
        (Message(2, Command.VIBRATE, b"\x01"), ErrorCode.BAD_LENGTH),
        (Message(3, Command.VIBRATE, encode_vibrate(0x80, 1.0, 1.0)), ErrorCode.BAD_SITE),
    ]
    with (
        PtyCuffEmulator(controller, tmp_path) as emulator,
        serial.Serial(emulator.port, 115200, timeout=2.0) as port,
    ):
        decoder = FrameDecoder()
        for request, code in cases:
            port.write(encode_frame(request))
            replies: list[Message] = []
            while not replies:
                data = port.read(max(1, port.in_waiting))
                assert data, f"no reply to {request}"
                replies = decoder.feed(data)
            (reply,) = replies
            assert reply.command == Command.ERROR and reply.seq == request.seq
            assert decode_ack(reply.payload, 2).data == bytes((request.command, code))
    assert controller.stats.vibrations == 0


def test_open_fails_clearly_when_the_port_is_missing(tmp_path):
    context = DeviceContext(WallClock(), EventBus())
    cuffs = create_device("vibrotactile", f"serial://{tmp_path}/ttyNONE", context)
    with pytest.raises(DeviceError, match=r"cannot open .*ttyNONE"):
        cuffs.open(timeout=1.0)
    assert not cuffs.is_open


def test_open_fails_when_nothing_answers(tmp_path):
    """A port with no controller behind it: open gives up after the retries."""
    controller = CuffController(WallClock())
    controller.faults.drop_acks = 1000
    with PtyCuffEmulator(controller, tmp_path) as emulator:
        cuffs = create_device("vibrotactile", f"serial://{emulator.port}?timeout_s=0.02&retries=1",
                              DeviceContext(WallClock(), EventBus()))
        with pytest.raises(DeviceError, match="PING .* not acknowledged after 2 attempts"):
            cuffs.open(timeout=1.0)
        assert not cuffs.is_open


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("serial://", "expected a port path"),
        ("serial:///dev/ttyUSB0?baud=12345", "not a standard rate"),
        ("serial:///dev/ttyUSB0?bauds=9600", "unknown parameter"),
        ("serial:///dev/ttyUSB0?timeout_s=0", "timeout_s"),
        ("serial:///dev/ttyUSB0?retries=-1", "retries"),
        ("serial:///dev/ttyUSB0?sites=a,a", "distinct"),
    ],
)
def test_url_errors(url, message):
    with pytest.raises(DeviceURLError, match=message):
        create_device("vibrotactile", url, DeviceContext(WallClock(), EventBus()))


def test_url_options_and_pyserial_url_handlers():
    context = DeviceContext(WallClock(), EventBus())
    cuffs = create_device(
        "vibrotactile",
        "serial://?port=socket://127.0.0.1:7000&baud=9600&sites=a,b,c&retries=5"
        "&directions=right:a,left:b,up:a|b,down:c",
        context,
    )
    assert isinstance(cuffs, SerialCuffs)
    assert cuffs.serial_transport.port == "socket://127.0.0.1:7000"
    assert cuffs.serial_transport.baudrate == 9600
    assert cuffs.sites == ("a", "b", "c") and cuffs.retries == 5
    assert cuffs.direction_sites["up"] == ("a", "b")
    with pytest.raises(DeviceURLError, match="not a subset of the sites"):
        create_device("vibrotactile", "serial:///dev/ttyUSB0?sites=a,b", context)
