"""The lab's EEG amplifier, emulated: synthetic EEG of a simulated person on an LSL outlet.

The person watches the rehearsed session — its stimuli (moves, cursor, vibrations) reach
them through :meth:`PersonOutlet.watch` as a participant perceives the screen and the cuffs
— and their responses are in the EEG that goes out over LSL, timestamped on LSL's clock,
to the session's own ``lsl://`` driver. :meth:`restart` takes the outlet away and brings it
back under the same source_id, as an amplifier's acquisition software restarting does.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext
from errloop.devices.lsl.lsl_outlet import EEGOutlet
from errloop.sims.devices.amplifier import SimAmplifier
from errloop.sims.devices.stimuli import STIMULI
from errloop.sims.subjects.person import SimulatedPerson
from errloop.sims.subjects.presets import subject_eeg

__all__ = ["PersonOutlet"]

PUSH_PERIOD_S = 0.02


class PersonOutlet:
    """Pushes the person's EEG every ``PUSH_PERIOD_S`` on its own thread until :meth:`close`."""

    def __init__(self, name: str, source_id: str, subject: str, seed: int, condition: str,
                 channels: tuple[str, ...], rate: float) -> None:
        self.name, self.source_id = name, source_id
        self.clock = WallClock()
        self.person_bus = EventBus()
        generator = subject_eeg(subject, seed, channels, rate, condition=condition)
        self.amplifier = SimAmplifier(DeviceContext(self.clock, self.person_bus), generator)
        self.person = SimulatedPerson(self.person_bus, self.amplifier)
        self.restarts = 0
        self._lock = threading.Lock()  # the outlet in use; None while restarting
        self._outlet: EEGOutlet | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def _new_outlet(self) -> EEGOutlet:
        return EEGOutlet(self.name, self.amplifier.channel_names, self.amplifier.sampling_rate,
                         source_id=self.source_id)

    def start(self) -> None:
        self.amplifier.open()
        self._outlet = self._new_outlet()
        self._thread = threading.Thread(target=self._guarded, name="rehearsal-eeg", daemon=True)
        self._thread.start()

    def watch(self, session_bus: EventBus) -> Callable[[], None]:
        """Let the person perceive the session's stimuli; returns the unsubscribe."""
        unsubscribe = [session_bus.subscribe(kind, self.person_bus.publish) for kind in STIMULI]
        return lambda: [u() for u in unsubscribe]

    def _guarded(self) -> None:
        try:
            while not self._stop.wait(PUSH_PERIOD_S):
                chunk = self.amplifier.read(timeout=0.0)
                with self._lock:
                    if self._outlet is not None and len(chunk):
                        self._outlet.push(chunk.data, chunk.timestamps)
        except BaseException as exc:  # noqa: BLE001 - re-raised by check() / close()
            self._error = exc

    def restart(self, down_s: float) -> None:
        """No outlet for ``down_s`` (the samples of that time never go out), then a new one."""
        with self._lock:
            outlet, self._outlet = self._outlet, None
        if outlet is not None:
            outlet.close()
        self._stop.wait(down_s)
        with self._lock:
            if not self._stop.is_set():
                self._outlet = self._new_outlet()
        self.restarts += 1

    def check(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"the emulated amplifier failed: {self._error!r}") from self._error

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                raise RuntimeError("the emulated amplifier did not stop within 5 s")
            self._thread = None
        self.person.close()
        with self._lock:
            if self._outlet is not None:
                self._outlet.close()
                self._outlet = None
        self.amplifier.close()
        self.check()
