"""LSL outlets: EEG as a live "amplifier" stream and session events as marker streams.

The EEG outlet describes its channels the way LSL tools expect (``desc/channels/channel``
with ``label``, ``unit``, ``type``), so recorders, viewers and mne-lsl read it as any lab
amplifier. Timestamps are pushed per sample: the EEG's own session-clock times, which on
the wall clock are ``pylsl.local_clock`` times. The EEG outlet publishes through any
:class:`~errloop.devices.lsl.sample_streams.SampleStreams` (pylsl by default; in memory
for an emulated amplifier in virtual time).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence

import numpy as np
import pylsl

from errloop.core.runtime.event_labels import CODES, event_label
from errloop.core.runtime.events import Event, EventBus
from errloop.devices.lsl.sample_streams import PylslStreams, SampleOutlet, SampleStreams

__all__ = ["EEGOutlet", "EventMarkerOutlet"]


class EEGOutlet:
    """An LSL EEG stream (float32, microvolts) with the channel labels in its description."""

    def __init__(
        self,
        name: str,
        channel_names: Sequence[str],
        sampling_rate: float,
        source_id: str = "",
        stream_type: str = "EEG",
        chunk_size: int = 0,
        manufacturer: str = "errloop",
        streams: SampleStreams | None = None,
    ) -> None:
        info = pylsl.StreamInfo(name, stream_type, len(channel_names), sampling_rate,
                                pylsl.cf_float32, source_id or name)
        desc = info.desc()
        desc.append_child_value("manufacturer", manufacturer)
        channels = desc.append_child("channels")
        for label in channel_names:
            ch = channels.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", "microvolts")
            ch.append_child_value("type", "EEG")
        self.name = name
        self.n_channels = len(channel_names)
        self._streams = streams or PylslStreams()
        self._outlet: SampleOutlet | None = self._streams.outlet(info, chunk_size)
        self.pushed = 0

    def push(self, data: np.ndarray, timestamps: np.ndarray) -> None:
        """Push samples (n, channels) with one timestamp each (local_clock seconds)."""
        if self._outlet is None:
            raise RuntimeError(f"LSL outlet {self.name!r} is closed")
        if len(timestamps) == 0:
            return
        if data.shape != (len(timestamps), self.n_channels):
            raise ValueError(f"expected ({len(timestamps)}, {self.n_channels}) samples, "
                             f"got {data.shape}")
        self._outlet.push_chunk(np.ascontiguousarray(data, dtype=np.float32),
                                np.asarray(timestamps, dtype=float).tolist())
        self.pushed += len(timestamps)

    def have_consumers(self) -> bool:
        return self._outlet is not None and self._outlet.have_consumers()

    def wait_for_consumers(self, timeout: float) -> bool:
        return self._outlet is not None and self._outlet.wait_for_consumers(timeout)

    def close(self) -> None:
        """Destroy the outlet (readers see the stream vanish)."""
        outlet, self._outlet = self._outlet, None
        if outlet is not None:
            self._streams.close_outlet(outlet)


class EventMarkerOutlet:
    """Publishes every event of an :class:`EventBus` as LSL markers, in three streams.

    ``name`` (type ``Markers``) carries one label per event from
    :data:`~errloop.core.runtime.event_labels.VOCABULARY`; ``name-json`` the event's full JSON;
    ``name-codes`` the label's integer code on one ``stim`` channel, the numeric event stream
    mne-lsl's ``EpochsStream`` epochs by (it does not take string streams). All three stamp a
    marker with the event's ``t`` - when it happened, on the session clock, which is LSL's
    ``local_clock`` when the session runs on the wall clock - so markers line up with the EEG
    however late they were published.
    """

    def __init__(
        self, bus: EventBus, name: str = "errloop-markers", source_id: str = "",
        event_type: type[Event] = Event,
    ) -> None:
        source_id = source_id or name
        self.name = name
        self._labels = _marker_outlet(name, "Markers", pylsl.cf_string, source_id,
                                      "one label per event (errloop.core.runtime.event_labels)")
        self._json = _marker_outlet(f"{name}-json", "EventJSON", pylsl.cf_string,
                                    f"{source_id}-json", f"JSON per event, stamped as in {name}")
        self._codes = _marker_outlet(f"{name}-codes", "Markers", pylsl.cf_int32,
                                     f"{source_id}-codes", "the code of each label of " + name,
                                     channel=("code", "stim"))
        self._lock = threading.Lock()
        self._closed = False
        self.pushed = 0
        self._unsubscribe = bus.subscribe(event_type, self.push)

    def push(self, event: Event) -> None:
        record = event.to_dict()
        label = event_label(record)
        with self._lock:
            if self._closed:
                return
            t = float(event.t)
            self._labels.push_sample([label], t)
            self._json.push_sample([json.dumps(record)], t)
            self._codes.push_sample([CODES[label]], t)
            self.pushed += 1

    def wait_for_consumers(self, timeout: float, stream: str = "labels") -> bool:
        """True once ``stream`` ("labels", "json" or "codes") has a consumer."""
        outlet = {"labels": "_labels", "json": "_json", "codes": "_codes"}[stream]
        return not self._closed and getattr(self, outlet).wait_for_consumers(timeout)

    def close(self) -> None:
        """Unsubscribe and destroy the outlets (readers see the streams vanish); idempotent."""
        self._unsubscribe()
        with self._lock:
            if not self._closed:
                self._closed = True
                del self._labels, self._json, self._codes  # destroying an outlet ends it


def _marker_outlet(name: str, stream_type: str, fmt: int, source_id: str, encoding: str,
                   channel: tuple[str, str] | None = None) -> pylsl.StreamOutlet:
    info = pylsl.StreamInfo(name, stream_type, 1, pylsl.IRREGULAR_RATE, fmt, source_id)
    desc = info.desc()
    desc.append_child_value("manufacturer", "errloop")
    desc.append_child_value("encoding", encoding)
    if channel is not None:
        ch = desc.append_child("channels").append_child("channel")
        ch.append_child_value("label", channel[0])
        ch.append_child_value("type", channel[1])
    return pylsl.StreamOutlet(info)
