"""A lab's robot server and cuff board in memory, at the addresses its config names.

The virtual-time rehearsal gives the session a :class:`~errloop.devices.transport.MemoryNetwork`
on the session clock in which the robot server (for ``ur5+udp://``, on the kinematic UR5) and
the cuff board's firmware logic (for ``serial://`` and ``can://``) are served at the lab's own
addresses. The lab's URLs stay as written, so the real drivers run with the lab's link
settings (key, timeouts, retries) in virtual time.

The faults of a rehearsal act on these emulators as on their processes on the wall clock:
:meth:`MemoryLab.stall_robot` stalls the robot server itself (as a SIGSTOPped process),
:attr:`MemoryLab.cuffs` is the board to unplug, and ``udp_loss`` makes the network drop
that share of datagrams (seeded by the session seed).
"""

from __future__ import annotations

from errloop.core.robot.task_space import TaskSpace, session_cells
from errloop.core.runtime.clock import Clock
from errloop.core.runtime.config import SessionConfig
from errloop.devices.transport import MemoryNetwork
from errloop.devices.ur.robot_link import DEFAULT_PORT, key_from_text
from errloop.devices.ur.robot_server import RobotServer
from errloop.devices.url import DeviceURL
from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend
from errloop.sims.emulators.cuff_controller import CuffController
from errloop.sims.emulators.cuff_emulator import (
    CuffEmulator,
    MemoryCanCuffEmulator,
    MemorySerialCuffEmulator,
)

__all__ = ["IN_MEMORY", "MemoryLab"]

#: The schemes whose real drivers the virtual rehearsal runs over the in-memory network.
IN_MEMORY = {"manipulator": ("ur5+udp",), "vibrotactile": ("serial", "can")}

#: One-way latency of the in-memory lab network (a switched lab LAN / a USB-serial adapter).
LATENCY_S = 0.0003


class MemoryLab:
    """Call :meth:`network` with the session clock: the emulators start on first use and
    stop when the session closes the network."""

    def __init__(self, config: SessionConfig, urls: dict[str, DeviceURL],
                 udp_loss: float = 0.0) -> None:
        self.config, self.udp_loss = config, udp_loss
        self.urls = {kind: url for kind, url in urls.items()
                     if url.scheme in IN_MEMORY.get(kind, ())}
        self.net: MemoryNetwork | None = None  # the session's, once it asked for it
        self.server: RobotServer | None = None
        self.cuffs: CuffEmulator | None = None

    def drives(self, kind: str) -> bool:
        """Whether the lab's own driver of ``kind`` runs over the in-memory network."""
        return kind in self.urls

    def network(self, clock: Clock) -> MemoryNetwork:
        net = self.net = MemoryNetwork(clock, latency_s=LATENCY_S, loss=self.udp_loss,
                                       seed=self.config.session.seed)
        net.on_first_use(lambda: self._start(clock, net))
        return net

    def stall_robot(self, length_s: float) -> None:
        """For ``length_s`` the robot server neither reads, ticks nor sends, as its process
        would under SIGSTOP; what the driver sends meanwhile waits for it, then is read."""
        if self.server is None:
            raise RuntimeError("the in-memory robot server is not running")
        self.server.stall(length_s)

    def _start(self, clock: Clock, net: MemoryNetwork) -> None:
        arm = self.urls.get("manipulator")
        if arm is not None:
            host, port = arm.require_host(DEFAULT_PORT)
            cells = session_cells(self.config)
            space = TaskSpace.from_config(self.config.robot)
            backend = MujocoUR5Backend(space, cells=cells, physics=False,
                                       seed=self.config.session.seed)
            self.server = RobotServer(backend, space, cells,
                                      key_from_text(arm.param("key", str)), host=host,
                                      port=port, clock=clock, network=net)
            self.server.start()
            net.on_close(self.server.close)
        cuffs = self.urls.get("vibrotactile")
        if cuffs is not None:
            controller = CuffController(clock, start_latency_s=0.002)
            if cuffs.scheme == "serial":
                port = cuffs.param("port", str, "") or cuffs.path
                board = MemorySerialCuffEmulator(controller, net, port)
            else:
                board = MemoryCanCuffEmulator(controller, net, cuffs.path.lstrip("/"),
                                              node=cuffs.param("node", int, 1),
                                              interface=cuffs.host)
            board.start()
            self.cuffs = board
            net.on_close(board.close)
