"""``errloop calibrate``: calibrate an ErrP decoder from recorded data; write report + model.

Input: a session's run folder or its ``session.xdf`` (its training moves, filtered as the
session filters them), a ``.npz`` (``epochs`` (n, channels, samples) in µV from the onset,
``labels`` 1 = error, ``sampling_rate``, optional ``channel_names``) or an MNE epochs
``.fif`` (``--error-event`` names the error events). Output folder: ``report.json``,
``summary.md``, ``auc_per_delay.png``, ``grand_average.png`` and ``model.npz``, which a
session config uses with ``[calibration] model = "OUT/model.npz"``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from errloop.cli.main import EXIT_USAGE, CliError
from errloop.cli.progress import Progress
from errloop.core.decoding.calibration import DEFAULT_DELAYS, calibrate
from errloop.core.decoding.calibration_report import write_calibration_report
from errloop.core.decoding.decoders import DECODERS
from errloop.core.decoding.model_io import save_model
from errloop.core.recording.datasets import DatasetError, load_dataset
from errloop.core.recording.session_recording import RECORDING_NAME

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate an ErrP decoder from a run folder, session.xdf, .npz or MNE .fif",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("input", type=Path,
                   help="run folder, session.xdf, .npz or MNE epochs -epo.fif")
    p.add_argument("-o", "--output", type=Path, required=True, help="report folder to write")
    p.add_argument("--decoder", default="best", choices=[*DECODERS, "best"],
                   help="decoder to cross-validate; 'best' compares paper and xdawn "
                        "(default: %(default)s)")
    p.add_argument("--error-event", action="append", default=[], metavar="NAME",
                   help="event name or code of error trials in a .fif (repeatable)")
    p.add_argument("--delays", type=float, nargs="+", default=list(DEFAULT_DELAYS),
                   metavar="S", help="candidate window delays in s (default: 0.0 ... 1.0)")
    p.add_argument("--window", type=float, default=0.8, metavar="S",
                   help="window length in s (default: %(default)s)")
    p.add_argument("--band-width", type=float, default=2.0, metavar="HZ",
                   help="band-power band width; 1 with --window 0.703125 gives the paper's "
                        "stated 45 time + 8 band features (default: %(default)s)")
    p.add_argument("--folds", type=int, default=10, help="CV folds (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    p.add_argument("--jobs", type=int, default=2, help="delays cross-validated in parallel "
                   "(default: %(default)s)")
    p.add_argument("--subject", default=None, help="subject label (default: file name)")
    p.add_argument("--preprocess", action="store_true",
                   help="apply CAR + 1-10 Hz band-pass to each epoch of a .npz/.fif (data not "
                        "yet filtered; a recording is always filtered like the session)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    bar = Progress.for_args("calibrate", args)
    try:
        ds = load_dataset(args.input, args.error_event, args.preprocess,
                          epoch_s=max(args.delays) + args.window)
        result = calibrate(
            ds.epochs, ds.labels, ds.sampling_rate, delays=args.delays, window_s=args.window,
            folds=args.folds, decoder=args.decoder, seed=args.seed,
            channel_names=ds.channel_names, progress=bar.callback("delays"), n_jobs=args.jobs,
            band_width_hz=args.band_width,
        )
    except DatasetError as exc:
        raise CliError(str(exc), EXIT_USAGE) from None
    except ValueError as exc:
        raise CliError(f"{args.input}: {exc}", EXIT_USAGE) from None
    finally:
        bar.close()
    if ds.rejected:
        print(f"{len(ds.rejected)} trial(s) left out (window incomplete or across a gap)")
    named = args.input.parent if args.input.name == RECORDING_NAME else args.input
    subject = args.subject or named.name.split(".")[0]
    out = write_calibration_report(result, ds.epochs, ds.labels, args.output, subject=subject,
                                   extra={"input": str(args.input), "source": ds.source})
    save_model(result.model, out / "model.npz")
    for name, scores in result.scores.items():
        mark = "*" if name == result.selected else " "
        i = scores.best_index
        print(f"{mark} {name:<6} delay {scores.best_delay:.2f} s  C {scores.c[i]:.2f}  "
              f"E {scores.e[i]:.2f}  AUC {scores.auc[i]:.3f}")
    print(f"report and model written to {out}")
    return 0
