"""What the kit does not check: the framing, the registry entry point, the board's values."""

from __future__ import annotations

import random
import threading

import numpy as np
import pytest
from errloop_boardamp.amplifier import BoardAmplifier
from errloop_boardamp.emulator import BURST, DEFAULT_INFO, BoardEmulator
from errloop_boardamp.framing import (
    DATA,
    INFO,
    SYNC,
    Decoder,
    data_payload,
    encode,
    info_payload,
    parse_data,
    parse_info,
)

from errloop.core.runtime.clock import VirtualClock, WallClock
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext, DeviceError
from errloop.devices.registry import available_devices, create_device


def test_frames_survive_any_chunking_and_garbage_between_them():
    rng = random.Random(7)
    for _ in range(200):
        frames = [(DATA, data_payload(k, [rng.uniform(-3000, 3000) for _ in range(8)]))
                  for k in range(rng.randint(1, 20))]
        stream = bytearray()
        for kind, payload in frames:
            stream += bytes(rng.randrange(256) for _ in range(rng.randint(0, 6))).replace(
                SYNC[:1], b"")  # noise without a sync byte cannot start a false frame
            stream += encode(kind, payload)
        decoder, got, i = Decoder(), [], 0
        while i < len(stream):
            step = rng.randint(1, 40)
            got += decoder.feed(bytes(stream[i:i + step]))
            i += step
        assert got == frames


def test_a_damaged_frame_is_skipped_and_the_next_one_kept():
    good, bad = encode(DATA, data_payload(1, [0.0] * 8)), bytearray(encode(DATA, data_payload(
        2, [5.0] * 8)))
    bad[7] ^= 0x10
    assert Decoder().feed(bytes(bad) + good) == [(DATA, data_payload(1, [0.0] * 8))]


def test_payloads_round_trip_at_the_board_resolution():
    assert parse_info(info_payload(DEFAULT_INFO)) == DEFAULT_INFO
    values = np.linspace(-3000, 3000, 8)
    counter, microvolts = parse_data(data_payload(2**32 + 5, values), 8)
    assert counter == 5 and np.allclose(microvolts, values, atol=0.05)
    assert encode(INFO, b"")[:2] == SYNC


def test_the_entry_point_registers_the_scheme():
    entry, = [e for e in available_devices() if e.scheme == "boardamp"]
    assert entry.kind == "amplifier" and entry.origin == "errloop-boardamp"
    assert entry.load() is BoardAmplifier


def test_samples_are_the_boards_values(errloop_rig):
    errloop_rig.start()
    try:
        amp = create_device("amplifier", errloop_rig.url(), DeviceContext(WallClock(), EventBus()))
        with amp:
            assert amp.channel_names == DEFAULT_INFO.channels and amp.sampling_rate == 250
            got = []
            while sum(map(len, got)) < 50:
                got.append(amp.read(1.0))
        data = np.concatenate([c.data for c in got])[:50]
        t = np.arange(50) / 250
        expected = (10 + 2 * np.arange(8)) * np.sin(2 * np.pi * 10 * t)[:, None]
        assert np.allclose(data, expected, atol=0.05)
    finally:
        errloop_rig.stop()


def test_bad_urls_and_the_virtual_clock_are_refused(tmp_path):
    context = DeviceContext(WallClock(), EventBus())
    with pytest.raises(ValueError, match="serial port"):
        create_device("amplifier", "boardamp://", context)
    with pytest.raises(ValueError, match="unknown parameter"):
        create_device("amplifier", "boardamp:///dev/ttyUSB0?rate=9", context)
    with pytest.raises(DeviceError, match="cannot open"):
        create_device("amplifier", f"boardamp://{tmp_path}/none", context).open(1.0)
    virtual = create_device("amplifier", "boardamp:///dev/null",
                            DeviceContext(VirtualClock(), EventBus()))
    with pytest.raises(DeviceError, match="real-time"):
        virtual.open(1.0)


def test_the_board_survives_its_cable_pulled_at_any_moment(tmp_path):
    """Unplugging closes the pty the board's thread is about to wait on or read, and a new
    pty may get the old one's number."""
    board, rng, pause = BoardEmulator(tmp_path).start(), random.Random(3), threading.Event()
    try:
        for _ in range(300):
            pause.wait(rng.uniform(0, BURST / DEFAULT_INFO.rate))  # any moment of its loop
            board.unplug()
            board.plug_in()
            assert board.error is None, board.error
        amp = create_device("amplifier", f"boardamp://{board.port}",
                            DeviceContext(WallClock(), EventBus()))
        with amp:
            assert amp.read(1.0) is not None
    finally:
        board.close()
