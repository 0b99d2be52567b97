"""The in-process MuJoCo manipulator (sim://) in virtual time."""

import numpy as np
import pytest

from errloop.core.recording.session_recording import load_recording
from errloop.core.runtime.clock import VirtualClock, WallClock
from errloop.core.runtime.config import parse_config
from errloop.core.runtime.events import (
    ArrivalEvent,
    EventBus,
    EventLog,
    MovementOnset,
)
from errloop.devices.base import DeviceContext, DeviceError, SafetyState
from errloop.devices.registry import create_device
from errloop.devices.settings import DeviceSettings
from errloop.protocol.session import run_session


def make(url="sim://", config=None):
    clock, bus = VirtualClock(), EventBus()
    log = EventLog(bus)
    settings = DeviceSettings.from_config(config) if config is not None else DeviceSettings()
    device = create_device("manipulator", url, DeviceContext(clock, bus, settings))
    return device, clock, log


def test_moves_publish_onset_and_arrival_at_ground_truth_times():
    device, clock, log = make("sim://?move_s=1.0&latency_s=0.05")
    with clock.participant():
        device.open()
        t0 = clock.now()
        device.move_to_cell((1, 0), trial=1)
        assert device.state().moving
        assert device.wait_until_arrived(5.0)
        state = device.state()
    onset, = log.of_type(MovementOnset)
    arrival, = log.of_type(ArrivalEvent)
    backend = device.backend
    assert onset.t == pytest.approx(backend.motion_starts[0] + device._t_base)
    assert arrival.t == pytest.approx(backend.arrivals[-1] + device._t_base)
    assert 0.05 - 0.008 <= onset.t - t0 <= 0.05 + 1e-9  # latency, on the 125 Hz tick
    assert arrival.t - onset.t == pytest.approx(1.0, abs=0.05)
    assert state.cell == (1, 0) and not state.moving and state.safety is SafetyState.NORMAL
    assert np.allclose(state.tool_position, device.cell_position((1, 0)), atol=3e-4)
    assert len(state.joint_positions) == 6


def test_only_configured_cells_and_poses_in_the_box():
    device, clock, _ = make()
    with clock.participant():
        device.open()
        with pytest.raises(DeviceError, match=r"cell \(5, 5\) is not a configured grid cell"):
            device.move_to_cell((5, 5))
        with pytest.raises(DeviceError, match="outside the safety box"):
            device.move_to_pose((0.45, 0.0, 0.0))
        device.move_to_pose((0.5, 0.05, 0.15))
        assert device.wait_until_arrived(5.0)
        assert np.allclose(device.state().tool_position, (0.5, 0.05, 0.15), atol=3e-4)


def test_config_grids_define_the_cells():
    config = parse_config("[training]\ngrid_length = 9\n[testing]\ngrid_radius = 2\n")
    device, clock, _ = make(config=config)
    with clock.participant():
        device.open()
        device.move_to_cell((4, 0))  # on the 9-cell line
        assert device.wait_until_arrived(5.0)
        with pytest.raises(DeviceError, match="not a configured grid cell"):
            device.move_to_cell((1, 2))  # |x|+|y| = 3: not in a radius-2 diamond


def test_lagging_joint_fault_delays_arrival():
    times = []
    for url in ("sim://", "sim://?lag_joint=0&lag_factor=0.01"):
        device, clock, log = make(url)
        with clock.participant():
            device.open()
            device.move_to_cell((3, 0), 1)
            assert device.wait_until_arrived(10.0)
        times.append(log.of_type(ArrivalEvent)[0].t - log.of_type(MovementOnset)[0].t)
    assert times[1] > times[0] + 0.05


def test_bad_url_parameters():
    with pytest.raises(ValueError, match="lag_joint"):
        make("sim://?lag_joint=7")
    with pytest.raises(ValueError, match="unknown parameter"):
        make("sim://?speed=3")


def test_session_on_the_mujoco_arm_is_deterministic(tmp_path):
    config = parse_config("[session]\nseed = 2\n[training]\ntrials = 30\n[testing]\ntrials = 0\n")
    a = run_session(config, run_dir=tmp_path / "a")
    b = run_session(config, run_dir=tmp_path / "b")
    ea = load_recording(a.run_dir / "session.xdf").events
    eb = load_recording(b.run_dir / "session.xdf").events
    assert ea == eb
    onsets = [e for e in ea if e["type"] == "MovementOnset"]
    assert len(onsets) >= 30


def test_physics_mode_over_the_url():
    device, clock, _log = make("sim://?physics=true&move_s=0.5")
    assert device.backend.physics
    with clock.participant():
        device.open()
        device.move_to_cell((0, 1), 1)
        assert device.wait_until_arrived(5.0)
        assert np.allclose(device.state().tool_position, device.cell_position((0, 1)), atol=3e-4)


def test_move_duration_comes_from_the_session_config():
    config = parse_config("[feedback]\nmove_duration_s = 0.5\n")
    device, clock, log = make(config=config)
    assert device.move_duration == 0.5
    with clock.participant():
        device.open()
        device.move_to_cell((1, 0), 1)
        assert device.wait_until_arrived(5.0)
    (onset,), (arrival,) = log.of_type(MovementOnset), log.of_type(ArrivalEvent)
    space = device.space
    planned = space.move_duration(space.joints_for_cell((0, 0)), space.joints_for_cell((1, 0)),
                                  0.5)  # 0.5 s, or longer if the joint limits need it
    assert planned < 1.0
    assert arrival.t - onset.t == pytest.approx(planned, abs=0.01)


@pytest.mark.timeout(30)
def test_runs_in_real_time_too():
    clock, bus = WallClock(), EventBus()
    log = EventLog(bus)
    device = create_device("manipulator", "sim://?move_s=0.2&latency_s=0.02",
                           DeviceContext(clock, bus))
    with device:
        t0 = clock.now()
        device.move_to_cell((0, 1), 1)
        assert device.wait_until_arrived(3.0)
        assert clock.now() - t0 >= 0.2
    (onset,), (arrival,) = log.of_type(MovementOnset), log.of_type(ArrivalEvent)
    assert t0 < onset.t < arrival.t <= clock.now()


def test_stop_ends_the_move_without_arrival():
    device, clock, log = make()
    with clock.participant():
        device.open()
        device.move_to_cell((3, 0), 1)
        clock.sleep(0.4)
        device.stop()
        assert not device.wait_until_arrived(2.0)
        clock.sleep(1.0)
        assert not device.state().moving
        device.move_to_cell((0, 0), 2)
        assert device.wait_until_arrived(5.0)
    assert [e.trial for e in log.of_type(ArrivalEvent)] == [2]
