"""Vibrotactile cuffs on a CAN bus: ``can://virtual/0?node=1``, ``can://socketcan/can0``.

The URL host is the python-can interface, the path its channel. Commands go to the
11-bit id ``0x300 + node``, replies come from ``0x380 + node``; the data bytes are
``CMD | SEQ | PAYLOAD`` (``docs/cuff-protocol.md``). CAN frames carry their own CRC, so
there is no framing layer; a reply with malformed data is counted and dropped.
"""

from __future__ import annotations

from typing import Any, Self

import can

from errloop.devices.base import DeviceContext
from errloop.devices.cuffs.cuff_link import (
    LINK_OPTIONS,
    CuffLink,
    CuffTransport,
    TransportError,
    link_options_from_url,
)
from errloop.devices.cuffs.cuff_protocol import (
    CAN_COMMAND_BASE,
    CAN_REPLY_BASE,
    Message,
    ProtocolError,
    can_data,
    message_from_can,
)
from errloop.devices.transport import FrameChannel, Network
from errloop.devices.url import DeviceURL

__all__ = ["CanCuffs", "CanTransport"]


class CanTransport(CuffTransport):
    """Cuff messages as CAN frames of one controller node, on a bus from the network."""

    def __init__(self, network: Network, interface: str, channel: str, node: int,
                 bitrate: int | None = None) -> None:
        if not 0 <= node <= 0x7F:
            raise ValueError(f"CAN node {node} outside 0-127")
        self.network = network
        self.interface, self.channel, self.node, self.bitrate = interface, channel, node, bitrate
        self.description = f"{interface}:{channel} node {node}"
        self.malformed = 0
        self._bus: FrameChannel | None = None

    def open(self, timeout: float) -> None:
        self._bus = self.network.can_bus(self.interface, self.channel,
                                         [CAN_REPLY_BASE + self.node], self.bitrate)

    def close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.close()

    def _get_bus(self) -> FrameChannel:
        if self._bus is None:
            raise TransportError(f"CAN {self.description} is not open")
        return self._bus

    def send(self, message: Message, timeout: float) -> None:
        frame = can.Message(
            arbitration_id=CAN_COMMAND_BASE + self.node, data=can_data(message),
            is_extended_id=False,
        )
        self._get_bus().send(frame, timeout)

    def receive(self, timeout: float) -> list[Message]:
        bus = self._get_bus()
        out: list[Message] = []
        frame = bus.recv(timeout)
        while frame is not None:
            if frame.arbitration_id == CAN_REPLY_BASE + self.node and not frame.is_error_frame:
                try:
                    out.append(message_from_can(frame.data))
                except ProtocolError:
                    self.malformed += 1
            frame = bus.recv(0.0)
        return out


class CanCuffs(CuffLink):
    scheme = "can"
    summary = "cuff controller on a CAN bus (can://virtual/0?node=1, can://socketcan/can0)"

    def __init__(
        self, context: DeviceContext, interface: str, channel: str, node: int = 1,
        bitrate: int | None = None, **options: Any,
    ) -> None:
        transport = CanTransport(context.network, interface, channel, node, bitrate)
        super().__init__(context, transport, name=f"cuffs:can:{channel}:{node}", **options)

    @classmethod
    def from_url(cls, url: DeviceURL, context: DeviceContext) -> Self:
        url.check_params(LINK_OPTIONS | {"node", "bitrate"})
        if not url.host:
            raise url.error("expected the python-can interface as host, e.g. can://virtual/0")
        channel = url.path.lstrip("/")
        if not channel:
            raise url.error("expected the channel as path, e.g. can://socketcan/can0")
        node = url.param("node", int, 1)
        if not 0 <= node <= 0x7F:
            raise url.error(f"parameter 'node'={node}: expected 0-127")
        bitrate = url.param("bitrate", int, 0) or None
        return cls(context, url.host, channel, node, bitrate, **link_options_from_url(url))
