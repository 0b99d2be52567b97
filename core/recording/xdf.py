"""XDF recording (the LSL ecosystem's file format), written incrementally and crash-safe.

The layout follows the XDF 1.0 specification: the magic ``XDF:``, then chunks of
``[NumLengthBytes][Length][Tag][Content]`` — FileHeader (1), StreamHeader (2), Samples (3),
ClockOffset (4), Boundary (5), StreamFooter (6). Samples are buffered per stream and
written as complete chunks with one ``os.write`` each, at least every ``flush_interval``
seconds (a background thread guarantees it even when the producer stalls), so a process
killed with ``kill -9`` leaves a file that ends on a chunk boundary, or at worst one torn
chunk that :func:`valid_length` finds and :meth:`XdfWriter.append` cuts off.

Readers: ``pyxdf.load_xdf``, MNE via pyxdf, EEGLAB and MATLAB's ``load_xdf``.
"""

from __future__ import annotations

import datetime as dt
import os
import socket
import struct
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.etree import ElementTree
from xml.sax.saxutils import escape, unescape

import numpy as np

from errloop.core.runtime.errors import RecordingError

__all__ = ["BOUNDARY_UUID", "StreamSpec", "XdfCheck", "XdfError", "XdfWriter", "check_xdf",
           "load_xdf", "scan_chunks", "valid_length"]

MAGIC = b"XDF:"
TAG_FILE_HEADER, TAG_STREAM_HEADER, TAG_SAMPLES, TAG_CLOCK_OFFSET = 1, 2, 3, 4
TAG_BOUNDARY, TAG_STREAM_FOOTER = 5, 6
#: The boundary chunk's fixed 16-byte signature (readers scan for it after corruption).
BOUNDARY_UUID = bytes.fromhex("43a546dccbf5410fb30ed5467383cbe4")

_NUMERIC = {"float32": "<f4", "double64": "<f8", "int8": "<i1", "int16": "<i2",
            "int32": "<i4", "int64": "<i8"}


class XdfError(RecordingError, RuntimeError):
    """A malformed recording or a misuse of the writer."""


@dataclass(frozen=True)
class StreamSpec:
    """One stream of the recording, as its StreamHeader describes it."""

    name: str
    type: str
    channel_count: int
    nominal_srate: float  # 0 for irregular streams (markers, decisions)
    channel_format: str  # float32 | double64 | int8..int64 | string
    channels: Sequence[Mapping[str, str]] = ()  # per channel: label, unit, type
    desc: Mapping[str, str] = field(default_factory=dict)
    source_id: str = ""
    hostname: str = ""  # where the stream comes from; this host unless the spec says otherwise
    desc_xml: str = ""  # further ``desc`` content as XML, verbatim (e.g. a source's own header)

    def __post_init__(self) -> None:
        if self.channel_format != "string" and self.channel_format not in _NUMERIC:
            raise XdfError(f"stream {self.name!r}: unknown channel_format {self.channel_format!r}")
        if self.channel_count < 1:
            raise XdfError(f"stream {self.name!r}: channel_count must be >= 1")
        if self.channels and len(self.channels) != self.channel_count:
            raise XdfError(
                f"stream {self.name!r}: {len(self.channels)} channel descriptions for "
                f"{self.channel_count} channels"
            )

    def header_xml(self, created_at: float) -> str:
        channels = "".join(
            "<channel>" + "".join(f"<{k}>{escape(str(v))}</{k}>" for k, v in ch.items())
            + "</channel>"
            for ch in self.channels
        )
        extra = "".join(f"<{k}>{escape(str(v))}</{k}>" for k, v in self.desc.items())
        desc = (f"<desc>{f'<channels>{channels}</channels>' if channels else ''}"
                f"{self.desc_xml}{extra}</desc>")
        return (
            '<?xml version="1.0"?><info>'
            f"<name>{escape(self.name)}</name><type>{escape(self.type)}</type>"
            f"<channel_count>{self.channel_count}</channel_count>"
            f"<nominal_srate>{self.nominal_srate!r}</nominal_srate>"
            f"<channel_format>{self.channel_format}</channel_format>"
            f"<source_id>{escape(self.source_id or self.name)}</source_id>"
            f"<hostname>{escape(self.hostname or socket.gethostname())}</hostname>"
            f"<created_at>{created_at!r}</created_at>{desc}</info>"
        )


def _varlen(n: int) -> bytes:
    if n < 256:
        return struct.pack("<BB", 1, n)
    if n < 2**32:
        return struct.pack("<BI", 4, n)
    return struct.pack("<BQ", 8, n)


def _chunk(tag: int, content: bytes) -> bytes:
    return _varlen(len(content) + 2) + struct.pack("<H", tag) + content


def _xml_text(data: Mapping[str, Any]) -> str:
    return "".join(f"<{k}>{escape(str(v))}</{k}>" for k, v in data.items())


class _StreamState:
    def __init__(self, stream_id: int, spec: StreamSpec) -> None:
        self.id, self.spec = stream_id, spec
        self.pending: list[bytes] = []
        self.pending_n = 0
        self.first_t: float | None = None
        self.last_t: float | None = None
        self.count = 0
        self.offsets: list[tuple[float, float]] = []
        if spec.channel_format != "string":
            self.dtype = np.dtype([("tb", "u1"), ("t", "<f8"),
                                   ("v", _NUMERIC[spec.channel_format], (spec.channel_count,))])


class XdfWriter:
    """Writes one XDF file as the session runs; thread-safe.

    ``add_stream`` before the first samples of a stream; ``push`` / ``push_strings`` as data
    arrives; ``clock_offset`` whenever a device reports one; ``close`` writes the footers.
    """

    #: Boundary chunks let readers re-synchronise after a damaged region.
    BOUNDARY_EVERY_S = 10.0

    def __init__(self, path: Path, header: Mapping[str, Any] | None = None, *,
                 flush_interval: float = 0.5, fsync: bool = True,
                 _append_streams: Mapping[str, int] | None = None) -> None:
        self.path = Path(path)
        self.flush_interval = flush_interval
        self._fsync = fsync
        self._lock = threading.RLock()
        self._streams: dict[str, _StreamState] = {}
        self._known_ids = dict(_append_streams or {})
        self._next_id = max(self._known_ids.values(), default=0) + 1
        self._closed = False
        self._last_boundary = time.monotonic()
        self._flush_error: BaseException | None = None
        if _append_streams is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
            # LabRecorder's form of the recording's start (MNE takes its meas_date from it)
            start = dt.datetime.now().astimezone().strftime("%Y-%m-%dT%H:%M:%S%z")
            head = _xml_text({"version": "1.0", "datetime": start, **(header or {})})
            self._write(MAGIC + _chunk(TAG_FILE_HEADER,
                                       f'<?xml version="1.0"?><info>{head}</info>'.encode()))
        else:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, name="xdf-flush", daemon=True)
        self._flusher.start()

    @classmethod
    def append(cls, path: Path, *, flush_interval: float = 0.5, fsync: bool = True) -> XdfWriter:
        """Continue an interrupted recording: cut a torn last chunk, reuse the stream ids."""
        path = Path(path)
        length = valid_length(path)
        if length < path.stat().st_size:
            os.truncate(path, length)
        ids: dict[str, int] = {}
        for tag, stream_id, content in scan_chunks(path):
            if tag == TAG_STREAM_FOOTER:
                raise XdfError(f"{path}: the recording was closed normally; nothing to resume")
            if tag == TAG_STREAM_HEADER and stream_id is not None:
                name = _between(content.decode("utf-8", "replace"), "name")
                ids[name] = stream_id
        return cls(path, flush_interval=flush_interval, fsync=fsync, _append_streams=ids)

    # -- streams ------------------------------------------------------------------------

    def add_stream(self, spec: StreamSpec, created_at: float) -> bool:
        """Declare a stream; in an appended file, a stream of the same name continues.

        Returns True when the stream is new to the file (its header was written)."""
        with self._lock:
            self._check_open()
            if spec.name in self._streams:
                raise XdfError(f"stream {spec.name!r} is already in the recording")
            if spec.name in self._known_ids:
                self._streams[spec.name] = _StreamState(self._known_ids[spec.name], spec)
                return False
            state = _StreamState(self._next_id, spec)
            self._next_id += 1
            self._streams[spec.name] = state
            content = struct.pack("<I", state.id) + spec.header_xml(created_at).encode()
            self._write(_chunk(TAG_STREAM_HEADER, content))
            return True

    def push(self, name: str, data: np.ndarray, timestamps: np.ndarray) -> None:
        """Numeric samples ``data (n, channels)`` with one timestamp each."""
        with self._lock:
            self._check_open()
            s = self._stream(name)
            if s.spec.channel_format == "string":
                raise XdfError(f"stream {name!r} holds strings; use push_strings")
            data = np.asarray(data)
            if data.ndim != 2 or data.shape[1] != s.spec.channel_count:
                raise XdfError(f"stream {name!r}: expected (n, {s.spec.channel_count}) samples, "
                               f"got shape {data.shape}")
            if len(timestamps) != len(data):
                raise XdfError(f"stream {name!r}: {len(data)} samples, {len(timestamps)} stamps")
            if not len(data):
                return
            rec = np.empty(len(data), dtype=s.dtype)
            rec["tb"], rec["t"], rec["v"] = 8, timestamps, data
            s.pending.append(rec.tobytes())
            self._account(s, len(data), float(timestamps[0]), float(timestamps[-1]))

    def push_strings(self, name: str, values: Sequence[str], timestamps: Sequence[float]) -> None:
        """One-channel string samples (markers, JSON records)."""
        with self._lock:
            self._check_open()
            s = self._stream(name)
            if s.spec.channel_format != "string" or s.spec.channel_count != 1:
                raise XdfError(f"stream {name!r} is not a one-channel string stream")
            if len(values) != len(timestamps):
                raise XdfError(f"stream {name!r}: {len(values)} values, {len(timestamps)} stamps")
            if not len(values):
                return
            parts = []
            for value, t in zip(values, timestamps, strict=True):
                raw = value.encode("utf-8")
                parts.append(struct.pack("<Bd", 8, t) + _varlen(len(raw)) + raw)
            s.pending.append(b"".join(parts))
            self._account(s, len(values), float(timestamps[0]), float(timestamps[-1]))

    def clock_offset(self, name: str, collection_time: float, offset: float) -> None:
        """Record that ``stream clock + offset = recorder clock`` at ``collection_time``."""
        with self._lock:
            self._check_open()
            s = self._stream(name)
            self._flush_stream(s)
            s.offsets.append((collection_time, offset))
            self._write(_chunk(TAG_CLOCK_OFFSET,
                               struct.pack("<Idd", s.id, collection_time, offset)))

    # -- flushing -----------------------------------------------------------------------

    def flush(self, sync: bool = True) -> None:
        """Write every buffered sample as complete chunks (and fsync if configured and ``sync``)."""
        with self._lock:
            if self._closed:
                return
            for s in self._streams.values():
                self._flush_stream(s)
            if time.monotonic() - self._last_boundary >= self.BOUNDARY_EVERY_S:
                self._write(_chunk(TAG_BOUNDARY, BOUNDARY_UUID))
                self._last_boundary = time.monotonic()
            if self._fsync and sync:
                os.fsync(self._fd)

    def close(self, footers: bool = True) -> None:
        """Flush, write the stream footers, close the file; idempotent.

        ``footers=False`` leaves the file open-ended, as a crash would (footers are
        optional in XDF): :meth:`append` continues it.
        """
        self._stop.set()
        if self._flusher.is_alive() and threading.current_thread() is not self._flusher:
            self._flusher.join(timeout=5.0)
        with self._lock:
            if self._closed:
                return
            try:
                for s in self._streams.values():
                    self._flush_stream(s)
                self._write(_chunk(TAG_BOUNDARY, BOUNDARY_UUID))
                for s in self._streams.values() if footers else ():
                    self._write(_chunk(TAG_STREAM_FOOTER,
                                       struct.pack("<I", s.id) + self._footer(s).encode()))
                os.fsync(self._fd)
            finally:
                self._closed = True
                os.close(self._fd)
        if self._flush_error is not None:
            raise XdfError(f"{self.path}: background flush failed: {self._flush_error!r}") from (
                self._flush_error
            )

    @property
    def closed(self) -> bool:
        return self._closed

    def sample_count(self, name: str) -> int:
        with self._lock:
            return self._stream(name).count

    # -- internals ----------------------------------------------------------------------

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval):
            try:
                self.flush()
            except BaseException as exc:  # surfaced by close() and the next push
                self._flush_error = exc
                return

    def _check_open(self) -> None:
        if self._closed:
            raise XdfError(f"{self.path}: the recording is closed")
        if self._flush_error is not None:
            raise XdfError(f"{self.path}: writing failed: {self._flush_error!r}") from (
                self._flush_error
            )

    def _stream(self, name: str) -> _StreamState:
        try:
            return self._streams[name]
        except KeyError:
            raise XdfError(f"no stream {name!r} in the recording "
                           f"(streams: {', '.join(self._streams)})") from None

    def _account(self, s: _StreamState, n: int, first: float, last: float) -> None:
        s.pending_n += n
        s.count += n
        s.first_t = first if s.first_t is None else s.first_t
        s.last_t = last

    def _flush_stream(self, s: _StreamState) -> None:
        if not s.pending_n:
            return
        body = b"".join(s.pending)
        head = struct.pack("<I", s.id) + _varlen(s.pending_n)
        self._write(_chunk(TAG_SAMPLES, head + body))
        s.pending.clear()
        s.pending_n = 0

    def _footer(self, s: _StreamState) -> str:
        offsets = "".join(f"<offset><time>{t!r}</time><value>{v!r}</value></offset>"
                          for t, v in s.offsets)
        return (
            '<?xml version="1.0"?><info>'
            f"<first_timestamp>{s.first_t if s.first_t is not None else 0.0!r}</first_timestamp>"
            f"<last_timestamp>{s.last_t if s.last_t is not None else 0.0!r}</last_timestamp>"
            f"<sample_count>{s.count}</sample_count>"
            f"<clock_offsets>{offsets}</clock_offsets></info>"
        )

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            written = os.write(self._fd, view)
            view = view[written:]


def _between(xml: str, tag: str) -> str:
    start = xml.find(f"<{tag}>")
    end = xml.find(f"</{tag}>", start)
    if start < 0 or end < 0:
        return ""
    return unescape(xml[start + len(tag) + 2 : end])


def scan_chunks(path: Path) -> list[tuple[int, int | None, bytes]]:
    """Every complete chunk as (tag, stream id or None, content after the id)."""
    out: list[tuple[int, int | None, bytes]] = []
    data = _read_xdf(path)
    pos = 4
    while (end := _chunk_end(data, pos)) is not None:
        tag = struct.unpack_from("<H", data, end[0])[0]
        body = data[end[0] + 2 : end[1]]
        if tag in (TAG_STREAM_HEADER, TAG_SAMPLES, TAG_CLOCK_OFFSET, TAG_STREAM_FOOTER):
            out.append((tag, struct.unpack_from("<I", body)[0], body[4:]))
        else:
            out.append((tag, None, body))
        pos = end[1]
    return out


def _read_xdf(path: Path) -> bytes:
    with open(path, "rb") as f:
        data = f.read()
    if data[:4] != MAGIC:
        raise XdfError(f"{path}: not an XDF file (no 'XDF:' magic)")
    return data


def _chunk_end(data: bytes, pos: int) -> tuple[int, int] | None:
    """(start of tag, end of chunk) of the chunk at ``pos``, or None if absent or torn."""
    if pos >= len(data):
        return None
    nbytes = data[pos]
    fmt = {1: "<B", 4: "<I", 8: "<Q"}.get(nbytes)
    if fmt is None or pos + 1 + nbytes > len(data):
        return None
    length = struct.unpack_from(fmt, data, pos + 1)[0]
    tag_at = pos + 1 + nbytes
    end = tag_at + length
    if length < 2 or end > len(data):
        return None
    return tag_at, end


def valid_length(path: Path) -> int:
    """Length of the file up to the end of its last complete chunk."""
    data = _read_xdf(path)
    pos = 4
    while (end := _chunk_end(data, pos)) is not None:
        pos = end[1]
    return pos


# ----------------------------------------------------------------------------- reading

_TAG_NAMES = {TAG_FILE_HEADER: "FileHeader", TAG_STREAM_HEADER: "StreamHeader",
              TAG_SAMPLES: "Samples", TAG_CLOCK_OFFSET: "ClockOffset",
              TAG_BOUNDARY: "Boundary", TAG_STREAM_FOOTER: "StreamFooter"}


@dataclass(frozen=True)
class XdfCheck:
    """What :func:`check_xdf` found: where the readable part ends, and whether it is whole."""

    valid_length: int  # bytes up to the end of the last complete chunk
    size: int  # bytes in the file
    streams: int  # stream headers
    chunks: int

    @property
    def incomplete(self) -> bool:
        """The file ends in a torn chunk (a crash or a copy cut short), cut off on reading."""
        return self.valid_length < self.size


def _xml(raw: bytes, at: int, what: str) -> ElementTree.Element:
    try:
        return ElementTree.fromstring(raw.decode("utf-8"))
    except (UnicodeDecodeError, ElementTree.ParseError) as exc:
        raise XdfError(f"{what} at byte {at}: not valid XML ({exc})") from None


def _stream_format(info: ElementTree.Element, what: str) -> tuple[int, str]:
    try:
        count = int(info.findtext("channel_count", ""))
        fmt = info.findtext("channel_format", "")
        float(info.findtext("nominal_srate", ""))
    except ValueError as exc:
        raise XdfError(f"{what}: bad channel_count or nominal_srate "
                       f"({exc})") from None
    if count < 1 or (fmt != "string" and fmt not in _NUMERIC):
        raise XdfError(f"{what}: channel_count {count} / channel_format "
                       f"{fmt!r} not usable")
    return count, fmt


def _varint(data: bytes, pos: int, end: int, what: str) -> tuple[int, int]:
    nbytes = data[pos] if pos < end else 0
    fmt = {1: "<B", 4: "<I", 8: "<Q"}.get(nbytes)
    if fmt is None or pos + 1 + nbytes > end:
        raise XdfError(f"{what}: bad length field at byte {pos}")
    return struct.unpack_from(fmt, data, pos + 1)[0], pos + 1 + nbytes


def _check_samples(data: bytes, start: int, end: int, what: str, count: int,
                   fmt: str) -> None:
    """Decode every sample of a Samples chunk (content ``data[start:end]``)."""
    n, pos = _varint(data, start, end, what)
    value_bytes = 0 if fmt == "string" else count * np.dtype(_NUMERIC[fmt]).itemsize
    size = 9 + value_bytes
    if fmt != "string" and n * size == end - pos and (
            n == 0 or np.all(np.frombuffer(data, np.uint8, n * size, pos)[::size] == 8)):
        return  # every sample stamped: the writer's own layout, checked at once
    for _ in range(n):
        if pos >= end or data[pos] not in (0, 8):
            raise XdfError(f"{what}: bad timestamp field at byte {pos}")
        pos += 1 + data[pos]
        if fmt == "string":
            for _ in range(count):
                length, pos = _varint(data, pos, end, what)
                try:
                    data[pos : pos + length].decode("utf-8")
                except UnicodeDecodeError:
                    raise XdfError(f"{what}: a string at byte {pos} is "
                                   "not UTF-8") from None
                pos += length
        else:
            pos += value_bytes
        if pos > end:
            raise XdfError(f"{what}: {n} samples do not fit its length")
    if pos != end:
        raise XdfError(f"{what}: {end - pos} bytes left after {n} samples")


def check_xdf(data: bytes, name: str = "XDF") -> XdfCheck:
    """Check every chunk of an XDF file's bytes; :class:`XdfError` names what and the offset.

    A torn last chunk is not an error (the file is :attr:`XdfCheck.incomplete`); anything
    else that a reader could trip over is: a bad length, an unknown tag, XML that does not
    parse, samples of an undeclared stream or that do not decode.
    """
    if data[:4] != MAGIC:
        raise XdfError(f"{name}: not an XDF file (no 'XDF:' magic at byte 0)")
    formats: dict[int, tuple[int, str]] = {}
    pos, chunks = 4, 0
    while pos < len(data):
        nbytes = data[pos]
        if nbytes not in (1, 4, 8):
            raise XdfError(f"{name}: bad chunk length field at byte {pos}")
        if pos + 1 + nbytes > len(data):
            break  # torn
        length = struct.unpack_from({1: "<B", 4: "<I", 8: "<Q"}[nbytes], data, pos + 1)[0]
        tag_at = pos + 1 + nbytes
        end = tag_at + length
        if length < 2:
            raise XdfError(f"{name}: chunk at byte {pos} is shorter than its tag")
        if end > len(data):
            break  # torn
        tag = struct.unpack_from("<H", data, tag_at)[0]
        what = f"{name}: {_TAG_NAMES.get(tag, 'chunk')}"
        body = tag_at + 2
        if tag not in _TAG_NAMES:
            raise XdfError(f"{name}: unknown chunk tag {tag} at byte {pos}")
        if (chunks == 0) != (tag == TAG_FILE_HEADER):
            raise XdfError(f"{what} at byte {pos}: the file must start with one FileHeader")
        if tag in (TAG_STREAM_HEADER, TAG_SAMPLES, TAG_CLOCK_OFFSET, TAG_STREAM_FOOTER):
            if end - body < 4:
                raise XdfError(f"{what} at byte {pos}: no stream id")
            stream_id = struct.unpack_from("<I", data, body)[0]
            known = stream_id in formats
            if tag == TAG_STREAM_HEADER and known:
                raise XdfError(f"{what} at byte {pos}: stream {stream_id} declared twice")
            if tag != TAG_STREAM_HEADER and not known:
                raise XdfError(f"{what} at byte {pos}: stream {stream_id} was never declared")
        if tag == TAG_FILE_HEADER:
            _xml(data[body:end], pos, what)
        elif tag == TAG_STREAM_HEADER:
            formats[stream_id] = _stream_format(_xml(data[body + 4 : end], pos, what),
                                                f"{what} at byte {pos}")
        elif tag == TAG_SAMPLES:
            _check_samples(data, body + 4, end, f"{what} at byte {pos}", *formats[stream_id])
        elif tag == TAG_CLOCK_OFFSET and end - body != 20:
            raise XdfError(f"{what} at byte {pos}: {end - body} bytes, expected 20")
        elif tag == TAG_BOUNDARY and data[body:end] != BOUNDARY_UUID:
            raise XdfError(f"{what} at byte {pos}: not the boundary signature")
        elif tag == TAG_STREAM_FOOTER:
            _xml(data[body + 4 : end], pos, what)
        chunks += 1
        pos = end
    if chunks == 0:
        raise XdfError(f"{name}: no complete FileHeader (the file ends at byte {len(data)})")
    return XdfCheck(valid_length=pos, size=len(data), streams=len(formats), chunks=chunks)


def load_xdf(path: Path, **kwargs: Any) -> tuple[list[dict[str, Any]], dict[str, Any], XdfCheck]:
    """``pyxdf.load_xdf`` of a file that :func:`check_xdf` passed (a torn tail cut off).

    Returns pyxdf's streams and header and the check, whose ``incomplete`` says whether the
    file was cut short. A damaged file raises :class:`XdfError` with the byte offset.
    """
    import io

    import pyxdf

    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise XdfError(f"{path}: cannot read: {exc.strerror or exc}") from None
    check = check_xdf(data, str(path))
    streams, header = pyxdf.load_xdf(io.BytesIO(data[: check.valid_length]), **kwargs)
    return streams, header, check
