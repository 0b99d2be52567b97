"""RTDE at 500 Hz: our client and ur-rtde side by side against one simulated controller.

Both receive the same recipe from the same MuJoCo-backed controller at the same time while
the arm keeps moving between cells. Per client: packages received, late cycles (a package
arriving more than half a cycle after its schedule, which is the controller timestamp
shifted by the smallest delay seen, plus packages never received) and p99 jitter of the
inter-packet interval (|interval - 2 ms|). Our client is timed on its receive thread;
ur-rtde (whose Python API has no callback) is timed in its own process by polling
``getTimestamp()`` every 0.1 ms, which adds up to 0.1 ms to its figures.

Then ur-rtde's RTDEControlInterface, which uploads its own control script into the
controller's URScript interpreter, moves joint 0 by 0.5 rad with ``moveJ`` (default speed
1.05 rad/s, acceleration 1.4 rad/s^2: a 1.195 s triangle profile) back and forth; per move,
the wall time ``moveJ`` blocked, next to the profile's duration, and the controller's count
of late/missed cycles at 500 Hz while the script ran.

``python -m benchmarks.bench_rtde --seconds 60`` (default 60 s); ``python -m benchmarks rtde``
runs 10 s and 4 moves.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from errloop.core.runtime.clock import WallClock
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext
from errloop.devices.ur.rtde import RTDEClient
from errloop.devices.ur.ur5_rtde import STATE_OUTPUTS, UR5RTDE

HOST = "127.0.0.77"  # ur-rtde always dials port 30004, so the controller gets its own address
DASHBOARD = 29977
CONTROL_HOST = "127.0.0.78"  # ur-rtde's control interface: standard ports on an address of its own
MOVE_RAD, MOVE_SPEED, MOVE_ACCELERATION = 0.5, 1.05, 1.4
PERIOD = 0.002
VARIABLES = list(STATE_OUTPUTS)

UR_RTDE_READER = r"""
import json, sys, time
import rtde_receive
host, seconds, variables = sys.argv[1], float(sys.argv[2]), sys.argv[3].split(",")
r = rtde_receive.RTDEReceiveInterface(host, 500.0, variables)
recv, stamps, last = [], [], None
end = time.monotonic() + seconds
while (now := time.monotonic()) < end:
    t = r.getTimestamp()
    if t != last:
        recv.append(now)
        stamps.append(t)
        last = t
    else:
        time.sleep(0.0001)
r.disconnect()
print(json.dumps({"recv": recv, "stamps": stamps}))
"""


UR_RTDE_MOVER = r"""
import json, sys, time
import rtde_control, rtde_receive
host, moves, rad, speed, acc = sys.argv[1], int(sys.argv[2]), *map(float, sys.argv[3:6])
c = rtde_control.RTDEControlInterface(host)
r = rtde_receive.RTDEReceiveInterface(host)
q0 = r.getActualQ()
seconds = []
for k in range(moves):
    target = [q0[0] + (rad if k % 2 == 0 else 0.0)] + q0[1:]
    t = time.monotonic()
    if not c.moveJ(target, speed, acc):
        sys.exit("moveJ failed")
    seconds.append(time.monotonic() - t)
c.stopScript()
c.disconnect()
print(json.dumps({"seconds": seconds}))
"""


def _triangle_or_trapezoid(distance: float, v: float, a: float) -> float:
    """Duration of the controller's movej profile for one joint from rest to rest."""
    if distance * a >= v * v:
        return distance / v + v / a
    return 2.0 * float(np.sqrt(distance / a))


def run_movej(moves: int) -> tuple[list[float], str]:
    """ur-rtde moveJ durations (s) and the controller's summary line."""
    sim = _start_controller(
        120,
        CONTROL_HOST,
        "--dashboard-port", "29999", "--primary-port", "30001", "--secondary-port", "30002",
        "--realtime-port", "30003", "--idle",
    )  # fmt: skip
    try:
        proc = subprocess.run(
            [sys.executable, "-c", UR_RTDE_MOVER, CONTROL_HOST, str(moves),
             str(MOVE_RAD), str(MOVE_SPEED), str(MOVE_ACCELERATION)],
            capture_output=True, text=True, timeout=60 + 5 * moves, check=False,
        )  # fmt: skip
        if proc.returncode != 0:
            raise RuntimeError(f"ur-rtde control failed: {proc.stderr[-1000:]}")
        seconds = json.loads(proc.stdout.splitlines()[-1])["seconds"]
    finally:
        sim.terminate()
        out, _ = sim.communicate(timeout=20)
    return seconds, out.strip().splitlines()[-1] if out.strip() else "no summary"


def interpreter_cost(cycles: int = 3000) -> float:
    """CPU seconds per control cycle of errloop_rtde.urscript in the interpreter (arm idle)."""
    import time

    from errloop.devices.ur import ur5_program as prog
    from errloop.sims.emulators.ur_controller import mujoco_controller

    sim = mujoco_controller(CONTROL_HOST, 0, dashboard_port=None)  # not started: no sockets
    program = sim.program
    assert program is not None
    start = time.process_time()
    for k in range(cycles):
        sim.inputs[prog.HEARTBEAT] = k
        program.cycle()
    return (time.process_time() - start) / cycles


def _figures(recv: np.ndarray, stamps: np.ndarray, seconds: float) -> dict[str, float]:
    recv, stamps = np.asarray(recv), np.asarray(stamps)
    cycles = np.round((stamps - stamps[0]) / PERIOD).astype(int)
    missed = int(cycles[-1] + 1 - len(np.unique(cycles)))
    delay = recv - stamps
    late = int(np.sum(delay - delay.min() > PERIOD / 2))
    jitter = np.abs(np.diff(recv) - PERIOD)
    return {
        "packages": float(len(recv)),
        "rate": len(recv) / seconds,
        "late": (late + missed) / (cycles[-1] + 1),
        "missed": float(missed),
        "p50": float(np.percentile(jitter, 50)),
        "p99": float(np.percentile(jitter, 99)),
        "max": float(jitter.max()),
    }


def _keep_moving(stop: threading.Event) -> None:
    """Move the arm between cells over a 50 Hz link of its own (light on this process)."""
    from errloop.core.robot.task_space import TaskSpace

    arm = UR5RTDE(
        DeviceContext(WallClock(), EventBus()),
        HOST,
        30004,
        space=TaskSpace(),
        dashboard_port=DASHBOARD,
        frequency=50.0,
    )
    arm.move_duration = 0.5
    with arm:
        cells, i = [(1, 0), (1, 1), (0, 1), (0, 0)], 0
        while not stop.is_set():
            arm.move_to_cell(cells[i % 4])
            arm.wait_until_arrived(5)
            i += 1


def _start_controller(seconds: float, host: str = HOST, *options: str) -> subprocess.Popen:
    """The simulated controller in its own process, as a real one would be."""
    ports = options or ("--dashboard-port", str(DASHBOARD))
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "errloop.cli",
            "ur-sim",
            "--host",
            host,
            *ports,
            "--seconds",
            str(seconds),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    ready, _, _ = select.select([proc.stdout], [], [], 30)
    line = proc.stdout.readline() if ready else ""
    if not line.startswith("RTDE on"):
        proc.kill()
        raise RuntimeError(f"simulated controller did not start: {line}{proc.stderr.read()}")
    return proc


def run(seconds: float, summary: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """Per client: receive times, controller timestamps, and the common span (s).

    ``summary[0]`` receives the controller's own account of its cycles.
    """
    clock = WallClock()
    sim = _start_controller(seconds + 30)
    recv: list[float] = []
    stamps: list[float] = []

    def on_state(values: dict, t: float) -> None:
        recv.append(t)
        stamps.append(values["timestamp"])

    stop = threading.Event()
    mover = threading.Thread(target=_keep_moving, args=(stop,), name="bench-mover")
    try:
        mover.start()
        reader = subprocess.Popen(
            [sys.executable, "-c", UR_RTDE_READER, HOST, str(seconds), ",".join(VARIABLES)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        client = RTDEClient(
            HOST, 30004, outputs=VARIABLES, frequency=500.0, clock=clock, on_state=on_state
        )
        with client:
            out, err = reader.communicate(timeout=seconds + 30)
        if reader.returncode != 0:
            raise RuntimeError(f"ur-rtde reader failed: {err[-1000:]}")
        theirs = json.loads(out.splitlines()[-1])
        # judge both over the same span: the time ur-rtde was reading
        start, end = theirs["stamps"][0], theirs["stamps"][-1]
        ours = (np.array(stamps) >= start) & (np.array(stamps) <= end)
        span = end - start
        return {
            "errloop RTDEClient": (np.array(recv)[ours], np.array(stamps)[ours], span),
            "ur-rtde RTDEReceiveInterface": (
                np.array(theirs["recv"]),
                np.array(theirs["stamps"]),
                span,
            ),
        }
    finally:
        stop.set()
        mover.join(10)
        sim.terminate()
        out, _ = sim.communicate(timeout=20)
        summary[0] = out.strip().splitlines()[-1] if out.strip() else "no summary"


def _plot(raw: dict[str, tuple[np.ndarray, np.ndarray, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    bins = np.linspace(0, 8, 161)
    for name, (recv, _, _) in raw.items():
        ax.hist(1e3 * np.diff(recv), bins=bins, histtype="step", label=name)
    ax.axvline(1e3 * PERIOD, color="grey", linestyle=":", label="2 ms period")
    ax.set(
        xlabel="inter-packet interval (ms)",
        ylabel="packages",
        yscale="log",
        title="RTDE at 500 Hz, same controller, same time",
    )
    ax.legend()
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)
    print(f"histogram written to {path}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seconds",
        type=float,
        default=60.0 if argv is not None else 10.0,
        help="how long both clients stream (default 60 s; 10 s via 'python -m benchmarks')",
    )
    parser.add_argument("--plot", type=Path, help="save a histogram of the intervals (PNG)")
    parser.add_argument(
        "--moves", type=int, default=10 if argv is not None else 4, help="ur-rtde moveJ moves"
    )
    args = parser.parse_args(argv if argv is not None else [])
    summary = [""]
    raw = run(args.seconds, summary)
    result = {name: _figures(*data) for name, data in raw.items()}
    if args.plot is not None:
        _plot(raw, args.plot)
    print(
        f"500 Hz for {args.seconds:g} s: one simulated controller in its own process, the "
        f"same {len(VARIABLES)}-variable recipe to both clients at once, arm moving; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs\n"
    )
    print(f"controller: {summary[0]}\n")
    print(
        "| client | packages | rate (Hz) | late cycles | missed | jitter p50 | jitter p99 "
        "| jitter max |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, f in result.items():
        print(
            f"| {name} | {f['packages']:.0f} | {f['rate']:.1f} | {100 * f['late']:.3f}% | "
            f"{f['missed']:.0f} | {1e3 * f['p50']:.3f} ms | {1e3 * f['p99']:.3f} ms | "
            f"{1e3 * f['max']:.2f} ms |"
        )
    ours, theirs = result["errloop RTDEClient"], result["ur-rtde RTDEReceiveInterface"]
    print(f"\np99 jitter ratio errloop / ur-rtde: {ours['p99'] / theirs['p99']:.2f}")
    seconds, controller = run_movej(args.moves)
    planned = _triangle_or_trapezoid(MOVE_RAD, MOVE_SPEED, MOVE_ACCELERATION)
    print(
        f"\nur-rtde moveJ of {MOVE_RAD:g} rad (v={MOVE_SPEED:g} rad/s, a={MOVE_ACCELERATION:g} "
        f"rad/s^2), {len(seconds)} moves through its control script in the interpreter:\n"
    )
    print("| planned profile | moveJ mean | min | max | mean / planned |")
    print("|---|---|---|---|---|")
    print(
        f"| {planned:.3f} s | {np.mean(seconds):.3f} s | {np.min(seconds):.3f} s | "
        f"{np.max(seconds):.3f} s | {np.mean(seconds) / planned:.3f} |"
    )
    print(f"\ncontroller with the control script running: {controller}")
    cost = interpreter_cost()
    print(
        f"\nerrloop_rtde.urscript in the interpreter: {1e6 * cost:.1f} us CPU per control "
        f"cycle ({100 * cost * 500:.1f}% of a 2 ms cycle)"
    )


if __name__ == "__main__":
    main(sys.argv[1:])
