"""``errloop study``: the paper's simulation study (Fig. 3 and Fig. 4) and larger sweeps."""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np

from errloop.cli.main import EXIT_USAGE, CliError
from errloop.cli.progress import Progress
from errloop.cli.workers import check_workers
from errloop.core.runtime.config import LearningConfig, load_config, parse_config

__all__ = ["parse_accuracies", "register"]

EPILOG = """\
examples:
  errloop study                                    the paper's study: 100%, 80%, 60%, simple Q
  errloop study --accuracies 0.5:1:0.05 --sims 1000 --jobs -1     sweep on every core
  errloop study --scheduler tcp://10.0.0.5:8786 --accuracies 0.5:1:0.05 --sims 1000
  errloop study --learning reward_before_update=true --learning switch_reward_sign=listing
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "study", help="run the simulation study (route and target learning)",
        description="Simulate route learning (Algorithm 1) and target learning (Algorithm 2) "
        "with a simulated ErrP critic, per condition; write the figures (Fig. 3/4 layout), a "
        "table of every iteration (Parquet, or CSV with --format csv) and a Markdown table "
        "next to the paper's numbers.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--accuracies", default="1.0,0.8,0.6", metavar="LIST",
                   help="ErrP detection accuracies: comma list and/or START:STOP:STEP ranges "
                   "(default: 1.0,0.8,0.6)")
    p.add_argument("--error-rate", type=float, metavar="E",
                   help="separate rate for error moves: accuracies then apply to correct moves")
    p.add_argument("--no-baseline", action="store_true", help="leave out simple Q-learning")
    p.add_argument("--sims", type=int, default=50, help="simulations per condition (50)")
    p.add_argument("--route-iterations", type=int, default=20,
                   help="route-learning iterations per target (20)")
    p.add_argument("--target-iterations", type=int, default=20,
                   help="target-learning iterations (20; 0 = none)")
    p.add_argument("--radius", type=int, help="diamond |x| + |y| <= radius (default 3)")
    p.add_argument("--targets", choices=("vertical", "horizontal"), help="target pair")
    p.add_argument("--config", type=Path,
                   help="take [learning] and the testing grid from this session config")
    p.add_argument("--learning", action="append", default=[], metavar="KEY=VALUE",
                   help="set a [learning] parameter (TOML value), repeatable")
    p.add_argument("--max-steps", type=int, default=10_000,
                   help="stop a simulation whose iteration takes this many steps")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    p.add_argument("-o", "--output", type=Path,
                   help="output folder (default runs/study-<time>)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (-1 = all cores)")
    p.add_argument("--chunk", type=int, default=50,
                   help="simulations per condition in one vectorised batch (seeds are per "
                   "batch: results depend on it, not on --jobs)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run the batches on this Dask scheduler (joblib's Dask backend)")
    p.add_argument("--connect-timeout", type=float, default=30.0, metavar="S",
                   help="seconds to wait for the Dask scheduler (30)")
    p.add_argument("--engine", choices=("vectorised", "scalar"), default="vectorised",
                   help="vectorised (default) or the one-step-at-a-time reference learners")
    p.add_argument("--format", dest="table_format", choices=("parquet", "csv"),
                   default="parquet", help="route_runs/target_runs tables: columnar Parquet "
                   "(default) or CSV")
    p.set_defaults(func=_run)


def parse_accuracies(text: str) -> list[float]:
    """``"1.0,0.8"`` or ``"0.5:1:0.05"`` (STOP included) or a mix -> sorted, high first."""
    values: list[float] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        try:
            if ":" in part:
                start, stop, step = (float(x) for x in part.split(":"))
                if step <= 0:
                    raise ValueError
                count = int(np.floor((stop - start) / step + 1e-9)) + 1
                values.extend(round(start + k * step, 10) for k in range(max(count, 0)))
            else:
                values.append(float(part))
        except ValueError:
            raise CliError(f"--accuracies: {part!r} is not a number or START:STOP:STEP "
                           "with STEP > 0", EXIT_USAGE) from None
    if not values:
        raise CliError("--accuracies: no accuracy given", EXIT_USAGE)
    for v in values:
        if not 0.0 <= v <= 1.0:
            raise CliError(f"--accuracies: {v} is outside [0, 1]", EXIT_USAGE)
    return sorted(set(values), reverse=True)


def _learning(args: argparse.Namespace) -> tuple[LearningConfig, int | None, str | None]:
    radius = targets = None
    if args.config is not None:
        config = load_config(args.config)
        learning = config.learning
        radius, targets = config.testing.grid_radius, config.testing.targets
    else:
        learning = LearningConfig()
    if args.learning:
        lines = ["[learning]"]
        for item in args.learning:
            key, sep, value = item.partition("=")
            if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key.strip()):
                raise CliError(f"--learning: expected KEY=VALUE, got {item!r}", EXIT_USAGE)
            lines.append(f"{key.strip()} = {value.strip()}")
        overrides = parse_config("\n".join(lines), source="--learning").learning
        given = {line.split(" = ")[0] for line in lines[1:]}
        learning = type(learning)(**{**vars(learning),
                                     **{k: getattr(overrides, k) for k in given}})
    return learning, radius, targets


def _run(args: argparse.Namespace) -> int:
    from errloop.sims.study.simulation import Condition, StudySettings, run_study
    from errloop.sims.study.study_report import comparison_table, write_outputs

    learning, radius, targets = _learning(args)
    accuracies = parse_accuracies(args.accuracies)
    if args.error_rate is not None and not 0.0 <= args.error_rate <= 1.0:
        raise CliError(f"--error-rate: {args.error_rate} is outside [0, 1]", EXIT_USAGE)
    conditions = [Condition.accuracy(a, args.error_rate) for a in accuracies]
    if not args.no_baseline:
        conditions.append(Condition.baseline())
    check_workers(args.jobs, args.scheduler)
    try:
        settings = StudySettings(
            sims=args.sims, route_iterations=args.route_iterations,
            target_iterations=args.target_iterations,
            radius=args.radius if args.radius is not None else (radius or 3),
            targets=args.targets or targets or "vertical", max_steps=args.max_steps,
            learning=learning)
        settings.grid()
    except ValueError as exc:
        raise CliError(str(exc), EXIT_USAGE) from None
    out_dir = args.output or Path("runs") / time.strftime("study-%Y%m%d-%H%M%S")
    bar = Progress.for_args("study", args)
    start = time.perf_counter()
    try:
        result = run_study(settings, conditions, args.seed, chunk=args.chunk, n_jobs=args.jobs,
                           scheduler=args.scheduler, engine=args.engine,
                           progress=bar.callback("iterations"),
                           connect_timeout=args.connect_timeout)
    except OSError as exc:
        if args.scheduler is None:
            raise
        raise CliError(f"cannot reach the Dask scheduler {args.scheduler}: {exc}") from None
    finally:
        bar.close()
    elapsed = time.perf_counter() - start
    try:
        summaries, written = write_outputs(result, out_dir, args.table_format)
    except OSError as exc:
        raise CliError(f"cannot write the results to {out_dir}: {exc}") from None
    print(comparison_table(summaries))
    capped = sum(s.capped for s in summaries)
    if capped:
        print(f"warning: {capped} simulations stopped at --max-steps {args.max_steps}",
              file=sys.stderr)
    n = len(conditions) * settings.sims
    print(f"{n} simulations ({len(conditions)} conditions x {settings.sims}) in {elapsed:.2f} s")
    for path in written:
        print(f"wrote {path}")
    return 0
