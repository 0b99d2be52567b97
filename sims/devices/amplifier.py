"""Simulated EEG amplifier: synthetic EEG on the session clock, behind ``Amplifier``.

Samples are generated lazily up to the clock's ``now`` (sample ``i`` exists from session
time ``t0 + i / rate`` on), in virtual or in real time; the signal for a seed is the same
whatever the read pattern. Stimulus-locked responses are added by the simulated person
through :meth:`SimAmplifier.add_response`. The person comes with the amplifier (``person``;
a ``sim://`` URL always brings one): from :meth:`~SimAmplifier.open` on it watches the
session's stimuli on the amplifier's own :class:`~errloop.sims.devices.stimuli.StimulusLink`,
and a resumed session replays the recorded stimuli to it (:class:`ReplaysHistory`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import TYPE_CHECKING, Self

import numpy as np

from errloop.core.decoding.montage import PAPER_MONTAGE
from errloop.core.runtime.events import Event
from errloop.devices.base import Amplifier, DeviceContext, SampleChunk
from errloop.devices.hooks import ReplaysHistory
from errloop.devices.url import DeviceURL
from errloop.sims.devices.stimuli import STIMULI, StimulusLink
from errloop.sims.subjects.eeg import (
    RESPONSE_START_S,
    BackgroundModel,
    ResponseInfo,
    SyntheticEEG,
    TaskChange,
)
from errloop.sims.subjects.presets import CALIBRATION_SEED, PRESETS, subject_eeg

if TYPE_CHECKING:  # the person module imports this one
    from errloop.sims.subjects.person import PersonModel, SimulatedPerson

__all__ = ["SimAmplifier", "session_seed"]

_PARAMS = {"subject", "rate", "seed", "difficulty", "condition", "lapse", "channels", "max_read_s",
           "dropout", "errp_drift", "latency_drift", "noise_drift"}
#: URL parameters of the slow drifts (per hour, see :mod:`errloop.sims.subjects.eeg`) -> model
#: fields
_DRIFTS = {"errp_drift": "amplitude_drift_per_h", "latency_drift": "latency_drift_s_per_h"}


def session_seed(context: DeviceContext) -> int:
    """The seed of the session the device belongs to (its config's ``[session] seed``), or
    :data:`~errloop.sims.subjects.presets.CALIBRATION_SEED` for a device outside a session:
    the synthetic EEG and the simulated person draw from it, so two sessions of different
    seeds never share their EEG or their lapses."""
    seed = context.settings.seed
    return int(seed) if seed is not None else CALIBRATION_SEED


class SimAmplifier(Amplifier, ReplaysHistory):
    scheme = "sim"
    summary = (
        "synthetic ErrP EEG (sim://?subject=S01&seed=1&rate=256&difficulty=&condition=&"
        "lapse=&channels=Fz,FCz,...&dropout=PERIOD_S:LENGTH_S&errp_drift=&latency_drift=&"
        "noise_drift=)"
    )

    def __init__(
        self,
        context: DeviceContext,
        generator: SyntheticEEG,
        name: str = "sim-amplifier",
        max_read_s: float = 60.0,
        dropout: tuple[float, float] | None = None,
        person: PersonModel | None = None,
    ) -> None:
        super().__init__(context, name)
        self.generator = generator
        #: The simulated person who watches the session from :meth:`open` on (None: nobody;
        #: the caller adds responses itself).
        self.person_model = person
        self.person: SimulatedPerson | None = None
        self._link: StimulusLink | None = None
        self.max_read_s = max_read_s
        #: (period, length) in seconds: the last ``length`` s of every ``period`` s of the
        #: stream never arrive (a lossy wireless link); the chunk after a hole has gap_before.
        self.dropout = dropout
        self._gap_pending = False
        self._t0 = 0.0
        self._next_index = 0
        #: Responses registered after part of them had already been read out.
        self.late_responses = 0

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params(_PARAMS)
        rate = url.param("rate", float, 256.0)
        if not 32 <= rate <= 4096:
            raise url.error(f"parameter 'rate'={rate}: expected 32-4096 Hz")
        # Unset in the URL, subject and condition follow the session's settings: the
        # simulated brain then responds to the feedback the session really gives.
        settings = context.settings
        subject = url.param("subject", str, settings.subject).upper()
        if subject not in PRESETS:
            raise url.error(f"parameter 'subject'={subject!r}: presets are {sorted(PRESETS)}")
        changes: dict[str, object] = {}
        if "difficulty" in url.params:
            difficulty = url.param("difficulty", float)
            if not 0 <= difficulty <= 1:
                raise url.error(f"parameter 'difficulty'={difficulty}: expected 0-1")
            changes["difficulty"] = difficulty
        if "lapse" in url.params:
            lapse = url.param("lapse", float)
            if not 0 <= lapse <= 1:
                raise url.error(f"parameter 'lapse'={lapse}: expected 0-1")
            changes["lapse_rate"] = lapse
        if "condition" in url.params:
            condition = url.param("condition", str).upper()
            if condition not in ("V", "VT"):
                raise url.error(f"parameter 'condition'={condition!r}: expected V or VT")
            changes["condition"] = condition
        elif settings.condition is not None:
            changes["condition"] = settings.condition
        for key, name in _DRIFTS.items():
            if key in url.params:
                changes[name] = url.param(key, float)
        background = None
        if "noise_drift" in url.params:
            noise_drift = url.param("noise_drift", float)
            if noise_drift < 0:
                raise url.error(f"parameter 'noise_drift'={noise_drift}: expected >= 0")
            background = BackgroundModel(sensor_drift_per_h=noise_drift)
        channels = PAPER_MONTAGE
        if "channels" in url.params:
            channels = tuple(c.strip() for c in url.param("channels", str).split(",") if c.strip())
        max_read = url.param("max_read_s", float, 60.0)
        if max_read <= 0:
            raise url.error(f"parameter 'max_read_s'={max_read}: expected > 0")
        dropout = None
        if "dropout" in url.params:
            try:
                period, length = (float(v) for v in url.param("dropout", str).split(":"))
            except ValueError:
                raise url.error("parameter 'dropout': expected PERIOD_S:LENGTH_S") from None
            if not 0 < length < period:
                raise url.error(f"parameter 'dropout'={period}:{length}: expected "
                                "0 < LENGTH_S < PERIOD_S")
            dropout = (period, length)
        seed = url.param("seed", int, session_seed(context))
        try:
            generator = subject_eeg(subject, seed, channels, rate, background, **changes)
        except ValueError as exc:
            raise url.error(str(exc)) from None
        from errloop.sims.subjects.person import PersonModel

        return cls(context, generator, max_read_s=max_read, dropout=dropout,
                   person=PersonModel())

    @property
    def channel_names(self) -> tuple[str, ...]:
        return self.generator.channel_names

    @property
    def sampling_rate(self) -> float:
        return self.generator.sampling_rate

    @property
    def t0(self) -> float:
        """Session time of sample 0."""
        return self._t0

    def _open(self, timeout: float) -> None:
        self._t0 = self.context.clock.now()
        self._next_index = 0
        if self.person_model is not None:
            from errloop.sims.subjects.person import SimulatedPerson

            self._link = StimulusLink(self.context.bus)
            self.person = SimulatedPerson(self._link.bus, self, self.person_model)
            self._link.connect()

    def _close(self) -> None:
        if self.person is not None:
            self.person.close()
        if self._link is not None:
            self._link.close()
        self.person = self._link = None

    replayed_events = STIMULI

    def replay(self, events: Iterable[Event]) -> int:
        """The recorded stimuli to the person only (nothing reaches the session)."""
        return self._link.replay(events) if self._link is not None else 0

    def sample_time(self, index: int) -> float:
        return self._t0 + index / self.sampling_rate

    def add_response(
        self, onset_t: float, is_error: bool, attended: bool | None = None
    ) -> ResponseInfo:
        """Add the brain's response to a stimulus perceived at session time ``onset_t``."""
        self._require_open()
        onset_index = (onset_t - self._t0) * self.sampling_rate
        if onset_index + RESPONSE_START_S * self.sampling_rate < self._next_index:
            self.late_responses += 1
        return self.generator.add_response(onset_index, is_error, attended)

    def change_task(self, onset_t: float, change: TaskChange) -> None:
        """The person's ErrP changes from the stimulus perceived at ``onset_t`` on
        (:meth:`~errloop.sims.subjects.eeg.SyntheticEEG.change_task`)."""
        self._require_open()
        self.generator.change_task((onset_t - self._t0) * self.sampling_rate, change)

    def _available(self) -> int:
        return math.floor((self.context.clock.now() - self._t0) * self.sampling_rate + 1e-9) + 1

    def read(self, timeout: float) -> SampleChunk:
        self._require_open()
        clock = self.context.clock
        if self._available() <= self._next_index and timeout > 0:
            clock.sleep_until(min(self.sample_time(self._next_index), clock.now() + timeout))
        start = self._next_index
        end = min(self._available(), start + int(self.max_read_s * self.sampling_rate))
        gap = False
        if self.dropout is not None:
            start, end, gap = self._skip_dropout(start, end)
        n = max(0, end - start)
        data = self.generator.samples(start, n)
        timestamps = self._t0 + (start + np.arange(n)) / self.sampling_rate
        self._next_index = max(self._next_index, start + n)
        return SampleChunk(data=data, timestamps=timestamps, gap_before=gap)

    def _skip_dropout(self, start: int, end: int) -> tuple[int, int, bool]:
        """Samples [start, end) without the dropped ones: past a hole (gap) or up to one."""
        assert self.dropout is not None
        period, length = (v * self.sampling_rate for v in self.dropout)

        def hole(i: int) -> tuple[int, int]:  # the hole at the end of sample i's period
            k = math.floor(i / period) + 1
            return math.ceil(k * period - length), math.ceil(k * period)

        hole_start, hole_end = hole(start)
        if start >= hole_start:
            self._gap_pending = True
            start = min(hole_end, end)
            hole_start, _ = hole(start)
        end = min(end, hole_start)
        gap = self._gap_pending and end > start
        self._gap_pending &= not gap
        return start, end, gap
