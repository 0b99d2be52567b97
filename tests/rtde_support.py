"""Shared pieces of the RTDE tests: per-test loopback addresses, a fast MuJoCo controller and
the ``sim`` fixture (import it into a test module to use it)."""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from errloop.core.robot.task_space import TaskSpace
from errloop.sims.emulators.ur_controller import SimURController, mujoco_controller

_hosts = itertools.count((os.getpid() * 7) % 252)


def loopback_host() -> str:
    """A 127.0.0.x of its own for each controller, so port 30004 never clashes."""
    return f"127.0.0.{2 + next(_hosts) % 252}"


def fast_space() -> TaskSpace:
    """The default task space with 2 cm cells and the UR5's top joint speed, so tests move fast."""
    return TaskSpace(spacing=0.02, max_speed=np.pi, max_acceleration=np.radians(8000.0))


def controller(host: str | None = None, port: int = 0, **options: Any) -> SimURController:
    """A started MuJoCo-backed controller (ephemeral ports for every interface by default)."""
    for name in ("dashboard_port", "primary_port", "secondary_port", "realtime_port"):
        options.setdefault(name, 0)
    options.setdefault("unlock_delay", 0.2)
    options.setdefault("space", fast_space())
    return mujoco_controller(host or loopback_host(), port, **options).start()


@pytest.fixture
def sim() -> Iterator[SimURController]:
    """A started controller on a loopback address of its own, closed after the test."""
    ctrl = controller()
    yield ctrl
    ctrl.close()
