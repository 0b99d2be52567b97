"""CAN-only cuff behaviour on python-can's virtual bus: ids, malformed frames, URLs."""

from __future__ import annotations

import can
import numpy as np
import pytest
from cuffs_harness import rig

from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import EventBus, VibrationStarted
from errloop.devices.base import DeviceContext
from errloop.devices.cuffs.can_cuffs import CanCuffs
from errloop.devices.cuffs.cuff_protocol import CAN_COMMAND_BASE, CAN_REPLY_BASE, Command
from errloop.devices.registry import create_device
from errloop.devices.url import DeviceURLError

pytestmark = pytest.mark.timeout(60)


def test_frames_use_the_documented_ids(tmp_path):
    with rig("can", tmp_path) as r:
        channel = r.cuffs.transport.channel
        with can.Bus(interface="virtual", channel=channel) as sniffer:
            r.cuffs.vibrate(["right_wrist"], 0.5)
            seen = []
            while (frame := sniffer.recv(1.0)) is not None:
                seen.append(frame)
                if frame.arbitration_id == CAN_REPLY_BASE + 5 and frame.data[0] == 0x81:
                    break
        vibrate = next(f for f in seen if f.arbitration_id == CAN_COMMAND_BASE + 5
                       and f.data[0] == Command.VIBRATE)
        assert not vibrate.is_extended_id
        assert bytes(vibrate.data[2:]) == bytes((0b0001, 255)) + (500).to_bytes(2, "little")
        ack = seen[-1]
        assert ack.data[1] == vibrate.data[1]  # same sequence number
        assert len(ack.data) == 2 + 4 + 1 and ack.data[-1] == 0b0001


def test_malformed_and_foreign_frames_are_ignored(tmp_path):
    rng = np.random.default_rng(8)
    with rig("can", tmp_path) as r:
        r.emulator.send_raw(*(
            rng.integers(0, 256, size=int(rng.integers(0, 9)), dtype=np.uint8).tobytes()
            for _ in range(1000)
        ))
        with can.Bus(interface="virtual", channel=r.cuffs.transport.channel) as other:
            other.send(can.Message(arbitration_id=CAN_REPLY_BASE + 6, data=b"\x83\x01\0\0\0\0"))
        r.cuffs.vibrate(["left_ankle"], 0.05, trial=3)
        assert r.log.of_type(VibrationStarted)[-1].trial == 3
        assert r.cuffs.transport.malformed > 0
        assert r.cuffs.link_state == "ok"


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("can:///0", "interface as host"),
        ("can://virtual", "channel as path"),
        ("can://virtual/0?node=200", "expected 0-127"),
        ("can://virtual/0?nodes=1", "unknown parameter"),
    ],
)
def test_url_errors(url, message):
    with pytest.raises(DeviceURLError, match=message):
        create_device("vibrotactile", url, DeviceContext(WallClock(), EventBus()))


def test_url_options():
    cuffs = create_device("vibrotactile", "can://socketcan/can0?node=3&bitrate=500000",
                          DeviceContext(WallClock(), EventBus()))
    assert isinstance(cuffs, CanCuffs)
    transport = cuffs.transport
    assert (transport.interface, transport.channel, transport.node, transport.bitrate) == (
        "socketcan", "can0", 3, 500000)
