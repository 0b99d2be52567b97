"""LSL sample streams in memory on the session clock: liblsl's behaviour, without sockets.

:class:`MemorySampleStreams` is the :class:`~errloop.devices.lsl.sample_streams.SampleStreams`
of a :class:`~errloop.devices.transport.MemoryNetwork`: an emulator publishes an outlet, the
``lsl://`` driver resolves, opens an inlet, pulls and measures the clock offset, every wait
on the session clock, so it runs on the
:class:`~errloop.core.runtime.clock.VirtualClock` (deterministic per seed) as on the wall
clock. Where the driver depends on it, it behaves as liblsl 1.16 does (measured with pylsl
on loopback):

* the stream info is a real ``pylsl.StreamInfo`` (the outlet's, with ``uid``,
  ``created_at`` on its host's clock and ``hostname`` filled in), so montage checks and the
  recorded header are liblsl's own;
* samples keep the timestamps the outlet pushed, on the publishing host's clock
  (:attr:`host_offset_s` from the session clock); ``time_correction`` answers that offset
  (exact: the lines are symmetric), the first call only after liblsl's probe round
  (8 probes 64 ms apart; sooner it times out), later calls at once;
* a push reaches subscribed inlets one network latency later, as one chunk; an inlet keeps
  ``max_buflen`` seconds (the oldest samples go when it is full); ``pull_chunk`` with
  ``min_samples`` returns what is there once that many came, else waits for
  ``max_samples``, up to ``timeout``;
* a closed outlet is lost to its inlets one latency later: from then on ``pull_chunk``,
  ``info`` and ``time_correction`` raise ``LostError`` — samples still buffered are not
  handed out, as liblsl's ``recover=False`` inlet does; resolving no longer finds it, and
  a new outlet under the same source_id is a new stream (a new ``uid``);
* ``resolve`` returns one round trip after a matching outlet is up, ``[]`` after its
  timeout.
"""

from __future__ import annotations

import ctypes
import re
import threading
import uuid
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pylsl
from pylsl.lib import lib as _liblsl
from pylsl.util import LostError
from pylsl.util import TimeoutError as LSLTimeoutError

from errloop.core.runtime.clock import Clock, ClockEvent
from errloop.devices.lsl.sample_streams import Pulled, SampleStreams

__all__ = ["MemorySampleStreams", "parse_predicate"]

#: liblsl's clock-offset probing (api_config defaults): the first estimate needs them all.
TIME_PROBE_COUNT, TIME_PROBE_INTERVAL_S = 8, 0.064

_TERM = re.compile(r"^\s*(name|type|source_id)\s*=\s*'([^']*)'\s*$")

_from_xml = _liblsl["lsl_streaminfo_from_xml"]  # a fresh binding: pylsl's own stays as is
_from_xml.restype, _from_xml.argtypes = ctypes.c_void_p, [ctypes.c_char_p]


def parse_predicate(predicate: str) -> dict[str, str]:
    """``name='x' and type='EEG'`` -> ``{"name": "x", "type": "EEG"}``; the terms the
    ``lsl://`` driver resolves by. Anything else is refused with ValueError."""
    terms = {}
    for term in predicate.split(" and "):
        match = _TERM.match(term)
        if match is None:
            raise ValueError(f"LSL predicate {predicate!r}: the in-memory streams resolve "
                             "by name='..', type='..' and source_id='..' joined by 'and'")
        terms[match.group(1)] = match.group(2)
    return terms


def _info_from_xml(text: str) -> pylsl.StreamInfo:
    handle = _from_xml(text.encode())
    if not handle:
        raise ValueError("liblsl refused the stream description")
    return pylsl.StreamInfo(handle=handle)


class _MemoryOutlet:
    """A published stream: the fan-out of its pushes to the subscribed inlets."""

    def __init__(self, streams: MemorySampleStreams, info: pylsl.StreamInfo, uid: str) -> None:
        self._streams = streams
        root = ET.fromstring(info.as_xml())
        for tag, value in (("uid", uid), ("created_at", repr(streams.local_clock())),
                           ("hostname", streams.hostname), ("session_id", "default")):
            node = root.find(tag)
            if node is None:
                node = ET.SubElement(root, tag)
            node.text = value
        self.xml = ET.tostring(root, encoding="unicode")
        self.info = _info_from_xml(self.xml)
        self.uid, self.source_id = uid, info.source_id()
        self.name, self.type = info.name(), info.type()
        self.n_channels, self.rate = info.channel_count(), info.nominal_srate()
        self.inlets: list[_MemoryInlet] = []
        self.closed = False
        self._consumer = streams.clock.new_event()

    def matches(self, terms: dict[str, str]) -> bool:
        own = {"name": self.name, "type": self.type, "source_id": self.source_id}
        return all(own[key] == value for key, value in terms.items())

    def push_chunk(self, x: np.ndarray, timestamp: list[float]) -> None:
        if self.closed:
            raise RuntimeError(f"LSL outlet {self.name!r} is closed")
        data = np.array(x, dtype=np.float32, ndmin=2)
        stamps = np.asarray(timestamp, dtype=float)
        if data.shape != (len(stamps), self.n_channels):
            raise ValueError(f"expected ({len(stamps)}, {self.n_channels}) samples, "
                             f"got {data.shape}")
        for inlet in list(self.inlets):
            self._streams.later(lambda inlet=inlet: inlet.receive(data, stamps))

    def have_consumers(self) -> bool:
        return bool(self.inlets)

    def wait_for_consumers(self, timeout: float) -> bool:
        return self._streams.clock.wait(self._consumer, timeout) and not self.closed

    def subscribe(self, inlet: _MemoryInlet) -> None:
        self.inlets.append(inlet)
        self._consumer.set()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for inlet in self.inlets:
            self._streams.later(inlet.lose)
        self.inlets.clear()


@dataclass
class _InletState:
    data: list[np.ndarray] = field(default_factory=list)
    stamps: list[np.ndarray] = field(default_factory=list)
    count: int = 0
    lost: bool = False


class _MemoryInlet:
    """One reader of an outlet (liblsl's inlet with ``recover=False``)."""

    def __init__(self, streams: MemorySampleStreams, outlet: _MemoryOutlet,
                 max_buflen: int) -> None:
        self._streams, self._outlet = streams, outlet
        self._clock = streams.clock
        self.capacity = max(1, int(np.ceil(max_buflen * (outlet.rate or 1.0))))
        self._state = _InletState(lost=outlet.closed)
        self._lock = threading.Lock()
        self._ready: ClockEvent = self._clock.new_event()
        self._subscribed = False
        self._probes_from: float | None = None  # when clock-offset probing started

    # -- from the outlet, one latency after it acted ------------------------------------

    def receive(self, data: np.ndarray, stamps: np.ndarray) -> None:
        with self._lock:
            state = self._state
            if state.lost:
                return
            state.data.append(data)
            state.stamps.append(stamps)
            state.count += len(stamps)
            while state.count > self.capacity:  # the oldest go, as liblsl's full buffer
                extra = state.count - self.capacity
                first = state.stamps[0]
                if len(first) <= extra:
                    state.data.pop(0)
                    state.stamps.pop(0)
                    state.count -= len(first)
                else:
                    state.data[0], state.stamps[0] = state.data[0][extra:], first[extra:]
                    state.count -= extra
            self._ready.set()

    def lose(self) -> None:
        with self._lock:
            self._state.lost = True
            self._ready.set()

    # -- the inlet API --------------------------------------------------------------------

    def _check_lost(self) -> None:
        if self._state.lost:
            raise LostError("the stream has been lost.")

    def _round_trip(self, timeout: float) -> None:
        rtt = 2 * self._streams.latency_s
        if rtt > timeout:
            self._clock.sleep(max(0.0, timeout))
            raise LSLTimeoutError("the operation timed out.")
        if rtt:
            self._clock.sleep(rtt)

    def info(self, timeout: float) -> pylsl.StreamInfo:
        self._check_lost()
        self._round_trip(timeout)
        self._check_lost()
        return _info_from_xml(self._outlet.xml)

    def open_stream(self, timeout: float) -> None:
        self._check_lost()
        if not self._subscribed:
            self._round_trip(timeout)
            self._check_lost()
            if self._outlet.closed:
                self.lose()
                self._check_lost()
            self._subscribed = True
            self._outlet.subscribe(self)

    def close_stream(self) -> None:
        if self._subscribed and self in self._outlet.inlets:
            self._outlet.inlets.remove(self)
        self._subscribed = False

    def pull_chunk(self, timeout: float = 0.0, max_samples: int = 1024,
                   min_samples: int | None = None,
                   as_numpy: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
        want = max_samples if min_samples is None else min_samples
        deadline = self._clock.now() + max(0.0, timeout)
        while (pulled := self._try_pull(want, max_samples, deadline)) is None:
            self._clock.wait(self._ready, deadline - self._clock.now())
        if isinstance(pulled, LostError):
            raise pulled
        return pulled

    def pull_chunk_then(self, timeout: float, max_samples: int, min_samples: int,
                        done: Callable[[Pulled], None]) -> Pulled | None:
        """:meth:`pull_chunk` without a thread, on a clock with ``wait_then``: its result
        (the chunk, or the ``LostError`` it would raise) now if it would return at once,
        else None and ``done(result)`` at the moment and in the order it would return."""
        deadline = self._clock.now() + max(0.0, timeout)
        wait_then = self._clock.wait_then  # type: ignore[attr-defined]

        def attempt() -> Pulled | None:
            pulled = self._try_pull(min_samples, max_samples, deadline)
            if pulled is None:
                wait_then(self._ready, deadline - self._clock.now(), resume)
            return pulled

        def resume(_by_event: bool) -> None:
            pulled = attempt()
            if pulled is not None:
                done(pulled)

        return attempt()

    def _try_pull(self, want: int, max_samples: int, deadline: float) -> Pulled | None:
        """What a pull waiting until ``deadline`` for ``want`` samples returns now, or None
        while it waits (for :attr:`_ready`, cleared here)."""
        with self._lock:
            if self._state.lost:
                return LostError("the stream has been lost.")
            if self._state.count >= want or (self._state.count and
                                             self._clock.now() >= deadline):
                return self._take(max_samples)
            self._ready.clear()
        if deadline - self._clock.now() <= 0:
            with self._lock:
                return self._take(max_samples)
        return None

    def _take(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        state = self._state
        if not state.count:
            return (np.empty((0, self._outlet.n_channels), dtype=np.float32), np.empty(0))
        data, stamps = np.concatenate(state.data), np.concatenate(state.stamps)
        taken = min(n, len(stamps))
        rest_data, rest_stamps = data[taken:], stamps[taken:]
        state.data = [rest_data] if len(rest_stamps) else []
        state.stamps = [rest_stamps] if len(rest_stamps) else []
        state.count = len(rest_stamps)
        return data[:taken], stamps[:taken]

    def time_correction(self, timeout: float) -> float:
        """The outlet host's clock offset (remote + offset = local); the first estimate
        comes after liblsl's probe round, later calls answer at once."""
        self._check_lost()
        now = self._clock.now()
        if self._probes_from is None:
            self._probes_from = now
        ready_at = (self._probes_from + TIME_PROBE_COUNT * TIME_PROBE_INTERVAL_S
                    + 2 * self._streams.latency_s)
        if now < ready_at:
            if ready_at - now > timeout:
                if timeout > 0:
                    self._clock.sleep(timeout)
                raise LSLTimeoutError("the operation timed out.")
            self._clock.sleep_until(ready_at)
            self._check_lost()
        return -self._streams.host_offset_s


class MemorySampleStreams(SampleStreams):
    """The LSL streams of one in-memory network (see the module doc).

    ``host_offset_s``: the publishing host's clock minus the session clock (an amplifier
    PC whose clock is not the session's); ``latency_s``: one way, for pushes, losses and
    replies.
    """

    hostname = "memory-lsl"

    def __init__(self, clock: Clock, latency_s: float = 0.0, host_offset_s: float = 0.0,
                 seed: int = 0) -> None:
        self.clock, self.latency_s, self.host_offset_s = clock, latency_s, host_offset_s
        self._outlets: list[_MemoryOutlet] = []
        self._published = clock.new_event()
        self._uids = np.random.default_rng(seed)
        self._lock = threading.Lock()

    def local_clock(self) -> float:
        """The publishing host's clock."""
        return self.clock.now() + self.host_offset_s

    def later(self, deliver: Callable[[], None]) -> None:
        """Run ``deliver`` one network latency from now (what crosses the network)."""
        if self.latency_s:
            self.clock.call_later(self.latency_s, deliver)
        else:
            deliver()

    def resolve(self, predicate: str, timeout: float) -> list[pylsl.StreamInfo]:
        terms = parse_predicate(predicate)
        deadline = self.clock.now() + max(0.0, timeout)
        while True:
            with self._lock:
                found = [o for o in self._outlets if o.matches(terms)]
                if not found:
                    self._published.clear()
            if found:
                answer_at = self.clock.now() + 2 * self.latency_s
                if answer_at > deadline:
                    self.clock.sleep_until(deadline)
                    return []
                self.clock.sleep_until(answer_at)
                return [_info_from_xml(o.xml) for o in found if not o.closed]
            remaining = deadline - self.clock.now()
            if remaining <= 0:
                return []
            self.clock.wait(self._published, remaining)

    def inlet(self, info: pylsl.StreamInfo, max_buflen: int) -> _MemoryInlet:
        uid = info.uid()
        with self._lock:
            outlet = next((o for o in self._outlets if o.uid == uid), None)
        if outlet is None:  # gone before the inlet was made: an inlet on a lost stream
            outlet = _MemoryOutlet(self, info, uid)
            outlet.closed = True
        return _MemoryInlet(self, outlet, max_buflen)

    def outlet(self, info: pylsl.StreamInfo, chunk_size: int = 0) -> _MemoryOutlet:
        uid = str(uuid.UUID(bytes=self._uids.bytes(16), version=4))
        outlet = _MemoryOutlet(self, info, uid)
        with self._lock:
            self._outlets.append(outlet)
            self._published.set()
        return outlet

    def close_outlet(self, outlet: _MemoryOutlet) -> None:  # type: ignore[override]
        with self._lock:
            if outlet in self._outlets:
                self._outlets.remove(outlet)
        outlet.close()
