"""Run the cuff firmware (``firmware/main.py``) unchanged under CPython, pins stubbed.

``python -m errloop.sims.emulators.firmware_host --pin-log FILE`` with stdin/stdout on a pty runs
the board's own ``main.py``, ``board.py`` and ``cuff_core.py`` behind it. The modules
MicroPython has and CPython lacks are stood in for here, with MicroPython's semantics:

- ``time.ticks_us``/``ticks_diff``/``ticks_add``: µs ticks that wrap at 2**30 (as on the
  RP2040), starting at ``--ticks-start`` so that a test can put the wrap a moment ahead;
- ``machine.Pin``/``PWM``/``WDT``: every PWM duty change is a line ``ticks pin duty`` in
  the pin log (what the motors were driven with, and when); the watchdog exits the
  process when it is not fed in time, as the board would reset;
- ``micropython.kbd_intr`` (nothing to do), and ``sys.stdin``/``sys.stdout`` as the raw,
  unbuffered byte streams MicroPython's USB serial is. End of input (the pty's other side
  closed) ends the process: the cable is gone.

Line faults for tests, applied to what the firmware writes: ``--drop-replies N`` loses
every N-th reply, ``--noise P`` puts 1-20 random bytes before a reply with probability P.

The ticks semantics are also what :mod:`errloop.sims.emulators.cuff_controller` feeds the firmware's
clock with.
"""

from __future__ import annotations

import argparse
import os
import random
import runpy
import sys
import threading
import time
import types
from importlib import resources
from typing import IO

__all__ = ["TICKS_PERIOD", "main", "ticks_add", "ticks_diff"]

#: MicroPython's ticks period on the RP2040 (and every 32-bit port): 2**30.
TICKS_PERIOD = 1 << 30
_HALF = TICKS_PERIOD // 2


def ticks_diff(a: int, b: int) -> int:
    """``a - b`` for two tick values, as MicroPython's ``time.ticks_diff``."""
    return ((a - b + _HALF) % TICKS_PERIOD) - _HALF


def ticks_add(ticks: int, delta: int) -> int:
    return (ticks + delta) % TICKS_PERIOD


class _Ticks:
    def __init__(self, start: int) -> None:
        self.start, self.t0 = start % TICKS_PERIOD, time.monotonic_ns()

    def us(self) -> int:
        return (self.start + (time.monotonic_ns() - self.t0) // 1000) % TICKS_PERIOD


class _PinLog:
    def __init__(self, stream: IO[str], ticks: _Ticks) -> None:
        self.stream, self.ticks = stream, ticks
        self.lock = threading.Lock()

    def write(self, pin: int, duty: int) -> None:
        with self.lock:
            self.stream.write(f"{self.ticks.us()} {pin} {duty}\n")
            self.stream.flush()


def _machine(log: _PinLog) -> types.ModuleType:
    machine = types.ModuleType("machine")

    class Pin:
        IN, OUT = 0, 1

        def __init__(self, pin_id: int, mode: int = 0) -> None:
            self.id, self.mode = pin_id, mode

    class PWM:
        def __init__(self, pin: Pin) -> None:
            self.pin, self._duty, self._freq = pin, None, 0

        def freq(self, hz: int | None = None) -> int:
            if hz is not None:
                self._freq = hz
            return self._freq

        def duty_u16(self, value: int | None = None) -> int:
            if value is not None:
                if not 0 <= value <= 0xFFFF:
                    raise ValueError(f"duty {value} outside 0-65535")
                self._duty = value
                log.write(self.pin.id, value)
            return self._duty or 0

    class WDT:
        def __init__(self, timeout: int) -> None:
            self.timeout_s = timeout / 1000
            self._fed = threading.Event()
            threading.Thread(target=self._watch, name="wdt", daemon=True).start()

        def feed(self) -> None:
            self._fed.set()

        def _watch(self) -> None:
            while self._fed.wait(self.timeout_s):
                self._fed.clear()
            os.write(2, f"watchdog: not fed for {self.timeout_s} s; the board resets\n".encode())
            os._exit(3)

    machine.Pin, machine.PWM, machine.WDT = Pin, PWM, WDT
    return machine


class _RawIn:
    """MicroPython's ``sys.stdin``: ``buffer.read(n)`` returns what is there, unbuffered."""

    def __init__(self, fd: int) -> None:
        self.fd, self.buffer = fd, self

    def fileno(self) -> int:
        return self.fd

    def read(self, n: int) -> bytes:
        try:
            data = os.read(self.fd, n)
        except OSError:  # EIO: the other side of the pty is gone
            data = b""
        if not data:
            raise SystemExit(0)
        return data


class _RawOut:
    """MicroPython's ``sys.stdout``; each ``buffer.write`` is one reply frame, so line
    faults are injected per reply."""

    def __init__(self, fd: int, drop_every: int = 0, noise: float = 0.0, seed: int = 0) -> None:
        self.fd, self.buffer = fd, self
        self.drop_every, self.noise = drop_every, noise
        self.rng = random.Random(seed)
        self.writes = 0

    def write(self, data: bytes) -> int:
        self.writes += 1
        if self.drop_every and self.writes % self.drop_every == 0:
            return len(data)
        if self.noise and self.rng.random() < self.noise:
            self._write_all(self.rng.randbytes(self.rng.randint(1, 20)))
        self._write_all(data)
        return len(data)

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.fd, view):]


def _install(ticks: _Ticks, log: _PinLog, out: _RawOut) -> None:
    time.ticks_us = ticks.us  # type: ignore[attr-defined]
    time.ticks_ms = lambda: ticks.us() // 1000  # type: ignore[attr-defined]
    time.ticks_diff = ticks_diff  # type: ignore[attr-defined]
    time.ticks_add = ticks_add  # type: ignore[attr-defined]
    sys.modules["machine"] = _machine(log)
    micropython = types.ModuleType("micropython")
    micropython.kbd_intr = lambda char: None  # type: ignore[attr-defined]
    sys.modules["micropython"] = micropython
    sys.stdin, sys.stdout = _RawIn(0), out  # type: ignore[assignment]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m errloop.sims.emulators.firmware_host",
        description="run the cuff firmware under CPython on stdin/stdout, pins stubbed")
    parser.add_argument("--pin-log", required=True, help="file for the PWM duty changes")
    parser.add_argument("--ticks-start", type=int, default=0,
                        help="ticks_us at start (put the 2**30 wrap a moment ahead)")
    parser.add_argument("--drop-replies", type=int, default=0, metavar="N",
                        help="lose every N-th reply (0: none)")
    parser.add_argument("--noise", type=float, default=0.0, metavar="P",
                        help="probability of random bytes before a reply")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise")
    args = parser.parse_args(argv)
    firmware = resources.files("errloop.firmware")
    ticks = _Ticks(args.ticks_start)
    with open(args.pin_log, "a", encoding="ascii") as stream:
        out = _RawOut(1, args.drop_replies, args.noise, args.seed)
        _install(ticks, _PinLog(stream, ticks), out)
        sys.path.insert(0, str(firmware))
        runpy.run_path(str(firmware / "main.py"), run_name="__main__")
    return 0


if __name__ == "__main__":
    sys.exit(main())
