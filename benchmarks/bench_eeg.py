"""Synthetic EEG throughput and LSL end-to-end latency (ours next to mne-lsl's StreamLSL).

Latency: the outlet pushes 8-sample chunks stamped as an amplifier would, each sample at its
acquisition time, so a chunk's first sample is 7/256 s older than the push. "Push ->
available" is measured per sample, from the push of its chunk to the moment a reader's
``read``/``get_data`` returned it. The age of the newest sample at each read (now - its
stamp) is shown too: it adds the 27 ms of acquisition age whenever a read ends on the first
sample of a chunk, which a reader that wakes on the first sample does (ours), and one that
polls every millisecond seldom does (mne-lsl). Both readers read the same stream at the same
time.
"""

from __future__ import annotations

import os
import threading
import time
import uuid
from pathlib import Path

import numpy as np

os.environ.setdefault("LSLAPICFG", str(Path(__file__).resolve().parent.parent / "configs"
                                       / "lsl_api.cfg"))

FS = 256.0
SESSION_S = 3000.0


def _generator() -> list[tuple[str, str]]:
    from errloop.sims.subjects.eeg import simulate_training
    from errloop.sims.subjects.presets import subject_eeg

    rows = []
    eeg = subject_eeg("S01")
    n = int(SESSION_S * FS)
    for k in range(1, int(SESSION_S / 2.5)):
        eeg.add_response(k * 2.5 * FS, k % 4 == 0)
    start = time.perf_counter()
    eeg.samples(0, n)
    wall = time.perf_counter() - start
    rows.append((f"{SESSION_S:.0f} s x 16 ch @ 256 Hz with 1200 responses: wall time",
                 f"{wall:.2f} s"))
    rows.append(("generator throughput",
                 f"{n / wall:,.0f} samples/s ({SESSION_S / wall:,.0f}x real time)"))
    start = time.perf_counter()
    simulate_training(subject_eeg("S02"), n_trials=600)
    rows.append(("600-trial training recording (1500 s)",
                 f"{time.perf_counter() - start:.2f} s"))
    return rows


def _latency(seconds: float = 10.0, chunk: int = 8) -> list[tuple[str, str]]:
    import pylsl
    from mne_lsl.stream import StreamLSL

    from errloop.core.decoding.montage import PAPER_MONTAGE
    from errloop.core.runtime.clock import WallClock
    from errloop.core.runtime.events import EventBus
    from errloop.devices.amplifiers.lsl_amplifier import LSLAmplifier
    from errloop.devices.base import DeviceContext
    from errloop.devices.lsl.lsl_outlet import EEGOutlet

    name = f"errloop-bench-{uuid.uuid4().hex[:8]}"
    outlet = EEGOutlet(name, PAPER_MONTAGE, FS, source_id=name)
    ours = LSLAmplifier(DeviceContext(WallClock(), EventBus()), stream_name=name)
    theirs = StreamLSL(bufsize=5, name=name, source_id=name)
    pushed: list[float] = []  # each chunk's push time = its last sample's stamp
    ours_seen: list[tuple[float, np.ndarray]] = []  # (when read returned, stamps it returned)
    theirs_seen: list[tuple[float, np.ndarray]] = []
    stop = threading.Event()
    try:
        ours.open(5.0)
        theirs.connect(acquisition_delay=0.001, timeout=5)
        outlet.wait_for_consumers(5.0)

        def read_ours() -> None:
            while not stop.is_set():
                c = ours.read(0.2)
                if len(c):
                    ours_seen.append((pylsl.local_clock(), c.timestamps - ours.clock_offset))

        def push() -> None:
            data = np.zeros((chunk, 16), dtype=np.float32)
            next_t = time.monotonic()
            while not stop.is_set():
                next_t += chunk / FS
                stop.wait(max(0.0, next_t - time.monotonic()))
                now = pylsl.local_clock()
                pushed.append(now)
                outlet.push(data, now - (chunk - 1 - np.arange(chunk)) / FS)

        threads = [threading.Thread(target=f, daemon=True) for f in (read_ours, push)]
        for t in threads:
            t.start()
        end = time.monotonic() + seconds
        last = 0.0
        while time.monotonic() < end:
            if theirs.n_new_samples:
                _, ts = theirs.get_data(winsize=0.2)
                seen = pylsl.local_clock()
                if len(ts) and ts[-1] > last:
                    theirs_seen.append((seen, ts[ts > last]))
                    last = ts[-1]
            time.sleep(0.0005)
        stop.set()
        for t in threads:
            t.join(2)
    finally:
        ours.close()
        theirs.disconnect()
        outlet.close()
    push_times = np.asarray(pushed)

    def per_sample(seen: list[tuple[float, np.ndarray]]) -> np.ndarray:
        """Available minus pushed, for every sample read (its chunk was pushed at the
        first push time at or after its stamp)."""
        lat = [t - push_times[np.searchsorted(push_times, stamps - 1e-3)] for t, stamps in seen]
        return np.concatenate(lat)

    def newest_age(seen: list[tuple[float, np.ndarray]]) -> np.ndarray:
        return np.asarray([t - stamps[-1] for t, stamps in seen])

    def fmt(x: np.ndarray) -> str:
        ms = x * 1e3
        return f"{np.percentile(ms, 50):.2f} / {np.percentile(ms, 99):.2f} ms (n={len(ms)})"

    return [(f"LSL push -> available per sample, p50 / p99, errloop LSLAmplifier "
             f"({chunk}-sample chunks)", fmt(per_sample(ours_seen))),
            ("LSL push -> available per sample, p50 / p99, mne-lsl StreamLSL "
             "(acquisition_delay 1 ms)", fmt(per_sample(theirs_seen))),
            ("age of the newest sample at each read, p50 / p99, errloop LSLAmplifier",
             fmt(newest_age(ours_seen))),
            ("age of the newest sample at each read, p50 / p99, mne-lsl StreamLSL",
             fmt(newest_age(theirs_seen)))]


def main() -> None:
    rows = _generator() + _latency()
    print("| measure | value |")
    print("|---|---|")
    for k, v in rows:
        print(f"| {k} | {v} |")


if __name__ == "__main__":
    main()
