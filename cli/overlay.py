"""``errloop calibrate-overlay CONFIG``: fit the grid overlay to where the arm appears on camera."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from errloop.cli.main import EXIT_USAGE, CliError
from errloop.core.runtime.config import load_config
from errloop.devices.base import DeviceError
from errloop.protocol.assembly import assemble

__all__ = ["register"]


def _cells(text: str) -> list[tuple[int, int]]:
    try:
        cells = [tuple(int(v) for v in item.split(",")) for item in text.split(";") if item]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected cells as 'x,y;x,y;...'") from None
    if any(len(c) != 2 for c in cells) or len(cells) < 4:
        raise argparse.ArgumentTypeError(f"{text!r}: expected at least 4 cells 'x,y;x,y;...'")
    return cells  # type: ignore[return-value]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "calibrate-overlay", help="fit the GUI's grid overlay to the camera image",
        description="Move the arm to reference cells (default: the diamond's tips and centre), "
        "detect the end-effector marker in the camera image and save the cell-to-pixel "
        "homography as JSON (use it as [gui] overlay = \"FILE\"). The arm moves: keep the "
        "workspace clear.",
    )
    p.add_argument("config", type=Path, help="session config naming the manipulator and camera")
    p.add_argument("-o", "--output", type=Path, required=True, help="homography JSON to write")
    p.add_argument("--cells", type=_cells, help="reference cells, e.g. '0,3;3,0;0,-3;-3,0'")
    p.add_argument("--realtime", action="store_true",
                   help="run on the wall clock (always with hardware)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from errloop.ui.calibrate import calibrate_overlay, reference_cells

    config = load_config(args.config)
    if not config.devices.camera:
        raise CliError(f"{args.config}: [devices] camera is empty; name the camera to "
                       "calibrate against", EXIT_USAGE)
    if not args.output.parent.is_dir():
        raise CliError(f"--output: folder {args.output.parent} does not exist", EXIT_USAGE)
    rig = assemble(config, realtime=args.realtime)
    clock, devices = rig.clock, rig.devices  # a simulated camera films the session's arm
    with clock.participant():
        devices.open()
        try:
            cells = args.cells or reference_cells(config.testing.grid_radius)
            result = calibrate_overlay(devices.manipulator, devices.camera, clock, cells)
        except (DeviceError, ValueError) as exc:
            raise CliError(str(exc)) from exc
        finally:
            devices.close()
    result.homography.save(args.output)
    for cell, (u, v), err in zip(result.cells, result.pixels, result.errors_px, strict=True):
        print(f"cell {cell}: marker at ({u:.1f}, {v:.1f}) px, fit error {err:.2f} px")
    print(f"overlay saved to {args.output} (largest fit error {result.max_error_px:.2f} px)",
          file=sys.stderr if result.max_error_px > 5 else sys.stdout)
    return 0
