"""CRC-16/CCITT-FALSE: the host's binascii.crc_hqx against the firmware's pure-Python table
CRC (what MicroPython runs, and what the host used before), on the same data in one run:
cuff frame bodies (3-9 bytes) and 1 KiB blocks."""

from __future__ import annotations

import binascii
import timeit

import numpy as np

from errloop.firmware import cuff_core

N = 20_000


def _ns_per_item(statement: str, data: list[bytes]) -> float:
    env = {"data": data, "crc_hqx": binascii.crc_hqx, "crc16": cuff_core.crc16}
    best = min(timeit.repeat(statement, globals=env, number=1, repeat=5))
    return best / len(data) * 1e9


def main() -> None:
    rng = np.random.default_rng(0)
    sets = {
        "frame bodies (3-9 B)": [rng.integers(0, 256, size=int(n), dtype=np.uint8).tobytes()
                                 for n in rng.integers(3, 10, size=N)],
        "1 KiB blocks": [rng.integers(0, 256, size=1024, dtype=np.uint8).tobytes()
                         for _ in range(N // 20)],
    }
    print("ns per item, best of 5 runs (the two CRCs agree on every item).\n")
    print("| data | binascii.crc_hqx | cuff_core.crc16 | ratio |")
    print("|---|---|---|---|")
    for name, data in sets.items():
        assert all(cuff_core.crc16(b) == binascii.crc_hqx(b, 0xFFFF) for b in data)
        host = _ns_per_item("for b in data: crc_hqx(b, 0xFFFF)", data)
        firmware = _ns_per_item("for b in data: crc16(b)", data)
        print(f"| {name} | {host:.0f} | {firmware:.0f} | {firmware / host:.1f}× |")
