"""In-process virtual cuffs: vibrations logged in session time, for fast simulated sessions."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Self

from errloop.core.events import VibrationStarted
from errloop.devices.base import DeviceContext, Vibrotactile
from errloop.devices.url import DeviceURL

__all__ = ["FeltVibration", "SimCuffs"]


@dataclass(frozen=True)
class FeltVibration:
    """What a person would have felt: site, start, duration, intensity."""

    site: str
    t: float
    duration: float
    intensity: float


class SimCuffs(Vibrotactile):
    scheme = "sim"
    summary = "in-process virtual cuffs (sim://?latency_s=0.002)"

    def __init__(self, context: DeviceContext, latency: float = 0.002, name: str = "sim-cuffs"):
        super().__init__(context, name)
        self.latency = latency
        self.felt: list[FeltVibration] = []

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"latency_s"})
        latency = url.param("latency_s", float, 0.002)
        if not 0 <= latency <= 1:
            raise url.error(f"parameter 'latency_s'={latency}: expected 0-1 s")
        return cls(context, latency)

    def _open(self, timeout: float) -> None:
        pass

    def _close(self) -> None:
        self.stop_all()

    def vibrate(
        self, sites: Sequence[str], duration: float, intensity: float = 1.0, trial: int = 0
    ) -> float:
        self._require_open()
        unknown = [s for s in sites if s not in self.sites]
        if unknown:
            raise ValueError(f"{self.name}: unknown site(s) {unknown}; sites are {self.sites}")
        if duration <= 0 or not 0 <= intensity <= 1:
            raise ValueError(f"{self.name}: need duration > 0 and 0 <= intensity <= 1")
        clock = self.context.clock
        sent = clock.now()
        start = sent + self.latency
        self.felt.extend(FeltVibration(s, start, duration, intensity) for s in sites)
        event = VibrationStarted(
            t=start, trial=trial, sites=tuple(sites), duration=duration, sent_t=sent
        )
        clock.call_at(start, lambda: self.context.bus.publish(event))
        return start

    def stop_all(self) -> None:
        now = self.context.clock.now()
        self.felt = [
            FeltVibration(f.site, f.t, min(f.duration, max(0.0, now - f.t)), f.intensity)
            if f.t + f.duration > now
            else f
            for f in self.felt
        ]
