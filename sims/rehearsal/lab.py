"""The emulators a lab config needs, as one object: :class:`LabEmulators`.

:meth:`LabEmulators.for_config` reads the lab's ``[devices]`` — hardware URLs as the lab
wrote them — and picks, for each device, the emulator that speaks its protocol:

=================  =============================================================
``lsl://``         synthetic EEG of a simulated person on an LSL outlet (pylsl; in
                   virtual time the in-memory LSL streams)
``ur5+udp://``     ``errloop robot-server`` (kinematic UR5) as a process of its own,
                   behind the lossy UDP proxy when ``udp-loss`` is asked for
``ur5+rtde://``    ``errloop ur-sim`` (the simulated UR controller) as a process
``serial://``      the cuff controller on the far end of a pty
``can://``         the cuff controller as a node on python-can's virtual bus
camera URLs        the simulated camera (``sim://``) with the lab's frame size and rate
=================  =============================================================

:attr:`devices` is what the drivers are pointed at: the lab's URL with the emulator's
address put in and every other parameter (keys, timeouts, montage, sites) kept, so the
rehearsal drives the lab's own link settings through the real drivers on the wall clock.

Two flavours. ``realtime=True`` is the above. ``realtime=False`` (virtual time) runs the
lab's own ``lsl://``, ``ur5+udp://``, ``ur5+rtde://``, ``serial://`` and ``can://`` drivers,
URLs as written, over the session's in-memory network (:attr:`network`,
:class:`~errloop.sims.rehearsal.memory_lab.MemoryLab`: the person's EEG outlet under the
lab's stream name, the robot server or the simulated UR controller and the cuff firmware at
the lab's addresses); cameras get their ``sim://`` twin with the same frame size (the
in-process simulated camera, which bypasses its driver).

The faults act on whichever emulators run: on the wall clock on the processes, the pty, the
CAN bus and LSL (SIGSTOP/SIGCONT, unplug, outlet restart, a lossy proxy); in virtual time on
the in-memory lab (the robot server or controller stalled, the EEG outlet taken away and
published again, the board's line or CAN node gone, datagrams dropped).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import subprocess
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from urllib.parse import urlencode

from errloop.core.runtime.clock import Clock, WallClock
from errloop.core.runtime.config import SessionConfig, to_toml
from errloop.core.runtime.errors import ConfigError
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DEFAULT_SITES
from errloop.devices.transport import Network
from errloop.devices.ur.robot_server import log as robot_server_log
from errloop.devices.url import DeviceURL
from errloop.sims.emulators.cuff_controller import CuffController
from errloop.sims.emulators.cuff_emulator import CanCuffEmulator, CuffEmulator, PtyCuffEmulator
from errloop.sims.emulators.process_stall import stopped
from errloop.sims.emulators.robot_server_process import robot_server_process
from errloop.sims.emulators.udp_proxy import LossyUDPProxy
from errloop.sims.emulators.ur_sim_process import ur_sim_process
from errloop.sims.rehearsal.fault_spec import LOSS_KIND, FaultSpecError, ScheduledFault
from errloop.sims.rehearsal.memory_lab import MemoryLab
from errloop.sims.rehearsal.person_outlet import PersonOutlet

__all__ = ["LabEmulators", "RehearsalError"]

CAMERA_SCHEMES = ("opencv", "genicam", "sim")
_START_TIMEOUT_S = 60.0  # a controller process imports MuJoCo before it listens


class RehearsalError(ConfigError):
    """A lab config the rehearsal cannot emulate; the message names the device and why."""


def _with(url: DeviceURL, netloc_path: str, params: dict[str, str]) -> str:
    query = f"?{urlencode(params, safe=',/:')}" if params else ""
    return f"{url.scheme}://{netloc_path}{query}"


def _sites(url: DeviceURL) -> tuple[str, ...]:
    text = url.params.get("sites", "")
    return tuple(s.strip() for s in text.split(",") if s.strip()) or DEFAULT_SITES


@contextlib.contextmanager
def _logged_to(logger: logging.Logger, path: Path) -> Iterator[None]:
    """``logger``'s records go to ``path`` only, for the ``with`` block."""
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    propagate, logger.propagate = logger.propagate, False
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate
        handler.close()


class LabEmulators:
    """Start with :meth:`start` (or ``with``); :attr:`devices` then holds the driven URLs."""

    def __init__(self, config: SessionConfig, workdir: Path, realtime: bool,
                 udp_loss: float = 0.0) -> None:
        self.config, self.workdir, self.realtime = config, Path(workdir), realtime
        self.lab = config.devices
        self.udp_loss = udp_loss
        #: The URLs the drivers are pointed at (filled by :meth:`start`).
        self.devices = dataclasses.replace(config.devices)
        self.robot_process: subprocess.Popen | None = None
        self.proxy: LossyUDPProxy | None = None
        self.eeg: PersonOutlet | None = None
        self.cuffs: CuffEmulator | None = None
        self._stack = contextlib.ExitStack()
        self._parsed = {kind: DeviceURL.parse(raw) for kind, raw in
                        dataclasses.asdict(config.devices).items() if raw}
        for kind, url in self._parsed.items():
            self._check_scheme(kind, url)
        self._memory = MemoryLab(config, self._parsed, udp_loss=udp_loss)

    @property
    def network(self) -> Callable[[Clock], Network] | None:
        """The drivers' transports for the session: None (the real ones) on the wall clock,
        the in-memory lab in virtual time."""
        return None if self.realtime else self._memory.network

    @classmethod
    def for_config(cls, config: SessionConfig, workdir: Path, realtime: bool,
                   faults: list[ScheduledFault] = ()) -> LabEmulators:
        loss = next((f.loss for f in faults if f.kind == LOSS_KIND), 0.0)
        lab = cls(config, workdir, realtime, udp_loss=loss)
        lab.check_faults(faults)
        return lab

    # -------------------------------------------------------------------- the lab's URLs

    _EMULATED = {"amplifier": ("lsl", "sim"), "manipulator": ("ur5+udp", "ur5+rtde", "sim"),
                 "vibrotactile": ("serial", "can", "sim"), "camera": CAMERA_SCHEMES}

    def _check_scheme(self, kind: str, url: DeviceURL) -> None:
        if url.scheme not in self._EMULATED[kind]:
            known = ", ".join(f"{s}://" for s in self._EMULATED[kind])
            raise RehearsalError(f"devices.{kind} = {url.raw!r}: no emulator for "
                                 f"{url.scheme}:// to rehearse with (emulated: {known})")

    def scheme(self, kind: str) -> str:
        url = self._parsed.get(kind)
        return url.scheme if url is not None else ""

    def check_faults(self, faults: list[ScheduledFault]) -> None:
        """Each fault needs the device it acts on (every device a fault acts on has an
        emulator in either flavour)."""
        needs = {"robot-stall": ("manipulator", ("ur5+udp", "ur5+rtde")),
                 "lsl-restart": ("amplifier", ("lsl",)),
                 "cuffs-unplug": ("vibrotactile", ("serial", "can")),
                 LOSS_KIND: ("manipulator", ("ur5+udp",))}
        for fault in faults:
            kind, schemes = needs[fault.kind]
            if self.scheme(kind) not in schemes:
                wanted = " or ".join(f"{s}://" for s in schemes)
                have = self._parsed[kind].raw if kind in self._parsed else "none"
                raise FaultSpecError(f"--faults item {fault.describe()!r}: needs a {wanted} "
                                     f"{kind} in [devices] (have {have!r})")

    # ------------------------------------------------------------------------ lifecycle

    def start(self) -> LabEmulators:
        self.workdir.mkdir(parents=True, exist_ok=True)
        if not self.realtime and self._memory.drives("manipulator"):
            # as the robot-server process's on the wall clock, the in-memory server's log
            # (stale datagrams after a stall, ...) goes to its file, not the terminal
            self._stack.enter_context(_logged_to(robot_server_log,
                                                 self.workdir / "robot-server.log"))
        try:
            for kind, url in self._parsed.items():
                driven = self._start(kind, url) if self.realtime else self._twin(kind, url)
                setattr(self.devices, kind, driven)
        except BaseException:
            self.close()
            raise
        return self

    def _start(self, kind: str, url: DeviceURL) -> str:
        if url.scheme == "sim":
            return url.raw
        start = getattr(self, f"_start_{url.scheme.replace('+', '_')}", None)
        if start is None:  # a camera
            return self._twin(kind, url)
        return start(url)

    def _twin(self, kind: str, url: DeviceURL) -> str:
        """In virtual time: the lab's ``url`` itself when its driver runs over the in-memory
        network, else (a camera) the simulated camera with the lab's frame size and rate."""
        if url.scheme == "sim" or self._memory.drives(kind):
            return url.raw
        params = {k: v for k, v in url.params.items() if k in ("width", "height", "fps")}
        return _with(url, "", params).replace(f"{url.scheme}://", "sim://", 1)

    def _start_lsl(self, url: DeviceURL) -> str:
        tag = uuid.uuid4().hex[:12]
        name = f"{url.params.get('name') or 'eeg'}-rehearsal-{tag}"
        self.eeg = PersonOutlet.for_url(url, self.config, name, f"rehearsal-{tag}")
        self.eeg.start()
        self._stack.callback(self.eeg.close)
        params = {k: v for k, v in url.params.items() if k not in ("name", "source_id")}
        params.update(name=name, source_id=f"rehearsal-{tag}")
        return _with(url, "", params)

    def _start_ur5_udp(self, url: DeviceURL) -> str:
        key_file = self.workdir / "robot.key"
        key_file.write_text(url.params.get("key", ""))
        config_file = self.workdir / "robot-server.toml"
        config_file.write_text(to_toml(self.config.to_dict()))
        self.robot_process, port = self._stack.enter_context(
            robot_server_process(key_file, "--config", str(config_file)))
        address = ("127.0.0.1", port)
        if self.udp_loss:
            self.proxy = self._stack.enter_context(
                LossyUDPProxy(address, loss=self.udp_loss, max_delay_s=0.0,
                              seed=self.config.session.seed))  # loss only, as in memory
            address = self.proxy.address
        return _with(url, f"{address[0]}:{address[1]}", dict(url.params))

    def _start_ur5_rtde(self, url: DeviceURL) -> str:
        controller = self._stack.enter_context(ur_sim_process(timeout=_START_TIMEOUT_S))
        self.robot_process = controller.process
        params = dict(url.params, dashboard_port=str(controller.dashboard_port))
        return _with(url, f"127.0.0.1:{controller.rtde_port}", params)

    def _controller(self, url: DeviceURL) -> CuffController:
        return CuffController(WallClock(), sites=_sites(url))

    def _start_serial(self, url: DeviceURL) -> str:
        self.cuffs = PtyCuffEmulator(self._controller(url), self.workdir)
        self.cuffs.start()
        self._stack.callback(self.cuffs.close)
        params = {k: v for k, v in url.params.items() if k != "port"}
        return _with(url, self.cuffs.port, params)

    def _start_can(self, url: DeviceURL) -> str:
        channel = f"rehearsal-{uuid.uuid4().hex[:12]}"
        node = int(url.params.get("node", 1))
        self.cuffs = CanCuffEmulator(self._controller(url), channel, node=node)
        self.cuffs.start()
        self._stack.callback(self.cuffs.close)
        params = {k: v for k, v in url.params.items() if k != "bitrate"}
        return _with(url, f"virtual/{channel}", params)

    @property
    def _eeg(self) -> PersonOutlet | None:
        """The emulated amplifier: its pylsl outlet on the wall clock, in memory else."""
        return self.eeg if self.realtime else self._memory.eeg

    def watch(self, session_bus: EventBus) -> None:
        """The emulated person perceives the session's stimuli (until :meth:`close`)."""
        if self._eeg is not None:
            self._stack.callback(self._eeg.watch(session_bus))

    def check(self) -> None:
        """Raise what failed on an emulator's own thread (or in the in-memory controller)."""
        for emulator in (self._eeg, self.cuffs):
            if emulator is not None:
                emulator.check()
        if not self.realtime:
            self._memory.check()

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> LabEmulators:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --------------------------------------------------------------------------- faults

    def on_session_end(self, stop: Callable[[], None]) -> None:
        """Run ``stop`` as the session ends, however it ends, while the emulators still run:
        in virtual time when the session closes the in-memory network, on the session
        clock (call it after the session opened its devices: the network's close hooks run
        last first). On the wall clock the caller stops what it started after the session."""
        if not self.realtime and self._memory.net is not None:
            self._memory.net.on_close(stop)

    def dropped_datagrams(self) -> int:
        """How many datagrams ``udp-loss`` dropped: the lossy proxy's on the wall clock, the
        in-memory network's in virtual time."""
        if self.realtime:
            return self.proxy.dropped if self.proxy is not None else 0
        net = self._memory.net
        return net.dropped_datagrams if net is not None else 0

    def stall_robot(self, length_s: float, hold: Callable[[float], object]) -> None:
        """Freeze the robot's controller while ``hold(length_s)`` waits: its process
        (SIGSTOP, SIGCONT) on the wall clock, the in-memory server or controller in virtual
        time."""
        if not self.realtime:
            self._memory.stall_robot(length_s)
            hold(length_s)
            return
        assert self.robot_process is not None
        with stopped(self.robot_process.pid):
            hold(length_s)

    def restart_eeg(self, length_s: float, hold: Callable[[float], object]) -> None:
        """The EEG outlet goes away for ``length_s`` and is published again: the pylsl
        outlet on the wall clock, the in-memory one in virtual time."""
        assert self._eeg is not None
        self._eeg.restart(length_s)

    def unplug_cuffs(self, length_s: float, hold: Callable[[float], object]) -> None:
        """The cuff controller's pty, CAN node or in-memory line goes away and comes back."""
        cuffs = self.cuffs if self.realtime else self._memory.cuffs
        assert cuffs is not None
        cuffs.disconnect()
        try:
            hold(length_s)
        finally:
            cuffs.reconnect()
