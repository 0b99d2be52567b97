"""A lossy, reordering UDP proxy on loopback: the bad network the robot link must survive.

``LossyUDPProxy(target)`` listens on ``127.0.0.1:<port>``; datagrams from a client go to
``target`` and the answers back to that client. Each datagram, either way, is dropped with
probability ``loss`` and otherwise delayed by a uniform random ``0..max_delay_s``, so
later datagrams overtake earlier ones. Seeded, with counters for the tests. ``blackhole``
cuts both ways, ``blackhole_upstream`` only client -> target; ``captured`` keeps every
datagram the client sent (what an eavesdropper records for a replay).
"""

from __future__ import annotations

import heapq
import itertools
import socket
import threading
import time
from typing import Self

import numpy as np

__all__ = ["LossyUDPProxy"]


class LossyUDPProxy:
    def __init__(
        self,
        target: tuple[str, int],
        loss: float = 0.2,
        max_delay_s: float = 0.01,
        seed: int = 0,
    ) -> None:
        if not 0 <= loss < 1:
            raise ValueError(f"loss must be in [0, 1), got {loss}")
        self.target = target
        self.loss = loss
        self.max_delay_s = max_delay_s
        self._rng = np.random.default_rng(seed)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._client: tuple[str, int] | None = None
        self._queue: list[tuple[float, int, bytes, tuple[str, int]]] = []
        self._order = itertools.count()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="lossy-udp-proxy", daemon=True)
        self.forwarded = 0
        self.dropped = 0
        self.reordered = 0
        self._last_sent_order = -1
        self._error: BaseException | None = None
        #: Set to True to drop everything (a cut cable).
        self.blackhole = False
        #: Set to True to drop only what the client sends (the target still answers).
        self.blackhole_upstream = False
        #: Every datagram the client sent, in arrival order.
        self.captured: list[bytes] = []

    @property
    def address(self) -> tuple[str, int]:
        return self._sock.getsockname()[:2]

    def start(self) -> Self:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stopping.set()
        self._thread.join(2.0)
        self._sock.close()
        if self._error is not None:
            raise RuntimeError(f"proxy failed: {self._error!r}") from self._error

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        try:
            while not self._stopping.is_set():
                now = time.monotonic()
                while self._queue and self._queue[0][0] <= now:
                    _, order, data, dest = heapq.heappop(self._queue)
                    if order < self._last_sent_order:
                        self.reordered += 1
                    self._last_sent_order = max(self._last_sent_order, order)
                    self._sock.sendto(data, dest)
                    self.forwarded += 1
                wait = self._queue[0][0] - now if self._queue else 0.05
                self._sock.settimeout(max(0.0005, min(wait, 0.05)))
                try:
                    data, addr = self._sock.recvfrom(65536)
                except TimeoutError:
                    continue
                if addr == tuple(self.target):
                    dest = self._client
                else:
                    self._client = addr
                    dest = self.target
                    self.captured.append(data)
                    if self.blackhole_upstream:
                        self.dropped += 1
                        continue
                if dest is None or self.blackhole or self._rng.random() < self.loss:
                    self.dropped += 1
                    continue
                due = time.monotonic() + self._rng.uniform(0.0, self.max_delay_s)
                heapq.heappush(self._queue, (due, next(self._order), data, dest))
        except Exception as exc:  # noqa: BLE001 - surfaced by close()
            self._error = exc
