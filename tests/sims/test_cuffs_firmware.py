"""The cuff firmware itself: its CRC and clock, MicroPython compatibility, and the board's
own main.py/board.py/cuff_core.py under CPython behind a pty (pins stubbed), driven by the
real serial:// driver. (The emulator runs the same cuff_core: the fault and fuzz tests in
test_cuffs_link.py and test_cuffs_serial.py exercise it too.)"""

from __future__ import annotations

import ast
import binascii
import contextlib
import os
import select
import subprocess
import sys
import tty
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import resources
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st

from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import EventBus, EventLog, VibrationStarted
from errloop.devices.base import DeviceContext, DeviceError
from errloop.devices.cuffs.cuff_protocol import (
    Command,
    ErrorCode,
    FrameDecoder,
    Message,
    crc16,
    decode_ack,
    encode_frame,
    encode_vibrate,
)
from errloop.devices.registry import create_device
from errloop.firmware import cuff_core
from errloop.sims.emulators.firmware_host import TICKS_PERIOD, ticks_diff

pytestmark = pytest.mark.timeout(120)

FIRMWARE = Path(str(resources.files("errloop.firmware")))
BOARD_FILES = ("cuff_core.py", "board.py", "main.py")
MOTOR_PINS = (2, 3, 4, 5)  # firmware/board.py's pin map, in site-bit order
#: Ack timeout well above a loaded machine's scheduling stalls (two processes here).
PARAMS = "timeout_s=0.5&retries=3&keepalive_s=0.1&reconnect_s=0.05"


# --------------------------------------------------------------------- pure logic


@given(st.binary(max_size=64))
def test_firmware_crc_is_crc_hqx(data):
    """The board's table CRC and the host's binascii.crc_hqx(data, 0xFFFF) agree."""
    assert cuff_core.crc16(data) == binascii.crc_hqx(data, 0xFFFF) == crc16(data)


def test_crc_check_value_on_both_sides():
    assert cuff_core.crc16(b"123456789") == crc16(b"123456789") == 0x29B1


@given(st.integers(0, TICKS_PERIOD - 1), st.integers(0, 2**32 - 1),
       st.lists(st.integers(0, TICKS_PERIOD // 2 - 1), max_size=40))
def test_clock32_extends_the_ticks_across_both_wraps(ticks0, start, steps):
    """ticks_us wraps at 2**30; the protocol clock must count on, wrapping at 2**32."""
    now = [ticks0]
    clock = cuff_core.Clock32(lambda: now[0], ticks_diff, start)
    elapsed = 0
    for step in steps:
        now[0] = (now[0] + step) % TICKS_PERIOD
        elapsed += step
        assert clock.now_us() == (start + elapsed) % 2**32


@pytest.mark.parametrize("name", BOARD_FILES)
def test_board_files_compile_with_micropythons_compiler(name, tmp_path):
    out = tmp_path / "out.mpy"
    result = subprocess.run(
        [sys.executable, "-m", "mpy_cross", "-o", str(out), str(FIRMWARE / name)],
        capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert out.stat().st_size > 0


@pytest.mark.parametrize("name", BOARD_FILES)
def test_board_files_use_only_what_micropython_has(name):
    allowed = {"time", "sys", "select", "machine", "micropython", "board", "cuff_core"}
    tree = ast.parse((FIRMWARE / name).read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            assert {a.name for a in node.names} <= allowed, ast.dump(node)
        elif isinstance(node, ast.ImportFrom):
            assert node.module in allowed, node.module
        assert not isinstance(node, ast.JoinedStr), f"f-string at line {node.lineno}"


def test_link_timeout_stops_the_motors_in_the_core():
    class Motors:
        count = 2

        def __init__(self):
            self.duty = [0, 0]

        def on(self, index, intensity, duration_ms):
            self.duty[index] = intensity
            return True

        def off(self, index):
            self.duty[index] = 0

        def running(self, index):
            return self.duty[index] > 0

    class Clock:
        us = 0

        def now_us(self):
            return self.us

    motors, clock = Motors(), Clock()
    controller = cuff_core.Controller(motors, clock, link_timeout_ms=2000)
    command, _ = controller.handle(1, Command.VIBRATE, encode_vibrate(0b11, 1.0, 60.0))
    assert command == Command.VIBRATE | 0x80 and motors.duty == [255, 255]
    clock.us = 1_999_000
    controller.poll()
    assert motors.duty == [255, 255]
    controller.handle(2, Command.PING, b"")  # any request keeps the link alive
    clock.us = 3_999_000
    controller.poll()
    assert motors.duty == [255, 255]
    clock.us = 4_000_001
    controller.poll()
    assert motors.duty == [0, 0] and controller.stats.link_timeouts == 1


# ------------------------------------------------------ the board's code on a pty


@dataclass
class PinLog:
    """The stubbed pins' duty changes, read from the firmware process's pipe."""

    fd: int
    entries: list[tuple[int, int, int]] = field(default_factory=list)  # ticks, pin, duty
    _rest: bytes = b""

    def duty(self, pin: int) -> int | None:
        return next((d for _, p, d in reversed(self.entries) if p == pin), None)

    def read(self, timeout: float) -> bool:
        """Take what the firmware logged, waiting up to ``timeout`` for a first line."""
        readable, _, _ = select.select([self.fd], [], [], timeout)
        if not readable:
            return False
        data = self._rest + os.read(self.fd, 65536)
        *lines, self._rest = data.split(b"\n")
        self.entries.extend(tuple(int(v) for v in line.split()) for line in lines)
        return True

    def wait_for(self, predicate, timeout: float = 10.0) -> None:
        deadline = WallClock().now() + timeout
        while not predicate(self):
            left = deadline - WallClock().now()
            if left <= 0 or not self.read(left):
                raise AssertionError(f"pins never reached the expected state: {self.entries}")


@dataclass
class Board:
    port: str
    pins: PinLog
    process: subprocess.Popen


@contextmanager
def board_on_pty(ticks_start: int = 0, line_faults: tuple[str, ...] = (),
                 link: Path | None = None, wait_ready: bool = True) -> Iterator[Board]:
    """``firmware/main.py`` under CPython on the master side of a pty; the driver opens
    the slave (or ``link``, a stable symlink to it, as udev's by-id names are). Returns once
    the firmware answered a PING (``wait_ready``). Leaving unplugs the board."""
    master, slave = os.openpty()
    tty.setraw(slave)
    log_r, log_w = os.pipe()
    process = subprocess.Popen(
        [sys.executable, "-m", "errloop.sims.emulators.firmware_host",
         "--pin-log", f"/dev/fd/{log_w}",
         "--ticks-start", str(ticks_start), *line_faults],
        stdin=master, stdout=master, stderr=subprocess.PIPE, pass_fds=(log_w,))
    os.close(master)
    os.close(log_w)
    port = os.ttyname(slave)
    if link is not None:
        tmp = link.with_name(link.name + ".tmp")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(port)
        tmp.replace(link)
    board = Board(str(link or port), PinLog(log_r), process)
    try:
        if wait_ready:
            with serial.Serial(board.port, 115200, timeout=30.0) as line:
                reply = exchange(line, Message(250, Command.PING))
                assert reply.command == Command.PING | 0x80
        yield board
    finally:
        if link is not None:
            link.unlink(missing_ok=True)
        died = process.poll()
        process.kill()
        _, err = process.communicate(timeout=10)
        assert died is None, f"the firmware exited early ({died}): {err.decode()}"
        os.close(slave)
        os.close(log_r)
        assert b"Traceback" not in err, err.decode()


def exchange(line: serial.Serial, request: Message) -> Message:
    """Send ``request`` on a plain pyserial port and wait (read timeout) for its reply."""
    line.write(encode_frame(request))
    decoder = FrameDecoder()
    while True:
        data = line.read(max(1, line.in_waiting))
        assert data, f"no reply to {request}"
        for reply in decoder.feed(data):
            if reply.seq == request.seq:
                return reply


def test_the_driver_runs_the_board_and_its_ticks_wrap():
    """The real driver against the board's firmware: commands drive the PWM pins, acks are
    stamped from ticks_us, and its 2**30 wrap (put 3 s after start) changes nothing."""
    with board_on_pty(ticks_start=TICKS_PERIOD - 3_000_000) as board:
        pins = board.pins
        pins.wait_for(lambda p: all(p.duty(pin) == 0 for pin in MOTOR_PINS))
        clock, bus = WallClock(), EventBus()
        log = EventLog(bus, VibrationStarted)
        cuffs = create_device("vibrotactile", f"serial://{board.port}?{PARAMS}",
                              DeviceContext(clock, bus))
        with cuffs:
            assert cuffs.version() == (1, 0)
            cuffs.vibrate(["left_ankle"], 5.0, intensity=0.6, trial=1)
            expected = round(0.6 * 255) * 65535 // 255
            pins.wait_for(lambda p: p.duty(MOTOR_PINS[2]) == expected)
            assert cuffs.status().active_sites == ("left_ankle",)
            cuffs.stop_all()
            pins.wait_for(lambda p: p.duty(MOTOR_PINS[2]) == 0)
            assert cuffs.status().active_sites == ()
            trial, give_up = 1, clock.now() + 30.0
            while not any(b[0] < a[0] for a, b in pairwise(pins.entries)):
                trial += 1
                assert clock.now() < give_up, "ticks_us never wrapped"
                cuffs.vibrate_direction("up", 0.005, trial=trial)
                n = len(pins.entries)
                pins.wait_for(lambda p, n=n: len(p.entries) >= n + 4)  # on, on, off, off
            cuffs.vibrate(["right_wrist"], 0.05, trial=trial + 1)
            on = len(pins.entries)
            pins.wait_for(lambda p: p.duty(MOTOR_PINS[0]) == 0 and len(p.entries) > on)
            started, stopped = pins.entries[on - 1][0], pins.entries[-1][0]
            assert 50_000 <= ticks_diff(stopped, started) < 200_000  # ended by its own timer
            events = log.of_type(VibrationStarted)
            assert [e.trial for e in events] == list(range(1, trial + 2))
            # A wrap handled wrongly would jump by 2**30 µs (1073.7 s); a loaded machine can
            # delay a start by some ms (the process descheduled), not by seconds.
            assert all(0 <= e.t - e.sent_t < 1.0 for e in events), events
            assert all(a.t < b.t for a, b in pairwise(events))
            assert cuffs.clock_map.uncertainty < 0.01
        assert all(pins.duty(pin) == 0 for pin in MOTOR_PINS)


def test_ack_stamps_count_on_across_the_ticks_wrap():
    """PING stamps advance with the host's clock while ticks_us wraps (1.5 s after start)."""
    clock = WallClock()
    with (board_on_pty(ticks_start=TICKS_PERIOD - 1_500_000) as board,
          serial.Serial(board.port, 115200, timeout=10.0) as line):
        samples = []
        end = clock.now() + 3.0
        while clock.now() < end:
            sent = clock.now()
            reply = exchange(line, Message(len(samples) % 255 + 1, Command.PING))
            received = clock.now()
            stamp = decode_ack(reply.payload, 0).controller_us
            samples.append(((sent + received) / 2, (received - sent) / 2, stamp))
    # The clock starts at the ticks (< 2**30) and counts on past the ticks' wrap.
    assert samples[0][2] < TICKS_PERIOD <= samples[-1][2]
    for (ta, ea, ca), (tb, eb, cb) in pairwise(samples):  # within the round trips
        assert abs(((cb - ca) % 2**32) / 1e6 - (tb - ta)) <= ea + eb + 0.001


def test_motors_stop_when_the_host_goes_quiet():
    with board_on_pty() as board, serial.Serial(board.port, 115200, timeout=10.0) as line:
        reply = exchange(line, Message(1, Command.VIBRATE, encode_vibrate(0b1111, 1.0, 30.0)))
        assert decode_ack(reply.payload, 1).data == b"\x0f"
        pins = board.pins
        pins.wait_for(lambda p: all(p.duty(pin) == 65535 for pin in MOTOR_PINS))
        on = pins.entries[-1][0]
        pins.wait_for(lambda p: all(p.duty(pin) == 0 for pin in MOTOR_PINS), timeout=20.0)
        quiet = ticks_diff(pins.entries[-1][0], on) / 1e6
        limit = cuff_core.LINK_TIMEOUT_MS / 1000
        assert limit <= quiet < limit + 1.0, quiet


def test_every_motor_is_off_after_a_reset():
    """A reset (the process killed and started again) switches every drive off before the
    firmware answers anything."""
    with board_on_pty() as board, serial.Serial(board.port, 115200, timeout=10.0) as line:
        exchange(line, Message(1, Command.VIBRATE, encode_vibrate(0b0101, 1.0, 30.0)))
        board.pins.wait_for(lambda p: p.duty(MOTOR_PINS[0]) == 65535)
    with board_on_pty() as board:
        board.pins.wait_for(lambda p: len(p.entries) >= len(MOTOR_PINS))
        first = board.pins.entries[: len(MOTOR_PINS)]
        assert sorted((pin, duty) for _, pin, duty in first) == [(p, 0) for p in MOTOR_PINS]


def test_framing_errors_and_fuzz_at_the_board():
    """Random bytes, truncated and corrupted frames, malformed requests: the board skips
    what is not a frame, answers errors, drives no motor, and answers correctly after."""
    rng = np.random.default_rng(14)
    with board_on_pty() as board, serial.Serial(board.port, 115200, timeout=10.0) as line:
        for _ in range(300):
            line.write(rng.integers(0, 256, size=int(rng.integers(1, 40)),
                                    dtype=np.uint8).tobytes())
        corrupted = bytearray(encode_frame(Message(3, Command.VIBRATE,
                                                   encode_vibrate(1, 1.0, 1.0))))
        corrupted[-1] ^= 0x40
        line.write(b"\xa5\x07" + bytes(corrupted) + encode_frame(Message(4, Command.PING))[:4])
        line.write(b"\x00" * 16)
        cases = [
            (Message(5, 0x42), ErrorCode.UNKNOWN_COMMAND),
            (Message(6, Command.VIBRATE, b"\x01"), ErrorCode.BAD_LENGTH),
            (Message(7, Command.VIBRATE, encode_vibrate(0x10, 1.0, 1.0)), ErrorCode.BAD_SITE),
            (Message(8, Command.VIBRATE, b"\x01\xff\x00\x00"), ErrorCode.BAD_ARGUMENT),
            (Message(9, Command.PING, b"\x00"), ErrorCode.BAD_LENGTH),
        ]
        for request, code in cases:
            reply = exchange(line, request)
            assert reply.command == Command.ERROR
            assert decode_ack(reply.payload, 2).data == bytes((request.command, code))
        version = exchange(line, Message(77, Command.VERSION))
        assert decode_ack(version.payload, 2).data == bytes(cuff_core.FIRMWARE_VERSION)
        status = exchange(line, Message(78, Command.STATUS))
        assert decode_ack(status.payload, 2).data == b"\x00\x00"
        board.pins.read(0.0)
        assert all(duty == 0 for _, _, duty in board.pins.entries)


def _on_count(pins: PinLog, pin: int) -> int:
    """How many times ``pin`` was switched from off to on."""
    duties = [d for _, p, d in pins.entries if p == pin]
    return sum(1 for a, b in pairwise(duties) if a == 0 and b > 0)


def test_lost_and_noisy_replies_never_vibrate_twice():
    """A line that loses every 4th reply and puts garbage before a third of them: the
    driver retries, the board answers retries from its cache, every vibration is driven
    exactly once."""
    faults = ("--drop-replies", "4", "--noise", "0.3", "--seed", "7")
    with board_on_pty(line_faults=faults) as board:
        clock, bus = WallClock(), EventBus()
        log = EventLog(bus, VibrationStarted)
        cuffs = create_device("vibrotactile", f"serial://{board.port}?timeout_s=0.3&retries=6"
                              "&keepalive_s=0.2", DeviceContext(clock, bus))
        pins = board.pins
        with cuffs:
            for trial in range(1, 41):
                site = trial % 2
                cuffs.vibrate([cuffs.sites[site]], 0.01, trial=trial)
                n = len(pins.entries)
                pins.wait_for(lambda p, n=n, s=site: len(p.entries) > n
                              and p.duty(MOTOR_PINS[s]) == 0)
            assert cuffs.stats.retries >= 10
            assert cuffs.serial_transport.decoder.stats.discarded_bytes > 0
        assert [e.trial for e in log.of_type(VibrationStarted)] == list(range(1, 41))
        assert _on_count(pins, MOTOR_PINS[0]) == _on_count(pins, MOTOR_PINS[1]) == 20


def test_board_unplugged_and_plugged_in_again(tmp_path):
    """The board vanishes (process and pty gone) and comes back rebooted under the same
    name: the driver reports the loss, reconnects, remaps the new clock and vibrates."""
    from cuffs_harness import Conditions

    link = tmp_path / "ttyACM-cuffs"
    clock, bus = WallClock(), EventBus()
    conditions, log = Conditions(bus), EventLog(bus, VibrationStarted)
    cuffs = create_device("vibrotactile", f"serial://{link}?{PARAMS}", DeviceContext(clock, bus))
    with board_on_pty(ticks_start=TICKS_PERIOD // 2, link=link):
        cuffs.open(timeout=10.0)
        conditions.wait_for("ok")
        cuffs.vibrate(["left_wrist"], 0.05, trial=1)
    try:
        conditions.wait_for("link_lost", timeout=10.0)
        with board_on_pty(link=link, wait_ready=False) as board:
            conditions.wait_for("ok", timeout=20.0)
            cuffs.vibrate(["right_ankle"], 0.05, trial=2)
            board.pins.wait_for(lambda p: p.duty(MOTOR_PINS[3]) == 65535)
            (_, second) = log.of_type(VibrationStarted)
            assert second.trial == 2 and 0 <= second.t - second.sent_t < 1.0
            cuffs.close()  # while the board is there: its stop-all is acknowledged
    finally:
        if cuffs.is_open:  # after a failure above the board may be gone: nothing to stop
            with contextlib.suppress(DeviceError):
                cuffs.close()
    # a board still booting when the port reappears may cost another loss before it answers
    assert cuffs.stats.link_losses >= 1 and cuffs.stats.reconnects >= 1
