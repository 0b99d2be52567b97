"""Playback amplifier: a recording replayed through the ``Amplifier`` interface.

``playback:///path?speed=1&loop=false&timestamps=original&start_s=0`` replays, on the
session clock (virtual or real time), one of:

* a run folder of a session (its ``session.xdf``, see
:mod:`errloop.core.recording.session_recording`),
* an ``.xdf`` file (its first EEG stream, read with pyxdf),
* an ``.npz`` with ``data`` (n, channels) µV, ``channel_names``, ``sampling_rate`` and
  optionally ``timestamps`` (loaded with ``allow_pickle=False``),
* any file MNE reads (``.fif``, ``.edf``, ``.bdf``, ``.set``, ``.vhdr`` ...; volts -> µV).

Samples are paced by their recorded timestamps divided by ``speed`` (``speed=max``: all
at once). ``timestamps=original`` keeps the recorded times (shifted by whole recording
lengths when looping, so they stay increasing); ``fresh`` stamps each sample with the
session time it became available. Looping and :meth:`PlaybackAmplifier.seek` mark the
discontinuity with ``gap_before``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Self

import numpy as np

from errloop.core.recording.session_recording import EEG_STREAM_KEY, RECORDING_NAME, eeg_stream
from errloop.core.recording.xdf import XdfError, load_xdf
from errloop.core.runtime.events import Condition, DeviceCondition
from errloop.devices.base import Amplifier, DeviceContext, DeviceError, SampleChunk
from errloop.devices.url import DeviceURL

__all__ = ["PlaybackAmplifier", "Recording", "load_recording"]


@dataclass(frozen=True)
class Recording:
    data: np.ndarray  # (n, channels) µV
    timestamps: np.ndarray  # (n,) seconds, increasing
    channel_names: tuple[str, ...]
    sampling_rate: float

    def __post_init__(self) -> None:
        n = len(self.timestamps)
        if self.data.ndim != 2 or self.data.shape != (n, len(self.channel_names)):
            raise ValueError(f"recording: data {self.data.shape} does not fit {n} timestamps "
                             f"and {len(self.channel_names)} channels")
        if n == 0:
            raise ValueError("recording: no samples")
        if n > 1 and not np.all(np.diff(self.timestamps) > 0):
            raise ValueError("recording: timestamps must increase")


def _from_npz(path: Path) -> Recording:
    with np.load(path, allow_pickle=False) as f:
        missing = {"data", "channel_names", "sampling_rate"} - set(f.files)
        if missing:
            raise ValueError(f"{path}: missing array(s) {sorted(missing)} "
                             "(needs data, channel_names, sampling_rate[, timestamps])")
        data = np.asarray(f["data"], dtype=float)
        rate = float(f["sampling_rate"])
        stamps = (np.asarray(f["timestamps"], dtype=float) if "timestamps" in f.files
                  else np.arange(len(data)) / rate)
        return Recording(data, stamps, tuple(str(c) for c in f["channel_names"]), rate)


def _from_xdf(path: Path) -> Recording:
    streams, header, _ = load_xdf(path)
    session = EEG_STREAM_KEY in header["info"]  # a session's header names its EEG stream
    for stream in [eeg_stream(streams, header)] if session else streams:
        info = stream["info"]
        if (session or info["type"][0].lower() == "eeg") and len(stream["time_stamps"]):
            labels: list[str] = []
            try:
                for ch in info["desc"][0]["channels"][0]["channel"]:
                    labels.append(ch["label"][0])
            except (KeyError, IndexError, TypeError):
                labels = [f"ch{i + 1}" for i in range(int(info["channel_count"][0]))]
            return Recording(np.asarray(stream["time_series"], dtype=float),
                             np.asarray(stream["time_stamps"], dtype=float), tuple(labels),
                             float(info["nominal_srate"][0]))
    raise ValueError(f"{path}: no EEG stream with samples in this XDF file")


def _from_mne(path: Path) -> Recording:
    import mne

    raw = mne.io.read_raw(path, preload=True, verbose="error")
    picks = mne.pick_types(raw.info, eeg=True) if "eeg" in raw else np.arange(len(raw.ch_names))
    data = raw.get_data(picks=picks).T * 1e6
    names = tuple(raw.ch_names[i] for i in picks)
    return Recording(data, raw.times.copy(), names, float(raw.info["sfreq"]))


def load_recording(path: str | Path) -> Recording:
    """Read any supported recording (see the module docstring)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"recording {path} does not exist")
    if path.is_dir():
        if not (path / RECORDING_NAME).exists():
            raise ValueError(f"{path}: a run folder needs its {RECORDING_NAME}")
        return _from_xdf(path / RECORDING_NAME)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return _from_npz(path)
    if suffix == ".xdf":
        return _from_xdf(path)
    if suffix == ".json":
        raise ValueError(f"{path}: give the run folder, not its {path.name}")
    try:
        return _from_mne(path)
    except (ValueError, RuntimeError, OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a run folder, .npz, .xdf or MNE-readable file: "
                         f"{exc}") from exc


class PlaybackAmplifier(Amplifier):
    scheme = "playback"
    summary = ("replays a recording (playback:///path?speed=1&loop=false&"
               "timestamps=original|fresh&start_s=0)")

    def __init__(
        self,
        context: DeviceContext,
        source: Recording | str | Path,
        speed: float = 1.0,
        loop: bool = False,
        fresh_timestamps: bool = False,
        start_s: float = 0.0,
        max_read_s: float = 60.0,
        name: str = "playback",
    ) -> None:
        super().__init__(context, name)
        if not speed > 0:
            raise ValueError(f"speed must be > 0 (math.inf: as fast as possible), got {speed}")
        self._source = source
        self.recording: Recording | None = source if isinstance(source, Recording) else None
        self.speed, self.loop, self.fresh_timestamps = speed, loop, fresh_timestamps
        self.start_s, self.max_read_s = start_s, max_read_s
        self._rel = np.zeros(1)
        self._period = 0.0
        self._anchor_j = 0
        self._anchor_t = 0.0
        self._next = 0
        self._gap = False
        self._played = False
        self.ended = False

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params({"speed", "loop", "timestamps", "start_s", "max_read_s"})
        if not url.path:
            raise url.error("expected a recording path, e.g. playback:///data/run-1")
        speed_text = url.param("speed", str, "1")
        speed = math.inf if speed_text.lower() == "max" else url.param("speed", float, 1.0)
        if not speed > 0:
            raise url.error(f"parameter 'speed'={speed_text}: expected > 0 or 'max'")
        stamps = url.param("timestamps", str, "original")
        if stamps not in ("original", "fresh"):
            raise url.error(f"parameter 'timestamps'={stamps!r}: expected original or fresh")
        start = url.param("start_s", float, 0.0)
        if start < 0:
            raise url.error(f"parameter 'start_s'={start}: expected >= 0")
        return cls(context, url.path, speed, url.param("loop", bool, False), stamps == "fresh",
                   start, url.param("max_read_s", float, 60.0))

    def _rec(self) -> Recording:
        if self.recording is None:
            raise DeviceError(f"{self.name} is not open")
        return self.recording

    @property
    def channel_names(self) -> tuple[str, ...]:
        if self.recording is None:  # the names are in the file: read it on first use
            self.recording = load_recording(self._source)  # type: ignore[arg-type]
        return self.recording.channel_names

    @property
    def sampling_rate(self) -> float:
        self.channel_names  # noqa: B018 - loads the recording
        return self._rec().sampling_rate

    def _open(self, timeout: float) -> None:
        try:
            self.channel_names  # noqa: B018 - loads the recording
        except (OSError, ValueError, XdfError) as exc:
            raise DeviceError(f"{self.name}: {exc}") from exc
        rec = self._rec()
        self._rel = rec.timestamps - rec.timestamps[0]
        self._period = float(self._rel[-1]) + 1.0 / rec.sampling_rate
        self.ended = False
        self._played = False
        self.seek(self.start_s)

    def _close(self) -> None:
        pass

    # ------------------------------------------------------------------ positions

    def _time_of(self, j: int) -> float:
        """Recording time of virtual sample ``j`` (sample ``j % n`` of cycle ``j // n``)."""
        cycle, k = divmod(j, len(self._rel))
        return cycle * self._period + float(self._rel[k])

    def seek(self, t_s: float) -> None:
        """Continue from recording time ``t_s`` (from its first sample) at the current time."""
        n = len(self._rel)
        if self.loop:
            cycle, within = divmod(max(0.0, t_s), self._period)
            j = int(cycle) * n + int(np.searchsorted(self._rel, within, "left"))
        else:
            j = int(np.searchsorted(self._rel, max(0.0, t_s), "left"))
            if j >= n:
                raise ValueError(f"{self.name}: seek to {t_s} s is past the recording's end "
                                 f"({self._rel[-1]:.3f} s)")
        self._anchor_j, self._next = j, j
        self._anchor_t = self.context.clock.now()
        self._gap = self._played  # a jump in the middle of the playback

    def _due(self, now: float) -> int:
        """One past the last virtual sample due at session time ``now``."""
        n = len(self._rel)
        if math.isinf(self.speed):
            return self._next + int(self.max_read_s * self._rec().sampling_rate) if self.loop \
                else n
        target = self._time_of(self._anchor_j) + (now - self._anchor_t) * self.speed + 1e-9
        cycle, within = divmod(target, self._period)
        due = int(cycle) * n + int(np.searchsorted(self._rel, within, "right"))
        return due if self.loop else min(due, n)

    def read(self, timeout: float) -> SampleChunk:
        self._require_open()
        clock, rec = self.context.clock, self._rec()
        n = len(self._rel)
        if not self.loop and self._next >= n:
            if not self.ended:
                self.ended = True
                self.context.bus.publish(DeviceCondition(
                    t=clock.now(), device=self.name, condition=Condition.ENDED,
                    detail="the recording has been played to its end"))
            return SampleChunk(np.empty((0, len(rec.channel_names))), np.empty(0))
        if self._due(clock.now()) <= self._next and timeout > 0:
            wait = (self._time_of(self._next) - self._time_of(self._anchor_j)) / self.speed
            clock.sleep_until(min(self._anchor_t + wait, clock.now() + timeout))
        due = min(self._due(clock.now()), self._next + int(self.max_read_s * rec.sampling_rate))
        if self.loop:  # a chunk never spans the wrap, so the wrap can be marked
            due = min(due, (self._next // n + 1) * n)
        j = np.arange(self._next, max(due, self._next))
        gap = self._gap or (len(j) > 0 and j[0] % n == 0 and j[0] > 0)
        self._gap = False
        k, cycle = j % n, j // n
        if self.fresh_timestamps:
            rel = cycle * self._period + self._rel[k] - self._time_of(self._anchor_j)
            stamps = self._anchor_t + rel / self.speed if math.isfinite(self.speed) else \
                np.full(len(j), clock.now())
        else:
            stamps = rec.timestamps[k] + cycle * self._period
        self._next = int(max(due, self._next))
        self._played = self._played or len(j) > 0
        return SampleChunk(data=rec.data[k], timestamps=stamps, gap_before=bool(gap and len(j)))
