"""Where parallel commands run: ``--jobs`` worker processes or a Dask ``--scheduler``."""

from __future__ import annotations

import re

from errloop.cli.main import EXIT_USAGE, CliError

__all__ = ["check_workers"]


def check_workers(jobs: int, scheduler: str | None) -> None:
    """Refuse a ``--jobs`` of 0 and a ``--scheduler`` that is not ``tcp://HOST:PORT``."""
    if scheduler is not None and not re.fullmatch(r"(tcp|tls)://[^\s/:]+:\d+", scheduler):
        raise CliError(f"--scheduler: expected tcp://HOST:PORT, got {scheduler!r}", EXIT_USAGE)
    if jobs == 0:
        raise CliError("--jobs: must be a positive count or -1 (all cores)", EXIT_USAGE)
