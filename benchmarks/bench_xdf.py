"""Reading a recording: the structure check before pyxdf (every chunk decoded) against
``pyxdf.load_xdf`` itself, side by side on one session file (a training-only paper session)."""

from __future__ import annotations

import io
import tempfile
import time
from pathlib import Path

import pyxdf

from errloop.core.recording.xdf import check_xdf
from errloop.core.runtime.config import parse_config
from errloop.protocol.session import run_session


def main() -> None:
    config = parse_config("[training]\ntrials = 600\n[testing]\ntrials = 0\n")
    with tempfile.TemporaryDirectory() as tmp:
        run = run_session(config, run_dir=Path(tmp) / "run")
        data = (run.run_dir / "session.xdf").read_bytes()
    check_s, load_s = [], []
    for _ in range(3):
        start = time.perf_counter()
        check = check_xdf(data)
        check_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        pyxdf.load_xdf(io.BytesIO(data), synchronize_clocks=False, dejitter_timestamps=False)
        load_s.append(time.perf_counter() - start)
    print("| measure | value |")
    print("|---|---|")
    print(f"| file | {len(data) / 1e6:.1f} MB, {check.chunks} chunks |")
    print(f"| check_xdf (best of 3) | {min(check_s):.3f} s |")
    print(f"| pyxdf.load_xdf (best of 3) | {min(load_s):.3f} s |")
    print(f"| check / load | {min(check_s) / min(load_s):.2f} |")
