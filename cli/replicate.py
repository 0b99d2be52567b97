"""``errloop replicate``: the paper's online experiment for the synthetic subjects, closed loop."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from errloop.cli.main import EXIT_USAGE, CliError
from errloop.cli.progress import Progress
from errloop.cli.workers import check_workers

__all__ = ["register"]

EPILOG = """\
examples:
  errloop replicate                                 the eight subjects in their paper conditions
  errloop replicate --conditions both --seeds 3 --jobs 2
  errloop replicate --subjects S01,S02 --set testing.trials=100 --set testing.route_trials=80
  errloop replicate --seeds 20 --scheduler tcp://HOST:8786
  errloop replicate --sim 'errp_drift=-0.3&latency_drift=0.1&noise_drift=1'
  errloop replicate --seeds 3 --adaptations none,supervised,unsupervised,both --jobs 2

Each run's seed is derived from its subject, condition and base seed (--seed .. --seed +
--seeds - 1): see errloop.protocol.replicate.run_seed. An output folder that already holds
runs of the same config keeps the finished ones and resumes the interrupted ones.
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replicate", help="run the paper's online experiment for the synthetic subjects",
        description="Closed-loop sessions (training, calibration, testing) of the synthetic "
        "subjects S01-S08 on the simulated devices in virtual time, in parallel; writes "
        "DIR/runs/<run>/, DIR/tables.csv (one row per run, the paper's values beside it) and "
        "DIR/report/.", epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--subjects", default="S01,S02,S03,S04,S05,S06,S07,S08", metavar="LIST",
                   help="comma-separated subjects (default: all eight)")
    p.add_argument("--conditions", default="paper", choices=("paper", "V", "VT", "both"),
                   help="paper: each subject in its condition of the paper (default); both: "
                   "each subject in V and in VT")
    p.add_argument("--seeds", type=int, default=1, metavar="N", help="base seeds per run (1)")
    p.add_argument("--seed", type=int, default=0, help="first base seed (0)")
    p.add_argument("--set", dest="settings", action="append", default=[],
                   metavar="SECTION.KEY=VALUE", help="config value for every run, repeatable "
                   "(TOML value; a bare word is a string)")
    p.add_argument("--sim", default="", metavar="QUERY", help="simulated-amplifier parameters "
                   "of every run: the slow drifts per hour, e.g. "
                   "'errp_drift=-0.3&latency_drift=0.1&noise_drift=1' (none)")
    p.add_argument("--adaptations", metavar="LIST", help="compare decoders: one replication "
                   "per [decoding] adaptation into DIR/<mode>/ (e.g. "
                   "none,supervised,unsupervised,both; none is required), then "
                   "DIR/adaptation.{md,html,csv}")
    p.add_argument("-o", "--output", type=Path, help="output folder "
                   "(default runs/replicate-<time>)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--jobs", type=int, default=1, help="worker processes (-1 = all cores)")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="run on this Dask scheduler (joblib's Dask backend)")
    p.add_argument("--connect-timeout", type=float, default=30.0, metavar="S",
                   help="seconds to wait for the Dask scheduler (30)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from errloop.protocol.replicate import plan_runs, replicate

    check_workers(args.jobs, args.scheduler)
    try:
        runs = plan_runs([s.strip() for s in args.subjects.split(",") if s.strip()],
                         args.conditions, args.seeds, args.seed)
    except ValueError as exc:
        raise CliError(str(exc), EXIT_USAGE) from None
    out_dir = args.output or Path("runs") / time.strftime("replicate-%Y%m%d-%H%M%S")
    bar = Progress.for_args("replicate", args)
    start = time.perf_counter()
    options = {"sim": args.sim, "n_jobs": args.jobs, "scheduler": args.scheduler,
               "connect_timeout": args.connect_timeout, "progress": bar.callback("runs")}
    try:
        if args.adaptations:
            return _compare(runs, out_dir, args, options)
        rows, index = replicate(runs, out_dir, args.settings, **options)
    except OSError as exc:
        if args.scheduler is None:
            raise CliError(f"{exc}") from None
        raise CliError(f"cannot reach the Dask scheduler {args.scheduler}: {exc}") from None
    finally:
        bar.close()
    elapsed = time.perf_counter() - start
    for cond in sorted({r["condition"] for r in rows}):
        group = [r for r in rows if r["condition"] == cond]
        mean = {k: sum(r[k] for r in group) / len(group) for k in ("train_auc", "test_auc",
                                                                  "delay")}
        print(f"{cond}: {len(group)} run(s), mean train AUC {mean['train_auc']:.3f}, "
              f"test AUC {mean['test_auc']:.3f}, delay {mean['delay']:.2f} s")
    incomplete = [r["run"] for r in rows if r["status"] != "complete"]
    if incomplete:
        print(f"warning: incomplete runs: {', '.join(incomplete)}", file=sys.stderr)
    print(f"{len(runs)} run(s) in {elapsed:.1f} s")
    print(f"tables: {out_dir / 'tables.csv'}")
    print(f"report: {index}")
    return 0


def _compare(runs: list, out_dir: Path, args: argparse.Namespace, options: dict) -> int:
    """--adaptations: one replication per decoder mode, then the comparison."""
    from errloop.protocol.adaptation_compare import replicate_adaptations

    modes = [m.strip() for m in args.adaptations.split(",") if m.strip()]
    note = (f"{len(runs)} run(s) per mode; --sim {args.sim!r}" if args.sim
            else f"{len(runs)} run(s) per mode")
    summary, page = replicate_adaptations(runs, out_dir, modes, args.settings, note, **options)
    for r in summary:
        if r["mode"] != "none":
            print(f"{r['condition']} {r['mode']}: AUC {r['test_auc']:.3f}, "
                  f"mean ΔAUC {r['d_auc']:+.3f}, worst subject {r['worst_d_auc']:+.3f}, "
                  f"goal {r['goal_met']}; on the same moves {r['d_auc_moves']:+.3f} "
                  f"(worst {r['worst_d_auc_moves']:+.3f})")
    print(f"comparison: {page}")
    return 0
