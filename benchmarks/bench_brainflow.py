"""BrainFlow amplifier: read latency next to polling BrainFlow directly, and ingest throughput.

Latency: how long after BrainFlow stamped a sample's arrival (its Unix time, mapped onto
the session clock for the driver) a reader has it in hand: through the driver (its poll
thread, clock map, dejitter and queue), and polling BrainFlow directly. Both read
BrainFlow's synthetic board (250 Hz, 16 EEG channels), one after the other, each for the
same time, the reader polling every 20 ms. Also: how far the driver's dejittered times
lie before the arrivals. Throughput: the driver's per-chunk work (clock map, counter check,
dejitter, queue) on in-memory board rows, as samples per second.
"""

from __future__ import annotations

import threading
import time
import warnings

import numpy as np

READ_S = 5.0
POLL_S = 0.02


def _percentiles(lat: np.ndarray) -> str:
    p50, p95 = np.percentile(lat * 1e3, [50, 95])
    return f"p50 {p50:.1f} ms, p95 {p95:.1f} ms, max {lat.max() * 1e3:.1f} ms"


def _driver_latency() -> tuple[np.ndarray, np.ndarray]:
    from errloop.core.runtime.clock import WallClock
    from errloop.core.runtime.events import EventBus
    from errloop.devices.base import DeviceContext
    from errloop.devices.registry import create_device

    clock = WallClock()
    amp = create_device("amplifier", "brainflow://?board=synthetic",
                        DeviceContext(clock, EventBus()))
    arrivals: list[np.ndarray] = []
    dejitter = amp._dejitter

    def recording_arrivals(indices: np.ndarray, times: np.ndarray) -> np.ndarray:
        arrivals.append(np.array(times))
        return dejitter(indices, times)

    amp._dejitter = recording_arrivals
    amp.open()
    read_at, stamps = [], []
    wait = threading.Event()
    try:
        deadline = time.monotonic() + READ_S
        while time.monotonic() < deadline:
            chunk = amp.read(timeout=0.0)
            read_at.extend([clock.now()] * len(chunk))
            stamps.extend(chunk.timestamps)
            wait.wait(POLL_S)
    finally:
        amp.close()
    arrived = np.concatenate(arrivals)[: len(read_at)]
    return np.asarray(read_at) - arrived, arrived - np.asarray(stamps)


def _brainflow_latency() -> np.ndarray:
    from brainflow.board_shim import BoardIds, BoardShim, BrainFlowInputParams

    board = BoardIds.SYNTHETIC_BOARD.value
    row = BoardShim.get_timestamp_channel(board)
    shim = BoardShim(board, BrainFlowInputParams())
    shim.prepare_session()
    shim.start_stream(45000)
    lat = []
    wait = threading.Event()
    try:
        deadline = time.monotonic() + READ_S
        while time.monotonic() < deadline:
            data = shim.get_board_data()
            now = time.time()
            lat.extend(now - data[row])
            wait.wait(POLL_S)
    finally:
        shim.stop_stream()
        shim.release_session()
    return np.asarray(lat)


def _throughput(chunk: int = 25, seconds: float = 600.0) -> tuple[float, float]:
    from brainflow.board_shim import BoardIds, BoardShim

    from errloop.core.runtime.clock import WallClock
    from errloop.core.runtime.events import EventBus
    from errloop.devices.amplifiers.brainflow_amplifier import BrainFlowAmplifier
    from errloop.devices.base import DeviceContext

    descr = BoardShim.get_board_descr(BoardIds.SYNTHETIC_BOARD.value)
    amp = BrainFlowAmplifier(DeviceContext(WallClock(), EventBus()),
                             BoardIds.SYNTHETIC_BOARD.value, buffer_s=seconds)
    n = int(seconds * descr["sampling_rate"])
    rows = np.zeros((descr["num_rows"], n))
    rows[descr["package_num_channel"]] = np.arange(n) % 256
    rows[descr["timestamp_channel"]] = time.time() + np.arange(n) / descr["sampling_rate"]
    rows[descr["eeg_channels"]] = np.random.default_rng(0).normal(size=(16, n))
    amp._sync()
    start = time.perf_counter()
    for i in range(0, n, chunk):
        amp._ingest(rows[:, i:i + chunk])
    wall = time.perf_counter() - start
    return n / wall, seconds / wall


def main() -> None:
    warnings.filterwarnings("ignore", message="pkg_resources is deprecated")
    from brainflow.board_shim import BoardShim

    BoardShim.disable_board_logger()
    (ours, before), theirs = _driver_latency(), _brainflow_latency()
    rate, speed = _throughput()
    rows = [
        (f"errloop brainflow:// read latency ({len(ours)} samples)", _percentiles(ours)),
        (f"BrainFlow get_board_data polled directly ({len(theirs)} samples)",
         _percentiles(theirs)),
        ("median latency ratio (errloop / direct)",
         f"{np.median(ours) / np.median(theirs):.2f}"),
        ("dejittered time before the arrival", _percentiles(before)),
        ("driver ingest throughput (25-sample chunks, 16 ch)",
         f"{rate:,.0f} samples/s ({speed:,.0f}x the board's 250 Hz)"),
    ]
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


if __name__ == "__main__":
    main()
