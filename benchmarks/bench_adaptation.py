"""The adaptive decoder's per-move cost and its snapshots, beside the static decoder.

* decision + update per move (wall and CPU, p50 / p99) of the paper decoder (880 features)
  on a synthetic subject's stream, static and each adaptation, measured in one run;
* the decoder's part of a learner snapshot per trial: the compact state a session records
  (the update's input) against the full state (every array), in bytes of JSON.

The closed-loop comparison itself (whole sessions, minutes per run) is the command
``errloop replicate --seeds 3 --adaptations none,supervised,unsupervised,both``.
"""

from __future__ import annotations

import copy
import json
import os

import numpy as np

from benchmarks.bench_decoding import FS, _online_latencies, _row, _session
from errloop.core.decoding.adaptation import FeatureAdaptation, tracked_offsets
from errloop.core.decoding.calibration import calibrate
from errloop.core.decoding.epochs import extract_epochs
from errloop.core.decoding.preprocessing import preprocess_offline
from errloop.core.runtime.config import DecodingConfig
from errloop.sims.subjects.eeg import PAPER_MONTAGE


def _snapshot_bytes(model, features: np.ndarray, labels: np.ndarray,
                    offsets: tuple[int, ...] = (0,)) -> tuple[float, float]:
    """Mean JSON bytes per trial of the decoder state: compact, full."""
    adapt = FeatureAdaptation(copy.deepcopy(model.decoder), "both", offsets=offsets)
    compact, full = [], []
    for x, label in zip(features, labels, strict=True):
        adapt.update(x, bool(label))
        compact.append(len(json.dumps(adapt.compact_state())))
        full.append(len(json.dumps(adapt.state_dict())))
    return float(np.mean(compact)), float(np.mean(full))


def main() -> None:
    data, stamps, onsets, labels = _session(400, "S02", seed=1)
    cut = extract_epochs(preprocess_offline(data, FS), stamps, onsets, FS, labels=labels)
    model = calibrate(cut.epochs, cut.labels, FS, delays=(0.4,), decoder="paper",
                      channel_names=PAPER_MONTAGE).model
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start")
    print("\n| paper decoder, per move | wall p50 ms | wall p99 ms | CPU p50 ms | CPU p99 ms "
          "| moves |")
    print("|---|---|---|---|---|---|")
    tracked = tracked_offsets(model, "supervised", DecodingConfig().latency_tracking_s)
    for mode in ("none", "supervised", "unsupervised", "both"):
        wall, cpu = _online_latencies(model, data, stamps, onsets, labels, mode)
        print(_row("static (decision)" if mode == "none" else f"{mode} (decision + update)",
                   wall, cpu))
    wall, cpu = _online_latencies(model, data, stamps, onsets, labels, "supervised", tracked)
    print(_row(f"supervised, {len(tracked)} window offsets tracked (decision + update)",
               wall, cpu))
    windows = cut.epochs[:, :, model.start_sample : model.start_sample + model.window_samples]
    compact, full = _snapshot_bytes(model, model.decoder.prepare(windows), cut.labels)
    stacked = np.stack([model.decoder.prepare(cut.epochs[:, :, model.start_sample + o :
                                                         model.start_sample + o
                                                         + model.window_samples])
                        for o in tracked], axis=1)
    compact_tracked, full_tracked = _snapshot_bytes(model, stacked, cut.labels, tracked)
    print("\n| decoder state per trial snapshot | bytes of JSON |")
    print("|---|---|")
    print(f"| full (every array) | {full:,.0f} |")
    print(f"| compact (the update's input, as recorded) | {compact:,.0f} ({compact / full:.2f} "
          "of full) |")
    print(f"| over 600 testing trials, full / compact | {600 * full / 1e6:.1f} MB / "
          f"{600 * compact / 1e6:.1f} MB |")
    print(f"| {len(tracked)} offsets tracked: full / compact | {full_tracked:,.0f} / "
          f"{compact_tracked:,.0f} |")


if __name__ == "__main__":
    main()
