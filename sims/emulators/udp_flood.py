"""An unauthenticated datagram flood at a robot server: what the link must shrug off.

``python -m errloop.sims.emulators.udp_flood HOST PORT SECONDS [SESSION [RATE]]`` sends, at
``RATE`` datagrams/s (0, the default: as fast as one process can), a mix of random bytes,
datagrams with the right magic and a forged tag, and well-formed headers of a live session
(``SESSION``, learnt by watching the wire) with a forged tag — the kind that would cost the
server an HMAC each. Prints the number sent.
"""

from __future__ import annotations

import socket
import sys
import time

import numpy as np

from errloop.devices.ur.robot_link import HEADER, MAGIC, PROTOCOL_VERSION, TAG_SIZE, MsgType

__all__ = ["flood", "flood_datagrams"]


def flood_datagrams(session: int, n: int = 512, seed: int = 0) -> list[bytes]:
    """``n`` distinct junk datagrams, a third of each kind."""
    rng = np.random.default_rng(seed)
    out: list[bytes] = []
    for i in range(n):
        kind = i % 3
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(1, 200))))
        elif kind == 1:
            out.append(MAGIC + rng.bytes(int(rng.integers(60, 140))))
        else:
            header = HEADER.pack(MAGIC, PROTOCOL_VERSION, int(MsgType.HEARTBEAT), session,
                                 int(rng.integers(1, 2**62)), 0.0, 0)
            out.append(header + rng.bytes(TAG_SIZE))
    return out


def flood(target: tuple[str, int], seconds: float, session: int = 1, rate: float = 0) -> int:
    """Send junk at ``target`` for ``seconds`` of wall time; returns how many were sent."""
    datagrams = flood_datagrams(session)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    try:
        start = time.monotonic()
        end = start + seconds
        while (now := time.monotonic()) < end:
            if rate and sent > rate * (now - start):  # ahead of the rate: wait a little
                time.sleep(min(0.001, end - now))
                continue
            for data in datagrams:
                try:
                    sock.sendto(data, target)
                except OSError:  # ICMP port unreachable or a full buffer: keep going
                    continue
                sent += 1
    finally:
        sock.close()
    return sent


def main(argv: list[str]) -> int:
    if not 3 <= len(argv) <= 5:
        print("usage: python -m errloop.sims.emulators.udp_flood"
              " HOST PORT SECONDS [SESSION [RATE]]",
              file=sys.stderr)
        return 2
    session = int(argv[3]) if len(argv) > 3 else 1
    rate = float(argv[4]) if len(argv) > 4 else 0.0
    print(flood((argv[0], int(argv[1])), float(argv[2]), session, rate), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
