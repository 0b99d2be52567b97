"""The one session assembler: explicit device settings from the config, simulations that
wire themselves, and the session observer (the GUI's seat) called by the runner."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from errloop.core.robot.task_space import session_cells
from errloop.core.runtime.clock import VirtualClock, WallClock
from errloop.core.runtime.config import parse_config
from errloop.core.runtime.events import CursorShown, EventLog, MoveCommanded, StimulusPerceived
from errloop.devices.base import DeviceContext
from errloop.devices.settings import DeviceSettings
from errloop.protocol.assembly import assemble
from errloop.protocol.observer import SessionObserver
from errloop.protocol.session import run_session


def _config(length: int, radius: int, move_s: float, subject: str = "S03",
            condition: str = "V", camera: str = ""):
    return parse_config(
        f'[session]\nsubject = "{subject}"\ncondition = "{condition}"\n'
        f'[devices]\ncamera = "{camera}"\n'
        f"[training]\ngrid_length = {length}\ninter_move_s = 2.5\n"
        f"[testing]\ngrid_radius = {radius}\n[feedback]\nmove_duration_s = {move_s}\n"
    )


def test_a_device_context_has_no_session_config():
    fields = {f.name for f in dataclasses.fields(DeviceContext)}
    assert fields == {"clock", "bus", "settings", "arm", "network"}


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(length=st.sampled_from([3, 5, 7]), radius=st.integers(1, 3),
       move_s=st.floats(0.1, 2.0), subject=st.sampled_from(["S01", "S02", "S05"]),
       condition=st.sampled_from(["V", "VT"]))
def test_every_driver_gets_the_settings_of_its_session(length, radius, move_s, subject,
                                                         condition):
    config = _config(length, radius, move_s, subject, condition)
    rig = assemble(config, realtime=False)
    expected = DeviceSettings.from_config(config)
    assert expected.cells == tuple(session_cells(config))
    assert (expected.move_duration_s, expected.subject, expected.condition) == (
        move_s, subject, condition)
    arm, amp = rig.devices.manipulator, rig.devices.amplifier
    assert arm.cells == frozenset(expected.cells)
    assert arm.move_duration == pytest.approx(move_s)
    assert np.allclose(arm.space.origin, config.robot.origin)
    # unset in the URL, the simulated subject is the session's, in its condition
    assert amp.generator.subject == subject and amp.generator.response.condition == condition
    assert isinstance(rig.clock, VirtualClock)


def test_the_simulated_camera_films_the_session_arm_without_wiring():
    assert isinstance(assemble(_config(7, 3, 1.0), realtime=True).clock, WallClock)
    rig = assemble(_config(7, 3, 0.5, camera="sim://?width=64&height=48"), realtime=False)
    camera, arm = rig.devices.camera, rig.devices.manipulator
    assert camera.context.arm is arm and camera.cells == tuple(session_cells(rig.config))
    with rig.clock.participant():
        arm.open()
        arm.move_to_cell((1, 0))
        assert arm.wait_until_arrived(5.0)
        # the pose the camera renders is the arm's, where it arrived
        assert np.allclose(camera._pose_source(), arm.space.joints_for_cell((1, 0)), atol=1e-3)
        arm.close()


def test_the_simulated_person_comes_with_the_assembled_amplifier():
    rig = assemble(_config(7, 3, 1.0), realtime=False)
    perceived = EventLog(rig.bus, StimulusPerceived)
    with rig.clock.participant():
        rig.devices.amplifier.open()
        rig.clock.sleep_until(1.0)
        rig.bus.publish(MoveCommanded(t=1.0, phase="training", trial=1, from_cell=(0, 0),
                                      to_cell=(-1, 0), direction="left", target=(3, 0),
                                      is_error=True))
        rig.bus.publish(CursorShown(t=1.0, trial=1, cell=(-1, 0)))
        rig.devices.amplifier.close()
    assert [(p.trial, p.is_error) for p in perceived.of_type(StimulusPerceived)] == [(1, True)]


class _Watcher(SessionObserver):
    def __init__(self) -> None:
        self.calls: list[str] = []
        self.samples = 0
        self.recorded = 0

    def started(self, rig) -> None:
        assert rig.devices.amplifier.is_open
        self.calls.append("started")

    def eeg(self, chunk, amplifier, recorded) -> None:
        self.samples += len(chunk)
        assert recorded >= self.recorded  # what the recording holds only grows
        self.recorded = recorded
        self.calls.append("eeg")

    def learners(self, qmaps, grid, guessed) -> None:
        assert set(qmaps) and all(c in grid for c in qmaps)
        self.calls.append("learners")

    def stopped(self) -> None:
        self.calls.append("stopped")


@pytest.mark.timeout(120)
def test_the_runner_tells_its_observer_what_it_shows(tmp_path):
    config = parse_config("[session]\nseed = 2\n[training]\ntrials = 20\n"
                          "[testing]\ntrials = 6\nroute_trials = 3\n")
    watcher = _Watcher()
    result = run_session(config, run_dir=tmp_path / "run", observer=watcher)
    assert watcher.calls[0] == "started" and watcher.calls[-1] == "stopped"
    assert watcher.calls.count("learners") == 6  # after every testing step
    assert watcher.samples == result.summary["eeg_samples"] == watcher.recorded
