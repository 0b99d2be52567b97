"""The ``errloop`` command: subcommands, exit codes (0 ok, 1 failure, 2 bad input).

Each subcommand lives in its own module with ``register(subparsers)``; add a module and
list it in :data:`SUBCOMMANDS`.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from errloop.core.config import ConfigError
from errloop.devices.url import DeviceURLError

__all__ = ["EXIT_FAILURE", "EXIT_OK", "EXIT_USAGE", "CliError", "build_parser", "main"]

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2

#: Modules that each add one subcommand.
SUBCOMMANDS = (
    "errloop.cli.run",
    "errloop.cli.devices",
    "errloop.cli.report",
    "errloop.cli.study",
    "errloop.cli.stream",
    "errloop.cli.cuffs",
    "errloop.cli.robot_server",
    "errloop.cli.overlay",
    "errloop.cli.calibrate",
    "errloop.cli.ur_sim",
    "errloop.cli.replicate",
)


class CliError(Exception):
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="errloop",
        description="Closed-loop robot learning from EEG error-related potentials.",
    )
    parser.add_argument("--version", action="version", version=f"errloop {_version()}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in SUBCOMMANDS:
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or EXIT_OK)
    except CliError as exc:
        print(f"errloop {args.command}: {exc}", file=sys.stderr)
        return exc.code
    except ConfigError as exc:
        print(f"errloop {args.command}: invalid config:", file=sys.stderr)
        for problem in exc.problems:
            print(f"  {problem}", file=sys.stderr)
        return EXIT_USAGE
    except DeviceURLError as exc:
        print(f"errloop {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"errloop {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
