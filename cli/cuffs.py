"""``errloop cuffs``: check real cuffs in the lab, or emulate a cuff controller on a pty.

``errloop cuffs check URL`` opens the cuffs, reports firmware, round trips and the clock
map, then vibrates each direction in turn so the experimenter can confirm every cuff sits
on the limb the protocol thinks it does. ``errloop cuffs emulate --link PATH`` runs the
controller emulator on a pty published at PATH until interrupted, then prints what a
person would have felt — for trying a session config with ``serial://PATH`` without
hardware.
"""

from __future__ import annotations

import argparse
import os
import signal
import threading
from pathlib import Path

import numpy as np

from errloop.cli.main import EXIT_USAGE, CliError
from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import DeviceCondition, EventBus
from errloop.devices.base import DeviceContext, DeviceError, Vibrotactile
from errloop.devices.cuffs.cuff_link import CuffLink
from errloop.devices.registry import create_device
from errloop.sims.devices.cuffs import FeltVibration

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("cuffs", help="check vibrotactile cuffs, or emulate a controller",
                              description="Check vibrotactile cuffs or emulate their controller.")
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    check = actions.add_parser(
        "check", help="ping the cuffs and vibrate every direction once",
        description="Open the cuffs, report firmware, round trips and the clock map, then "
        "vibrate each direction in turn.",
    )
    check.add_argument("url", help="cuffs URL, e.g. serial:///dev/ttyUSB0?baud=115200")
    check.add_argument("--duration", type=float, default=1.0, help="seconds per vibration")
    check.add_argument("--intensity", type=float, default=1.0, help="0-1")
    check.add_argument("--pings", type=int, default=50, help="round trips to measure")
    check.set_defaults(func=_check)
    emulate = actions.add_parser(
        "emulate", help="run the cuff controller emulator on a pty",
        description="Emulate a cuff controller on a pty published at --link until "
        "interrupted (Ctrl-C) or --seconds pass; then print what was felt.",
    )
    emulate.add_argument("--link", type=Path, required=True,
                         help="path of the port to publish, e.g. /tmp/ttyCUFF0")
    emulate.add_argument("--seconds", type=float, help="stop after this long")
    emulate.add_argument("--drift-ppm", type=float, default=0.0, help="controller clock drift")
    emulate.add_argument("--plot", type=Path, help="also draw what was felt (PNG, SVG or PDF)")
    emulate.set_defaults(func=_emulate)


def _check(args: argparse.Namespace) -> int:
    if not 0 < args.duration <= 10 or not 0 <= args.intensity <= 1 or args.pings < 1:
        raise CliError("need 0 < --duration <= 10, 0 <= --intensity <= 1, --pings >= 1",
                       EXIT_USAGE)
    clock, bus = WallClock(), EventBus()
    bus.subscribe(DeviceCondition, lambda e: print(f"  [{e.condition}] {e.detail}"))
    cuffs = create_device("vibrotactile", args.url, DeviceContext(clock, bus))
    assert isinstance(cuffs, Vibrotactile)
    try:
        with cuffs:
            _report_link(cuffs, args.pings)
            for direction, sites in cuffs.direction_sites.items():
                print(f"{direction:>6}: {' + '.join(sites)}", flush=True)
                cuffs.vibrate_direction(direction, args.duration, args.intensity)
                clock.sleep(args.duration + 0.5)
    except DeviceError as exc:
        raise CliError(str(exc)) from None
    return 0


def _report_link(cuffs: Vibrotactile, pings: int) -> None:
    if not isinstance(cuffs, CuffLink):
        print(f"{cuffs.name}: simulated cuffs, sites {', '.join(cuffs.sites)}")
        return
    rtt = np.array([cuffs.ping() for _ in range(pings)]) * 1e3
    major, minor = cuffs.firmware_version or (0, 0)
    print(f"{cuffs.name}: firmware {major}.{minor}, sites {', '.join(cuffs.sites)}")
    print(f"round trip over {pings} pings: median {np.median(rtt):.3f} ms, "
          f"max {rtt.max():.3f} ms; clock map ±{cuffs.clock_map.uncertainty * 1e3:.3f} ms")
    status = cuffs.status()
    if status.faulty_sites:
        print(f"faulty motors: {', '.join(status.faulty_sites)}")


def _emulate(args: argparse.Namespace) -> int:
    from errloop.sims.emulators.cuff_controller import CuffController
    from errloop.sims.emulators.cuff_emulator import PtyCuffEmulator

    link: Path = args.link
    if args.plot is not None and args.plot.suffix.lower() not in (".png", ".svg", ".pdf"):
        raise CliError(f"--plot {args.plot}: expected a .png, .svg or .pdf file", EXIT_USAGE)
    if not link.parent.is_dir():
        raise CliError(f"--link {link}: folder {link.parent} does not exist", EXIT_USAGE)
    if link.exists() and not link.is_symlink():
        raise CliError(f"--link {link}: exists and is not a symlink; not replacing it",
                       EXIT_USAGE)
    controller = CuffController(WallClock(), drift_ppm=args.drift_ppm)
    emulator = PtyCuffEmulator(controller, link.parent, link_name=link.name)
    clock = controller.clock
    end = clock.now() + args.seconds if args.seconds is not None else float("inf")
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    emulator.start()
    try:
        print(f"emulating a cuff controller on {emulator.port}", flush=True)
        while not stop.wait(min(1.0, max(0.0, end - clock.now()))) and clock.now() < end:
            emulator.check()
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        emulator.close()
    felt = controller.felt.entries
    print(f"felt {len(felt)} vibrations ({controller.stats.commands} commands, "
          f"{controller.stats.duplicates} retries answered from the cache):")
    if felt:
        t0 = felt[0].t
        print("| t (s) | site | duration (s) | intensity |")
        print("|---|---|---|---|")
        for f in felt:
            print(f"| {f.t - t0:.3f} | {f.site} | {f.duration:.3f} | {f.intensity:.2f} |")
    if args.plot is not None:
        _plot_felt(felt, controller.sites, args.plot)
        print(f"plot: {args.plot}")
    return 0


def _plot_felt(felt: list[FeltVibration], sites: tuple[str, ...], path: Path) -> None:
    """One row per site, one bar per vibration (shade = intensity); written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = felt[0].t if felt else 0.0
    fig, ax = plt.subplots(figsize=(10, 0.6 * len(sites) + 1.5))
    for row, site in enumerate(sites):
        bars = [(f.t - t0, f.duration) for f in felt if f.site == site]
        shades = [(0.8, 0.1, 0.1, 0.2 + 0.8 * f.intensity) for f in felt if f.site == site]
        ax.broken_barh(bars, (row - 0.4, 0.8), facecolors=shades)
    ax.set_yticks(range(len(sites)), sites)
    ax.set_xlabel("time since the first vibration (s)")
    ax.set_title(f"what was felt: {len(felt)} vibrations")
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp")
    fig.savefig(tmp, format=path.suffix.lstrip(".").lower())
    plt.close(fig)
    os.replace(tmp, path)
