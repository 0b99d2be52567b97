"""Cuff command latency: command sent -> start acknowledged, over a pty and a virtual CAN bus;
and what a link costs in virtual time (the board and the driver in memory).

The real drivers talk to the controller emulator. "acknowledged start" is the start time
the controller reports, mapped onto the session clock, minus the time the command was
sent; "round trip" is until the driver has the acknowledgement in hand (``vibrate``
returns). The emulator starts motors at once, so the first is the transport's one-way
latency plus the emulator's processing.
"""

from __future__ import annotations

import tempfile
import time
import uuid

import numpy as np
from tqdm import tqdm

from errloop.core.runtime.clock import VirtualClock, WallClock
from errloop.core.runtime.events import EventBus, EventLog, VibrationStarted
from errloop.devices.base import DeviceContext
from errloop.devices.registry import create_device
from errloop.devices.transport import MemoryNetwork
from errloop.sims.emulators.cuff_controller import CuffController
from errloop.sims.emulators.cuff_emulator import (
    CanCuffEmulator,
    CuffEmulator,
    MemoryCanCuffEmulator,
    MemorySerialCuffEmulator,
    PtyCuffEmulator,
)

N = 2000
VIRTUAL_TRIALS = 240  # 600 s of session, a 1 s vibration every 2.5 s


def _measure(transport: str, tmp: str) -> dict[str, float]:
    clock, bus = WallClock(), EventBus()
    log = EventLog(bus, VibrationStarted)
    controller = CuffController(clock, drift_ppm=50.0)
    if transport == "pty":
        emulator: CuffEmulator = PtyCuffEmulator(controller, tmp)
        url = f"serial://{emulator.port}?baud=115200"
    else:
        channel = f"bench-{uuid.uuid4().hex[:6]}"
        emulator = CanCuffEmulator(controller, channel)
        url = f"can://virtual/{channel}"
    round_trips = []
    with emulator:
        cuffs = create_device("vibrotactile", url, DeviceContext(clock, bus))
        with cuffs:
            for trial in tqdm(range(N), desc=transport, leave=False):
                t0 = clock.now()
                cuffs.vibrate(["left_wrist"], 0.005, trial=trial)
                round_trips.append(clock.now() - t0)
            uncertainty = cuffs.clock_map.uncertainty
            retries = cuffs.stats.retries
    events = log.of_type(VibrationStarted)
    felt = controller.felt.entries
    ack = np.array([e.t - e.sent_t for e in events])
    error = np.array([e.t - f.t for e, f in zip(events, felt, strict=True)])
    rtt = np.array(round_trips)
    return {
        "ack_p50": np.percentile(ack, 50), "ack_p99": np.percentile(ack, 99),
        "rtt_p50": np.percentile(rtt, 50), "rtt_p99": np.percentile(rtt, 99),
        "err_p99": np.percentile(np.abs(error), 99), "uncertainty": uncertainty,
        "retries": retries,
    }


def _virtual_cpu_s(transport: str) -> float:
    """CPU seconds (all threads) for VIRTUAL_TRIALS vibrations on the session clock."""
    clock, bus = VirtualClock(), EventBus()
    started = time.process_time()
    with clock.participant():
        net = MemoryNetwork(clock, latency_s=0.0003)
        controller = CuffController(clock, start_latency_s=0.002)
        if transport == "serial":
            board: CuffEmulator = MemorySerialCuffEmulator(controller, net, "/dev/ttyUSB0")
            url = "serial:///dev/ttyUSB0"
        else:
            board = MemoryCanCuffEmulator(controller, net, "can0", interface="socketcan")
            url = "can://socketcan/can0"
        cuffs = create_device("vibrotactile", url, DeviceContext(clock, bus, network=net))
        with board, cuffs:
            for trial in range(1, VIRTUAL_TRIALS + 1):
                cuffs.vibrate_direction("right", 1.0, trial=trial)
                clock.sleep(2.5)
    return time.process_time() - started


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        results = {name: _measure(name, tmp) for name in ("pty", "can")}
    print(f"{N} vibration commands per transport, real driver against the emulator.\n")
    print("| measure (ms) | serial over pty | CAN (python-can virtual) |")
    print("|---|---|---|")
    rows = [
        ("command -> acknowledged start, p50", "ack_p50"),
        ("command -> acknowledged start, p99", "ack_p99"),
        ("command -> ack in hand (round trip), p50", "rtt_p50"),
        ("command -> ack in hand (round trip), p99", "rtt_p99"),
        ("|mapped start - true start|, p99", "err_p99"),
        ("clock-map error bound at the end of the run", "uncertainty"),
    ]
    for label, key in rows:
        pty, can = results["pty"][key] * 1e3, results["can"][key] * 1e3
        print(f"| {label} | {pty:.3f} | {can:.3f} |")
    print(f"| retries (count) | {results['pty']['retries']} | {results['can']['retries']} |")
    session_s = VIRTUAL_TRIALS * 2.5
    print(f"\nIn virtual time, {session_s:.0f} s of session ({VIRTUAL_TRIALS} vibrations), the "
          "real driver against the board in memory.\n")
    print("| measure | serial | CAN |")
    print("|---|---|---|")
    cpu = {name: _virtual_cpu_s(name) for name in ("serial", "can")}
    print(f"| CPU s (all threads) | {cpu['serial']:.3f} | {cpu['can']:.3f} |")
    print(f"| session s per CPU s | {session_s / cpu['serial']:.0f} | "
          f"{session_s / cpu['can']:.0f} |")
