"""``errloop devices``: what the registry knows, builtins and plugins."""

from __future__ import annotations

import argparse

from errloop.devices.registry import DEVICE_KINDS, available_devices, broken_plugins

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("devices", help="list the registered device implementations",
                              description="List device URL schemes per device kind.")
    p.add_argument("--kind", choices=DEVICE_KINDS, help="only this kind")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    for kind in DEVICE_KINDS:
        if args.kind and kind != args.kind:
            continue
        entries = [e for e in available_devices() if e.kind == kind]
        print(f"{kind}:")
        for entry in entries:
            try:
                summary = entry.load().summary
            except Exception as exc:  # show a broken driver, keep listing the others
                summary = f"(cannot load: {exc})"
            origin = "" if entry.origin == "builtin" else f" [{entry.origin}]"
            print(f"  {entry.scheme + '://':<14} {summary}{origin}")
        if not entries:
            print("  (none)")
    broken = broken_plugins()
    if broken:
        print("broken plugins (configs using them fail):")
    for plugin in broken:
        print(f"  {plugin.name + '://':<14} {plugin.target} [{plugin.origin}]: {plugin.reason}")
    return 0
