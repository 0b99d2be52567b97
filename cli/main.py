"""The ``errloop`` command: subcommands, exit codes (0 ok, 1 failure, 2 bad input, 130 Ctrl-C).

Each subcommand lives in its own module with ``register(subparsers)``; add a module and
list it in :data:`SUBCOMMANDS`. Every subcommand gets the common options (``-v``,
``--log-level``, ``--quiet``, ``--debug``). An expected failure ends as one line on stderr
(see :mod:`errloop.cli.failures`); ``--debug`` adds its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import traceback
from collections.abc import Sequence

from errloop.core.runtime.errors import ErrloopError

__all__ = ["EXIT_FAILURE", "EXIT_INTERRUPTED", "EXIT_OK", "EXIT_USAGE", "CliError",
           "build_parser", "leaf_parsers", "main"]

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

#: Modules that each add one subcommand.
SUBCOMMANDS = (
    "errloop.cli.run",
    "errloop.cli.rehearse",
    "errloop.cli.devices",
    "errloop.cli.report",
    "errloop.cli.study",
    "errloop.cli.stream",
    "errloop.cli.cuffs",
    "errloop.cli.robot_server",
    "errloop.cli.overlay",
    "errloop.cli.calibrate",
    "errloop.cli.ur_sim",
    "errloop.cli.config",
    "errloop.cli.export",
    "errloop.cli.replicate",
)

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")
_LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class CliError(ErrloopError):
    """A failure to report on stderr without a traceback; ``code`` is the exit code."""

    def __init__(self, message: str, code: int = EXIT_FAILURE) -> None:
        super().__init__(message)
        self.code = code


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("errloop")
    except PackageNotFoundError:
        return "unknown"


def leaf_parsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """The parsers that run a command (``errloop run``, ``errloop cuffs check``, ...)."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return [parser]
    seen: dict[int, argparse.ArgumentParser] = {}
    for action in subs:
        for child in action.choices.values():
            for leaf in leaf_parsers(child):
                seen.setdefault(id(leaf), leaf)
    return list(seen.values())


def _add_common_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("output and logging")
    group.add_argument("-v", "--verbose", action="count", default=0,
                       help="log more: -v info, -vv debug (also liblsl's own log)")
    group.add_argument("--log-level", type=str.upper, choices=LOG_LEVELS, metavar="LEVEL",
                       help=f"log level, one of {', '.join(LOG_LEVELS)} (overrides -v)")
    group.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    group.add_argument("--debug", action="store_true",
                       help="show the traceback of a failure")


def build_parser() -> argparse.ArgumentParser:
    from errloop.cli.failures import exit_code_table

    parser = argparse.ArgumentParser(
        prog="errloop",
        description="Closed-loop robot learning from EEG error-related potentials.",
        epilog=exit_code_table(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"errloop {_version()}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in SUBCOMMANDS:
        importlib.import_module(module_name).register(subparsers)
    for leaf in leaf_parsers(parser):
        _add_common_options(leaf)
    return parser


def _log_level(args: argparse.Namespace) -> int:
    if args.log_level:
        return getattr(logging, args.log_level)
    return (logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)]


def configure_logging(level: int) -> None:
    """Every logger to stderr: errloop's at ``level``, libraries' (pyxdf, ...) and liblsl's
    own log only from ``-v`` on (by default a library speaks only through its errors)."""
    root = logging.getLogger()
    for handler in [h for h in root.handlers if getattr(h, "_errloop_cli", False)]:
        root.removeHandler(handler)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(_LOG_FORMAT))
    handler._errloop_cli = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level if level < logging.WARNING else logging.ERROR)
    logging.getLogger("errloop").setLevel(level)
    from errloop.devices.lsl.lsl_log import set_liblsl_log_level

    set_liblsl_log_level(verbose=level <= logging.DEBUG)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(_log_level(args))
    from errloop.cli.failures import describe

    try:
        return int(args.func(args) or EXIT_OK)
    except BaseException as exc:  # every way out: a message and an exit code, or re-raised
        if isinstance(exc, SystemExit):
            raise
        failure = describe(exc)
        if failure is None:
            raise  # not an expected failure: a bug, with its traceback
        if args.debug:
            traceback.print_exception(exc, file=sys.stderr)
        for line in failure.lines:
            print(f"errloop {args.command}: {line}", file=sys.stderr)
        return failure.code


if __name__ == "__main__":
    sys.exit(main())
