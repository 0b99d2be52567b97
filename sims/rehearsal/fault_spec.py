"""``--faults`` of ``errloop rehearse``: which fault, when on the session clock, how long.

``robot-stall@120s:0.8s,lsl-restart@300s,cuffs-unplug@400s:2s,udp-loss:20%`` — each item is
``KIND@AT[:LENGTH]`` (times in s, ``ms`` or ``min``; seconds when the unit is left out) or,
for the lossy network, ``udp-loss:P%`` for the whole session. A bad item is refused with
an error that quotes it and says what was expected.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from errloop.core.runtime.errors import ConfigError

__all__ = ["FAULT_KINDS", "FaultSpecError", "ScheduledFault", "parse_faults"]

#: Timed fault kinds -> (what each does on the emulator's side, default length in s).
FAULT_KINDS: dict[str, tuple[str, float]] = {
    "robot-stall": ("freeze the robot's controller (as SIGSTOP, then SIGCONT)", 0.8),
    "lsl-restart": ("take the EEG outlet away and publish it again", 1.0),
    "cuffs-unplug": ("unplug the cuff controller (its serial line or CAN node goes away)", 2.0),
}
LOSS_KIND = "udp-loss"
_UNITS = {"ms": 1e-3, "s": 1.0, "": 1.0, "min": 60.0}
_TIME = re.compile(r"^(\d+(?:\.\d*)?|\.\d+)(ms|s|min|)$")


class FaultSpecError(ConfigError):
    """A ``--faults`` item that cannot be scheduled; the message quotes it."""


@dataclass(frozen=True)
class ScheduledFault:
    kind: str
    at_s: float  # session time since the start of the run; 0 for a whole-session fault
    length_s: float  # how long the fault lasts (a whole-session fault: forever)
    loss: float = 0.0  # udp-loss only: the probability of dropping each datagram

    def describe(self) -> str:
        if self.kind == LOSS_KIND:
            return f"{LOSS_KIND}:{self.loss:.0%}"
        return f"{self.kind}@{self.at_s:g}s:{self.length_s:g}s"


def _seconds(text: str, item: str, what: str) -> float:
    match = _TIME.match(text.strip())
    if match is None:
        raise FaultSpecError(f"--faults item {item!r}: {what} {text!r} is not a time "
                             "like 120s, 800ms or 2min")
    return float(match.group(1)) * _UNITS[match.group(2)]


def _loss(item: str, text: str) -> ScheduledFault:
    value = text.strip()
    percent = value.endswith("%")
    try:
        loss = float(value.rstrip("%")) / (100.0 if percent else 1.0)
    except ValueError:
        loss = -1.0
    if not 0 < loss < 1:
        raise FaultSpecError(f"--faults item {item!r}: expected udp-loss:P% with 0 < P < 100, "
                             "e.g. udp-loss:20%")
    return ScheduledFault(LOSS_KIND, 0.0, float("inf"), loss)


def _parse_item(item: str) -> ScheduledFault:
    if item.startswith(LOSS_KIND):
        rest = item[len(LOSS_KIND):]
        if not rest.startswith(":"):
            raise FaultSpecError(f"--faults item {item!r}: expected udp-loss:P%, e.g. "
                                 "udp-loss:20%")
        return _loss(item, rest[1:])
    kind, at, when = item.partition("@")
    if kind not in FAULT_KINDS:
        known = ", ".join([*FAULT_KINDS, LOSS_KIND])
        raise FaultSpecError(f"--faults item {item!r}: unknown fault {kind!r}; known: {known}")
    if not at:
        raise FaultSpecError(f"--faults item {item!r}: expected {kind}@TIME[:LENGTH], "
                             f"e.g. {kind}@120s:{FAULT_KINDS[kind][1]:g}s")
    start, _, length = when.partition(":")
    at_s = _seconds(start, item, "the time")
    length_s = _seconds(length, item, "the length") if length else FAULT_KINDS[kind][1]
    if length_s <= 0:
        raise FaultSpecError(f"--faults item {item!r}: the length must be > 0")
    return ScheduledFault(kind, at_s, length_s)


def parse_faults(spec: str) -> list[ScheduledFault]:
    """The faults of ``spec``, in the order they start (whole-session faults first)."""
    items = [item.strip() for item in spec.split(",")]
    if not spec.strip() or any(not item for item in items):
        raise FaultSpecError(f"--faults {spec!r}: an empty item (items are separated by ',')")
    faults = [_parse_item(item) for item in items]
    if sum(f.kind == LOSS_KIND for f in faults) > 1:
        raise FaultSpecError(f"--faults {spec!r}: give udp-loss once")
    return sorted(faults, key=lambda f: f.at_s)
