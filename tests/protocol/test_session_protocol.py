"""Phases, faults, reports and docs of the session, on simulated devices in virtual time."""

from pathlib import Path

import numpy as np
import pytest

from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.config import parse_config
from errloop.core.runtime.events import DeviceCondition
from errloop.protocol.control import SessionAborted
from errloop.protocol.docs import render
from errloop.protocol.report import analyse, write_report
from errloop.protocol.session import run_session
from errloop.sims.subjects.presets import subject_eeg

CFG = ("[session]\nseed = {seed}\ncondition = \"{cond}\"\n[training]\ntrials = {n}\n"
       "[testing]\ntrials = {m}\nroute_trials = {r}\n{extra}")


def config(seed=2, cond="VT", n=120, m=20, r=12, extra=""):
    return parse_config(CFG.format(seed=seed, cond=cond, n=n, m=m, r=r, extra=extra))


AMP = "[devices]\namplifier = \"sim://?subject=S01&difficulty=0&lapse=0\"\n"


@pytest.mark.timeout(180)
def test_errp_visible_in_grand_average_and_report(tmp_path):
    a = run_session(config(cond="V", extra=AMP), run_dir=tmp_path / "a").run_dir
    b = run_session(config(seed=4, n=60), run_dir=tmp_path / "b").run_dir
    fig = analyse(a)
    diff = fig.error - fig.correct
    # the preset's main negativity: 650 ms shifted by the subject's configured latency
    expected = 0.65 + subject_eeg("S01").response.shift_s
    window = (fig.times > 0.1) & (fig.times < 1.4)
    t_min = fig.times[window][np.argmin(diff[window])]
    assert abs(t_min - expected) < 0.1 and diff[window].min() < -5.0
    index = write_report([a, b], tmp_path / "report")
    page = index.read_text()
    assert "mean VT" in page and "mean V" in page
    for name in ("fig5_grand_average", "fig5_causal", "fig5_time_frequency",
                 "fig6_route_learning", "fig7_target_learning"):
        assert (tmp_path / "report" / f"{name}.png").stat().st_size > 1000
        assert (tmp_path / "report" / f"{name}.csv").read_text().count("\n") > 1


@pytest.mark.timeout(120)
def test_v_condition_has_no_vibration(tmp_path):
    run = run_session(config(cond="V", n=30, m=5, r=3), run_dir=tmp_path / "v").run_dir
    events = load_recording(run / "session.xdf").events
    assert not [e for e in events if e["type"] == "VibrationStarted"]
    assert len([e for e in events if e["type"] == "CursorShown"]) == 35


def _inject(at, condition, device="sim-amplifier"):
    def hook(control):
        clock, bus = control._clock, control._bus
        clock.call_at(at, lambda: bus.publish(
            DeviceCondition(t=clock.now(), device=device, condition=condition)))
    return hook


@pytest.mark.timeout(120)
def test_fault_pauses_then_recovers(tmp_path):
    hooks = [_inject(30.0, "stream_lost"), _inject(50.0, "ok")]

    def hook(control):
        for h in hooks:
            h(control)

    result = run_session(config(n=30, m=5, r=3), run_dir=tmp_path / "f", control_hook=hook)
    events = load_recording(result.run_dir / "session.xdf").events
    phases = [(e["t"], e["phase"]) for e in events if e["type"] == "PhaseChanged"
              and e["phase"].startswith("control.")]
    assert [p for _, p in phases] == ["control.paused", "control.running"]
    assert phases[0][0] == pytest.approx(30.0) and phases[1][0] == pytest.approx(50.0)
    commands = [e["t"] for e in events if e["type"] == "MoveCommanded"]
    assert not [t for t in commands if 30.0 < t < 50.0]  # nothing commanded while paused
    assert result.summary["testing_trials"] == 5


@pytest.mark.timeout(60)
def test_fault_policy_abort(tmp_path):
    with pytest.raises(SessionAborted, match="stream_lost"):
        run_session(config(n=30, m=5, r=3, extra="[faults]\npolicy = \"abort\"\n"),
                    run_dir=tmp_path / "x", control_hook=_inject(20.0, "stream_lost"))
    assert load_recording(tmp_path / "x" / "session.xdf").events  # closed cleanly, readable


def test_protocol_docs_are_generated_from_the_tables():
    docs = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
    assert docs.read_text(encoding="utf-8") == render()


def _conditions(*timeline):
    hooks = [_inject(t, condition, device="sim-cuffs") for t, condition in timeline]

    def hook(control):
        for h in hooks:
            h(control)

    return hook


@pytest.mark.timeout(120)
def test_lost_cuffs_pause_the_session_until_they_return(tmp_path):
    result = run_session(config(n=30, m=5, r=3), run_dir=tmp_path / "p",
                         control_hook=_conditions((30.0, "link_lost"), (50.0, "ok")))
    events = load_recording(result.run_dir / "session.xdf").events
    phases = [e["phase"] for e in events if e["type"] == "PhaseChanged"
              and e["phase"].startswith("control.")]
    assert phases == ["control.paused", "control.running"]
    commands = [e["t"] for e in events if e["type"] == "MoveCommanded"]
    assert not [t for t in commands if 30.0 < t < 50.0]
    vibrations = {e["trial"] for e in events if e["type"] == "VibrationStarted"}
    moves = [e["trial"] for e in events if e["type"] == "MoveCommanded"]
    assert len(vibrations) == len(set(moves))  # every trial had its vibration
    assert result.summary["testing_trials"] == 5


@pytest.mark.timeout(120)
def test_lost_cuffs_visual_only_goes_on_and_marks_the_recording(tmp_path):
    extra = "[feedback]\non_cuffs_lost = \"visual_only\"\n"
    result = run_session(config(n=30, m=5, r=3, extra=extra), run_dir=tmp_path / "v",
                         control_hook=_conditions((30.0, "link_lost"), (50.0, "ok")))
    events = load_recording(result.run_dir / "session.xdf").events
    assert not [e for e in events if e["type"] == "PhaseChanged"
                and e["phase"] == "control.paused"]
    modes = [(e["t"], e["mode"]) for e in events if e["type"] == "FeedbackModeChanged"]
    assert [m for _, m in modes] == ["visual", "visuotactile"]
    assert modes[0][0] == pytest.approx(30.0) and modes[1][0] == pytest.approx(50.0)
    commands = [e["t"] for e in events if e["type"] == "MoveCommanded"]
    assert [t for t in commands if 30.0 < t < 50.0]  # the session went on
    vibrated = [e["sent_t"] for e in events if e["type"] == "VibrationStarted"]
    assert not [t for t in vibrated if 30.0 < t < 50.0]
    assert [t for t in vibrated if t > 50.0]  # and vibrates again once the cuffs are back
