"""Vibrotactile cuffs on a serial line (USB-serial board): ``serial:///dev/ttyUSB0?baud=115200``.

The port comes from the context's network: on hardware pyserial's ``serial_for_url``, so
``?port=`` also takes any pyserial URL (``socket://127.0.0.1:7000``, ``rfc2217://...``) for
controllers behind a serial server.
Framing, retries and reconnection are described in ``docs/cuff-protocol.md``; use a
``/dev/serial/by-id/...`` path so that the port keeps its name after a USB re-plug.
"""

from __future__ import annotations

from typing import Any, Self

import serial

from errloop.devices.base import DeviceContext
from errloop.devices.cuffs.cuff_link import (
    LINK_OPTIONS,
    CuffLink,
    CuffTransport,
    TransportError,
    link_options_from_url,
)
from errloop.devices.cuffs.cuff_protocol import DecoderStats, FrameDecoder, Message, encode_frame
from errloop.devices.transport import ByteStream, Network
from errloop.devices.url import DeviceURL

__all__ = ["SerialCuffs", "SerialTransport"]

class SerialTransport(CuffTransport):
    """Framed messages over a serial line from the network; garbage on the line is
    skipped (resync)."""

    def __init__(self, network: Network, port: str, baudrate: int = 115200) -> None:
        self.network, self.port, self.baudrate = network, port, baudrate
        self.description = port
        self.decoder = FrameDecoder()
        self._line: ByteStream | None = None

    @property
    def decoder_stats(self) -> DecoderStats:
        return self.decoder.stats

    def open(self, timeout: float) -> None:
        self._line = self.network.serial(self.port, self.baudrate)
        self.decoder.reset()

    def close(self) -> None:
        line, self._line = self._line, None
        if line is not None:
            line.close()

    def _get_line(self) -> ByteStream:
        if self._line is None:
            raise TransportError(f"{self.port} is not open")
        return self._line

    def send(self, message: Message, timeout: float) -> None:
        self._get_line().write(encode_frame(message), timeout)

    def receive(self, timeout: float) -> list[Message]:
        data = self._get_line().read(4096, timeout)
        return self.decoder.feed(data) if data else []


class SerialCuffs(CuffLink):
    scheme = "serial"
    summary = "cuff controller on a serial port (serial:///dev/ttyUSB0?baud=115200)"

    def __init__(
        self, context: DeviceContext, port: str, baudrate: int = 115200, **options: Any
    ) -> None:
        self.serial_transport = SerialTransport(context.network, port, baudrate)
        super().__init__(context, self.serial_transport, name=f"cuffs:{port}", **options)

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params(LINK_OPTIONS | {"baud", "port"})
        port = url.param("port", str, "") or url.path
        if not port:
            raise url.error("expected a port path (serial:///dev/ttyUSB0) or ?port=")
        baud = url.param("baud", int, 115200)
        if baud not in serial.SerialBase.BAUDRATES:
            raise url.error(f"parameter 'baud'={baud}: not a standard rate (e.g. 115200)")
        return cls(context, port, baud, **link_options_from_url(url))
