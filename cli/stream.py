"""``errloop stream --sim``: publish synthetic EEG (and task markers) as live LSL streams."""

from __future__ import annotations

import argparse
import sys
import threading

from errloop.cli.main import EXIT_USAGE, CliError
from errloop.sims.subjects.presets import PRESETS

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "stream", help="publish synthetic EEG as an LSL amplifier stream",
        description="Publish the synthetic ErrP EEG of a subject preset as an LSL EEG stream "
        "(NAME, source_id NAME-eeg) and the task's events as LSL marker streams "
        "(NAME-markers: labels such as move/error; NAME-markers-json: each event's JSON; "
        "NAME-markers-codes: the labels' codes, for mne-lsl's EpochsStream), in real time, "
        "until interrupted or --seconds have passed.",
    )
    p.add_argument("--sim", action="store_true", required=True,
                   help="stream the synthetic EEG (the only source for now)")
    p.add_argument("--name", default="errloop-sim", help="LSL stream name (default %(default)s)")
    p.add_argument("--subject", default="S01", type=str.upper, choices=sorted(PRESETS),
                   help="synthetic subject preset (default %(default)s)")
    p.add_argument("--seed", type=int, default=1, help="random seed (default %(default)s)")
    p.add_argument("--rate", type=float, default=256.0, help="sampling rate, Hz")
    p.add_argument("--interval", type=float, default=2.5, help="seconds between moves")
    p.add_argument("--seconds", type=float, default=0.0,
                   help="stop after this long (default: run until Ctrl-C)")
    p.add_argument("--no-markers", action="store_true", help="no marker stream")
    p.set_defaults(func=_stream)


def _stream(args: argparse.Namespace) -> int:
    from errloop.sims.emulators.lsl_stream import SimStreamer, StreamSettings

    if args.rate < 32 or args.interval <= 0 or args.seconds < 0:
        raise CliError("need --rate >= 32, --interval > 0 and --seconds >= 0", EXIT_USAGE)
    settings = StreamSettings(name=args.name, subject=args.subject, seed=args.seed,
                              rate=args.rate, interval_s=args.interval,
                              markers=not args.no_markers)
    streamer = SimStreamer(settings)
    streamer.start()
    print(f"streaming {settings.subject} as LSL '{settings.name}' ({settings.rate:g} Hz)"
          + ("" if args.no_markers else f" with markers '{settings.name}-markers'"),
          file=sys.stderr, flush=True)
    done = threading.Event()
    try:
        while not done.wait(min(0.5, args.seconds) if args.seconds else 0.5):
            streamer.check()
            if args.seconds and streamer.clock.now() - streamer.amplifier.t0 >= args.seconds:
                break
    except KeyboardInterrupt:  # Ctrl-C is how a stream without --seconds ends
        pass
    finally:
        streamer.stop()
    print(f"pushed {streamer.eeg.pushed} samples, {streamer.trials} moves", file=sys.stderr)
    return 0
