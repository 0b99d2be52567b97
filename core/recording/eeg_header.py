"""The EEG stream's XDF header: the source's own identity kept, channels described fully.

LabRecorder copies an LSL stream's header into the file as it is: name, type, source_id,
hostname and ``desc``. We do the same for the stream the amplifier reads, so a recording
still says which device and host it came from, and add what the EEG meta-data convention
asks of every channel: ``label``, ``unit`` (``microvolts``: the amplifier delivers µV),
``type`` and, for 10-10 labels, ``location`` (millimetres; X right, Y front, Z up: MNE's
head frame of the standard 10-05 montage).
"""

from __future__ import annotations

import functools
import socket
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from typing import Any

from errloop.core.recording.xdf import StreamSpec

__all__ = ["EEG_UNIT", "eeg_stream_spec", "standard_fiducials_mm", "standard_position_mm"]

EEG_UNIT = "microvolts"


@functools.cache
def _standard_montage() -> tuple[dict[str, tuple[float, float, float]],
                                 dict[str, tuple[float, float, float]]]:
    """Electrodes (lower-case labels) and fiducials of the 10-05 template head, mm."""
    import mne

    # MNE >= 1.13 names the template head of its 10-05 montage; older versions do not
    name = ("colin27_1005" if "colin27_1005" in mne.channels.get_builtin_montages()
            else "standard_1005")
    montage = mne.channels.make_standard_montage(name)
    montage.apply_trans(mne.channels.compute_native_head_t(montage))
    positions = montage.get_positions()

    def mm(xyz: Any) -> tuple[float, float, float]:
        return tuple(float(v) * 1000.0 for v in xyz)

    return ({name.lower(): mm(xyz) for name, xyz in positions["ch_pos"].items()},
            {name: mm(positions[name]) for name in ("nasion", "lpa", "rpa")})


def standard_position_mm(label: str) -> tuple[float, float, float] | None:
    """Where the 10-05 system puts ``label`` (case-insensitive), or None if not a 10-05 label."""
    return _standard_montage()[0].get(label.lower())


def standard_fiducials_mm() -> dict[str, tuple[float, float, float]]:
    """Nasion, LPA and RPA of the head the positions are on (for co-registration)."""
    return dict(_standard_montage()[1])


def _child(parent: ET.Element, tag: str) -> ET.Element:
    found = parent.find(tag)
    return found if found is not None else ET.SubElement(parent, tag)


def _describe_channels(desc: ET.Element, channel_names: Sequence[str]) -> None:
    channels = _child(desc, "channels")
    existing = channels.findall("channel")
    if len(existing) != len(channel_names):  # not the source's channels: describe them anew
        for ch in existing:
            channels.remove(ch)
        existing = [ET.SubElement(channels, "channel") for _ in channel_names]
    for ch, label in zip(existing, channel_names, strict=True):
        _child(ch, "label").text = label
        _child(ch, "unit").text = EEG_UNIT  # samples are scaled to µV whatever the source sent
        if not (_child(ch, "type").text or "").strip():
            ch.find("type").text = "EEG"
        position = standard_position_mm(label)
        if ch.find("location") is None and position is not None:
            location = ET.SubElement(ch, "location")
            for axis, value in zip("XYZ", position, strict=True):
                ET.SubElement(location, axis).text = f"{value:.2f}"


def eeg_stream_spec(channel_names: Sequence[str], sampling_rate: float,
                    source_xml: str | None = None) -> StreamSpec:
    """The EEG stream's spec: the source's LSL header (``StreamInfo.as_xml()``) when there
    is one, else a stream ``EEG`` of this host; channels as the amplifier delivers them."""
    info = ET.fromstring(source_xml) if source_xml else ET.Element("info")
    desc = info.find("desc")
    if desc is None:
        desc = ET.Element("desc")
    _describe_channels(desc, channel_names)
    return StreamSpec(
        name=(info.findtext("name") or "").strip() or "EEG",
        type=(info.findtext("type") or "").strip() or "EEG",
        channel_count=len(channel_names), nominal_srate=float(sampling_rate),
        channel_format="float32",
        source_id=(info.findtext("source_id") or "").strip(),
        hostname=(info.findtext("hostname") or "").strip() or socket.gethostname(),
        desc_xml="".join(ET.tostring(child, encoding="unicode") for child in desc),
    )
