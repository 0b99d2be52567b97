"""Per-device link statistics for ``summary.json``: what each driver's link went through.

Every device: how often its link or stream failed (``gaps``), how often it came back
(``reconnects``) and for how long it was down, from the :class:`DeviceCondition` events it
published. On top, what the driver itself counts: the UDP robot link's retransmissions and
round trips (sampled once per move, at its arrival: one acknowledged command each), the
cuff link's retries, timeouts and reopenings, the RTDE client's reconnects, the LSL
amplifier's clock-offset measurements and overwritten samples.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from errloop.core.runtime.events import ArrivalEvent, DeviceCondition, EventBus
from errloop.devices.base import Device
from errloop.protocol.devices import DeviceSet

__all__ = ["LinkMonitor"]


class LinkMonitor:
    """Watches the session bus from construction until :meth:`close`."""

    def __init__(self, bus: EventBus, devices: DeviceSet) -> None:
        self.devices = devices
        self._down_since: dict[str, float] = {}
        self._counts: dict[str, dict[str, float]] = {
            d.name: {"gaps": 0, "reconnects": 0, "down_s": 0.0} for d in devices.all()}
        self._rtts: list[float] = []
        self._unsubscribe = [bus.subscribe(DeviceCondition, self._on_condition),
                             bus.subscribe(ArrivalEvent, self._on_arrival)]

    def _on_condition(self, event: DeviceCondition) -> None:
        counts = self._counts.setdefault(event.device,
                                         {"gaps": 0, "reconnects": 0, "down_s": 0.0})
        if event.condition == "ok":
            since = self._down_since.pop(event.device, None)
            if since is not None:
                counts["reconnects"] += 1
                counts["down_s"] += event.t - since
        elif event.device not in self._down_since:
            counts["gaps"] += 1
            self._down_since[event.device] = event.t

    def _on_arrival(self, event: ArrivalEvent) -> None:
        rtt = getattr(self.devices.manipulator, "last_rtt", None)
        if isinstance(rtt, float) and np.isfinite(rtt):
            self._rtts.append(rtt)

    def close(self) -> None:
        for unsubscribe in self._unsubscribe:
            unsubscribe()

    def summary(self) -> dict[str, dict[str, Any]]:
        """Device name -> its link's figures (JSON-ready; round trips in ms)."""
        out: dict[str, dict[str, Any]] = {}
        for device in self.devices.all():
            stats: dict[str, Any] = dict(self._counts.get(device.name, {}))
            stats["down_s"] = round(float(stats.get("down_s", 0.0)), 3)
            stats.update(_driver_counts(device))
            out[device.name] = stats
        manipulator = self.devices.manipulator.name
        if self._rtts and manipulator in out:
            rtt_ms = np.asarray(self._rtts) * 1e3
            out[manipulator]["round_trip_ms"] = {
                "p50": round(float(np.percentile(rtt_ms, 50)), 3),
                "p99": round(float(np.percentile(rtt_ms, 99)), 3), "n": len(rtt_ms)}
        return out


def _driver_counts(device: Device) -> dict[str, Any]:
    """The counters a driver keeps of its own link (nothing for a device without a link)."""
    from errloop.devices.amplifiers.lsl_amplifier import LSLAmplifier
    from errloop.devices.cuffs.cuff_link import CuffLink
    from errloop.devices.ur.ur5_rtde import UR5RTDE
    from errloop.devices.ur.ur5_udp import UR5UDPManipulator

    if isinstance(device, UR5UDPManipulator):
        return {"retransmits": device.retransmissions, "sent": dict(device.sent),
                "rejected": dict(device.rejected)}
    if isinstance(device, CuffLink):
        s = device.stats
        return {"requests": s.requests, "retransmits": s.retries, "timeouts": s.timeouts,
                "link_losses": s.link_losses, "transport_reopens": s.reconnects}
    if isinstance(device, UR5RTDE):
        return {"rtde_reconnects": device.link.client.reconnects}
    if isinstance(device, LSLAmplifier):
        return {"clock_offsets": len(device.clock_offsets),
                "overwritten_samples": device.lost_samples}
    return {}
