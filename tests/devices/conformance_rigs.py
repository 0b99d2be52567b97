"""Rigs of the in-tree devices for the conformance kit: each driver against its emulator.

Every registered scheme has one here; ``tests/devices/test_conformance.py`` runs the kit's
suite of its kind on it.
"""

from __future__ import annotations

import threading
import uuid
from pathlib import Path

import numpy as np
import pylsl
from cuffs_harness import FAST
from rtde_support import controller

from errloop.core.decoding.montage import PAPER_MONTAGE
from errloop.core.robot.task_space import session_cells
from errloop.core.runtime.clock import Clock, VirtualClock
from errloop.core.runtime.config import SessionConfig
from errloop.devices.base import Device, DeviceContext
from errloop.devices.lsl.lsl_outlet import EEGOutlet
from errloop.devices.ur.robot_server import RobotServer
from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend
from errloop.sims.emulators.cuff_controller import CuffController
from errloop.sims.emulators.cuff_emulator import CanCuffEmulator, PtyCuffEmulator
from errloop.sims.emulators.udp_proxy import LossyUDPProxy
from errloop.testing import Rig

FS = 256.0
#: Samples per LSL push (32 ms at 256 Hz, about what an amplifier's driver delivers).
PUSH = 8


class VirtualRig(Rig):
    """An in-process simulated device on a virtual clock: no far side to start."""

    def __init__(self, kind: str, url: str = "sim://") -> None:
        self.kind, self._url = kind, url  # type: ignore[misc]

    def url(self) -> str:
        return self._url

    def make_clock(self) -> Clock:
        return VirtualClock()

    def __repr__(self) -> str:
        return f"VirtualRig({self.kind}={self._url})"


class SimManipulatorRig(VirtualRig):
    def __init__(self) -> None:
        super().__init__("manipulator", "sim://?move_s=0.5")

    def protective_stop(self, device: Device) -> None:
        device.protective_stop("collision")  # type: ignore[attr-defined]


class LSLRig(Rig):
    """An LSL outlet on loopback fed in real time by a thread; lost = outlet closed."""

    kind = "amplifier"
    call_timeout_s = 0.5  # the URL's stall_s

    def start(self) -> None:
        self.name = f"errloop-kit-{uuid.uuid4().hex[:10]}"
        self._pushing = threading.Event()
        self._thread: threading.Thread | None = None
        self._open_outlet()

    def url(self) -> str:
        return f"lsl://?name={self.name}&source_id={self.name}&stall_s=0.5&retry_s=0.2"

    def _open_outlet(self) -> None:
        self.outlet = EEGOutlet(self.name, PAPER_MONTAGE, FS, source_id=self.name)
        self._stop = threading.Event()
        self._pushing.set()
        self._thread = threading.Thread(target=self._push, args=(self.outlet, self._stop),
                                        name=f"{self.name}-pusher", daemon=True)
        self._thread.start()

    def _push(self, outlet: EEGOutlet, stop: threading.Event) -> None:
        k = 0
        t0 = pylsl.local_clock()
        while not stop.is_set():
            due = t0 + (k + PUSH) / FS
            stop.wait(max(0.0, due - pylsl.local_clock()))
            if self._pushing.is_set():
                outlet.push(np.zeros((PUSH, len(PAPER_MONTAGE)), np.float32),
                            t0 + (k + np.arange(PUSH)) / FS)
            k += PUSH

    def _close_outlet(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.outlet.close()

    def stop(self) -> None:
        self._close_outlet()

    def silence(self, device: Device) -> None:
        self._pushing.clear()

    def resume(self, device: Device) -> None:
        self._pushing.set()

    def lose(self, device: Device) -> None:
        self._close_outlet()

    def restore(self, device: Device) -> None:
        self._open_outlet()


class PlaybackRig(Rig):
    """A recording in an .npz replayed at its own pace, stamped on the session clock."""

    kind = "amplifier"

    def __init__(self, folder: Path) -> None:
        self.path = folder / "recording.npz"

    def start(self) -> None:
        rng = np.random.default_rng(19)
        n = int(60 * FS)
        np.savez(self.path, data=rng.normal(0, 10, (n, len(PAPER_MONTAGE))),
                 channel_names=np.array(PAPER_MONTAGE), sampling_rate=FS)

    def url(self) -> str:
        return f"playback://{self.path}?timestamps=fresh"


class BrainFlowRig(Rig):
    """BrainFlow's own synthetic board (no far side: BrainFlow generates the samples)."""

    kind = "amplifier"
    clock_tolerance_s = 0.5  # the board hands samples over in bursts

    def url(self) -> str:
        return "brainflow://?board=synthetic"


class RobotServerRig(Rig):
    """ur5+udp: the robot server on the MuJoCo arm behind a proxy that can cut the link."""

    kind = "manipulator"
    key = "lab-shared-secret"

    def start(self) -> None:
        self.backend = MujocoUR5Backend(tool_noise_m=1e-5, seed=3)
        self.server = RobotServer(self.backend, self.backend.space,
                                  session_cells(SessionConfig()), self.key.encode(), port=0)
        self.server.start()
        self.proxy = LossyUDPProxy(self.server.address, loss=0.0, seed=1)
        self.proxy.__enter__()

    def url(self) -> str:
        host, port = self.proxy.address
        # heartbeats every 20 ms: a loaded machine must starve the link for 250 ms (12 in a
        # row) before the server's watchdog stops the arm
        return f"ur5+udp://{host}:{port}?key={self.key}&move_s=0.4&heartbeat_ms=20"

    def stop(self) -> None:
        self.proxy.close()
        self.server.close()

    def lose(self, device: Device) -> None:
        self.proxy.blackhole = True

    def restore(self, device: Device) -> None:
        self.proxy.blackhole = False

    def protective_stop(self, device: Device) -> None:
        self.backend.protective_stop("joint torque limit")


class URControllerRig(Rig):
    """ur5+rtde: the simulated UR controller (RTDE, dashboard, program) on loopback TCP."""

    kind = "manipulator"
    call_timeout_s = 0.5  # the driver's ?timeout=

    def start(self) -> None:
        self.sim = controller(unlock_delay=0.0)

    def url(self) -> str:
        return (f"ur5+rtde://{self.sim.host}:{self.sim.port}?dashboard_port="
                f"{self.sim.dashboard_port}&move_s=0.2&timeout={self.call_timeout_s}")

    def build(self, context: DeviceContext) -> Device:
        arm = super().build(context)
        arm.space = self.sim.backend.space  # type: ignore[attr-defined]
        return arm

    def stop(self) -> None:
        self.sim.close()

    def protective_stop(self, device: Device) -> None:
        self.sim.protective_stop()

    def lose(self, device: Device) -> None:
        self._ports = (self.sim.host, self.sim.port, self.sim.dashboard_port)
        self.sim.close()

    def restore(self, device: Device) -> None:
        host, port, dashboard = self._ports
        self.sim = controller(host, port, dashboard_port=dashboard, unlock_delay=0.0)


class CuffRig(Rig):
    """serial:// over a pty or can:// on python-can's virtual bus, against the emulator."""

    kind = "vibrotactile"
    call_timeout_s = 0.5  # FAST: 0.1 s per attempt, 3 retries

    def __init__(self, transport: str, folder: Path) -> None:
        self.transport, self.folder = transport, folder

    def start(self) -> None:
        from errloop.core.runtime.clock import WallClock

        self.controller = CuffController(WallClock(), drift_ppm=150.0)
        if self.transport == "serial":
            self.emulator = PtyCuffEmulator(self.controller, self.folder)
            self._url = f"serial://{self.emulator.port}?baud=115200&{FAST}"
        else:
            channel = f"kit-{uuid.uuid4().hex[:8]}"
            self.emulator = CanCuffEmulator(self.controller, channel, node=5)
            self._url = f"can://virtual/{channel}?node=5&{FAST}"
        self.emulator.start()

    def url(self) -> str:
        return self._url

    def stop(self) -> None:
        self.emulator.close()

    def silence(self, device: Device) -> None:
        self.controller.faults.drop_acks = 10_000

    def resume(self, device: Device) -> None:
        self.controller.faults.drop_acks = 0

    def lose(self, device: Device) -> None:
        self.emulator.disconnect()

    def restore(self, device: Device) -> None:
        self.emulator.reconnect()

    def __repr__(self) -> str:
        return f"CuffRig({self.transport})"


class VideoFileRig(Rig):
    """opencv:// on a generated MJPEG file, played at its frame rate and looped."""

    kind = "camera"

    def __init__(self, folder: Path) -> None:
        self.path = folder / "clip.avi"

    def start(self) -> None:
        import cv2

        writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0,
                                 (160, 120))
        for i in range(30):
            frame = np.zeros((120, 160, 3), np.uint8)
            frame[40:60, 4 + 5 * i:8 + 5 * i] = 255
            writer.write(frame)
        writer.release()

    def url(self) -> str:
        return f"opencv://{self.path}?loop=true"


class GenICamRig(Rig):
    """genicam:// on the GenTL producer that ships with the genicam package (a simulator)."""

    kind = "camera"

    def url(self) -> str:
        import genicam

        return f"genicam://?cti={Path(genicam.__file__).with_name('viky.cti')}&pixel_format=Mono8"
