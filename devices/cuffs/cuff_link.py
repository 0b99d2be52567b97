"""What the serial and CAN cuff drivers share: requests, retries, the reader, the link state.

A driver is a :class:`CuffLink` (a :class:`~errloop.devices.base.Vibrotactile`) on a
:class:`CuffTransport` that moves :class:`~errloop.devices.cuffs.cuff_protocol.Message` s.
One reader task (on the session clock) receives every reply and matches it to its request
by sequence number, through the reliable-request engine the robot link uses too
(:mod:`errloop.devices.reliable`): a request that is not acknowledged within ``ack_timeout``
is sent again, identical (same sequence number, same bytes), so the controller recognises
the retry and answers without acting twice. The port or bus comes from the context's
:class:`~errloop.devices.transport.Network`: real hardware, or an emulator in memory (then
the driver runs in virtual time too).

The reader also keeps the link alive: when the line is quiet it pings the controller,
which refreshes the controller-clock -> session-clock map and detects a silent
controller. A transport failure (USB unplugged, CAN error) or ``lost_after`` missed pings
puts the link in ``link_lost``; the reader reopens the port every ``reconnect_s`` and the
first answered ping brings it back to ``ok``. Both changes are published as
:class:`~errloop.core.runtime.events.DeviceCondition`; while the link is lost, commands fail at
once with :class:`CuffsUnavailable` and the session's policy decides what to do.
"""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from errloop.core.runtime.clock import Task
from errloop.core.runtime.events import Condition, DeviceCondition, VibrationStarted
from errloop.devices.base import (
    DEFAULT_DIRECTION_SITES,
    DEFAULT_SITES,
    DeviceContext,
    DeviceError,
    Vibrotactile,
)
from errloop.devices.clock_sync import DeviceClockMap
from errloop.devices.cuffs.cuff_protocol import (
    ACK_DATA_LEN,
    ACK_FLAG,
    Command,
    ErrorCode,
    Message,
    ProtocolError,
    decode_ack,
    encode_vibrate,
    mask_to_sites,
    sites_to_mask,
)
from errloop.devices.reliable import Pending, RequestEngine, RequestTimeout, counter
from errloop.devices.transport import TransportError
from errloop.devices.url import DeviceURL

__all__ = [
    "CuffCommandError",
    "CuffLink",
    "CuffStatus",
    "CuffTransport",
    "CuffsUnavailable",
    "LinkStats",
    "TransportError",
    "link_options_from_url",
]

LINK_OPTIONS = frozenset(
    {"timeout_s", "retries", "keepalive_s", "reconnect_s", "sites", "directions"}
)
_READ_SLICE_S = 0.02  # how long one reader iteration waits for bytes on the wall clock
#: in virtual time: the shortest and longest wait for bytes (time must advance; close()
#: must find the reader within its join timeout)
_MIN_SLICE_S, _MAX_SLICE_S = 0.001, 0.25


class CuffsUnavailable(DeviceError):
    """The link to the cuff controller is lost; nothing was sent."""


class CuffCommandError(DeviceError):
    """The controller answered with an error reply."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


class CuffTransport(ABC):
    """Moves whole messages to and from the controller; every call has a timeout."""

    #: Shown in conditions and errors, e.g. ``/dev/ttyUSB0`` or ``virtual:0 node 1``.
    description: str = ""

    @abstractmethod
    def open(self, timeout: float) -> None:
        """Open the port or bus; raise :class:`TransportError` when it is not there."""

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def send(self, message: Message, timeout: float) -> None: ...

    @abstractmethod
    def receive(self, timeout: float) -> list[Message]:
        """Messages that arrived within ``timeout`` (possibly none)."""


@dataclass(frozen=True)
class CuffStatus:
    active_sites: tuple[str, ...]
    faulty_sites: tuple[str, ...]
    t: float  # session time of the controller's reading


@dataclass
class LinkStats:
    requests: int = 0
    retries: int = 0
    timeouts: int = 0
    unmatched_replies: int = 0  # late duplicates of an answered request, or noise
    link_losses: int = 0
    reconnects: int = 0


def link_options_from_url(url: DeviceURL) -> dict[str, Any]:
    """The options every cuff driver URL accepts (see ``docs/cuff-protocol.md``)."""
    ranges = {"timeout_s": (0.001, 10.0), "keepalive_s": (0.01, 60.0), "reconnect_s": (0.01, 60.0)}
    defaults = {"timeout_s": 0.1, "keepalive_s": 0.5, "reconnect_s": 0.2}
    seconds: dict[str, float] = {}
    for key, (low, high) in ranges.items():
        seconds[key] = url.param(key, float, defaults[key])
        if not low <= seconds[key] <= high:
            raise url.error(f"parameter {key!r}={seconds[key]}: expected {low}-{high} s")
    retries = url.param("retries", int, 3)
    if not 0 <= retries <= 20:
        raise url.error(f"parameter 'retries'={retries}: expected 0-20")
    options: dict[str, Any] = {
        "ack_timeout": seconds["timeout_s"], "keepalive_s": seconds["keepalive_s"],
        "reconnect_s": seconds["reconnect_s"], "retries": retries,
    }
    sites: tuple[str, ...] = DEFAULT_SITES
    if "sites" in url.params:
        sites = tuple(s.strip() for s in url.params["sites"].split(",") if s.strip())
        if not 1 <= len(sites) <= 8 or len(set(sites)) != len(sites):
            raise url.error("parameter 'sites': expected 1-8 distinct comma-separated names")
        options["sites"] = sites
    directions: dict[str, tuple[str, ...]] = dict(DEFAULT_DIRECTION_SITES)
    if "directions" in url.params:
        directions = {}
        for item in url.params["directions"].split(","):
            direction, _, names = item.partition(":")
            directions[direction.strip()] = tuple(n.strip() for n in names.split("|") if n)
        options["direction_sites"] = directions
    for direction, names in directions.items():
        if not names or any(n not in sites for n in names):
            raise url.error(
                f"direction {direction!r} maps to {list(names)}, not a subset of the sites "
                f"{list(sites)}; give e.g. directions=right:a,left:b,up:a|b,down:c"
            )
    return options


class CuffLink(Vibrotactile):
    """A cuff controller reached through a transport (base of the serial and CAN drivers)."""

    #: Missed keep-alive pings in a row after which the link counts as lost.
    lost_after = 3
    #: Round trips measured at open to map the controller clock.
    sync_pings = 8

    def __init__(
        self,
        context: DeviceContext,
        transport: CuffTransport,
        name: str,
        sites: Sequence[str] = DEFAULT_SITES,
        direction_sites: Mapping[str, Sequence[str]] | None = None,
        ack_timeout: float = 0.1,
        retries: int = 3,
        keepalive_s: float = 0.5,
        reconnect_s: float = 0.2,
    ) -> None:
        if context.network.wall_clock_only and not context.clock.realtime:
            raise DeviceError(f"{name}: a hardware driver needs the wall clock (WallClock); "
                              "in virtual time, give the context an in-memory network")
        if not 1 <= len(sites) <= 8:
            raise ValueError(f"{name}: the controller drives 1-8 sites, got {len(sites)}")
        super().__init__(context, name, sites, direction_sites)
        self.transport = transport
        self.ack_timeout, self.retries = ack_timeout, retries
        self.keepalive_s, self.reconnect_s = keepalive_s, reconnect_s
        self.clock_map = DeviceClockMap()
        self.stats = LinkStats()
        self.firmware_version: tuple[int, int] | None = None
        self.requests = RequestEngine(context.clock, ack_timeout, counter(1, wrap=256),
                                      attempts=retries + 1)
        self._stop = context.clock.new_event()
        self._reader: Task | None = None
        self._reader_error: BaseException | None = None
        self._link = "closed"  # "ok" | "link_lost" | "closed"
        self._port_open = False
        self._port_broken = False
        self._last_traffic = 0.0
        self._missed_pings = 0

    # ------------------------------------------------------------------ lifecycle

    @property
    def link_state(self) -> str:
        return self._link

    def _open(self, timeout: float) -> None:
        try:
            self.transport.open(timeout)
        except TransportError as exc:
            raise DeviceError(
                f"{self.name}: cannot open {self.transport.description}: {exc}"
            ) from exc
        self._port_open, self._port_broken = True, False
        self._stop.clear()
        self._reader_error = None
        self._missed_pings = 0
        self.clock_map.reset()  # the controller may have rebooted since the last open
        self._link = "ok"
        self._last_traffic = self.context.clock.now()
        self._reader = self.context.clock.spawn(self._run, f"{self.name}-reader")
        try:
            for _ in range(self.sync_pings):
                self._request(Command.PING)
            for _ in range(2 * self.sync_pings):
                if self.clock_map.synced:
                    break
                self._request(Command.PING)  # only first-attempt round trips count
            if not self.clock_map.synced:
                raise DeviceError(f"{self.name}: every ping needed a retry; line too lossy "
                                  "to map the controller clock")
            self.firmware_version = self._version()
        except BaseException:
            self._shutdown()
            raise
        self._publish_condition(
            Condition.OK,
            f"connected on {self.transport.description}, firmware "
            f"{self.firmware_version[0]}.{self.firmware_version[1]}, clock map "
            f"±{self.clock_map.uncertainty * 1e3:.2f} ms",
        )

    def _close(self) -> None:
        """Stop every motor, then the reader; the port is closed last."""
        stop_error: DeviceError | None = None
        if self._link == "ok" and self._reader_error is None:
            try:
                self._stop_and_verify()
            except DeviceError as exc:
                stop_error = exc
        self._shutdown()
        if self._reader_error is not None:
            raise DeviceError(f"{self.name}: the reader thread failed") from self._reader_error
        if stop_error is not None:
            raise DeviceError(f"{self.name}: stop-all on close failed: {stop_error}")

    def _shutdown(self) -> None:
        self._stop.set()
        reader, self._reader = self._reader, None
        if reader is not None:
            try:
                self.context.clock.join(reader, timeout=2.0)
            except TimeoutError:
                raise DeviceError(f"{self.name}: the reader did not stop within 2 s") from None
        self.requests.fail_all(CuffsUnavailable(f"{self.name} is closing"))
        self._link = "closed"
        if self._port_open:
            self._port_open = False
            self.transport.close()

    # ------------------------------------------------------------------- commands

    def vibrate(
        self, sites: Sequence[str], duration: float, intensity: float = 1.0, trial: int = 0
    ) -> float:
        self._require_open()
        try:
            mask = sites_to_mask(sites, self.sites)
            payload = encode_vibrate(mask, intensity, duration)
        except (ValueError, ProtocolError) as exc:
            raise ValueError(f"{self.name}: {exc}") from None
        reply, sent, received = self._request(Command.VIBRATE, payload)
        ack = decode_ack(reply.payload, ACK_DATA_LEN[Command.VIBRATE])
        started = mask_to_sites(ack.data[0], self.sites)
        # The map is good to ± half a round trip; a start before the command left is not
        # possible, so that bound is applied too.
        start = max(self.clock_map.to_session(ack.controller_us, received), sent)
        missing = [s for s in sites if s not in started]
        if missing:
            self._publish_condition(Condition.MOTOR_FAULT, f"{', '.join(missing)} did not start")
        self.context.bus.publish(
            VibrationStarted(t=start, trial=trial, sites=started, duration=duration, sent_t=sent)
        )
        return start

    def stop_all(self) -> None:
        """Stop every motor and check that they did (a motor stuck on is a ``motor_fault``)."""
        self._require_open()
        self._stop_and_verify()

    def _stop_and_verify(self) -> None:
        self._request(Command.STOP_ALL)
        running = self._status().active_sites
        if running:
            detail = f"{', '.join(running)} still running after stop-all"
            self._publish_condition(Condition.MOTOR_FAULT, detail)
            raise DeviceError(f"{self.name}: {detail}")

    def ping(self) -> float:
        """One round trip; returns its duration in seconds (also refines the clock map)."""
        self._require_open()
        _, sent, received = self._request(Command.PING)
        return received - sent

    def status(self) -> CuffStatus:
        """Which motors run now and which are faulty, as the controller sees them."""
        self._require_open()
        return self._status()

    def _status(self) -> CuffStatus:
        reply, _, received = self._request(Command.STATUS)
        ack = decode_ack(reply.payload, ACK_DATA_LEN[Command.STATUS])
        return CuffStatus(
            active_sites=mask_to_sites(ack.data[0], self.sites),
            faulty_sites=mask_to_sites(ack.data[1], self.sites),
            t=self.clock_map.to_session(ack.controller_us, received),
        )

    def version(self) -> tuple[int, int]:
        """The controller's firmware version (major, minor)."""
        self._require_open()
        return self._version()

    def _version(self) -> tuple[int, int]:
        reply, _, _ = self._request(Command.VERSION)
        ack = decode_ack(reply.payload, ACK_DATA_LEN[Command.VERSION])
        return ack.data[0], ack.data[1]

    # ------------------------------------------------------------------- requests

    def _check_link(self) -> None:
        if self._reader_error is not None:
            raise DeviceError(f"{self.name}: the reader thread failed") from self._reader_error
        if self._link != "ok":
            raise CuffsUnavailable(f"{self.name}: link to the controller lost, nothing sent")

    def _request(
        self, command: Command, payload: bytes = b"", retries: int | None = None
    ) -> tuple[Message, float, float]:
        """Send until acknowledged; returns (reply, first send time, reply arrival time)."""
        self._check_link()
        attempts = (self.retries if retries is None else retries) + 1
        pending = self.requests.register(command)
        message = Message(pending.seq, command, payload)
        self.stats.requests += 1
        try:
            self.requests.call(pending, lambda _: self._send(message), attempts)
        except RequestTimeout as exc:
            self.stats.timeouts += 1
            raise DeviceError(
                f"{self.name}: {command.name} (seq {pending.seq}) not acknowledged after "
                f"{exc.sends} attempts of {self.ack_timeout} s"
            ) from None
        finally:
            self.stats.retries += max(0, pending.attempts - 1)
        first_sent = pending.first_sent
        reply = pending.reply
        assert reply is not None
        if reply.command == Command.ERROR:
            ack = decode_ack(reply.payload, 2)
            code = ack.data[1]
            name = ErrorCode(code).name if code in ErrorCode._value2member_map_ else str(code)
            raise CuffCommandError(f"{self.name}: controller refused {command.name}: {name}", code)
        if command == Command.PING and pending.attempts == 1:
            ack = decode_ack(reply.payload, 0)
            self.clock_map.add(pending.sent, pending.received, ack.controller_us)
        return reply, first_sent, pending.received

    def _send(self, message: Message) -> float:
        """Write one message; returns the session time it left. Transport failure -> lost."""
        sent = self.context.clock.now()
        try:
            self.transport.send(message, self.ack_timeout)
        except TransportError as exc:
            self._lose_link(f"write failed: {exc}", port_failed=True)
            raise CuffsUnavailable(f"{self.name}: link lost while sending: {exc}") from exc
        return sent

    # --------------------------------------------------------------------- reader

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if self._port_broken and self._port_open:
                    self._port_open = False
                    self.transport.close()
                if not self._port_open:
                    self._reopen()
                    continue
                try:
                    messages = self.transport.receive(self._read_slice())
                except TransportError as exc:
                    self._lose_link(f"read failed: {exc}", port_failed=True)
                    continue
                now = self.context.clock.now()
                for message in messages:
                    self._dispatch(message, now)
                self._keep_alive(now)
        except BaseException as exc:  # stored; every call and close() re-raise it
            self._reader_error = exc
            self.requests.fail_all(DeviceError(f"{self.name}: the reader thread failed: {exc!r}"))
            with contextlib.suppress(Exception):  # the original failure is what gets raised
                self._publish_condition(Condition.FAILED, f"reader thread: {exc!r}")

    def _reopen(self) -> None:
        if self.context.clock.wait(self._stop, self.reconnect_s):
            return
        try:
            self.transport.open(self.reconnect_s)
        except TransportError:
            return
        self._port_open, self._port_broken = True, False
        self.stats.reconnects += 1
        self._last_traffic = 0.0  # ping at once

    def _dispatch(self, message: Message, now: float) -> None:
        pending = self.requests.deliver(
            message.seq, message, now,
            lambda p, m: m.command in (p.command | ACK_FLAG, Command.ERROR))
        if pending is None:
            self.stats.unmatched_replies += 1
            return
        self._last_traffic = now
        self._missed_pings = 0

    def _keep_alive(self, now: float) -> None:
        """Expire unanswered keep-alive pings; ping when the line has been quiet."""
        expired = self.requests.expire(now)
        if expired:
            self._missed_pings += len(expired)
            if self._link == "ok" and self._missed_pings >= self.lost_after:
                self._lose_link(f"{self._missed_pings} pings unanswered", port_failed=False)
        if now - self._last_traffic < self._ping_interval():
            return
        pending = self.requests.register(Command.PING, on_reply=self._keepalive_reply)
        self._last_traffic = now
        try:
            pending.sent = self._send(Message(pending.seq, Command.PING))
        except CuffsUnavailable:
            self.requests.discard(pending)

    def _ping_interval(self) -> float:
        """How long the line may stay quiet before a keep-alive ping (shorter when lost)."""
        return self.keepalive_s if self._link == "ok" else min(self.keepalive_s, 0.1)

    def _read_slice(self) -> float:
        """How long one reader iteration waits for bytes: a short slice on the wall clock;
        in virtual time, where every wake-up is a hand-off of the clock, until the reader's
        next duty (a ping due, or one expiring)."""
        clock = self.context.clock
        if clock.realtime:
            return _READ_SLICE_S
        due = self._last_traffic + self._ping_interval()
        expiry = self.requests.next_expiry()
        if expiry is not None:
            due = min(due, expiry)
        return min(max(due - clock.now(), _MIN_SLICE_S), _MAX_SLICE_S)

    def _keepalive_reply(self, pending: Pending) -> None:
        assert pending.reply is not None
        if pending.reply.command != (Command.PING | ACK_FLAG):
            return
        if self._link != "ok":
            self.clock_map.reset()  # the controller may have rebooted
        ack = decode_ack(pending.reply.payload, 0)
        self.clock_map.add(pending.sent, pending.received, ack.controller_us)
        if self._link == "link_lost":
            self._link = "ok"
            self._publish_condition(
                Condition.OK, f"link restored on {self.transport.description}, clock map "
                f"±{self.clock_map.uncertainty * 1e3:.2f} ms",
            )

    def _lose_link(self, reason: str, port_failed: bool) -> None:
        was_ok = self._link == "ok"
        if was_ok:
            self._link = "link_lost"
        if port_failed:
            self._port_broken = True  # the reader closes and reopens it
        self.requests.fail_all(CuffsUnavailable(f"{self.name}: link lost: {reason}"))
        if was_ok:
            self.stats.link_losses += 1
            self._publish_condition(Condition.LINK_LOST, f"{self.transport.description}: {reason}")

    def _publish_condition(self, condition: Condition, detail: str) -> None:
        self.context.bus.publish(
            DeviceCondition(t=self.context.clock.now(), device=self.name,
                            condition=condition, detail=detail)
        )
