"""Overlay calibration: the homography, calibrating against the (simulated) arm, the CLI."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from errloop.cli.main import main
from errloop.core.learning.grids import diamond_grid
from errloop.core.robot.overlay import Homography, default_homography
from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.config import parse_config
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext, DeviceError
from errloop.sims.devices.camera import SimCamera
from errloop.sims.devices.manipulator import SimManipulator
from errloop.ui.calibrate import calibrate_overlay, session_overlay

pytestmark = [pytest.mark.timeout(120),
              pytest.mark.system_packages("libegl1", "libgl1-mesa-dri")]

H_TRUE = np.array([[30.0, 8.0, 320.0], [1.5, -25.0, 240.0], [0.002, 0.01, 1.0]])


def _apply(h, pts):
    p = (h @ np.c_[pts, np.ones(len(pts))].T).T
    return p[:, :2] / p[:, 2:]


def test_fit_recovers_a_perspective_map_and_inverts():
    cells = np.array(diamond_grid(3).cells, dtype=float)
    pixels = _apply(H_TRUE, cells)
    h = Homography.fit(cells, pixels, (640, 480))
    np.testing.assert_allclose(h.matrix, H_TRUE / H_TRUE[2, 2], rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(h.unproject(h.project(cells)), cells, atol=1e-9)
    assert h.reprojection_error(cells, pixels) < 1e-8
    # four points suffice; noise of 0.5 px stays sub-pixel with the 25
    four = [(0, 3), (3, 0), (0, -3), (-3, 0)]
    assert Homography.fit(four, _apply(H_TRUE, np.array(four, float)), (640, 480)
                          ).reprojection_error(cells, pixels) < 1e-6
    noisy = pixels + np.random.default_rng(0).normal(0, 0.5, pixels.shape)
    assert Homography.fit(cells, noisy, (640, 480)).reprojection_error(cells, pixels) < 1.0


def test_fit_rejects_bad_reference_points():
    with pytest.raises(ValueError, match="at least 4"):
        Homography.fit([(0, 0), (1, 0), (0, 1)], [(0, 0), (1, 0), (0, 1)], (10, 10))
    with pytest.raises(ValueError, match="collinear"):
        Homography.fit([(x, 0) for x in range(-3, 4)], [(10 * x, 0) for x in range(7)], (9, 9))
    with pytest.raises(ValueError, match="matching"):
        Homography.fit([(0, 0)] * 4, [(0, 0)] * 5, (9, 9))
    with pytest.raises(ValueError, match="finite"):
        Homography.fit([(0, 0), (1, 0), (0, 1), (1, np.nan)], [(0, 0)] * 4, (9, 9))


def test_json_round_trip_is_atomic_and_validated(tmp_path):
    h = default_homography((800, 600))
    path = tmp_path / "overlay.json"
    h.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["overlay.json"]  # no temp file left
    back = Homography.load(path)
    np.testing.assert_array_equal(back.matrix, h.matrix)
    assert back.size == (800, 600)
    path.write_text(json.dumps({"matrix": [[1, 0], [0, 1]], "size": [1, 1]}))
    with pytest.raises(ValueError, match="3x3"):
        Homography.load(path)
    path.write_text(json.dumps({"size": [1, 1]}))
    with pytest.raises(ValueError, match="matrix"):
        Homography.load(path)


def _sim(camera_follows: bool = True):
    clock = VirtualClock()
    ctx = DeviceContext(clock=clock, bus=EventBus())
    arm = SimManipulator(ctx, move_duration=0.5)
    cam = SimCamera(ctx, fps=15.0, queue=2)
    if camera_follows:
        cam.follow(arm)
    return clock, arm, cam


def test_calibration_against_the_arm_matches_the_camera_model():
    clock, arm, cam = _sim()
    with clock.participant(), arm, cam:
        result = calibrate_overlay(arm, cam, clock)
    assert result.max_error_px < 1.0
    truth = cam.overlay_homography(arm)
    cells = diamond_grid(3).cells
    gap = np.hypot(*(result.homography.project(cells) - truth.project(cells)).T)
    assert gap.max() < 2.0  # five marked points predict all 25 cells within 2 px


def test_calibration_notices_a_camera_that_does_not_see_the_arm():
    clock, arm, cam = _sim(camera_follows=False)
    with clock.participant(), arm, cam, pytest.raises(DeviceError, match="same place"):
        calibrate_overlay(arm, cam, clock)


def test_cli_writes_the_overlay_a_session_then_uses(tmp_path, capsys):
    cfg = tmp_path / "cam.toml"
    cfg.write_text('[devices]\ncamera = "sim://"\n')
    out = tmp_path / "overlay.json"
    assert main(["calibrate-overlay", str(cfg), "--output", str(out)]) == 0
    assert "overlay saved" in capsys.readouterr().out
    config = parse_config(f'[devices]\ncamera = "sim://"\n[gui]\noverlay = "{out}"\n')
    clock = VirtualClock()
    cam = SimCamera(DeviceContext(clock=clock, bus=EventBus()))
    np.testing.assert_array_equal(session_overlay(config, cam).matrix,
                                  Homography.load(out).matrix)
    small = SimCamera(DeviceContext(clock=clock, bus=EventBus()), size=(320, 240))
    with pytest.raises(ValueError, match="calibrated for"):
        session_overlay(config, small)
    missing = replace(config, gui=replace(config.gui, overlay=str(tmp_path / "none.json")))
    with pytest.raises(FileNotFoundError, match="calibrate-overlay"):
        session_overlay(missing, cam)
    # no file: the simulated camera's own projection; no camera: a plain layout
    plain = parse_config("")
    assert session_overlay(plain, None).size == (640, 480)


def test_cli_without_a_camera_is_bad_input(tmp_path, capsys):
    cfg = tmp_path / "nocam.toml"
    cfg.write_text("[session]\nseed = 1\n")
    assert main(["calibrate-overlay", str(cfg), "--output", str(tmp_path / "o.json")]) == 2
    assert "camera is empty" in capsys.readouterr().err
    cfg.write_text('[devices]\ncamera = "sim://"\n')
    assert main(["calibrate-overlay", str(cfg), "--output", "/nonexistent/dir/o.json"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_live_overlay_check_flags_a_shifted_overlay():
    from errloop.ui.overlay_check import OverlayCheck

    clock, arm, cam = _sim()
    with clock.participant(), arm, cam:
        good = cam.overlay_homography(arm)
        shifted = Homography(np.array([[1, 0, 12.0], [0, 1, 0], [0, 0, 1]]) @ good.matrix,
                             good.size)
        checks = [OverlayCheck(good), OverlayCheck(shifted)]
        arm.move_to_cell((2, 1))
        for check in checks:
            check.moving()
        assert arm.wait_until_arrived(5.0)
        for check in checks:
            check.arrived((2, 1), clock.now())
        for _ in range(10):
            frame = cam.read(timeout=1.0)
            for check in checks:
                check.frame(frame)
    ok, bad = (c.health() for c in checks)
    assert ok["condition"] == "ok" and ok["error_px"] < 2.0 and ok["cell"] == [2, 1]
    assert bad["condition"] == "misaligned" and 10.0 < bad["error_px"] < 14.0
