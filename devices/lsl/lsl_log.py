"""liblsl's own log (its INFO lines on stderr): quiet unless asked.

liblsl reads its settings once, from the first of ``$LSLAPICFG``, ``./lsl_api.cfg``,
``~/lsl_api/lsl_api.cfg`` and ``/etc/lsl_api/lsl_api.cfg``. Before the first LSL call this
hands it that same file's content with ``[log] level`` added (-2: errors only; 0: info), so
every other setting stays the user's. A file that sets ``[log]`` itself is left alone.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

__all__ = ["LIBLSL_INFO", "LIBLSL_QUIET", "lsl_config_file", "set_liblsl_log_level"]

LIBLSL_QUIET, LIBLSL_INFO = -2, 0
_LOG_SECTION = re.compile(r"^\s*\[log\]", re.MULTILINE | re.IGNORECASE)


def lsl_config_file() -> Path | None:
    """The configuration file liblsl would read, if any."""
    env = os.environ.get("LSLAPICFG")
    candidates = ([Path(env)] if env else []) + [
        Path("lsl_api.cfg"), Path.home() / "lsl_api" / "lsl_api.cfg",
        Path("/etc/lsl_api/lsl_api.cfg")]
    return next((p for p in candidates if p.is_file()), None)


def set_liblsl_log_level(*, verbose: bool) -> bool:
    """Set liblsl's log level unless its config file does; True when it was set here."""
    path = lsl_config_file()
    try:
        text = path.read_text(encoding="utf-8") if path is not None else ""
    except (OSError, UnicodeDecodeError):
        text = ""
    if _LOG_SECTION.search(text):
        return False
    import pylsl

    level = LIBLSL_INFO if verbose else LIBLSL_QUIET
    try:
        pylsl.set_config_content(f"{text}\n[log]\nlevel = {level}\n")
    except (AttributeError, NotImplementedError, RuntimeError):  # a liblsl older than 1.16
        return False
    return True
