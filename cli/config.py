"""``errloop config``: the session config with every key explained.

``errloop config --defaults`` prints the whole default config, each key's help, range or
choices as a comment above it; the output loads back as a config (``> my.toml`` is a
starting point). ``errloop config FILE`` validates FILE and prints it the same way, with
every key it leaves out filled in with its default. The same text per key is in
docs/config.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from errloop.core.runtime.config import load_config
from errloop.core.runtime.config_docs import commented_toml

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "config", help="print the default config, or a config with its defaults filled in",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--defaults", action="store_true",
                       help="print the whole default config with each key's help")
    which.add_argument("file", nargs="?", type=Path,
                       help="session config to validate and print in full")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    config = None if args.defaults else load_config(args.file)
    print(commented_toml(config), end="")
    return 0
