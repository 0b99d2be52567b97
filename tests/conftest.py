"""Test-wide set-up: LSL stays on loopback (the project's own config) before any LSL call."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
os.environ["LSLAPICFG"] = str(ROOT / "configs" / "lsl_api.cfg")
os.environ.setdefault("MUJOCO_GL", "egl")
