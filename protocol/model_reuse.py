"""A session that tests with a model calibrated before (``[calibration] model``).

A lab calibrates on day 1 (a training-only session, then ``errloop calibrate RUN_DIR``, or
any run's ``decoder.npz``) and tests on day 2: the session skips training and calibration.
The model must fit the amplifier (same channels in the same order, same rate); otherwise
the session is refused before anything is recorded. Where the model came from (its path,
SHA-256 and calibration scores) goes into the run's ``calibration.json`` and the
recording's header, and the model itself into the run folder, so a resume uses the same.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from errloop.core.decoding.model import ErrPModel
from errloop.core.decoding.model_io import load_model
from errloop.core.recording.session_recording import write_json_atomic
from errloop.core.runtime.config import SessionConfig
from errloop.devices.base import Amplifier

__all__ = ["GivenModel", "install_given_model", "load_given_model"]


@dataclass(frozen=True)
class GivenModel:
    model: ErrPModel
    provenance: dict[str, Any]  # JSON-ready: path, sha256, decoder, delay, scores
    source: Path  # the file read


def load_given_model(config: SessionConfig, amplifier: Amplifier,
                     run_copy: Path | None = None) -> GivenModel | None:
    """The configured model, checked against the open amplifier; None when none is set.

    ``run_copy``, when it exists, is read instead: a resumed run keeps the very model it
    started with, wherever the configured file went since.

    Raises :class:`~errloop.core.decoding.model.MontageMismatchError` naming the channels or the
    rate that differ, :class:`~errloop.core.decoding.model_io.ModelFileError` for a bad file.
    """
    if not config.calibration.model:
        return None
    path = Path(config.calibration.model).expanduser().resolve()
    source = run_copy if run_copy is not None and run_copy.exists() else path
    model = load_model(source, amplifier.channel_names, amplifier.sampling_rate)
    provenance = {
        "path": str(path),
        "sha256": hashlib.sha256(source.read_bytes()).hexdigest(),
        "decoder": model.decoder_name,
        "delay": model.delay,
        "window_s": model.window_s,
        "sampling_rate": model.sampling_rate,
        "channel_names": list(model.channel_names),
        "cv": model.cv,
    }
    return GivenModel(model, provenance, source)


def install_given_model(given: GivenModel, run_dir: Path, model_name: str) -> None:
    """Copy the model file into the run folder (byte for byte, atomically) and say where it
    came from in calibration.json."""
    target = run_dir / model_name
    if given.source != target:
        tmp = target.with_name(f".{target.name}.tmp")
        shutil.copyfile(given.source, tmp)
        os.replace(tmp, target)
    cv = given.model.cv
    best = {"delay": given.model.delay, "auc": cv.get("auc"), "c": cv.get("c"),
            "e": cv.get("e")}
    write_json_atomic(run_dir / "calibration.json",
                      {"best": best, "accepted": True, "model": given.provenance,
                       "n_trials": cv.get("n_trials"), "n_errors": cv.get("n_errors")})
