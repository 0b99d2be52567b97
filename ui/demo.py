"""The GUI on the simulated devices in real time: ``python -m errloop.ui.demo configs/sim.toml``.

Runs the training phase of the config on the wall clock with the GUI attached: the person's
view shows the grid and cursor (over the simulated camera's video when the config or
``--camera`` names one), the operator's view shows the EEG, averages at FCz, device health
and the learning curve, and its controls pause, resume or abort the protocol. It is also
the reference for serving :class:`~errloop.ui.server.UiServer` from a runner of its own.
"""

from __future__ import annotations

import argparse
import sys
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np

from errloop.core.runtime.clock import Clock
from errloop.core.runtime.config import SessionConfig, load_config
from errloop.protocol.assembly import assemble
from errloop.protocol.control import SessionAborted
from errloop.protocol.devices import DeviceSet
from errloop.protocol.steps import StepContext
from errloop.protocol.training import TrainingProtocol, TrainingTrial
from errloop.ui.server import UiServer

__all__ = ["feed_eeg", "main", "run_demo"]


def feed_eeg(devices: DeviceSet, ui: UiServer, clock: Clock, stop: threading.Event,
             period: float = 0.05) -> None:
    """Read the amplifier and hand the chunks to the GUI (with stream figures) until ``stop``."""
    amp = devices.amplifier
    total, t_first = 0, None
    while not stop.wait(period):
        chunk = amp.read(timeout=0.0)
        if not len(chunk):
            continue
        ui.push_eeg(chunk.data, chunk.timestamps, amp.channel_names, amp.sampling_rate)
        total += len(chunk)
        t_first = chunk.timestamps[0] if t_first is None else t_first
        span = chunk.timestamps[-1] - t_first
        ui.set_health(amp.name, stream=amp.stream_state.value, samples=total,
                      rate_hz=round(total / span, 1) if span > 0 else 0.0,
                      gap=bool(chunk.gap_before))


def run_demo(config: SessionConfig, host: str | None = None, port: int | None = None,
             camera: str | None = None, wait_start: bool = False,
             ready: threading.Event | None = None,
             servers: list[UiServer] | None = None) -> list[TrainingTrial]:
    """Run the training phase in real time with the GUI; returns the trials made.

    ``host``/``port`` default to the config's ``[gui]`` section.
    ``ready`` is set once the GUI serves; ``servers`` receives the :class:`UiServer`
    (both for callers that drive a browser against it).
    """
    if camera is not None:
        config = replace(config, devices=replace(config.devices, camera=camera))
    rig = assemble(config, realtime=True)
    clock, bus, control, devices = rig.clock, rig.bus, rig.control, rig.devices
    devices.open()  # a simulated amplifier brings its person, a simulated camera films the arm
    ctx: StepContext | None = None
    stop = threading.Event()
    feeder_errors: list[BaseException] = []
    trials: list[TrainingTrial] = []
    ui: UiServer | None = None

    def feed() -> None:
        try:
            feed_eeg(devices, ui, clock, stop)
        except Exception as exc:  # noqa: BLE001 - re-raised once the session is over
            feeder_errors.append(exc)
            control.abort(f"EEG to the GUI failed: {exc}")

    feeder = threading.Thread(target=feed, name="ui-eeg", daemon=True)
    try:
        ui = UiServer.for_session(config, bus, control, clock, devices,
                                  host=host or config.gui.host,
                                  port=config.gui.port if port is None else port)
        ui.start()
        if servers is not None:
            servers.append(ui)
        feeder.start()
        if ready is not None:
            ready.set()
        if wait_start and not ui.wait_for_start(timeout=3600.0):
            raise SessionAborted("nobody pressed Start within an hour")
        ctx = rig.step_context()
        protocol = TrainingProtocol(config.training, ctx,
                                    np.random.default_rng(config.session.seed))
        trials = protocol.run()
    except SessionAborted as exc:
        print(f"stopped: {exc}", file=sys.stderr)
    finally:
        stop.set()
        if feeder.is_alive():
            feeder.join(5.0)
        if ui is not None:
            ui.stop()
        if ctx is not None and ctx.tactile is not None:
            ctx.tactile.close()
        devices.close()
    if feeder_errors:
        raise RuntimeError(f"EEG to the GUI failed: {feeder_errors[0]!r}") from feeder_errors[0]
    if ui is not None:
        ui.check()
    return trials


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m errloop.ui.demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("config", type=Path, help="session config (TOML), e.g. configs/sim.toml")
    p.add_argument("--host", help="address to serve on (default: [gui] host, loopback); "
                   "open both views from the printed URLs (they carry the tokens)")
    p.add_argument("--port", type=int, help="TCP port (default: [gui] port; 0 = any free port)")
    p.add_argument("--camera", help="camera URL overriding the config, e.g. sim://")
    p.add_argument("--wait-start", action="store_true",
                   help="wait for Start in the operator's view before the first move")
    args = p.parse_args(argv)
    try:
        config = load_config(args.config)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    trials = run_demo(config, args.host, args.port, args.camera, args.wait_start)
    print(f"{len(trials)} trials")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
