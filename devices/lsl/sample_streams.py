"""LSL sample streams on the transport seam: what the ``lsl://`` driver resolves and pulls.

A driver never calls pylsl itself; it asks its network for :class:`SampleStreams`
(``context.network.sample_streams()``) and talks to what that hands out:

* :meth:`SampleStreams.resolve` — the streams matching an XPath predicate
  (``name='gUSBamp' and type='EEG'``), waiting up to ``timeout`` for the first;
* :meth:`SampleStreams.inlet` — a :class:`SampleInlet` on one of them: ``info``,
  ``open_stream``, ``pull_chunk``, ``time_correction``, ``close_stream``, each with a
  timeout, exactly pylsl's ``StreamInlet`` calls (a lost stream raises pylsl's
  ``LostError``, a timed-out call pylsl's ``TimeoutError``);
* :meth:`SampleStreams.outlet` — a :class:`SampleOutlet` publishing a stream
  (``push_chunk`` with one timestamp per sample, on the publishing host's clock).

:class:`PylslStreams` is liblsl itself (the hardware path: the calls go straight to
pylsl). :class:`~errloop.devices.lsl.memory_streams.MemorySampleStreams` is the same in
memory on the session clock, for emulators publishing in virtual time.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Protocol

import numpy as np
import pylsl
from pylsl.util import LostError

__all__ = ["PylslStreams", "Pulled", "SampleInlet", "SampleOutlet", "SampleStreams"]

#: What a pull ends with: the chunk (samples, timestamps), or the ``LostError`` it raised.
Pulled = tuple[np.ndarray, np.ndarray] | LostError


class SampleInlet(Protocol):
    """The calls of pylsl's ``StreamInlet`` a driver makes (``recover=False``)."""

    def info(self, timeout: float) -> pylsl.StreamInfo: ...

    def open_stream(self, timeout: float) -> None: ...

    def pull_chunk(self, timeout: float = 0.0, max_samples: int = 1024,
                   min_samples: int | None = None,
                   as_numpy: bool | None = None) -> tuple[np.ndarray, np.ndarray]: ...

    def time_correction(self, timeout: float) -> float: ...

    def close_stream(self) -> None: ...



class SampleOutlet(Protocol):
    """The calls of pylsl's ``StreamOutlet`` a publisher makes."""

    def push_chunk(self, x: np.ndarray, timestamp: list[float]) -> None: ...

    def have_consumers(self) -> bool: ...

    def wait_for_consumers(self, timeout: float) -> bool: ...


class SampleStreams(ABC):
    """Where LSL streams are found, read and published."""

    #: The publishing host's clock minus the session clock, seconds (an outlet stamps
    #: its samples on its host's clock; ``time_correction`` measures the difference).
    host_offset_s: float = 0.0

    @abstractmethod
    def resolve(self, predicate: str, timeout: float) -> list[pylsl.StreamInfo]:
        """Streams matching ``predicate``: as soon as one is seen, ``[]`` after ``timeout``."""

    @abstractmethod
    def inlet(self, info: pylsl.StreamInfo, max_buflen: int) -> SampleInlet:
        """An inlet on the resolved stream ``info`` buffering ``max_buflen`` seconds; a lost
        stream stays lost (no recovery: the driver resolves a new instance itself)."""

    @abstractmethod
    def outlet(self, info: pylsl.StreamInfo, chunk_size: int = 0) -> SampleOutlet:
        """Publish the stream ``info``; dropping every reference to it (or ``close``)
        ends it, as destroying a pylsl outlet does."""

    def close_outlet(self, outlet: SampleOutlet) -> None:  # noqa: B027 - pylsl: drop it
        """End ``outlet`` now (its inlets see the stream lost)."""


class PylslStreams(SampleStreams):
    """liblsl: streams on the lab network (on this machine, per the LSL config)."""

    def resolve(self, predicate: str, timeout: float) -> list[pylsl.StreamInfo]:
        return pylsl.resolve_bypred(predicate, 1, timeout)

    def inlet(self, info: pylsl.StreamInfo, max_buflen: int) -> SampleInlet:
        return pylsl.StreamInlet(info, max_buflen=max_buflen, recover=False)

    def outlet(self, info: pylsl.StreamInfo, chunk_size: int = 0) -> SampleOutlet:
        return pylsl.StreamOutlet(info, chunk_size)
