"""The robot link's per-datagram fast paths compute what the plain code computes."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from errloop.devices.clock_sync import DeviceClockMap
from errloop.devices.ur.robot_link import (
    _PAYLOADS,
    LinkRejected,
    MsgType,
    decode,
    encode,
    state_fields,
)

KEY = b"0123456789abcdef"


def plain_offset(samples, max_drift):
    """The offset as of the latest round trip, from every sample in the window."""
    latest = samples[-1]
    best = min(samples, key=lambda s: s.rtt / 2 + abs(latest.received - s.midpoint) * max_drift)
    return best.offset


@pytest.mark.parametrize("seed", range(6))
def test_the_kept_clock_offset_is_the_offset_of_the_samples(seed):
    rng = np.random.default_rng(seed)
    clock_map, t, samples = DeviceClockMap(window=8), 0.0, []
    for _ in range(200):
        t += float(rng.uniform(0.0, 0.5))
        rtt, offset = float(rng.uniform(1e-4, 0.02)), 3.0 + t * 2e-5
        samples.append(clock_map.add_exchange(t, t + rtt, t + rtt / 2 + offset))
        for _ in range(int(rng.integers(0, 3))):
            assert clock_map.offset == plain_offset(samples[-8:], clock_map.max_drift)
        if rng.random() < 0.02:
            clock_map.reset()
            samples.clear()
            assert clock_map.offset == 0.0


def random_fields(msg_type, rng):
    fields = []
    for count, code in re.findall(r"(\d*)(\D)", _PAYLOADS[msg_type].format.lstrip("!")):
        for _ in range(int(count or 1)):
            if code in "df":
                fields.append(float(np.float32(rng.normal(0.0, 10.0))))
            elif code == "B":
                fields.append(int(rng.integers(0, 3)))  # a valid safety code
            elif code in "iI":
                fields.append(int(rng.integers(0, 1000)))
            else:
                fields.append(int(rng.integers(0, 2**40)))
    return tuple(fields)


@pytest.mark.parametrize("msg_type", [t for t in MsgType if _PAYLOADS[t].size])
def test_every_float_field_and_no_other_is_checked_for_nan_and_infinity(msg_type):
    rng = np.random.default_rng(int(msg_type))
    for _ in range(20):
        fields = random_fields(msg_type, rng)
        assert _PAYLOADS[msg_type].unpack(_PAYLOADS[msg_type].pack(*fields))  # valid layout
        data = encode(KEY, msg_type, 7, 1, 1.0, fields)
        fields = decode(KEY, data).fields
        assert decode(KEY, data).type is msg_type
        for i, value in enumerate(fields):
            if not isinstance(value, float):
                continue
            for bad in (math.nan, math.inf, -math.inf):
                broken = fields[:i] + (bad,) + fields[i + 1:]
                with pytest.raises(LinkRejected, match="not_finite"):
                    decode(KEY, encode(KEY, msg_type, 7, 1, 1.0, broken))


def test_state_fields_of_arrays_and_of_lists_are_the_same_floats():
    rng = np.random.default_rng(3)
    for _ in range(50):
        q, qd, tool = rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)
        args = ("normal", True, True, False, (1, 2), 3, 2, 0.5)
        from_arrays = state_fields(0.25, q, qd, tool, *args)
        from_lists = state_fields(0.25, list(q), list(qd), list(tool), *args)
        assert from_arrays == from_lists
        assert all(type(v) is float for v in from_arrays[:16])
