"""``errloop run CONFIG``: run a session (simulated or on hardware) into a run folder."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from errloop.core.config import load_config
from errloop.protocol.session import run_session
from errloop.protocol.training import TrainingTrial

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run", help="run a session from a TOML config",
        description="Run a session. With simulated devices it runs in virtual time "
        "(as fast as possible) unless --realtime is given.",
    )
    p.add_argument("config", type=Path, help="session config (TOML), e.g. configs/sim.toml")
    p.add_argument("--realtime", action="store_true", help="run on the wall clock")
    p.add_argument("--output", type=Path, help="run folder (default: under session.output_dir)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    config = load_config(args.config)
    bar = tqdm(total=config.training.trials, desc="training", unit="trial",
               disable=args.quiet, file=sys.stderr)

    def on_trial(trial: TrainingTrial) -> None:
        bar.update(1)

    try:
        result = run_session(config, realtime=args.realtime, run_dir=args.output,
                             on_trial=on_trial)
    finally:
        bar.close()
    s = result.summary
    print(f"{s['training_trials']} trials ({s['training_errors']} errors), "
          f"{s['eeg_samples']} EEG samples, {s['session_seconds']:.0f} s of session time")
    print(f"results: {result.run_dir}")
    return 0
