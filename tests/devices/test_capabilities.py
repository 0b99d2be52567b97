"""Optional capabilities are named interfaces, checked with isinstance, not attribute probes."""

from __future__ import annotations

import numpy as np
import pytest

from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext
from errloop.devices.capabilities import CalibratesOverlay, MapsCells
from errloop.devices.registry import resolve
from errloop.sims.devices.camera import SimCamera
from errloop.sims.devices.manipulator import SimManipulator
from tests.protocol.machine_fakes import FakeArm


def _ctx() -> DeviceContext:
    return DeviceContext(VirtualClock(), EventBus())


@pytest.mark.parametrize("url", ["sim://", "ur5+rtde://127.0.0.1"])
def test_arms_with_their_own_task_space_map_cells(url):
    cls, _ = resolve("manipulator", url)
    assert issubclass(cls, MapsCells)


def test_an_arm_without_a_map_has_no_such_capability_and_the_camera_uses_the_task_space():
    ctx = _ctx()
    plain, mapped = FakeArm(ctx), SimManipulator(ctx, move_duration=0.5)
    assert not isinstance(plain, MapsCells) and isinstance(mapped, MapsCells)
    camera = SimCamera(ctx)
    assert isinstance(camera, CalibratesOverlay)
    cells = [(0, 0), (1, 0), (0, -2)]
    from_plain = camera.cell_positions(plain, cells)
    from_mapped = camera.cell_positions(mapped, cells)
    for c in cells:
        np.testing.assert_allclose(from_plain[c], camera.space.cell_position(c))
        np.testing.assert_allclose(from_mapped[c], mapped.cell_position(c))

