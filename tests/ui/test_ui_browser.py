"""The GUI in a real browser: Debian chromium, headless, driven by Playwright, on loopback."""

from __future__ import annotations

import base64
import io
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from errloop.core.learning.grids import diamond_grid
from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.config import parse_config
from errloop.core.runtime.events import (
    CursorShown,
    ErrPDecision,
    EventBus,
    EventLog,
    IterationEnded,
    MoveCommanded,
    PhaseChanged,
    TrialStarted,
)
from errloop.core.runtime.phases import ControlState, Machine, MachineState, SessionPhase
from errloop.protocol.control import SessionControl
from errloop.ui.browser import browser_context
from errloop.ui.demo import run_demo
from errloop.ui.server import UiServer

pytestmark = [pytest.mark.timeout(120), pytest.mark.system_packages("chromium")]

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"


def artifact(name: str) -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS / name


@pytest.fixture
def session():
    clock, bus = WallClock(), EventBus()
    log, control = EventLog(bus), SessionControl(clock, bus)
    ui = UiServer(bus, control, clock, port=0, announce=lambda line: None)
    ui.start()
    yield clock, bus, log, control, ui
    ui.stop()
    ui.check()


@pytest.fixture(scope="module")
def browser():
    with browser_context() as context:
        yield context


def _command(clock, bus, trial, frm, to, target, phase="training"):
    t = clock.now()
    direction = {(1, 0): "right", (-1, 0): "left", (0, 1): "up", (0, -1): "down"}[
        (to[0] - frm[0], to[1] - frm[1])]
    bus.publish(TrialStarted(t=t, phase=phase, trial=trial, iteration=1))
    bus.publish(MoveCommanded(t=t, phase=phase, trial=trial, from_cell=frm, to_cell=to,
                              direction=direction, target=target, is_error=False))
    bus.publish(CursorShown(t=t, trial=trial, cell=to))
    return t


def _canvas_rgb(page, x, y):
    return page.evaluate(
        "([x, y]) => Array.from(document.getElementById('view').getContext('2d')"
        ".getImageData(x, y, 1, 1).data.slice(0, 3))", [x, y])


def test_person_view_shows_cursor_and_reports_its_draw_time(session, browser):
    clock, bus, log, _, ui = session
    page = browser.new_page()
    errors = []
    page.on("pageerror", errors.append)
    page.goto(ui.person_url())
    page.wait_for_function("document.body.dataset.cursor === '0,0'", timeout=10_000)
    bus.publish(PhaseChanged(t=clock.now(), phase=MachineState(Machine.TRAINING, "ready")))
    reports = []
    for trial, (frm, to) in enumerate([((0, 0), (1, 0)), ((1, 0), (2, 0)), ((2, 0), (3, 0))], 1):
        t_cmd = _command(clock, bus, trial, frm, to, target=(3, 0))
        page.wait_for_function(f"document.body.dataset.recordedSeq === '{trial}'",
                               timeout=10_000)
        assert page.evaluate("document.body.dataset.cursor") == f"{to[0]},{to[1]}"
        shown = [e for e in log.of_type(CursorShown) if e.source == "display"]
        assert len(shown) == trial
        report = shown[-1]
        assert report.trial == trial and report.cell == to
        # drawn after the command (up to the clock-sync error), and before we looked
        assert t_cmd - 0.005 <= report.t <= clock.now()
        reports.append(report.t - t_cmd)
    # the red cursor and the green target are on the canvas where the layout puts them
    layout = page.evaluate("window.errloopPerson.layout")
    pixels = {tuple(c): p for c, p in zip(layout["cells"], layout["pixels"], strict=True)}
    r, g, b = _canvas_rgb(page, *map(round, pixels[(3, 0)]))
    assert r > 200 and g < 60 and b < 60  # cursor on the target cell, drawn over the green
    bus.publish(PhaseChanged(t=clock.now(), phase=SessionPhase.ROUTE_LEARNING))
    _command(clock, bus, 4, (0, 0), (0, 1), target=(0, 3), phase="route_learning")
    page.wait_for_function("document.body.dataset.recordedSeq === '4'", timeout=10_000)
    assert page.evaluate("document.body.dataset.grid") == "diamond3"
    layout = page.evaluate("window.errloopPerson.layout")
    pixels = {tuple(c): p for c, p in zip(layout["cells"], layout["pixels"], strict=True)}
    r, g, b = _canvas_rgb(page, *map(round, pixels[(0, 3)]))
    assert g > 180 and r < 60  # the target in green
    page.screenshot(path=artifact("person_route_learning.png"))
    bus.publish(PhaseChanged(t=clock.now(), phase=SessionPhase.TARGET_LEARNING))
    _command(clock, bus, 5, (0, 1), (0, 2), target=(0, 3), phase="target_learning")
    page.wait_for_function("document.body.dataset.recordedSeq === '5'", timeout=10_000)
    assert page.evaluate("document.body.dataset.target") == ""  # hidden in target learning
    r, g, b = _canvas_rgb(page, *map(round, pixels[(0, 3)]))
    assert not (g > 180 and r < 60)
    page.screenshot(path=artifact("person_target_learning.png"))
    assert not errors
    assert all(0 <= d < 1.0 for d in reports)
    display = ui.dashboard.health_message()["devices"]["person's view"]
    assert display["condition"] == "ok" and display["connected"] == 1
    page.close()
    for _ in range(100):  # the server notices the page is gone
        if ui.dashboard.health_message()["devices"]["person's view"]["connected"] == 0:
            break
        clock.sleep(0.05)
    assert ui.dashboard.health_message()["devices"]["person's view"]["condition"] == "disconnected"


def test_person_view_is_read_only(session, browser):
    _, _, log, control, ui = session
    page = browser.new_page()
    page.goto(ui.person_url())
    page.wait_for_function("document.body.dataset.connection === 'open'", timeout=10_000)
    replies = page.evaluate("""() => new Promise((resolve) => {
        const ws = new WebSocket("ws://" + location.host + "/ws/person");
        const got = [];
        ws.onmessage = (ev) => { const m = JSON.parse(ev.data);
            if (m.type === "error") got.push(m.error);
            if (got.length === 3) { ws.close(); resolve(got); } };
        ws.onopen = () => {
            ws.send(JSON.stringify({type: "control", action: "pause", confirmed: true}));
            ws.send(JSON.stringify({type: "move", cell: [1, 0]}));
            ws.send("not json");
        };
    })""")
    assert "read-only" in replies[0] and "read-only" in replies[1] and "JSON" in replies[2]
    assert control.state is ControlState.RUNNING
    assert not [e for e in log.of_type(CursorShown) if e.source == "display"]
    page.close()


def test_operator_view_panels_and_confirmed_controls(session, browser):
    clock, bus, _, control, ui = session
    page = browser.new_page()
    errors = []
    page.on("pageerror", errors.append)
    page.goto(ui.operator_url())
    page.wait_for_function("document.body.dataset.control === 'running'", timeout=10_000)
    # data for every panel: EEG + averages, decisions, Q-maps, learning curve, health
    rate, names = 256.0, ("Fz", "FCz", "Cz")
    rng = np.random.default_rng(0)
    t0 = clock.now() - 6.0
    stamps = t0 + np.arange(int(6 * rate)) / rate
    for k in range(4):
        t_cmd = t0 + 0.5 + 1.2 * k
        bus.publish(MoveCommanded(t=t_cmd, phase="training", trial=k + 1, from_cell=(0, 0),
                                  to_cell=(1, 0), direction="right", target=(3, 0),
                                  is_error=k % 2 == 0))
    data = rng.normal(0, 5, (len(stamps), 3))
    for i in range(0, len(stamps), 26):  # 0.1 s chunks, as an acquisition loop reads them
        ui.push_eeg(data[i:i + 26], stamps[i:i + 26], names, rate)
    for k in range(3):
        bus.publish(ErrPDecision(t=clock.now(), trial=k + 1, is_error=k == 1, score=0.3 * k,
                                 delay=0.5, latency=0.004))
    for steps in (9, 7, 5, 3):
        bus.publish(IterationEnded(t=clock.now(), phase="route_learning", iteration=1,
                                   steps=steps, target=(0, 3)))
    grid = diamond_grid(3)
    q = rng.normal(0, 10, (len(grid), len(grid)))
    ui.push_qmaps({(0, 3): q, (0, -3): -q}, grid, guessed=(0, 3))
    ui.set_health("amplifier:sim", rate_hz=256.0, lost_samples=0, link="ok")
    page.wait_for_function("window.errloopOperator.averages && "
                           "window.errloopOperator.averages.n_error === 2", timeout=10_000)
    page.wait_for_function("window.errloopOperator.qmaps && window.errloopOperator.eeg",
                           timeout=10_000)
    model = page.evaluate("window.errloopOperator")
    assert model["averages"]["n_correct"] == 2 and model["averages"]["channel"] == "FCz"
    assert len(model["eeg"]["channels"]) == 3
    assert [d["trial"] for d in model["decisions"]["latest"]] == [3, 2, 1]
    assert model["curves"]["steps"]["route_learning"] == [9, 7, 5, 3]
    assert len(model["qmaps"]["maps"]) == 2
    assert page.locator("#health").inner_text().count("amplifier:sim") == 1
    page.screenshot(path=artifact("operator.png"), full_page=True)

    # pause needs confirmation: cancel first, nothing happens
    page.click("#btn-pause")
    page.click("#confirm-no")
    assert control.state is ControlState.RUNNING
    page.click("#btn-pause")
    page.click("#confirm-yes")
    page.wait_for_function("document.body.dataset.control === 'paused'", timeout=10_000)
    assert control.state is ControlState.PAUSED
    page.click("#btn-resume")
    page.click("#confirm-yes")
    page.wait_for_function("document.body.dataset.control === 'running'", timeout=10_000)
    page.click("#btn-abort")
    page.click("#confirm-yes")
    page.wait_for_function("document.body.dataset.control === 'aborted'", timeout=10_000)
    assert control.state is ControlState.ABORTED
    assert not errors
    page.close()


def test_pause_button_pauses_the_running_protocol(browser):
    config = parse_config(
        "[session]\nseed = 2\ncondition = 'V'\n"
        "[devices]\nmanipulator = 'sim://?move_s=0.1&latency_s=0.01'\n"
        "[training]\ntrials = 12\ninter_move_s = 0.25\n[feedback]\nmove_duration_s = 0.1\n")
    ready, servers, result = threading.Event(), [], {}
    runner = threading.Thread(
        target=lambda: result.setdefault("trials", run_demo(
            config, port=0, ready=ready, servers=servers)), daemon=True)
    runner.start()
    assert ready.wait(20)
    ui = servers[0]
    moves = EventLog(ui.bus, MoveCommanded)
    page = browser.new_page()
    page.goto(ui.operator_url())
    page.wait_for_function("Number(document.getElementById('trial').textContent) >= 2",
                           timeout=20_000)
    page.click("#btn-pause")
    page.click("#confirm-yes")
    page.wait_for_function("document.body.dataset.control === 'paused'", timeout=10_000)
    n_paused = len(moves.of_type(MoveCommanded))
    ui.clock.sleep(1.0)  # four inter-move intervals: a running protocol would move
    assert len(moves.of_type(MoveCommanded)) <= n_paused + 1  # the one already under way
    assert runner.is_alive()
    page.click("#btn-resume")
    page.click("#confirm-yes")
    runner.join(30)
    assert not runner.is_alive()
    assert len(result["trials"]) == 12
    page.close()


def test_operator_token_is_required_and_given_in_the_printed_url(browser):
    clock, bus = WallClock(), EventBus()
    control = SessionControl(clock, bus)
    lines = []
    with UiServer(bus, control, clock, port=0, token="s3cret", announce=lines.append) as ui:
        assert any("token=s3cret" in line for line in lines)
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(ui.url + "/operator", timeout=5)
        assert err.value.code == 401
        with urllib.request.urlopen(ui.url + "/", timeout=5) as resp:  # person: no token
            assert resp.status == 200
        page = browser.new_page()
        page.goto(ui.url + "/operator?token=s3cret")
        page.wait_for_function("document.body.dataset.control === 'running'", timeout=10_000)
        page.close()
    off = UiServer(bus, control, clock, host="0.0.0.0", port=0, announce=lines.append)
    assert off.token and len(off.token) >= 20



def test_overlay_over_the_simulated_video_matches_the_end_effector(browser):
    """The browser's grid overlay sits on the rendered marker of the simulated arm."""
    from PIL import Image

    from errloop.core.robot.tracking import detect_marker
    from errloop.devices.base import DeviceContext
    from errloop.sims.devices.camera import SimCamera
    from errloop.sims.devices.manipulator import SimManipulator

    clock, bus = WallClock(), EventBus()
    ctx = DeviceContext(clock=clock, bus=bus)
    control = SessionControl(clock, bus)
    arm = SimManipulator(ctx, move_duration=0.3, onset_latency=0.0)
    cam = SimCamera(ctx, fps=15.0, queue=2)
    cam.follow(arm)
    with arm, cam, UiServer(bus, control, clock, port=0, camera=cam,
                            homography=cam.overlay_homography(arm),
                            announce=lambda line: None) as ui:
        page = browser.new_page()
        page.goto(ui.person_url())
        page.wait_for_function("Number(document.body.dataset.frames) > 2", timeout=20_000)
        bus.publish(PhaseChanged(t=clock.now(), phase=SessionPhase.ROUTE_LEARNING))
        errors = []
        for trial, (frm, to) in enumerate([((0, 0), (1, 0)), ((1, 0), (1, 1)),
                                           ((1, 1), (0, 1))], 1):
            _command(clock, bus, trial, frm, to, target=(0, 3), phase="route_learning")
            arm.move_to_cell(to, trial)
            assert arm.wait_until_arrived(5.0)
            t_arrived = clock.now()
            page.wait_for_function(f"window.errloopPerson.frame.t > {t_arrived}",
                                   timeout=10_000)
            shot = page.evaluate("""() => {
                const f = window.errloopPerson.frame;
                const c = document.createElement("canvas");
                c.width = f.bitmap.width; c.height = f.bitmap.height;
                c.getContext("2d").drawImage(f.bitmap, 0, 0);
                const L = window.errloopPerson.layout;
                return {png: c.toDataURL("image/png"), layout: L};
            }""")
            raw = base64.b64decode(shot["png"].split(",", 1)[1])
            image = np.asarray(Image.open(io.BytesIO(raw)).convert("RGB"))
            det = detect_marker(image)
            assert det is not None
            layout = shot["layout"]
            (u, v), = [p for c, p in zip(layout["cells"], layout["pixels"], strict=True)
                       if tuple(c) == to]
            errors.append(float(np.hypot(det.x - u, det.y - v)))
        page.wait_for_function("document.body.dataset.recordedSeq === '3'", timeout=10_000)
        page.screenshot(path=artifact("person_video_overlay.png"))
        page.close()
        overlay: dict = {}
        for _ in range(50):  # the live check reports about once a second, once at rest
            overlay = ui.dashboard.health_message()["devices"].get("overlay", {})
            if overlay.get("cell") == [0, 1]:
                break
            clock.sleep(0.1)
    assert max(errors) < 4.0, errors
    # the server's own live check saw the marker where the overlay puts it
    assert overlay.get("condition") == "ok", overlay
    assert overlay["error_px"] < 4.0 and overlay["cell"] == [0, 1]
