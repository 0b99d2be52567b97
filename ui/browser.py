"""Headless chromium driven by Playwright: checks the GUI in a real browser (tests, benchmark).

Uses the system chromium (Debian package ``chromium``), never a downloaded browser.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]


@contextlib.contextmanager
def browser_context(width: int = 1280, height: int = 900,
                    executable: str = CHROMIUM) -> Iterator[Any]:
    """A fresh persistent context (own user-data dir) of the system chromium."""
    from playwright.sync_api import sync_playwright

    if not Path(executable).exists():
        raise RuntimeError(f"{executable} not found: install the system chromium "
                           "(Debian: apt-get install chromium)")
    user_data = tempfile.mkdtemp(prefix="errloop-chromium-")
    try:
        with sync_playwright() as pw:
            context = pw.chromium.launch_persistent_context(
                user_data, executable_path=executable, args=ARGS, headless=True,
                viewport={"width": width, "height": height},
            )
            try:
                yield context
            finally:
                context.close()
    finally:
        shutil.rmtree(user_data, ignore_errors=True)

