"""``errloop export RUN... --to fif|epochs|bids|edf -o DIR``: recorded sessions for EEG tools.

``fif``: MNE Raw (``RUN_raw.fif``) with one annotation per event, described by its label
(``move/error``, ``decision/correct``, ... see docs/recording.md); ``epochs``: the training
and testing moves as MNE epochs (``RUN-epo.fif``, ids ``training/move/error`` ...);
``bids``: EEG-BIDS through mne-bids (DIR is the dataset root; each export of a subject's run
adds the next ``run-N``); ``edf``: EDF+ with the labels as annotations (``RUN.edf``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from errloop.cli.main import EXIT_USAGE, CliError

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    from errloop.core.recording.export import EXPORT_FORMATS

    p = subparsers.add_parser(
        "export", help="export a recorded session as MNE .fif, epochs, EEG-BIDS or EDF",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN",
                   help="run folder (or its session.xdf); several are exported in order")
    p.add_argument("--to", required=True, choices=EXPORT_FORMATS, help="format to write")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="DIR",
                   help="folder to write into (created if missing; the BIDS root for bids)")
    p.set_defaults(func=_export)


def _export(args: argparse.Namespace) -> int:
    from errloop.core.recording.export import ExportError, export_recording

    for run in args.runs:
        try:
            written = export_recording(run, args.to, args.output)
        except ExportError as exc:
            raise CliError(str(exc), EXIT_USAGE) from None
        except FileExistsError as exc:
            raise CliError(f"{exc}; not overwritten") from None
        print(f"exported: {written}")
    return 0
