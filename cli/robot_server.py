"""``errloop robot-server``: the robot-side program of the UDP link.

Runs on the PC next to the arm: receives authenticated commands from the control side
(driver ``ur5+udp://``) and executes them on a backend (the MuJoCo UR5 for now). Binds
127.0.0.1 unless told otherwise, stops the arm when the control side falls silent for the
watchdog timeout, and prints what it rejected when it ends (Ctrl-C, SIGTERM, ``--seconds``);
``-v`` logs every rejection.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from pathlib import Path

from errloop.cli.main import EXIT_USAGE, CliError
from errloop.core.robot.task_space import TaskSpace, TaskSpaceError, session_cells
from errloop.core.runtime.config import SessionConfig, load_config
from errloop.devices.ur.robot_link import DEFAULT_PORT, key_from_text
from errloop.devices.ur.robot_server import RobotServer

__all__ = ["register"]

KEY_ENV = "ERRLOOP_ROBOT_KEY"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "robot-server",
        help="robot-side UDP server that executes motion commands on the arm",
        description="Serve the arm to the control side over the authenticated UDP link "
        "(see docs/udp-protocol.md). The shared key comes from --key-file, --key or "
        f"${KEY_ENV}.",
    )
    p.add_argument("--config", type=Path, help="session TOML (its [robot] section and grids)")
    p.add_argument("--bind", default=f"127.0.0.1:{DEFAULT_PORT}", metavar="HOST:PORT",
                   help="address to listen on (default: %(default)s; port 0 picks one)")
    p.add_argument("--key", help=f"shared key text (prefer --key-file or ${KEY_ENV})")
    p.add_argument("--key-file", type=Path, help="file holding the shared key")
    p.add_argument("--backend", default="mujoco", metavar="mujoco|menagerie|rtde://HOST",
                   help="what executes the motion: the MuJoCo UR5 built from its DH table, the "
                   "UR5e of a local MuJoCo Menagerie at $MENAGERIE_ROOT, or a real UR over RTDE "
                   "(errloop_rtde.urscript playing on it) (default: %(default)s)")
    p.add_argument("--kinematic", action="store_true",
                   help="MuJoCo backends: follow the planned trajectory exactly, no dynamics "
                        "(fast; for rehearsals and tests)")
    p.add_argument("--watchdog", type=float, metavar="S",
                   help="stop the arm after S s of silence (default: [robot] watchdog_s)")
    p.add_argument("--seconds", "--run-for", type=float, metavar="S",
                   help="exit after S seconds (--run-for: the old name)")
    p.set_defaults(func=_run)


def _key(args: argparse.Namespace) -> bytes:
    if args.key_file is not None:
        try:
            text = args.key_file.read_text(encoding="utf-8").strip()
        except OSError as exc:
            raise CliError(f"cannot read --key-file: {exc}", EXIT_USAGE) from None
    elif args.key is not None:
        text = args.key
    elif os.environ.get(KEY_ENV):
        text = os.environ[KEY_ENV]
    else:
        raise CliError(f"no shared key: give --key-file, --key or set ${KEY_ENV}", EXIT_USAGE)
    try:
        return key_from_text(text)
    except ValueError as exc:
        raise CliError(str(exc), EXIT_USAGE) from None


def _bind(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise CliError(f"--bind {text!r}: expected HOST:PORT, e.g. 127.0.0.1:{DEFAULT_PORT}",
                       EXIT_USAGE)
    return host, int(port)


def _run(args: argparse.Namespace) -> int:
    key = _key(args)
    host, port = _bind(args.bind)
    config = load_config(args.config) if args.config else SessionConfig()
    watchdog = args.watchdog if args.watchdog is not None else config.robot.watchdog_s
    if not 0.01 <= watchdog <= 10:
        raise CliError(f"--watchdog {watchdog}: expected 0.01-10 s", EXIT_USAGE)
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"errloop robot-server: listening on {host}, not loopback", file=sys.stderr)

    from errloop.core.robot.ur5_kinematics import UR5, UR5E
    from errloop.sims.arm.mujoco_ur5 import MujocoUR5Backend
    from errloop.sims.arm.ur5_model import MenagerieError, menagerie_ur5e_xml

    menagerie = None
    if args.backend == "menagerie":
        try:
            menagerie = menagerie_ur5e_xml()
        except MenagerieError as exc:
            raise CliError(str(exc), EXIT_USAGE) from None
        if menagerie is None:
            raise CliError("--backend menagerie needs $MENAGERIE_ROOT (a local MuJoCo "
                           "Menagerie checkout)", EXIT_USAGE)
    cells = session_cells(config)
    if args.backend in ("mujoco", "menagerie"):
        try:
            space = TaskSpace.from_config(config.robot, UR5E if menagerie else UR5)
            space.check(cells)
        except TaskSpaceError as exc:
            raise CliError(f"[robot]: {exc}", EXIT_USAGE) from None
        try:
            backend = MujocoUR5Backend(space, cells=cells, menagerie=menagerie,
                                       physics=not args.kinematic)
        except MenagerieError as exc:
            raise CliError(str(exc), EXIT_USAGE) from None
    elif args.backend.startswith("rtde://"):
        from errloop.devices.ur.ur5_rtde import RTDERobotBackend

        try:
            space = TaskSpace.from_config(config.robot, UR5)
            space.check(cells)
        except TaskSpaceError as exc:
            raise CliError(f"[robot]: {exc}", EXIT_USAGE) from None
        try:
            backend = RTDERobotBackend.from_url(args.backend)
            backend.open()
        except ValueError as exc:
            raise CliError(f"--backend: {exc}", EXIT_USAGE) from None
        except RuntimeError as exc:
            raise CliError(f"--backend {args.backend}: {exc}") from None
    else:
        raise CliError(
            f"--backend {args.backend!r}: expected 'mujoco', 'menagerie' or 'rtde://HOST'",
            EXIT_USAGE,
        )
    started = backend.now()
    server = RobotServer(backend, space, cells, key, host=host, port=port, watchdog_s=watchdog,
                         move_duration=config.feedback.move_duration_s)
    done = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        try:
            server.start()
        except OSError as exc:
            raise CliError(str(exc)) from None
        bound_host, bound_port = server.address
        print(f"robot server listening on {bound_host}:{bound_port} "
              f"({len(cells)} cells, watchdog {watchdog * 1e3:.0f} ms)", flush=True)
        try:
            while not done.wait(0.2):
                server.check()
                if args.seconds is not None and backend.now() - started >= args.seconds:
                    break
        except KeyboardInterrupt:
            pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        server.close()
        backend.close()
    accepted = ", ".join(f"{k} {v}" for k, v in sorted(server.accepted.items())) or "none"
    rejected = ", ".join(f"{k} {v}" for k, v in sorted(server.rejected.items())) or "none"
    print(f"executed {len(server.executed)} commands; watchdog stops {server.watchdog_stops}; "
          f"accepted: {accepted}; rejected: {rejected}", flush=True)
    return 0
