"""Vibrotactile cuffs on a serial line (USB-serial board): ``serial:///dev/ttyUSB0?baud=115200``.

The port is opened with pyserial's ``serial_for_url``, so ``?port=`` also takes any pyserial
URL (``socket://127.0.0.1:7000``, ``rfc2217://...``) for controllers behind a serial server.
Framing, retries and reconnection are described in ``docs/cuff-protocol.md``; use a
``/dev/serial/by-id/...`` path so that the port keeps its name after a USB re-plug.
"""

from __future__ import annotations

import contextlib
import termios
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
from errloop.devices.url import DeviceURL

__all__ = ["SerialCuffs", "SerialTransport"]

_PORT_ERRORS = (serial.SerialException, OSError, termios.error, ValueError, TypeError)


class SerialTransport(CuffTransport):
    """Framed messages over a pyserial port; garbage on the line is skipped (resync)."""

    def __init__(
        self, port: str, baudrate: int = 115200, read_timeout: float = 0.02,
        write_timeout: float = 0.1,
    ) -> None:
        self.port, self.baudrate = port, baudrate
        self.read_timeout, self.write_timeout = read_timeout, write_timeout
        self.description = port
        self.decoder = FrameDecoder()
        self._serial: serial.SerialBase | None = None

    @property
    def decoder_stats(self) -> DecoderStats:
        return self.decoder.stats

    def open(self, timeout: float) -> None:
        # Fixed timeouts: changing them later reconfigures the port on every call.
        try:
            self._serial = serial.serial_for_url(
                self.port, baudrate=self.baudrate, timeout=self.read_timeout,
                write_timeout=self.write_timeout, exclusive=True,
            )
        except _PORT_ERRORS as exc:
            raise TransportError(f"cannot open {self.port}: {exc}") from exc
        self.decoder.reset()

    def close(self) -> None:
        port, self._serial = self._serial, None
        if port is not None:
            with contextlib.suppress(*_PORT_ERRORS):  # unplugged: nothing left to release
                port.close()

    def _port(self) -> serial.SerialBase:
        if self._serial is None:
            raise TransportError(f"{self.port} is not open")
        return self._serial

    def send(self, message: Message, timeout: float) -> None:
        port = self._port()
        try:
            port.write(encode_frame(message))
        except _PORT_ERRORS as exc:
            raise TransportError(f"{self.port}: {exc}") from exc

    def receive(self, timeout: float) -> list[Message]:
        port = self._port()
        try:
            data = port.read(1)  # waits up to read_timeout
            if data and (waiting := port.in_waiting):
                data += port.read(waiting)
        except _PORT_ERRORS as exc:
            raise TransportError(f"{self.port}: {exc}") from exc
        return self.decoder.feed(data) if data else []


class SerialCuffs(CuffLink):
    scheme = "serial"
    summary = "cuff controller on a serial port (serial:///dev/ttyUSB0?baud=115200)"

    def __init__(
        self, context: DeviceContext, port: str, baudrate: int = 115200, **options: Any
    ) -> None:
        write_timeout = float(options.get("ack_timeout", 0.1))
        self.serial_transport = SerialTransport(port, baudrate, write_timeout=write_timeout)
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
