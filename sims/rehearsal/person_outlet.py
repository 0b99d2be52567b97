"""The lab's EEG amplifier, emulated: synthetic EEG of a simulated person on an LSL outlet.

The person watches the rehearsed session — its stimuli (moves, cursor, vibrations) reach
them through :meth:`PersonOutlet.watch` as a participant perceives the screen and the cuffs
— and their responses are in the EEG that goes out over LSL, timestamped on LSL's clock,
to the session's own ``lsl://`` driver. :meth:`restart` takes the outlet away and brings it
back under the same source_id, as an amplifier's acquisition software restarting does.

It publishes through any :class:`~errloop.devices.lsl.sample_streams.SampleStreams` on any
clock: pylsl on its own wall clock for a rehearsal on the wall clock; the session's
in-memory streams on the session clock in virtual time, its pushes a periodic task of that
clock (there clock callbacks, so a push wakes no thread).
Samples go out stamped on the publishing host's clock (``streams.host_offset_s`` from the
clock the person's EEG is generated on), as an amplifier PC stamps them.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from errloop.core.decoding.montage import PAPER_MONTAGE
from errloop.core.runtime.clock import Clock, Task, WallClock, spawn_periodic
from errloop.core.runtime.config import SessionConfig
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext
from errloop.devices.lsl.lsl_outlet import EEGOutlet
from errloop.devices.lsl.sample_streams import PylslStreams, SampleStreams
from errloop.devices.url import DeviceURL
from errloop.sims.devices.amplifier import SimAmplifier
from errloop.sims.devices.stimuli import STIMULI
from errloop.sims.subjects.person import SimulatedPerson
from errloop.sims.subjects.presets import subject_eeg

__all__ = ["PersonOutlet"]

PUSH_PERIOD_S = 0.02


class PersonOutlet:
    """Pushes the person's EEG every ``PUSH_PERIOD_S`` as a task of ``clock`` (default: a
    wall clock of its own) into ``streams`` (default: pylsl) until :meth:`close`."""

    def __init__(self, name: str, source_id: str, subject: str, seed: int, condition: str,
                 channels: tuple[str, ...], rate: float, clock: Clock | None = None,
                 streams: SampleStreams | None = None) -> None:
        self.name, self.source_id = name, source_id
        self.clock = clock or WallClock()
        self.streams = streams or PylslStreams()
        self.person_bus = EventBus()
        generator = subject_eeg(subject, seed, channels, rate, condition=condition)
        self.amplifier = SimAmplifier(DeviceContext(self.clock, self.person_bus), generator)
        self.person = SimulatedPerson(self.person_bus, self.amplifier)
        self.restarts = 0
        self._lock = threading.Lock()  # the outlet in use; None while restarting
        self._outlet: EEGOutlet | None = None
        self._stop = self.clock.new_event()
        self._task: Task | None = None

    @classmethod
    def for_url(cls, url: DeviceURL, config: SessionConfig, name: str, source_id: str,
                clock: Clock | None = None,
                streams: SampleStreams | None = None) -> PersonOutlet:
        """The session's simulated person on an outlet of the montage and rate the lab's
        ``lsl://`` URL expects, published as ``name``/``source_id``."""
        session = config.session
        channels = (tuple(c.strip() for c in url.params["channels"].split(",") if c.strip())
                    if "channels" in url.params else PAPER_MONTAGE)
        return cls(name, source_id, session.subject, session.seed, session.condition,
                   channels, float(url.params.get("rate", 256.0)), clock=clock,
                   streams=streams)

    def _new_outlet(self) -> EEGOutlet:
        return EEGOutlet(self.name, self.amplifier.channel_names, self.amplifier.sampling_rate,
                         source_id=self.source_id, streams=self.streams)

    def start(self) -> None:
        """Open the amplifier and publish (in virtual time: as a participant of the clock)."""
        self.amplifier.open()
        self._outlet = self._new_outlet()
        self._task = spawn_periodic(self.clock, self._stop, PUSH_PERIOD_S, self._push,
                                    "rehearsal-eeg")

    def watch(self, session_bus: EventBus) -> Callable[[], None]:
        """Let the person perceive the session's stimuli; returns the unsubscribe."""
        unsubscribe = [session_bus.subscribe(kind, self.person_bus.publish) for kind in STIMULI]
        return lambda: [u() for u in unsubscribe]

    def _push(self) -> None:
        chunk = self.amplifier.read(timeout=0.0)
        with self._lock:
            if self._outlet is not None and len(chunk):
                self._outlet.push(chunk.data, chunk.timestamps + self.streams.host_offset_s)

    def restart(self, down_s: float) -> None:
        """No outlet for ``down_s`` (the samples of that time never go out), then a new one."""
        with self._lock:
            outlet, self._outlet = self._outlet, None
        if outlet is not None:
            outlet.close()
        self.clock.wait(self._stop, down_s)
        with self._lock:
            if not self._stop.is_set():
                self._outlet = self._new_outlet()
        self.restarts += 1

    def check(self) -> None:
        error = self._task.error if self._task is not None else None
        if error is not None:
            raise RuntimeError(f"the emulated amplifier failed: {error!r}") from error

    def close(self) -> None:
        self._stop.set()
        if self._task is not None and not self.clock.wait(self._task.done_event, 5.0):
            raise RuntimeError("the emulated amplifier did not stop within 5 s")
        self.person.close()
        with self._lock:
            if self._outlet is not None:
                self._outlet.close()
                self._outlet = None
        self.amplifier.close()
        self.check()
