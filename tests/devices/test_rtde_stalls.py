"""A frozen UR controller (its process stopped, SIGSTOP, for 0.8 s) at random moments of
the ur5+rtde driver's work: before a command, with one in flight, mid-move, just after
arrival. Each time the driver reports the link lost at once, ends the move it can no longer
follow instead of hanging, and once the link is back the next move is taken and arrives —
what the session needs to pause and carry on (the whole-session case is in
tests/protocol/test_rehearsal_faults.py)."""

from __future__ import annotations

import random
import threading

import numpy as np
import pytest

from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import Condition, DeviceCondition, EventBus
from errloop.devices.base import DeviceContext
from errloop.devices.registry import create_device
from errloop.devices.ur.ur5_rtde import UR5RTDE, CommandLinkLost
from errloop.sims.emulators.process_stall import stall_for
from errloop.sims.emulators.ur_sim_process import ur_sim_process

pytestmark = pytest.mark.timeout(300)
STALL_S = 0.8
MOVE_S = 0.4
CELLS = ((0, 1), (1, 0), (0, -1), (-1, 0))


class LinkWatch:
    """The driver's link conditions, awaitable."""

    def __init__(self, bus: EventBus) -> None:
        self.cond = threading.Condition()
        self.conditions: list[Condition] = []
        bus.subscribe(DeviceCondition, self._on)

    def _on(self, event: DeviceCondition) -> None:
        with self.cond:
            self.conditions.append(event.condition)
            self.cond.notify_all()

    def wait_for(self, count: int, timeout: float) -> list[Condition]:
        with self.cond:
            met = self.cond.wait_for(lambda: len(self.conditions) >= count, timeout)
            assert met, [str(c) for c in self.conditions]
            return list(self.conditions)


@pytest.fixture(scope="module")
def controller():
    with ur_sim_process() as ctrl:
        yield ctrl


def _arm(ctrl) -> tuple[UR5RTDE, LinkWatch]:
    context = DeviceContext(WallClock(), EventBus())
    url = (f"ur5+rtde://{ctrl.host}:{ctrl.rtde_port}?dashboard_port={ctrl.dashboard_port}"
           f"&move_s={MOVE_S}")
    arm = create_device("manipulator", url, context)
    assert isinstance(arm, UR5RTDE)
    watch = LinkWatch(context.bus)
    arm.open(timeout=10)
    return arm, watch


@pytest.mark.parametrize("seed", range(2))
def test_a_stall_at_any_moment_ends_the_move_and_the_next_one_is_taken(controller, seed):
    rng = random.Random(seed)
    arm, watch = _arm(controller)
    try:
        for k in range(6):
            target = CELLS[(seed + k) % len(CELLS)]
            seen = len(watch.conditions)
            # before the command is sent (so it is in flight when the link drops), mid-move,
            # or after the arrival, in turn; the moment within each at random
            delay = (-1.0, rng.uniform(0.0, MOVE_S), MOVE_S + rng.uniform(0.05, 0.3))[k % 3]
            resume = stall_for(controller.process.pid, STALL_S) if delay < 0 else None
            try:
                arm.move_to_cell(target)
                in_flight = False
            except CommandLinkLost:
                in_flight = True
            assert in_flight == (delay < 0)
            if resume is None:
                threading.Event().wait(delay)  # the random moment itself is what is tested
                resume = stall_for(controller.process.pid, STALL_S)
            # the move ends for this side (arrived, or given up when the link went down)
            assert arm.wait_until_arrived(MOVE_S + STALL_S + 3.0)
            lost, back = watch.wait_for(seen + 2, STALL_S + 10.0)[seen:seen + 2]
            assert (lost, back) == (Condition.LINK_LOST, Condition.OK)
            resume.join(STALL_S + 1.0)
            arm.move_to_cell(target)  # taken, whatever the controller did meanwhile
            assert arm.wait_until_arrived(MOVE_S + 3.0)
            assert arm.state().cell == target
            assert np.allclose(arm.state().tool_position, arm.cell_position(target), atol=1e-3)
    finally:
        arm.close()
