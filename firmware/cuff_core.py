"""The cuff controller's firmware logic (docs/cuff-protocol.md), board-independent.

This one file is both the board's protocol engine and the host emulator's: the board's
``main.py`` runs it against real pins and the USB serial line, and
``errloop.sims.emulators.cuff_controller`` runs the very same code against a felt log, so what the
tests check is what the board does. It is therefore written in the subset MicroPython
and CPython share: no imports, no dataclasses, enums, typing or f-strings, bytes sliced
rather than edited in place.

The board supplies two small objects:

- a *clock* with ``now_us()`` -> the protocol's u32 µs clock (:class:`Clock32` builds it
  from ``time.ticks_us``, which wraps sooner);
- *motors*: ``count``, ``on(index, intensity, duration_ms) -> bool`` (False: the motor
  did not turn), ``off(index)`` and ``running(index) -> bool``.
"""

START = 0xA5
MAX_PAYLOAD = 6
ACK_FLAG = 0x80

VIBRATE = 0x01
STOP_ALL = 0x02
PING = 0x03
STATUS = 0x04
VERSION = 0x05
ERROR = 0x7F

UNKNOWN_COMMAND = 1
BAD_LENGTH = 2
BAD_SITE = 3
BAD_ARGUMENT = 4
MOTOR_FAULT = 5

FIRMWARE_VERSION = (1, 0)
#: Requests whose replies are kept, so that a retry is answered without acting twice.
DUPLICATE_WINDOW = 16
#: Motors stop when no request has arrived for this long (the host pings every 0.5 s).
LINK_TIMEOUT_MS = 2000

U32_MASK = 0xFFFFFFFF
_U32_HALF = 0x80000000


# ----------------------------------------------------------------------------- CRC-16


def _crc_table():
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF); MicroPython has no binascii.crc_hqx."""
    crc = 0xFFFF
    table = _CRC_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ byte]
    return crc


# ---------------------------------------------------------------------------- framing


def encode_frame(seq: int, command: int, payload: bytes, crc=crc16) -> bytes:
    """``0xA5 | LEN | SEQ | CMD | PAYLOAD | CRC16 (little-endian)``."""
    body = bytes((len(payload), seq, command)) + bytes(payload)
    check = crc(body)
    return bytes((START,)) + body + bytes((check & 0xFF, check >> 8))


class FrameStats:
    """What the parser saw: good frames, and what resynchronisation cost."""

    def __init__(self) -> None:
        self.frames = 0
        self.crc_errors = 0
        self.bad_lengths = 0
        self.discarded_bytes = 0  # bytes skipped while looking for a valid frame


class FrameParser:
    """Incremental frame parser that resynchronises after garbage or a corrupted frame.

    Bytes before a start byte are skipped; a frame with an impossible length or a wrong
    CRC costs only its start byte and scanning resumes at the next byte, so a valid frame
    right after garbage is never lost. At most one incomplete frame is kept between feeds.
    ``crc`` is the CRC-16 function (the host passes a faster one with the same values).
    """

    def __init__(self, crc=crc16) -> None:
        self.crc = crc
        self.stats = FrameStats()
        self.pending = b""

    def feed(self, data) -> list:
        """The ``(seq, command, payload)`` of every complete valid frame, in order."""
        buf = self.pending + bytes(data)
        stats, crc = self.stats, self.crc
        out = []
        i, n = 0, len(buf)
        start_byte = bytes((START,))
        while i < n:
            start = buf.find(start_byte, i)
            if start < 0:
                stats.discarded_bytes += n - i
                i = n
                break
            stats.discarded_bytes += start - i
            i = start
            if n - i < 2:
                break
            length = buf[i + 1]
            if length > MAX_PAYLOAD:
                stats.bad_lengths += 1
                stats.discarded_bytes += 1
                i += 1
                continue
            end = i + 6 + length
            if n < end:
                break
            body = buf[i + 1 : end - 2]
            if crc(body) != buf[end - 2] | (buf[end - 1] << 8):
                stats.crc_errors += 1
                stats.discarded_bytes += 1
                i += 1
                continue
            out.append((body[1], body[2], body[3:]))
            stats.frames += 1
            i = end
        self.pending = buf[i:]
        return out

    def reset(self) -> None:
        self.pending = b""


# ------------------------------------------------------------------------------ clock


def diff_us(a: int, b: int) -> int:
    """``a - b`` for two u32 µs stamps, correct across one wrap (±35 min)."""
    return ((a - b + _U32_HALF) & U32_MASK) - _U32_HALF


class Clock32:
    """The protocol's u32 µs clock from the board's ``ticks_us``/``ticks_diff``.

    MicroPython's ticks wrap at a port-specific period (2**30 µs ≈ 17.9 min on the
    RP2040), the protocol's at 2**32: each reading adds the ticks elapsed since the last
    one, so it must be read at least once per half tick period (the main loop polls).
    """

    def __init__(self, ticks_us, ticks_diff, start_us=None) -> None:
        self._ticks_us, self._ticks_diff = ticks_us, ticks_diff
        self._last = ticks_us()
        self._now = (self._last if start_us is None else start_us) & U32_MASK

    def now_us(self) -> int:
        ticks = self._ticks_us()
        self._now = (self._now + self._ticks_diff(ticks, self._last)) & U32_MASK
        self._last = ticks
        return self._now


# ------------------------------------------------------------------------- controller


class ControllerStats:
    def __init__(self) -> None:
        self.commands = 0  # executed (duplicates not counted)
        self.duplicates = 0  # retries answered from the cache
        self.errors = 0  # error replies sent
        self.vibrations = 0
        self.link_timeouts = 0  # times the motors were stopped because the host went quiet


def _stamp(controller_us: int, data: bytes) -> bytes:
    t = controller_us & U32_MASK
    return bytes((t & 0xFF, (t >> 8) & 0xFF, (t >> 16) & 0xFF, t >> 24)) + data


class Controller:
    """The protocol state machine: a request in, its reply out; motor timers; link timeout.

    Every motor is off after construction and after :meth:`reset` (power-on state).
    ``start_latency_us`` is the motors' spin-up time, added to a VIBRATE's start stamp.
    """

    def __init__(self, motors, clock, start_latency_us: int = 0,
                 link_timeout_ms: int = LINK_TIMEOUT_MS) -> None:
        self.motors, self.clock = motors, clock
        self.start_latency_us = start_latency_us
        self.link_timeout_us = link_timeout_ms * 1000
        self.stats = ControllerStats()
        self.reset()

    def reset(self) -> None:
        """Power-on state: every motor off, no timers, an empty retry cache."""
        for index in range(self.motors.count):
            self.motors.off(index)
        self._deadlines = [None] * self.motors.count
        self._faulty = 0
        self._recent = []  # (seq, command, payload, reply), oldest first
        self._last_request = self.clock.now_us()

    def handle(self, seq: int, command: int, payload: bytes):
        """The reply ``(command, payload)`` to a request; None for a message that is a reply."""
        if command & ACK_FLAG or command == ERROR:
            return None
        payload = bytes(payload)
        self._last_request = self.clock.now_us()
        for entry in self._recent:
            if entry[0] == seq and entry[1] == command and entry[2] == payload:
                self.stats.duplicates += 1
                return entry[3]
        reply = self._execute(command, payload)
        recent = [e for e in self._recent if e[0] != seq]
        recent.append((seq, command, payload, reply))
        self._recent = recent[-DUPLICATE_WINDOW:]
        return reply

    def poll(self) -> None:
        """Stop motors whose time is up, and every motor when the host has gone quiet."""
        now = self.clock.now_us()
        if diff_us(now, self._last_request) > self.link_timeout_us:
            if any(d is not None for d in self._deadlines):
                self.stats.link_timeouts += 1
                self._stop_all()
            return
        for index, deadline in enumerate(self._deadlines):
            if deadline is not None and diff_us(now, deadline) >= 0:
                self._deadlines[index] = None
                self.motors.off(index)

    def _stop_all(self) -> None:
        for index in range(self.motors.count):
            self._deadlines[index] = None
            self.motors.off(index)

    def _execute(self, command: int, payload: bytes):
        self.stats.commands += 1
        if command < VIBRATE or command > VERSION:
            return self._error(command, UNKNOWN_COMMAND)
        if (len(payload) != 4) if command == VIBRATE else payload:
            return self._error(command, BAD_LENGTH)
        data = b""
        now = self.clock.now_us()
        if command == VIBRATE:
            mask, intensity = payload[0], payload[1]
            duration_ms = payload[2] | (payload[3] << 8)
            if mask == 0 or mask >> self.motors.count:
                return self._error(command, BAD_SITE)
            if duration_ms == 0:
                return self._error(command, BAD_ARGUMENT)
            now = (now + self.start_latency_us) & U32_MASK
            started = 0
            for index in range(self.motors.count):
                bit = 1 << index
                if not mask & bit:
                    continue
                if self.motors.on(index, intensity, duration_ms):
                    started |= bit
                    self._faulty &= ~bit
                    self._deadlines[index] = (now + duration_ms * 1000) & U32_MASK
                else:
                    self._faulty |= bit
                    self._deadlines[index] = None
            if not started:
                return self._error(command, MOTOR_FAULT)
            self.stats.vibrations += 1
            data = bytes((started,))
        elif command == STOP_ALL:
            self._stop_all()
        elif command == STATUS:
            running = 0
            for index in range(self.motors.count):
                if self.motors.running(index):
                    running |= 1 << index
            data = bytes((running, self._faulty))
        elif command == VERSION:
            data = bytes(FIRMWARE_VERSION)
        return (command | ACK_FLAG, _stamp(now, data))

    def _error(self, command: int, code: int):
        self.stats.errors += 1
        return (ERROR, _stamp(self.clock.now_us(), bytes((command, code))))
