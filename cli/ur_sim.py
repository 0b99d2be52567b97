"""``errloop ur-sim``: a simulated UR controller (RTDE, dashboard, URScript) on the MuJoCo UR5.

Point ``ur5+rtde://HOST``, ur-rtde (receive and control), or any RTDE client at it, or send
URScript to its ports 30001-30003; it runs until interrupted (or for ``--seconds``).
"""

from __future__ import annotations

import argparse
import signal
import threading

from errloop.cli.main import EXIT_USAGE, CliError

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "ur-sim",
        help="run a simulated UR controller (RTDE, dashboard, URScript)",
        description="Serve RTDE (port 30004), the dashboard (29999) and the primary, secondary "
        "and real-time interfaces (30001-30003) on a loopback address, backed by the MuJoCo "
        "UR5, running errloop_rtde.urscript (or a program sent to 30001-30003) in its "
        "URScript interpreter.",
    )
    p.add_argument("--host", default="127.0.0.1", help="loopback address to bind (127.x.y.z)")
    p.add_argument("--port", type=int, default=30004, help="RTDE port (0: any free port)")
    p.add_argument("--dashboard-port", type=int, default=29999, help="dashboard server port")
    p.add_argument("--primary-port", type=int, default=30001, help="primary interface port")
    p.add_argument("--secondary-port", type=int, default=30002, help="secondary interface port")
    p.add_argument("--realtime-port", type=int, default=30003, help="real-time interface port")
    p.add_argument(
        "--idle",
        action="store_true",
        help="start with no program playing (send one to 30001-30003, or let ur-rtde "
        "upload its own)",
    )
    p.add_argument(
        "--series",
        choices=("e", "cb"),
        default="e",
        help="e-Series (500 Hz) or CB-series (125 Hz) controller",
    )
    p.add_argument("--seconds", type=float, default=None, help="stop after this long")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from errloop.sims.emulators.ur_controller import mujoco_controller

    if not args.host.startswith("127."):
        raise CliError(
            f"--host {args.host}: the simulator binds loopback addresses only", EXIT_USAGE
        )
    try:
        sim = mujoco_controller(
            args.host,
            args.port,
            series=args.series,
            dashboard_port=args.dashboard_port,
            primary_port=args.primary_port,
            secondary_port=args.secondary_port,
            realtime_port=args.realtime_port,
            program_running=not args.idle,
        ).start()
    except OSError as exc:
        raise CliError(f"cannot bind {args.host}:{args.port}: {exc}") from exc
    ports = ", ".join(f"{kind} {port}" for kind, port in sim.script_ports.items())
    print(
        f"RTDE on {args.host}:{sim.port}, dashboard on {args.host}:{sim.dashboard_port}, "
        f"{ports} ({args.series}-series, {sim.rate:g} Hz)",
        flush=True,
    )
    end = None if args.seconds is None else sim.clock.now() + args.seconds
    done = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        while end is None or sim.clock.now() < end:
            sim.check()  # a failed server thread ends the command with its error
            left = 0.2 if end is None else min(0.2, max(0.0, end - sim.clock.now()))
            if done.wait(left):
                break
    except KeyboardInterrupt:
        pass
    except RuntimeError as exc:
        raise CliError(f"simulated controller failed: {exc.__cause__}") from exc
    finally:
        signal.signal(signal.SIGTERM, previous)
        sim.close()
    share = sim.late_cycles / max(1, sim.cycles + sim.late_cycles)
    print(
        f"{sim.cycles} cycles run, {sim.late_cycles} skipped as late ({100 * share:.3f}%), "
        f"{len(sim.dropped_clients)} client(s) dropped for not reading",
        flush=True,
    )
    return 0
