"""Exporting the full paper session (configs/sim.toml): reading the XDF back, building the MNE
Raw, and each ``errloop export`` format, side by side in one run, with the files' sizes."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from errloop.core.recording.export import EXPORT_FORMATS, export_recording, recording_raw
from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import load_config
from errloop.protocol.session import run_session

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "sim.toml"


def _size(path: Path) -> int:
    return (sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir()
            else path.stat().st_size)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        run = run_session(load_config(CONFIG), run_dir=Path(tmp) / "run").run_dir
        xdf = run / "session.xdf"
        rows = []
        start = time.perf_counter()
        rec = load_recording(xdf)
        rows.append(("read the XDF (load_recording)", time.perf_counter() - start, _size(xdf)))
        start = time.perf_counter()
        recording_raw(rec)
        rows.append(("MNE Raw with annotations", time.perf_counter() - start, 0))
        for to in EXPORT_FORMATS:
            out = Path(tmp) / to
            start = time.perf_counter()
            written = export_recording(run, to, out)
            rows.append((f"export --to {to} (whole command)", time.perf_counter() - start,
                         _size(out if to == "bids" else written)))
    print(f"{len(rec.eeg_t)} EEG samples, {len(rec.events)} events\n")
    print("| step | wall time | size |")
    print("|---|---|---|")
    for name, seconds, size in rows:
        print(f"| {name} | {seconds:.1f} s | {f'{size / 1e6:.1f} MB' if size else ''} |")


if __name__ == "__main__":
    main()
