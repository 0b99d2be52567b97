"""What one run of a session holds while it runs, shared by the acquisition, the resume
and the phases (see :mod:`errloop.protocol.session`)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from errloop.core.decoding.calibration import CalibrationResult
from errloop.core.decoding.calibration_worker import CalibrationWorker
from errloop.core.decoding.online_decoder import OnlineDecoder
from errloop.core.recording.session_recording import SessionRecorder
from errloop.core.runtime.clock import Clock
from errloop.core.runtime.config import SessionConfig
from errloop.core.runtime.events import EventBus
from errloop.protocol.devices import DeviceSet
from errloop.protocol.errp import FilteredSignal
from errloop.protocol.model_reuse import GivenModel
from errloop.protocol.observer import SessionObserver
from errloop.protocol.steps import StepContext

__all__ = ["Progress", "RunState"]


@dataclass(frozen=True)
class Progress:
    """What the progress line shows; ``accuracy`` is the decoder's so far (testing only)."""

    phase: str
    done: int
    total: int
    session_t: float  # seconds of session time since this run started
    accuracy: float | None = None


@dataclass
class RunState:
    config: SessionConfig
    run_dir: Path
    clock: Clock
    bus: EventBus
    devices: DeviceSet
    ctx: StepContext
    recorder: SessionRecorder | None  # None while a resume prepares (nothing on record yet)
    signal: FilteredSignal
    rng: np.random.Generator
    on_progress: Callable[[Progress], None] | None
    review: Callable[[CalibrationResult], bool] | None
    training_moves: list[tuple[float, bool]] = field(default_factory=list)
    fed_until: float = -np.inf  # the filter holds the EEG up to this timestamp
    #: A resumed run checks once that the live EEG continues the recorded one without a gap.
    check_seam: bool = False
    #: The filter and the decoder take each chunk together (and a decoder starts between two).
    feed_lock: threading.Lock = field(default_factory=threading.Lock)
    decoder_hits: int = 0
    decoder_total: int = 0
    reruns: int = 0  # calibration re-runs of the training so far
    observer: SessionObserver | None = None  # the GUI, when the session runs with one
    decoder: OnlineDecoder | None = None  # fed by the acquisition once testing starts
    started: float = 0.0  # session-clock time this run started (LSL time on the wall clock)
    given_model: GivenModel | None = None  # [calibration] model: test with it, no training
    #: a second process for the calibration's cross-validation, warming up during training
    calibration_worker: CalibrationWorker | None = None
