"""Stops injected into simulated sessions, and what a resumed run must reproduce exactly.

A session in virtual time is stopped at a chosen moment of *session time* in one of the
ways a real one ends early, then resumed (``resume_session``) until it finishes; its
outcome is compared with the uninterrupted run of the same config:

``kill``       kill -9: at the moment, the run folder is copied as the disk holds it; the
               run then ends and the copy replaces it (nothing after the moment reached disk)
``signal``     SIGINT/SIGTERM as ``errloop run`` handles them (``SessionControl.request_stop``)
``abort``      the operator's abort (GUI, terminal)
``amplifier``  the EEG amplifier fails (its reads raise from the moment on)
``robot``      the arm refuses the first move commanded after the moment
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import SessionConfig
from errloop.devices.base import DeviceError
from errloop.protocol.control import SessionControl
from errloop.protocol.session import resume_session, run_session
from errloop.sims.devices.amplifier import SimAmplifier
from errloop.sims.devices.manipulator import SimManipulator

KINDS = ("kill", "signal", "abort", "amplifier", "robot")
#: Protocol events compared one by one (the state machines' PhaseChanged and the resume
#: marker differ by design: a resumed run starts its machines again).
SKIPPED_EVENTS = ("PhaseChanged", "SessionResumed")
PHASES = ("training", "calibration", "route_learning", "target_learning")


class InjectedKill(BaseException):
    """Ends a run at the moment of a simulated kill -9 (nothing after it counts)."""


@dataclass(frozen=True)
class Outcome:
    """Everything a resumed run must reproduce."""

    summary: dict[str, Any]
    calibration: dict[str, Any] | None
    model: dict[str, np.ndarray] | None
    decisions: list[tuple[int, float, float, float]]
    events: list[tuple[float, str, str]]
    eeg_sha: str
    n_eeg: int


def outcome(run_dir: Path) -> Outcome:
    rec = load_recording(run_dir / "session.xdf")
    summary = json.loads((run_dir / "summary.json").read_text())
    summary.pop("run_dir")
    calibration = run_dir / "calibration.json"
    model = None
    if (run_dir / "decoder.npz").exists():
        with np.load(run_dir / "decoder.npz") as z:
            model = {k: z[k] for k in z.files}
    events = sorted((e["t"], e["type"], json.dumps({k: v for k, v in e.items()
                                                    if k not in ("run", "t")}, sort_keys=True))
                    for e in rec.events if e["type"] not in SKIPPED_EVENTS)
    return Outcome(
        summary=summary,
        calibration=json.loads(calibration.read_text()) if calibration.exists() else None,
        model=model,
        decisions=[(int(d["trial"]), d["is_error"], d["score"], d["latency"])
                   for d in rec.decisions],
        events=events,
        eeg_sha=hashlib.sha256(rec.eeg.tobytes() + rec.eeg_t.tobytes()).hexdigest(),
        n_eeg=len(rec.eeg_t),
    )


def differences(ref: Outcome, got: Outcome) -> list[str]:
    """What differs, each named with its first differing item (empty: exactly the same)."""
    out = []
    for key in ("summary", "calibration", "decisions", "eeg_sha", "n_eeg"):
        a, b = getattr(ref, key), getattr(got, key)
        if a != b:
            if isinstance(a, list) and isinstance(b, list):
                pairs = enumerate(zip(a, b, strict=False))
                i = next((i for i, (x, y) in pairs if x != y), min(len(a), len(b)))
                out.append(f"{key}: {len(a)} vs {len(b)}, first difference at {i}: "
                           f"{a[i] if i < len(a) else None} vs {b[i] if i < len(b) else None}")
            elif isinstance(a, dict) and isinstance(b, dict):
                keys = [k for k in a.keys() | b.keys() if a.get(k) != b.get(k)]
                out.append(f"{key}: {', '.join(sorted(keys))} differ")
            else:
                out.append(f"{key} differs")
    if ref.events != got.events:
        only_ref = sorted(set(ref.events) - set(got.events))[:3]
        only_got = sorted(set(got.events) - set(ref.events))[:3]
        out.append(f"events: {len(ref.events)} vs {len(got.events)}; only uninterrupted "
                   f"{only_ref}; only resumed {only_got}")
    if (ref.model is None) != (got.model is None) or (
            ref.model is not None and any(not np.array_equal(ref.model[k], got.model[k])
                                          for k in ref.model)):
        out.append("decoder.npz differs")
    return out


def phase_windows(run_dir: Path) -> dict[str, tuple[float, float]]:
    """Session-time span of each phase of a finished run."""
    rec = load_recording(run_dir / "session.xdf")
    starts = {}
    for e in rec.events:
        if e["type"] == "PhaseChanged" and e["phase"] in (*PHASES, "done"):
            starts.setdefault(e["phase"], e["t"])
    order = [p for p in (*PHASES, "done") if p in starts]
    return {p: (starts[p], starts[n]) for p, n in zip(order, order[1:], strict=False)}


def moments(windows: dict[str, tuple[float, float]], per_phase: int,
            rng: np.random.Generator) -> list[tuple[str, float]]:
    """``per_phase`` random moments of session time inside each phase."""
    return [(phase, float(rng.uniform(a, b))) for phase, (a, b) in windows.items()
            for _ in range(per_phase)]


@contextlib.contextmanager
def device_failure(kind: str, at: float) -> Iterator[None]:
    """The simulated amplifier or arm fails from session time ``at`` on (``..._open``: it
    cannot be connected)."""
    cls, name = {"amplifier": (SimAmplifier, "read"), "robot": (SimManipulator, "move_to_cell"),
                 "robot_open": (SimManipulator, "_open"),
                 "amplifier_open": (SimAmplifier, "_open")}[kind]
    original = getattr(cls, name)

    def failing(self: Any, *args: Any, **kwargs: Any) -> Any:
        if self.context.clock.now() >= at:
            raise DeviceError(f"{self.name}: injected failure at t={at:.3f}")
        return original(self, *args, **kwargs)

    setattr(cls, name, failing)
    try:
        yield
    finally:
        setattr(cls, name, original)


def stop_at(kind: str, at: float, run_dir: Path) -> Callable[[SessionControl], None]:
    """A control hook that stops the session at session time ``at`` the ``kind`` way."""

    def hook(control: SessionControl) -> None:
        def act() -> None:
            if kind == "signal":
                control.request_stop("SIGTERM")
            elif kind == "abort":
                control.abort("operator")
            elif kind == "kill":
                shutil.copytree(run_dir, run_dir.with_name(run_dir.name + ".disk"))
                # the timer runs on whichever task hands the clock on (in virtual time the
                # acquisition and the emulators' loops are callbacks, not threads): the kill
                # lands on one of them, and the abort ends the run from any
                control.abort("kill -9")
                raise InjectedKill

        control.clock.call_at(at, act)

    return hook


def run_until_stopped(config: SessionConfig, run_dir: Path, kind: str, at: float,
                      resume: bool = False,
                      review: Callable[[Any], bool] | None = None) -> BaseException | None:
    """Run (or resume) a session that the ``kind`` stop ends at ``at``; what it raised."""
    hook = stop_at(kind, at, run_dir) if kind in ("kill", "signal", "abort") else None
    failure = device_failure(kind, at) if kind in ("amplifier", "robot") else (
        contextlib.nullcontext())
    raised: BaseException | None = None
    with failure:
        try:
            if resume:
                resume_session(run_dir, control_hook=hook, review=review)
            else:
                run_session(config, run_dir=run_dir, control_hook=hook, review=review)
        except BaseException as exc:  # every kind of stop ends the run with an exception
            raised = exc
    disk = run_dir.with_name(run_dir.name + ".disk")
    if disk.exists():  # kill -9: only what was on disk at the moment survives
        shutil.rmtree(run_dir)
        disk.rename(run_dir)
    return raised


def folder_state(run_dir: Path) -> dict[str, str]:
    """Every file of a run folder by content hash (to check that nothing changed)."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run_dir.iterdir()) if p.is_file()}
