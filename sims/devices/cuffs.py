"""In-process virtual cuffs for fast simulated sessions (either clock), and the felt log.

:class:`FeltLog` records what a person wearing the cuffs would have felt: which site
vibrated, from when, for how long, how strongly. The in-process :class:`SimCuffs` and the
wire-level controller emulator (:mod:`errloop.sims.emulators.cuff_controller`) both write one, so a
test can compare what the protocol asked for with what was felt, whichever path it took.
"""

from __future__ import annotations

import bisect
import math
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Self

import numpy as np

from errloop.core.runtime.events import Condition, DeviceCondition, VibrationStarted
from errloop.devices.base import DEFAULT_SITES, DeviceContext, DeviceError, Vibrotactile
from errloop.devices.url import DeviceURL

__all__ = ["FeltLog", "FeltVibration", "SimCuffs"]


@dataclass(frozen=True)
class FeltVibration:
    """What a person would have felt: site, start (session time), duration, intensity 0-1."""

    site: str
    t: float
    duration: float
    intensity: float

    @property
    def end(self) -> float:
        return self.t + self.duration


class FeltLog:
    """Thread-safe log of vibrations; a new vibration on a running site replaces it.

    A session logs thousands; a stop or a new start only ever changes the ones still
    running or scheduled, so those are found by their end (kept sorted) instead of by a
    scan of the whole log.
    """

    def __init__(self) -> None:
        self._entries: list[FeltVibration | None] = []  # in order of start; None: never felt
        self._by_end: list[tuple[float, int]] = []  # (end, index in _entries), sorted
        self._count = 0
        self._lock = threading.Lock()

    def start(self, site: str, t: float, duration: float, intensity: float) -> None:
        with self._lock:
            self._truncate(t, {site})
            felt = FeltVibration(site, t, duration, intensity)
            bisect.insort(self._by_end, (felt.end, len(self._entries)))
            self._entries.append(felt)
            self._count += 1

    def stop_all(self, t: float, keep: frozenset[str] | set[str] = frozenset()) -> None:
        """Motors stop at ``t`` (but ``keep``): running ones end there, later ones never start."""
        with self._lock:
            sites = None if not keep else {f.site for f in self._live(t)} - set(keep)
            self._truncate(t, sites)

    def _live(self, t: float) -> list[FeltVibration]:
        """The entries that end after ``t``."""
        first = bisect.bisect_right(self._by_end, (t, math.inf))
        return [f for _, i in self._by_end[first:] if (f := self._entries[i]) is not None]

    def _truncate(self, t: float, sites: set[str] | None) -> None:
        first = bisect.bisect_right(self._by_end, (t, math.inf))
        later = self._by_end[first:]
        del self._by_end[first:]
        for _, i in later:
            f = self._entries[i]
            assert f is not None
            if sites is None or f.site in sites:
                if f.t >= t:  # scheduled but not started: never felt
                    self._entries[i] = None
                    self._count -= 1
                    continue
                f = self._entries[i] = replace(f, duration=t - f.t)
            bisect.insort(self._by_end, (f.end, i))

    def active(self, t: float) -> tuple[str, ...]:
        """Sites vibrating at session time ``t``."""
        with self._lock:
            return tuple(sorted({f.site for f in self._live(t) if f.t <= t}))

    def for_site(self, site: str) -> list[FeltVibration]:
        return [f for f in self if f.site == site]

    @property
    def entries(self) -> list[FeltVibration]:
        with self._lock:
            return [f for f in self._entries if f is not None]

    def __iter__(self) -> Iterator[FeltVibration]:
        return iter(self.entries)

    def __len__(self) -> int:
        with self._lock:
            return self._count


class SimCuffs(Vibrotactile):
    """Virtual cuffs on the session clock: start after ``latency`` (+ jitter), logged as felt.

    ``stuck`` sites never start (a stalled motor), reported as a ``motor_fault`` condition,
    as the real controller does.
    """

    scheme = "sim"
    summary = "in-process virtual cuffs (sim://?latency_s=0.002&jitter_s=0&stuck=&seed=0)"

    def __init__(
        self,
        context: DeviceContext,
        latency: float = 0.002,
        name: str = "sim-cuffs",
        jitter: float = 0.0,
        stuck: Sequence[str] = (),
        seed: int = 0,
        sites: Sequence[str] = DEFAULT_SITES,
    ) -> None:
        super().__init__(context, name, sites)
        unknown = [s for s in stuck if s not in self.sites]
        if unknown:
            raise ValueError(f"{name}: stuck site(s) {unknown} are not sites {list(self.sites)}")
        self.latency, self.jitter = latency, jitter
        self.stuck = frozenset(stuck)
        self.felt = FeltLog()
        self._seed = seed
        self._rng = np.random.default_rng(seed)

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"latency_s", "jitter_s", "stuck", "seed"})
        latency = url.param("latency_s", float, 0.002)
        jitter = url.param("jitter_s", float, 0.0)
        if not 0 <= latency <= 1:
            raise url.error(f"parameter 'latency_s'={latency}: expected 0-1 s")
        if not 0 <= jitter <= 0.1:
            raise url.error(f"parameter 'jitter_s'={jitter}: expected 0-0.1 s")
        stuck = tuple(s for s in url.param("stuck", str, "").split(",") if s)
        try:
            return cls(context, latency, jitter=jitter, stuck=stuck,
                       seed=url.param("seed", int, 0))
        except ValueError as exc:
            raise url.error(str(exc)) from None

    def _open(self, timeout: float) -> None:
        pass

    def _close(self) -> None:
        self.felt.stop_all(self.context.clock.now())

    def vibrate(
        self, sites: Sequence[str], duration: float, intensity: float = 1.0, trial: int = 0
    ) -> float:
        self._require_open()
        unknown = [s for s in sites if s not in self.sites]
        if unknown or not sites:
            raise ValueError(f"{self.name}: unknown site(s) {unknown}; sites are {self.sites}")
        if duration <= 0 or not 0 <= intensity <= 1:
            raise ValueError(f"{self.name}: need duration > 0 and 0 <= intensity <= 1")
        clock = self.context.clock
        sent = clock.now()
        start = sent + self.latency + self._jitter(trial)
        # in the cuffs' own site order, as a controller's bit mask reports them
        started = tuple(s for s in self.sites if s in sites and s not in self.stuck)
        if not started:
            self._condition(Condition.MOTOR_FAULT, f"{', '.join(sites)} did not start")
            raise DeviceError(f"{self.name}: none of {list(sites)} could start (motor fault)")
        if len(started) < len(sites):
            missing = [s for s in sites if s not in started]
            self._condition(Condition.MOTOR_FAULT, f"{', '.join(missing)} did not start")
        for site in started:
            self.felt.start(site, start, duration, intensity)
        event = VibrationStarted(t=start, trial=trial, sites=started, duration=duration,
                                 sent_t=sent)
        clock.call_at(start, lambda: self.context.bus.publish(event))
        return start

    def _jitter(self, trial: int) -> float:
        """A trial's start jitter depends on the trial alone, so a resumed session draws
        what the interrupted one did."""
        if not self.jitter:
            return 0.0
        rng = np.random.default_rng([self._seed, trial]) if trial > 0 else self._rng
        return float(rng.uniform(0, self.jitter))

    def stop_all(self) -> None:
        self._require_open()
        self.felt.stop_all(self.context.clock.now())

    def _condition(self, condition: Condition, detail: str) -> None:
        self.context.bus.publish(DeviceCondition(t=self.context.clock.now(), device=self.name,
                                                 condition=condition, detail=detail))
