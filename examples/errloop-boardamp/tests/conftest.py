"""The rig the errloop conformance kit runs the driver on: the board emulator behind a pty."""

from __future__ import annotations

import pytest
from errloop_boardamp.emulator import BoardEmulator

from errloop.devices.base import Device
from errloop.testing import Rig


class BoardRig(Rig):
    kind = "amplifier"
    call_timeout_s = 0.5  # the reader reacts within READ_S; reconnects every retry_s

    def __init__(self, folder) -> None:
        self.folder = folder

    def start(self) -> None:
        self.board = BoardEmulator(self.folder).start()

    def stop(self) -> None:
        self.board.close()

    def url(self) -> str:
        return f"boardamp://{self.board.port}?stall_s=0.3&retry_s=0.1"

    def silence(self, device: Device) -> None:
        self.board.mute()

    def resume(self, device: Device) -> None:
        self.board.unmute()

    def lose(self, device: Device) -> None:
        self.board.unplug()

    def restore(self, device: Device) -> None:
        self.board.plug_in()


@pytest.fixture
def errloop_rig(tmp_path):
    return BoardRig(tmp_path)
