"""Run folder recording: events as JSON lines and EEG as raw binary, written as they come.

Each write is flushed, so a crash loses at most what was not yet handed to the recorder;
the files stay readable up to the last complete record.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from .events import Event

__all__ = ["RunRecorder", "read_eeg", "read_events", "write_json_atomic"]


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON through a temporary file and a rename: never a half-written file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class RunRecorder:
    def __init__(self, run_dir: Path, channel_names: tuple[str, ...], sampling_rate: float):
        self.run_dir = run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        self.n_channels = len(channel_names)
        write_json_atomic(
            run_dir / "eeg.json",
            {"channels": list(channel_names), "sampling_rate": sampling_rate, "unit": "uV",
             "data": "eeg.f32 (n, channels) little-endian float32",
             "timestamps": "eeg_t.f64 little-endian float64, session clock"},
        )
        self._events = open(run_dir / "events.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._eeg = open(run_dir / "eeg.f32", "ab")  # noqa: SIM115
        self._eeg_t = open(run_dir / "eeg_t.f64", "ab")  # noqa: SIM115
        self.n_samples = 0

    def event(self, event: Event) -> None:
        self._events.write(json.dumps(event.to_dict()) + "\n")
        self._events.flush()

    def samples(self, data: np.ndarray, timestamps: np.ndarray) -> None:
        if data.shape[1:] != (self.n_channels,):
            raise ValueError(f"expected {self.n_channels} channels, got shape {data.shape}")
        self._eeg.write(np.ascontiguousarray(data, dtype="<f4").tobytes())
        self._eeg_t.write(np.ascontiguousarray(timestamps, dtype="<f8").tobytes())
        self._eeg.flush()
        self._eeg_t.flush()
        self.n_samples += len(timestamps)

    def close(self) -> None:
        for f in (self._events, self._eeg, self._eeg_t):
            if not f.closed:
                f.close()


def read_events(run_dir: Path) -> list[dict[str, Any]]:
    with open(run_dir / "events.jsonl", encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def read_eeg(run_dir: Path) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    meta = json.loads((run_dir / "eeg.json").read_text())
    t = np.fromfile(run_dir / "eeg_t.f64", dtype="<f8")
    data = np.fromfile(run_dir / "eeg.f32", dtype="<f4")
    n = min(len(t), len(data) // len(meta["channels"]))
    return data[: n * len(meta["channels"])].reshape(n, -1), t[:n], meta
