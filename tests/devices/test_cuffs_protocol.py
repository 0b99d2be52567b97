"""The cuff wire protocol: framing, resync, payloads, clock mapping, fuzzing."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from errloop.core.runtime.clock import VirtualClock
from errloop.devices.base import DEFAULT_SITES
from errloop.devices.clock_sync import DeviceClockMap
from errloop.devices.cuffs.cuff_protocol import (
    ACK_FLAG,
    MAX_PAYLOAD,
    START,
    U32,
    Command,
    ErrorCode,
    FrameDecoder,
    Message,
    ProtocolError,
    can_data,
    crc16,
    decode_ack,
    decode_vibrate,
    encode_frame,
    encode_vibrate,
    mask_to_sites,
    message_from_can,
    sites_to_mask,
    unwrap_u32,
)
from errloop.sims.emulators.cuff_controller import CuffController

messages = st.builds(
    Message,
    seq=st.integers(0, 255),
    command=st.integers(0, 255),
    payload=st.binary(max_size=MAX_PAYLOAD),
)


def test_crc_check_value():
    assert crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE catalogue check value


def test_frame_layout():
    frame = encode_frame(Message(seq=7, command=Command.VIBRATE, payload=b"\x03\xff\xe8\x03"))
    assert frame[:5] == bytes((START, 4, 7, 0x01, 0x03))
    assert len(frame) == 6 + 4
    assert int.from_bytes(frame[-2:], "little") == crc16(frame[1:-2])


@given(st.lists(messages, max_size=8), st.integers(1, 7))
def test_frames_round_trip_in_any_chunking(batch, chunk):
    stream = b"".join(encode_frame(m) for m in batch)
    decoder = FrameDecoder()
    out = []
    for i in range(0, len(stream), chunk):
        out.extend(decoder.feed(stream[i : i + chunk]))
    assert out == batch
    assert decoder.stats.discarded_bytes == 0


@given(st.lists(messages, min_size=1, max_size=5), st.lists(st.binary(max_size=20), min_size=1))
def test_resync_after_garbage(batch, garbage):
    """Garbage between frames costs only garbage; every frame after it is decoded."""
    decoder = FrameDecoder()
    pairs = zip(garbage * len(batch), batch, strict=False)
    stream = b"".join(g + encode_frame(m) for g, m in pairs)
    decoded = decoder.feed(stream)
    # Garbage may by chance contain a valid frame; the real ones must all be there, in order.
    it = iter(decoded)
    assert all(any(d == m for d in it) for m in batch)


def test_corrupted_frame_is_skipped_and_the_next_one_kept():
    good = Message(1, Command.PING)
    bad = bytearray(encode_frame(Message(2, Command.STATUS)))
    bad[3] ^= 0x10
    decoder = FrameDecoder()
    assert decoder.feed(bytes(bad) + encode_frame(good)) == [good]
    assert decoder.stats.crc_errors == 1


def test_impossible_length_resyncs():
    good = Message(3, Command.VERSION)
    decoder = FrameDecoder()
    assert decoder.feed(bytes((START, 200)) + encode_frame(good)) == [good]
    assert decoder.stats.bad_lengths == 1


def test_truncated_frame_waits_then_completes():
    frame = encode_frame(Message(4, Command.STOP_ALL))
    decoder = FrameDecoder()
    assert decoder.feed(frame[:-1]) == []
    assert decoder.feed(frame[-1:]) == [Message(4, Command.STOP_ALL)]


def test_fuzz_decoder_100k_random_strings():
    """>= 100k random byte strings: no exception, bounded buffer, and it still decodes after."""
    rng = np.random.default_rng(1)
    decoder = FrameDecoder()
    lengths = rng.integers(0, 48, size=100_000)
    blob = rng.integers(0, 256, size=int(lengths.sum()), dtype=np.uint8).tobytes()
    # Bias towards the start byte and small lengths so that many candidate frames are checked.
    blob = bytes(START if b % 11 == 0 else b for b in blob)
    pos, decoded = 0, 0
    for n in lengths:
        out = decoder.feed(blob[pos : pos + n])
        pos += n
        decoded += len(out)
        assert all(len(m.payload) <= MAX_PAYLOAD for m in out)
        assert len(decoder.pending) < 6 + MAX_PAYLOAD
    assert decoder.stats.bad_lengths + decoder.stats.crc_errors > 10_000
    assert decoder.feed(encode_frame(Message(9, Command.PING)) * 2)[-1] == Message(9, Command.PING)


def test_fuzz_controller_and_payload_decoders_100k():
    """Random messages at the controller logic and the payload decoders: errors, never crashes."""
    rng = np.random.default_rng(2)
    controller = CuffController(VirtualClock())
    commands = [*range(8), 0x7F, 0x81, 0xFF]
    codes = set(ErrorCode)
    n = 100_000
    lengths = rng.integers(0, MAX_PAYLOAD + 1, size=n)
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    blob = rng.integers(0, 256, size=int(offsets[-1]), dtype=np.uint8).tobytes()
    seqs = rng.integers(0, 256, size=n).tolist()
    picks = rng.choice(commands, size=n).tolist()
    for i in range(n):
        payload = blob[offsets[i] : offsets[i + 1]]
        message = Message(seqs[i], picks[i], payload)
        reply = controller.handle(message)
        if message.is_reply:
            assert reply is None
            continue
        assert reply is not None and reply.seq == message.seq
        if reply.command == Command.ERROR:
            assert decode_ack(reply.payload, 2).data[1] in codes
        else:
            assert reply.command == message.command | ACK_FLAG
        for decode in (decode_vibrate, lambda p: decode_ack(p, 2), message_from_can):
            with contextlib.suppress(ProtocolError):
                decode(payload if i % 2 else payload + payload)
    assert controller.stats.errors > 0 and controller.stats.vibrations > 0


@pytest.mark.parametrize(
    ("command", "payload", "code"),
    [
        (0x42, b"", ErrorCode.UNKNOWN_COMMAND),
        (Command.VIBRATE, b"\x01\x02", ErrorCode.BAD_LENGTH),
        (Command.PING, b"\x00", ErrorCode.BAD_LENGTH),
        (Command.VIBRATE, encode_vibrate(0x10, 1.0, 1.0), ErrorCode.BAD_SITE),
        (Command.VIBRATE, b"\x01\xff\x00\x00", ErrorCode.BAD_ARGUMENT),
    ],
)
def test_error_replies(command, payload, code):
    controller = CuffController(VirtualClock())
    reply = controller.handle(Message(5, command, payload))
    assert reply.command == Command.ERROR and reply.request_command == command
    assert decode_ack(reply.payload, 2).data == bytes((command, code))


def test_payload_validation():
    with pytest.raises(ProtocolError, match="intensity"):
        encode_vibrate(1, 1.2, 1.0)
    with pytest.raises(ProtocolError, match="duration"):
        encode_vibrate(1, 1.0, 70.0)
    with pytest.raises(ProtocolError, match="mask"):
        encode_vibrate(0, 1.0, 1.0)
    with pytest.raises(ProtocolError, match="exceeds"):
        Message(1, 1, b"1234567")
    assert decode_vibrate(encode_vibrate(0b1010, 0.5, 1.0)).duration_ms == 1000


def test_site_masks():
    assert sites_to_mask(["right_wrist", "right_ankle"], DEFAULT_SITES) == 0b1001
    assert mask_to_sites(0b0110, DEFAULT_SITES) == ("left_wrist", "left_ankle")
    with pytest.raises(ValueError, match="unknown site"):
        sites_to_mask(["elbow"], DEFAULT_SITES)


@given(messages)
def test_can_mapping_round_trip(message):
    data = can_data(message)
    assert 2 <= len(data) <= 8
    assert message_from_can(data) == message


def test_duplicate_is_answered_from_the_cache():
    clock = VirtualClock()
    controller = CuffController(clock)
    request = Message(9, Command.VIBRATE, encode_vibrate(1, 1.0, 1.0))
    first = controller.handle(request)
    assert controller.handle(request) == first
    assert (controller.stats.vibrations, controller.stats.duplicates) == (1, 1)
    other = Message(9, Command.VIBRATE, encode_vibrate(2, 1.0, 1.0))  # same seq, new command
    controller.handle(other)
    assert controller.stats.vibrations == 2


@pytest.mark.parametrize("reference", [0, U32 - 5, U32 + 5, 7 * U32 + 123])
def test_unwrap(reference):
    for true in (reference - 1000, reference, reference + 1000):
        if true >= 0:
            assert unwrap_u32(true % U32, reference) == true


def test_clock_map_follows_offset_and_wrap():
    clock_map = DeviceClockMap()
    offset = U32 * 1e-6 - 0.5  # the device clock wraps half a second into the test
    rng = np.random.default_rng(3)
    for k in range(40):
        sent = 10.0 + 0.05 * k
        delay_out, delay_back = rng.uniform(0.0002, 0.003, size=2)
        device_us = round((sent + delay_out + offset) * 1e6)
        clock_map.add(sent, sent + delay_out + delay_back, device_us % U32)
    t = 11.9
    raw = round((t + offset) * 1e6) % U32
    assert abs(clock_map.to_session(raw, t + 0.01) - t) <= clock_map.uncertainty + 1e-6
    assert clock_map.uncertainty < 0.003
    with pytest.raises(ValueError, match="before the request"):
        clock_map.add(2.0, 1.0, 0)
    clock_map.reset()
    with pytest.raises(RuntimeError, match="not synchronised"):
        clock_map.to_session(raw, t)


def test_clock_map_prefers_fresh_samples_when_the_device_drifts():
    """A fast but old round trip loses to a slower fresh one once drift outweighs it."""
    drift = 200e-6  # the device clock runs 200 ppm fast
    clock_map = DeviceClockMap(max_drift_ppm=250.0)

    def device_us(t):
        return round((100.0 + t * (1 + drift)) * 1e6)

    clock_map.add(0.0, 0.0001, device_us(0.00005))  # excellent round trip at t = 0
    for k in range(1, 15):  # ordinary round trips (1 ms) later on
        t = 5.0 * k
        clock_map.add(t, t + 0.001, device_us(t + 0.0005))
    t = 70.0
    mapped = clock_map.to_session(device_us(t) % U32, t)
    assert abs(mapped - t) < 0.001  # the old sample alone would be off by 14 ms
    assert clock_map.uncertainty_at(t) <= 0.0005 + 0.0025
    assert abs(mapped - t) <= clock_map.uncertainty_at(t)
