"""Abstract device interfaces: amplifier, manipulator, vibrotactile cuffs, camera.

Every device has the same lifecycle: construct (cheap, no I/O), :meth:`Device.open`,
use, :meth:`Device.close` (idempotent, also on ``with`` exit). Every blocking call takes
a timeout. Devices get a :class:`DeviceContext` with the session clock and event bus so
that what they report is timestamped on the EEG's clock, and the
:class:`~errloop.devices.settings.DeviceSettings` they need of the session.

To add a device: subclass one of the four kinds, set ``scheme``, implement
``from_url`` and the abstract methods, and register it (see :mod:`.registry`).
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Self

import numpy as np

from errloop.core.runtime.clock import Clock
from errloop.core.runtime.errors import DeviceError
from errloop.core.runtime.events import Condition, EventBus
from errloop.devices.settings import DeviceSettings
from errloop.devices.url import DeviceURL

if TYPE_CHECKING:
    from errloop.devices.transport import Network

__all__ = [
    "DEFAULT_DIRECTION_SITES",
    "DEFAULT_SITES",
    "Amplifier",
    "Camera",
    "Device",
    "DeviceClosedError",
    "DeviceContext",
    "DeviceError",
    "Frame",
    "Manipulator",
    "ManipulatorState",
    "SafetyState",
    "SampleChunk",
    "StreamState",
    "Vibrotactile",
]


class DeviceClosedError(DeviceError):
    """The device is not open."""


def _real_network() -> Network:
    from errloop.devices.transport import RealNetwork  # it builds on this module

    return RealNetwork()


@dataclass
class DeviceContext:
    """What every device gets: the session clock, the event bus, its explicit settings and
    the network its transports come from."""

    clock: Clock
    bus: EventBus
    settings: DeviceSettings = field(default_factory=DeviceSettings)
    #: The session's arm, for devices that watch it (a simulated camera films it).
    arm: Manipulator | None = None
    #: Where drivers get their sockets, serial ports and CAN buses
    #: (:mod:`errloop.devices.transport`): the real ones, or emulators' in memory.
    network: Network = field(default_factory=_real_network)


class Device(ABC):
    """Lifecycle shared by all devices."""

    #: URL scheme this class answers to in the registry (e.g. ``"sim"``, ``"lsl"``).
    scheme: ClassVar[str]
    #: The device kind ("amplifier", "manipulator", "vibrotactile", "camera").
    kind: ClassVar[str]
    #: One-line description shown by ``errloop devices``.
    summary: ClassVar[str] = ""

    def __init__(self, context: DeviceContext, name: str = "") -> None:
        self.context = context
        self.name = name or f"{self.kind}:{getattr(self, 'scheme', '?')}"
        self._is_open = False

    @classmethod
    @abstractmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        """Build the device from its URL; bad parameters raise ``DeviceURLError``."""

    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self, timeout: float = 10.0) -> None:
        """Connect to the device within ``timeout`` seconds; no-op when already open."""
        if self._is_open:
            return
        self._open(timeout)
        self._is_open = True

    def close(self) -> None:
        """Release the device; safe to call any number of times."""
        if not self._is_open:
            return
        self._is_open = False
        self._close()

    @abstractmethod
    def _open(self, timeout: float) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...

    def _require_open(self) -> None:
        if not self._is_open:
            raise DeviceClosedError(f"{self.name} is not open")

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- amplifier


class StreamState(enum.Enum):
    OK = Condition.OK
    LOST = Condition.STREAM_LOST  # no data within the stall timeout; the driver reconnects


@dataclass(frozen=True)
class SampleChunk:
    """Samples ``data[n_samples, n_channels]`` with one session-clock timestamp each."""

    data: np.ndarray
    timestamps: np.ndarray
    #: Set when samples are missing *before* this chunk (a gap from a stream loss).
    gap_before: bool = False

    def __post_init__(self) -> None:
        if self.data.ndim != 2 or self.timestamps.ndim != 1:
            raise ValueError("SampleChunk needs data (n, channels) and timestamps (n,)")
        if len(self.data) != len(self.timestamps):
            raise ValueError(
                f"SampleChunk: {len(self.data)} samples but {len(self.timestamps)} timestamps"
            )

    def __len__(self) -> int:
        return len(self.timestamps)


class Amplifier(Device):
    """An EEG source."""

    kind = "amplifier"

    @property
    @abstractmethod
    def channel_names(self) -> tuple[str, ...]: ...

    @property
    @abstractmethod
    def sampling_rate(self) -> float: ...

    @property
    def units(self) -> str:
        return "uV"

    @property
    def source_header_xml(self) -> str | None:
        """The LSL header (``StreamInfo.as_xml()``) of the stream read, kept in recordings."""
        return None

    @property
    def stream_state(self) -> StreamState:
        """``LOST`` while the stream is stalled or gone (an explicit condition, not a hang)."""
        return StreamState.OK

    @abstractmethod
    def read(self, timeout: float) -> SampleChunk:
        """Samples since the last read; waits up to ``timeout`` for at least one sample.

        Returns an empty chunk when nothing arrived in time (check :attr:`stream_state`).
        """


# ------------------------------------------------------------------------- manipulator


class SafetyState(enum.Enum):
    NORMAL = "normal"
    PROTECTIVE_STOP = "protective_stop"
    EMERGENCY_STOP = "emergency_stop"
    LINK_LOST = "link_lost"

    @property
    def condition(self) -> Condition:
        """The device condition a manipulator in this state reports (``ok`` when normal)."""
        return Condition.OK if self is SafetyState.NORMAL else Condition(self.value)


@dataclass(frozen=True)
class ManipulatorState:
    t: float
    joint_positions: tuple[float, ...]
    tool_position: tuple[float, float, float]  # metres, robot base frame
    moving: bool
    safety: SafetyState
    cell: tuple[int, int] | None = None  # the last cell arrived at, if any


class Manipulator(Device):
    """A robot arm that moves its end effector between grid cells.

    Implementations publish :class:`~errloop.core.runtime.events.MovementOnset` and
    :class:`~errloop.core.runtime.events.ArrivalEvent` with the time they really happened.
    """

    kind = "manipulator"

    @staticmethod
    def move_duration_param(url: DeviceURL, context: DeviceContext) -> float:
        """Seconds per move: the URL's ``move_s``, by default the session's
        ``feedback.move_duration_s`` (1 s without a session), so one setting moves every
        driver alike."""
        move = url.param("move_s", float, context.settings.move_duration_s)
        if not 0.05 <= move <= 10:
            raise url.error(f"parameter 'move_s'={move}: expected 0.05-10 s")
        return move

    @abstractmethod
    def move_to_cell(self, cell: tuple[int, int], trial: int = 0) -> None:
        """Start moving to a configured grid cell; returns once the command is accepted."""

    def move_to_pose(self, position: tuple[float, float, float], trial: int = 0) -> None:
        """Start moving the tool to ``position`` (inside the configured safety box)."""
        raise DeviceError(f"{self.name} does not accept free poses, only grid cells")

    @abstractmethod
    def stop(self) -> None:
        """Stop the arm now."""

    @abstractmethod
    def state(self) -> ManipulatorState: ...

    @abstractmethod
    def wait_until_arrived(self, timeout: float) -> bool:
        """Block until the current move finished (True) or ``timeout`` passed (False)."""

    def rearm(self) -> None:
        """Clear a protective stop after the operator checked the arm."""


# ------------------------------------------------------------------------ vibrotactile

#: The paper's mapping (§2, VT): right wrist = right, left wrist = left, both wrists = up,
#: both ankles = down.
DEFAULT_DIRECTION_SITES: Mapping[str, tuple[str, ...]] = {
    "right": ("right_wrist",),
    "left": ("left_wrist",),
    "up": ("left_wrist", "right_wrist"),
    "down": ("left_ankle", "right_ankle"),
}

DEFAULT_SITES: tuple[str, ...] = ("right_wrist", "left_wrist", "left_ankle", "right_ankle")


class Vibrotactile(Device):
    """A set of vibration motors at body sites."""

    kind = "vibrotactile"

    def __init__(
        self,
        context: DeviceContext,
        name: str = "",
        sites: Sequence[str] = DEFAULT_SITES,
        direction_sites: Mapping[str, Sequence[str]] | None = None,
    ) -> None:
        super().__init__(context, name)
        self.sites = tuple(sites)
        mapping = dict(direction_sites or DEFAULT_DIRECTION_SITES)
        for direction, ds in mapping.items():
            unknown = [s for s in ds if s not in self.sites]
            if unknown:
                raise ValueError(
                    f"direction {direction!r} maps to unknown site(s) {unknown}; "
                    f"sites are {list(self.sites)}"
                )
        self.direction_sites: dict[str, tuple[str, ...]] = {
            d: tuple(s) for d, s in mapping.items()
        }

    @abstractmethod
    def vibrate(
        self, sites: Sequence[str], duration: float, intensity: float = 1.0, trial: int = 0
    ) -> float:
        """Vibrate ``sites`` for ``duration`` s; returns the session time it started.

        Publishes :class:`~errloop.core.runtime.events.VibrationStarted`.
        """

    def vibrate_direction(
        self, direction: str, duration: float, intensity: float = 1.0, trial: int = 0
    ) -> float:
        try:
            sites = self.direction_sites[direction]
        except KeyError:
            raise ValueError(
                f"no sites configured for direction {direction!r} "
                f"(configured: {sorted(self.direction_sites)})"
            ) from None
        return self.vibrate(sites, duration, intensity, trial)

    @abstractmethod
    def stop_all(self) -> None: ...


# ------------------------------------------------------------------------------ camera


@dataclass(frozen=True)
class Frame:
    image: np.ndarray  # (height, width, 3) uint8 RGB
    t: float  # session-clock time of exposure
    index: int
    meta: dict[str, Any] = field(default_factory=dict)


class Camera(Device):
    kind = "camera"

    @property
    @abstractmethod
    def resolution(self) -> tuple[int, int]:
        """(width, height) in pixels."""

    @property
    @abstractmethod
    def frame_rate(self) -> float: ...

    @abstractmethod
    def read(self, timeout: float) -> Frame:
        """The next frame; raises ``TimeoutError`` when none arrives within ``timeout``."""
