"""A damaged XDF file either loads (flagged incomplete when cut short) or raises XdfError
naming the byte offset — never another exception (seeded corruptions of a real recording)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from errloop.core.recording.session_recording import SessionRecorder
from errloop.core.recording.xdf import XdfError, check_xdf, load_xdf

OFFSET = re.compile(r"byte \d+")


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> bytes:
    """A small session file with every stream the recorder writes."""
    from errloop.core.runtime.events import MoveCommanded, PhaseChanged

    path = tmp_path_factory.mktemp("xdf") / "session.xdf"
    rec = SessionRecorder(path, ["Fz", "FCz", "Cz"], 256.0, 0.0, {"config": "{}"})
    rng = np.random.default_rng(0)
    for k in range(6):
        t = k * 0.5 + np.arange(128) / 256.0
        rec.eeg(rng.normal(size=(128, 3)).astype(np.float32), t)
        rec.robot(t[0], [0.1, 0.2, 0.3], k % 2 == 0, (k, 0), "normal")
        rec.event(MoveCommanded(t=t[0], trial=k, phase="training", is_error=k % 3 == 0,
                                from_cell=(0, 0), to_cell=(1, 0), direction="right",
                                target=(0, 3)))
        rec.snapshot(t[-1], {"phase": "training", "trial": k})
        rec.writer.flush(sync=False)
    rec.event(PhaseChanged(t=3.0, phase="done"))
    rec.close()
    return path.read_bytes()


def _load(tmp_path, data: bytes):
    path = tmp_path / "damaged.xdf"
    path.write_bytes(data)
    return load_xdf(path, synchronize_clocks=False, dejitter_timestamps=False)


def _corrupt(data: bytes, rng: np.random.Generator) -> bytes:
    kind = rng.integers(4)
    if kind == 0:  # cut short anywhere
        return data[: rng.integers(0, len(data))]
    buf = bytearray(data)
    if kind == 1:  # flip bytes
        for at in rng.integers(0, len(buf), rng.integers(1, 8)):
            buf[at] ^= 1 << int(rng.integers(8))
    elif kind == 2:  # overwrite a run with garbage
        at = int(rng.integers(0, len(buf)))
        n = int(rng.integers(1, 64))
        buf[at : at + n] = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    else:  # garbage inserted
        at = int(rng.integers(0, len(buf)))
        buf[at:at] = rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
    return bytes(buf)


def test_the_intact_recording_loads_whole(tmp_path, recording):
    streams, _, check = _load(tmp_path, recording)
    assert not check.incomplete and len(streams) == check.streams == 8  # every stream written


@pytest.mark.parametrize("seed", range(4))
def test_every_corruption_loads_or_names_the_offset(tmp_path, recording, seed):
    rng = np.random.default_rng(seed)
    outcomes = {"loaded": 0, "incomplete": 0, "refused": 0}
    for _ in range(150):
        data = _corrupt(recording, rng)
        try:
            _, _, check = _load(tmp_path, data)
        except XdfError as exc:
            assert OFFSET.search(str(exc)), str(exc)
            outcomes["refused"] += 1
        else:
            outcomes["incomplete" if check.incomplete else "loaded"] += 1
    assert outcomes["refused"] and outcomes["incomplete"]


def test_every_truncation_is_flagged_incomplete_or_refused(recording):
    for cut in range(0, len(recording), 97):
        try:
            check = check_xdf(recording[:cut])
        except XdfError as exc:
            assert OFFSET.search(str(exc))
        else:
            assert check.incomplete and check.valid_length <= cut
