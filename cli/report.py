"""``errloop report RUN_DIR...``: HTML + PNG report from one or more session recordings."""

from __future__ import annotations

import argparse
from pathlib import Path

from .main import CliError

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report", help="write the HTML report of one or more recorded sessions",
        description="Grand averages, time-frequency, calibration and testing tables, route and "
        "target learning figures. Several run folders are aggregated per condition.",
    )
    p.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR")
    p.add_argument("--output", type=Path,
                   help="report folder (default: RUN_DIR/report, or ./report for several)")
    p.set_defaults(func=_report)


def _report(args: argparse.Namespace) -> int:
    from errloop.protocol.report import write_report

    for d in args.run_dirs:
        if not (d / "session.xdf").exists():
            raise CliError(f"{d}: no session.xdf (not a run folder)", code=2)
    out = args.output or (args.run_dirs[0] / "report" if len(args.run_dirs) == 1
                          else Path("report"))
    print(f"report: {write_report(args.run_dirs, out)}")
    return 0
