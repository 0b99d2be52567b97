"""``errloop report RUN_DIR...``: HTML + PNG report from one or more session recordings."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from errloop.cli.main import EXIT_USAGE, CliError
from errloop.core.recording.session_recording import RECORDING_NAME

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report", help="write the HTML report of one or more recorded sessions",
        description="Grand averages, time-frequency, calibration and testing tables, route and "
        "target learning figures. Several run folders are aggregated per condition.",
    )
    p.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR",
                   help="run folders (each with its session.xdf); other folders are skipped")
    p.add_argument("-o", "--output", type=Path,
                   help="report folder (default: RUN_DIR/report, or ./report for several)")
    p.set_defaults(func=_report)


def _report(args: argparse.Namespace) -> int:
    from errloop.protocol.report import write_report

    runs = [d for d in args.run_dirs if (d / RECORDING_NAME).is_file()]
    for d in args.run_dirs:
        if d not in runs:
            print(f"errloop report: skipping {d}: no {RECORDING_NAME} (not a run folder)",
                  file=sys.stderr)
    if not runs:
        raise CliError("no run folder among the arguments", EXIT_USAGE)
    out = args.output or (runs[0] / "report" if len(runs) == 1 else Path("report"))
    print(f"report: {write_report(runs, out)}")
    return 0
