"""``errloop rehearse CONFIG``: a lab's session through its own drivers, against emulators."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from errloop.cli.main import EXIT_USAGE, CliError
from errloop.cli.progress import Progress

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "rehearse", help="rehearse a lab config: its drivers against emulated devices",
        description="Run the session of a lab config (hardware URLs) through its real drivers "
        "against an emulator of each device: synthetic EEG of a simulated person on LSL, "
        "errloop robot-server or the simulated UR controller, the cuff controller on a pty or "
        "a virtual CAN bus, the simulated camera. The result is a normal run folder; "
        "summary.json says which URL each driver drove and what its link went through. "
        "Without --realtime the session runs in virtual time: the lsl://, ur5+udp://, "
        "ur5+rtde://, serial:// and can:// drivers over an in-memory network to the "
        "simulated person's EEG outlet, the robot server or the simulated UR controller and "
        "the cuff firmware; cameras as the sim:// camera.",
    )
    p.add_argument("config", type=Path, help="lab config (TOML), e.g. configs/lab-udp.toml")
    p.add_argument("--trials", type=int, metavar="N",
                   help="N training and N testing trials (default: the config's)")
    p.add_argument("--realtime", action="store_true",
                   help="wall clock, real loopback sockets, a pty and LSL")
    p.add_argument("-o", "--output", type=Path, help="run folder (default: under "
                   "session.output_dir)")
    p.add_argument("--faults", metavar="SPEC", default="",
                   help="faults at session times (from the start of training), e.g. "
                   "robot-stall@120s:0.8s,lsl-restart@300s,cuffs-unplug@400s:2s,udp-loss:20%%; "
                   "on either clock")
    p.set_defaults(func=_rehearse)


def _rehearse(args: argparse.Namespace) -> int:
    from errloop.cli.rehearsal import rehearse, with_trials
    from errloop.cli.run import StopOnSignal, _exit_code, session_progress
    from errloop.core.runtime.config import load_config
    from errloop.protocol.control import SessionAborted
    from errloop.protocol.session import make_run_dir
    from errloop.sims.rehearsal.fault_spec import FaultSpecError, parse_faults
    from errloop.sims.rehearsal.lab import RehearsalError

    if args.trials is not None and args.trials < 1:
        raise CliError(f"--trials {args.trials}: expected at least 1", EXIT_USAGE)
    try:
        faults = parse_faults(args.faults) if args.faults else []
    except FaultSpecError as exc:
        raise CliError(str(exc), EXIT_USAGE) from None
    config = load_config(args.config)
    if args.trials is not None:
        config = with_trials(config, args.trials)
    # nobody sits at the terminal of a rehearsal: the calibration is reviewed by its AUC
    config = dataclasses.replace(
        config, calibration=dataclasses.replace(config.calibration, review="auto"))
    run_dir = args.output or make_run_dir(config)
    reporter = Progress.for_args("rehearse", args)
    try:
        with StopOnSignal() as stop:
            result = rehearse(config, realtime=args.realtime, run_dir=run_dir, faults=faults,
                              on_progress=session_progress(reporter), control_hook=stop.hook)
    except (FaultSpecError, RehearsalError) as exc:
        raise CliError(str(exc), EXIT_USAGE) from None
    except SessionAborted as exc:
        raise CliError(f"rehearsal stopped: {exc}", code=_exit_code(exc)) from None
    except (ValueError, RuntimeError) as exc:
        if not str(exc).startswith("calibration"):
            raise
        raise CliError(f"{exc}; rehearse with more --trials") from None
    finally:
        reporter.close()
    s = result.summary
    rehearsal = s["rehearsal"]
    print(f"rehearsed on the {rehearsal['clock']} clock: {s['training_trials']} training, "
          f"{s['testing_trials']} testing trials")
    folds = rehearsal["calibration_folds"]
    if folds is not None and folds["used"] != folds["configured"]:
        print(f"calibration: {folds['used']}-fold cross-validation instead of "
              f"{folds['configured']} ({folds['errors']} error trials of {folds['trials']})")
    for kind, url in s["devices"].items():
        print(f"  {kind:<12} {rehearsal['lab_devices'].get(kind, '')} -> {url}")
    for name, stats in s["links"].items():
        print(f"  {name}: {json.dumps(stats)}")
    for fault in rehearsal["faults"]:
        when = f" at {fault['started_s']:.1f} s" if "started_s" in fault else ""
        dropped = f": {fault['dropped']} datagrams dropped" if "dropped" in fault else ""
        print(f"  fault {fault['fault']}{when}{dropped}")
    print(f"results: {result.run_dir}")
    return 0
