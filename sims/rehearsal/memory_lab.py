"""A lab's amplifier, robot and cuff board in memory, at the addresses its config names.

The virtual-time rehearsal gives the session a :class:`~errloop.devices.transport.MemoryNetwork`
on the session clock in which the simulated person's EEG (for ``lsl://``, an outlet under the
URL's stream name on an amplifier PC whose clock is :data:`LSL_HOST_OFFSET_S` off the
session's), the robot server (for ``ur5+udp://``) or the simulated UR controller (for
``ur5+rtde://``: RTDE and dashboard ports, see :func:`memory_controller`), each on the
kinematic UR5, and the cuff board's firmware logic (for ``serial://`` and ``can://``) are
served at the lab's own addresses. The lab's URLs stay as written, so the real drivers run
with the lab's link settings (stream names, key, ports, timeouts, retries) in virtual time.

The faults of a rehearsal act on these emulators as on their processes on the wall clock:
:meth:`MemoryLab.stall_robot` stalls the robot server or the controller itself (as a
SIGSTOPped process),
:attr:`MemoryLab.eeg` is the outlet to take away and publish again, :attr:`MemoryLab.cuffs`
the board to unplug, and ``udp_loss`` makes the network drop that share of datagrams
(seeded by the session seed).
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
from errloop.sims.emulators.ur_controller import (
    SERIES_VERSIONS,
    SimURController,
    mujoco_controller,
)
from errloop.sims.emulators.ur_memory_io import MemoryIO
from errloop.sims.rehearsal.person_outlet import PersonOutlet

__all__ = ["IN_MEMORY", "MemoryLab", "memory_controller"]

#: The schemes whose real drivers the virtual rehearsal runs over the in-memory network.
IN_MEMORY = {"amplifier": ("lsl",), "manipulator": ("ur5+udp", "ur5+rtde"),
             "vibrotactile": ("serial", "can")}

#: One-way latency of the in-memory lab network (a switched lab LAN / a USB-serial adapter).
LATENCY_S = 0.0003
#: The amplifier PC's LSL clock minus the session host's (liblsl's clocks count from each
#: machine's boot): the driver must map every sample through ``time_correction``.
LSL_HOST_OFFSET_S = 1234.5


class MemoryLab:
    """Call :meth:`network` with the session clock: the emulators start on first use and
    stop when the session closes the network."""

    def __init__(self, config: SessionConfig, urls: dict[str, DeviceURL],
                 udp_loss: float = 0.0) -> None:
        self.config, self.udp_loss = config, udp_loss
        self.urls = {kind: url for kind, url in urls.items()
                     if url.scheme in IN_MEMORY.get(kind, ())}
        self.net: MemoryNetwork | None = None  # the session's, once it asked for it
        #: the robot server (ur5+udp) or the UR controller (ur5+rtde), once started
        self.robot: RobotServer | SimURController | None = None
        self.cuffs: CuffEmulator | None = None
        self.eeg: PersonOutlet | None = None

    def drives(self, kind: str) -> bool:
        """Whether the lab's own driver of ``kind`` runs over the in-memory network."""
        return kind in self.urls

    def network(self, clock: Clock) -> MemoryNetwork:
        net = self.net = MemoryNetwork(clock, latency_s=LATENCY_S, loss=self.udp_loss,
                                       seed=self.config.session.seed,
                                       lsl_host_offset_s=LSL_HOST_OFFSET_S)
        eeg = self.urls.get("amplifier")
        if eeg is not None:  # made now, so the person watches the session from its start
            name = eeg.param("name", str, "") or "eeg"
            self.eeg = PersonOutlet.for_url(eeg, self.config, name,
                                            eeg.param("source_id", str, "") or f"{name}-amp",
                                            clock=clock, streams=net.lsl)
        net.on_first_use(lambda: self._start(clock, net))
        return net

    def stall_robot(self, length_s: float) -> None:
        """For ``length_s`` the robot server or controller neither reads, ticks nor sends, as
        its process would under SIGSTOP; what the driver sends meanwhile waits, then is read."""
        if self.robot is None:
            raise RuntimeError("the in-memory robot is not running")
        self.robot.stall(length_s)

    def check(self) -> None:
        """Raise what failed in the in-memory controller's loops."""
        if isinstance(self.robot, SimURController):
            self.robot.check()

    def _start(self, clock: Clock, net: MemoryNetwork) -> None:
        if self.eeg is not None:
            self.eeg.start()
            net.on_close(self.eeg.close)
        arm = self.urls.get("manipulator")
        if arm is not None:
            self.robot = (memory_controller(arm, self.config, clock, net)
                          if arm.scheme == "ur5+rtde" else self._robot_server(arm, clock, net))
            self.robot.start()
            net.on_close(self.robot.close)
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

    def _robot_server(self, arm: DeviceURL, clock: Clock, net: MemoryNetwork) -> RobotServer:
        host, port = arm.require_host(DEFAULT_PORT)
        cells = session_cells(self.config)
        space = TaskSpace.from_config(self.config.robot)
        backend = MujocoUR5Backend(space, cells=cells, physics=False,
                                   seed=self.config.session.seed)
        return RobotServer(backend, space, cells, key_from_text(arm.param("key", str)),
                           host=host, port=port, clock=clock, network=net)


def memory_controller(arm: DeviceURL, config: SessionConfig, clock: Clock,
                      net: MemoryNetwork) -> SimURController:
    """The simulated UR controller (not yet started) at a ``ur5+rtde://`` URL's RTDE and
    dashboard ports, on the kinematic UR5, its control loop timers of ``clock``.

    A CB-series controller (125 Hz), unless the URL asks the driver for a faster stream
    (``frequency`` above 125 Hz, which only an e-Series serves): the driver asks for the
    controller's top rate, and each cycle is a package that wakes its receive task, so at
    125 Hz a virtual session takes about a third of the wall time it takes at 500 Hz. It is
    a real controller's rate (CB3), the robot server's tick rate, and the driver's heartbeat
    (50 Hz) and the program's watchdog hold at either rate.
    """
    host, port = arm.require_host(30004)
    fast = arm.param("frequency", float, 0.0) > SERIES_VERSIONS["cb"][1]
    return mujoco_controller(
        host, port, series="e" if fast else "cb", space=TaskSpace.from_config(config.robot),
        physics=False, cells=session_cells(config),
        dashboard_port=arm.param("dashboard_port", int, 29999), primary_port=None,
        secondary_port=None, realtime_port=None, clock=clock, io=MemoryIO(net, host, clock))
