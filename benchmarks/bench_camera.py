"""Simulated camera frames/s and command -> cursor-drawn latency in the browser.

Frames/s: the MuJoCo camera rendering the UR5 scene offscreen at 640x480 as fast as it
can (a 120 Hz schedule it cannot keep, so it renders back to back), with the settings
side by side. Latency: cursor commands published on the bus, the person's view in
headless chromium drawing them and reporting the draw time on the session clock; the
figure is reported time minus command time, without and with the video streaming.
"""

from __future__ import annotations

import os
import time

import numpy as np

from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import CursorShown, EventBus, EventLog, MoveCommanded, PhaseChanged
from errloop.core.runtime.phases import Machine, SessionPhase
from errloop.devices.base import DeviceContext
from errloop.protocol.control import SessionControl
from errloop.sims.devices.camera import SimCamera
from errloop.ui.browser import browser_context
from errloop.ui.server import UiServer

RENDER_SECONDS = 3.0
N_COMMANDS = 40


def _render_rate(shadows: bool, antialias: bool, size: tuple[int, int] = (640, 480)) -> float:
    ctx = DeviceContext(clock=WallClock(), bus=EventBus())
    cam = SimCamera(ctx, size=size, fps=120.0, shadows=shadows, antialias=antialias, queue=1000)
    with cam:
        first = cam.read(timeout=10.0)
        start = time.perf_counter()
        n = 0
        while time.perf_counter() - start < RENDER_SECONDS:
            last = cam.read(timeout=10.0)
            n += 1
    return n / (last.t - first.t)


def _latencies(with_video: bool) -> np.ndarray:
    clock, bus = WallClock(), EventBus()
    control = SessionControl(clock, bus)
    log = EventLog(bus, CursorShown)
    ctx = DeviceContext(clock=clock, bus=bus)
    cam = SimCamera(ctx, fps=15.0) if with_video else None
    if cam is not None:
        cam.open()
    cells = [(0, 0), (1, 0), (1, 1), (0, 1)]
    try:
        with UiServer(bus, control, clock, port=0, camera=cam, announce=lambda s: None) as ui, \
                browser_context() as browser:
            page = browser.new_page()
            page.goto(ui.person_url())
            page.wait_for_function("document.body.dataset.connection === 'open'", timeout=20_000)
            page.wait_for_timeout(500)  # clock-sync burst
            bus.publish(PhaseChanged(t=clock.now(), phase=SessionPhase.ROUTE_LEARNING))
            commands = {}
            for trial in range(1, N_COMMANDS + 1):
                frm, to = cells[(trial - 1) % 4], cells[trial % 4]
                t = clock.now()
                commands[trial] = t
                bus.publish(MoveCommanded(t=t, phase=Machine.TESTING, trial=trial,
                                          from_cell=frm, to_cell=to, direction="right",
                                          target=(0, 3), is_error=False))
                bus.publish(CursorShown(t=t, trial=trial, cell=to))
                page.wait_for_function(f"document.body.dataset.recordedSeq === '{trial}'",
                                       timeout=10_000)
                page.wait_for_timeout(50)
            page.close()
    finally:
        if cam is not None:
            cam.close()
    shown = {e.trial: e.t for e in log.of_type(CursorShown) if e.source == "display"}
    return np.array([shown[k] - commands[k] for k in sorted(shown)])


def main() -> None:
    rows = []
    for shadows, antialias in ((False, False), (False, True), (True, False)):
        rate = _render_rate(shadows, antialias)
        rows.append((f"shadows={'on' if shadows else 'off'}, "
                     f"antialias={'on' if antialias else 'off'}", rate))
    print(f"MUJOCO_GL={os.environ['MUJOCO_GL']}, {os.cpu_count()} CPUs\n")
    print("| simulated camera 640x480 | frames/s |")
    print("|---|---|")
    for label, rate in rows:
        print(f"| {label} | {rate:.1f} |")
    print()
    print(f"| command -> cursor drawn ({N_COMMANDS} commands) | median ms | p95 ms | max ms |")
    print("|---|---|---|---|")
    for with_video in (False, True):
        lat = _latencies(with_video) * 1e3
        label = "with 15 fps video" if with_video else "overlay only"
        print(f"| {label} | {np.median(lat):.1f} | {np.percentile(lat, 95):.1f} | "
              f"{lat.max():.1f} |")
