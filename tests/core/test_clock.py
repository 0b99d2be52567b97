import itertools
import math
import signal
import threading
import time

import pytest

from errloop.core.runtime.clock import (
    DeadlockError,
    TaskFailed,
    VirtualClock,
    WallClock,
    spawn_loop,
    spawn_periodic,
)
from errloop.core.runtime.thread_state import cpu_time


def test_virtual_time_advances_only_when_waiting_and_fast():
    clock = VirtualClock()
    with clock.participant():
        assert clock.now() == 0.0
        started = time.perf_counter()
        clock.sleep(3600.0)
        assert clock.now() == 3600.0
    assert time.perf_counter() - started < 1.0  # an hour of session time takes no real time


def _interleaving(seed_offset: float) -> list[tuple[float, str]]:
    clock = VirtualClock(start=seed_offset)
    log: list[tuple[float, str]] = []

    def worker(name: str, period: float) -> None:
        for _ in range(5):
            clock.sleep(period)
            log.append((clock.now() - seed_offset, name))

    with clock.participant():
        tasks = [clock.spawn(lambda n=n, p=p: worker(n, p), n) for n, p in
                 (("a", 0.3), ("b", 0.2), ("c", 0.3))]
        for task in tasks:
            clock.join(task, timeout=10.0)
    return log


def test_virtual_clock_is_deterministic():
    runs = [_interleaving(0.0) for _ in range(5)]
    assert all(run == runs[0] for run in runs)
    times = [t for t, _ in runs[0]]
    assert times == sorted(times)
    # equal deadlines resolve in the order the participants started waiting
    assert runs[0][:3] == [(pytest.approx(0.2), "b"), (pytest.approx(0.3), "a"),
                           (pytest.approx(0.3), "c")]


def test_virtual_wait_on_event_and_timeout():
    clock = VirtualClock()
    with clock.participant():
        event = clock.new_event()
        clock.call_at(5.0, event.set)
        assert clock.wait(event, timeout=10.0) is True
        assert clock.now() == 5.0
        other = clock.new_event()
        assert clock.wait(other, timeout=2.0) is False
        assert clock.now() == 7.0


def test_an_event_set_and_cleared_before_the_hand_over_wakes_nobody():
    """Who runs next is decided when the baton is handed on: an event set and cleared again
    meanwhile wakes none of its waiters, an event set first wakes the one that waited first,
    and waits that ended leave nothing behind in the clock."""
    clock = VirtualClock()
    woke: list[tuple[float, str, bool]] = []
    event = clock.new_event()

    def waiter(name: str) -> None:
        got = clock.wait(event, timeout=1.0)
        woke.append((clock.now(), name, got))

    with clock.participant():
        tasks = [clock.spawn(lambda n=n: waiter(n), n) for n in ("a", "b")]
        clock.sleep(0.5)  # both wait now
        event.set()
        event.clear()
        clock.sleep(0.1)
        assert woke == []
        event.set()
        clock.sleep(0.0)
        for task in tasks:
            clock.join(task, timeout=5.0)
        assert woke == [(0.6, "a", True), (0.6, "b", True)]
        event.clear()
        for _ in range(1000):  # waits woken long before their timeouts
            clock.call_later(0.001, event.set)
            assert clock.wait(event, timeout=3600.0)
            event.clear()
        assert len(clock._due) < 10 and not event._waiting


def test_long_timeouts_jump_and_deadlock_is_reported_not_hung():
    clock = VirtualClock()
    with clock.participant():
        event = clock.new_event()
        task = clock.spawn(lambda: clock.wait(event, timeout=1e9), "waits-long")
        assert clock.join(task, timeout=2e9) is False
        assert clock.now() == pytest.approx(1e9)

    clock2 = VirtualClock()
    errors = []

    def waiter() -> None:
        with clock2.participant("lonely"):
            try:
                clock2.wait(clock2.new_event(), timeout=math.inf)  # nobody can ever set it
            except DeadlockError as exc:
                errors.append(exc)

    t = threading.Thread(target=waiter)
    t.start()
    t.join(5.0)
    assert not t.is_alive()
    assert errors and "lonely" in str(errors[0])


@pytest.mark.skipif(cpu_time(threading.get_ident()) is None,
                    reason="no thread CPU clocks on this platform")
def test_a_participant_blocked_outside_the_clock_is_reported_not_hung():
    """The main participant holds an OS lock while it sleeps on the clock; the task that
    gets the baton blocks on that lock, so time can never move again. The waiting main
    participant's watch reports the task, and where it is stuck, instead of hanging."""
    clock, os_lock, took = VirtualClock(stall_s=0.3), threading.Lock(), threading.Event()

    def takes_the_os_lock() -> None:
        with os_lock:  # blocks in the kernel while holding the baton
            took.set()

    with clock.participant():
        with os_lock:
            task = clock.spawn(takes_the_os_lock, "grabber")
            with pytest.raises(DeadlockError, match=r"'grabber' holds the baton") as caught:
                clock.sleep(1.0)
        assert "test_clock.py" in str(caught.value) and "takes_the_os_lock" in str(caught.value)
        assert took.wait(5.0)  # the lock released, the task got on
        task.join(5.0)


@pytest.mark.skipif(cpu_time(threading.get_ident()) is None,
                    reason="no thread CPU clocks on this platform")
@pytest.mark.parametrize("watcher_leaves", [False, True])
def test_the_first_participant_blocked_is_reported_by_another(watcher_leaves):
    """The watch is kept by the two earliest participants: when the first one is the
    blocked holder, the second reports it; when the second watcher has left while a later
    participant already waited, that one takes over the watch and reports it."""
    clock, os_lock, errors = VirtualClock(stall_s=0.3), threading.Lock(), []

    def holds_the_os_lock_and_sleeps() -> None:
        with os_lock:
            try:
                clock.sleep(1.0)
            except DeadlockError as exc:
                errors.append(exc)

    with clock.participant("main"):
        early = (clock.spawn(lambda: clock.sleep(0.05), "early")  # a watcher, gone at 0.05
                 if watcher_leaves else None)
        task = clock.spawn(holds_the_os_lock_and_sleeps, "holder")
        clock.sleep(0.1)  # the holder has the OS lock and sleeps until t = 1
        assert early is None or early.done
        with os_lock:  # blocks in the kernel holding the baton, until the holder gives up
            pass
    task.join(5.0)
    assert errors and "'main' holds the baton" in str(errors[0])


def test_a_participant_that_computes_long_is_not_taken_for_blocked():
    clock = VirtualClock(stall_s=0.2)

    def computes() -> int:  # holds the baton, computing, for three times stall_s
        end, n = time.perf_counter() + 0.6, 0
        while time.perf_counter() < end:
            n += 1
        return n

    with clock.participant():
        task = clock.spawn(computes, "computes")
        clock.sleep(1.0)
        assert clock.join(task, timeout=1.0) > 0


def test_task_failure_surfaces():
    clock = VirtualClock()

    def boom() -> None:
        clock.sleep(1.0)
        raise ValueError("sensor on fire")

    with clock.participant():
        task = clock.spawn(boom, "boom")
        with pytest.raises(TaskFailed, match="sensor on fire"):
            clock.join(task, timeout=5.0)


def test_timer_failure_surfaces():
    clock = VirtualClock()
    with clock.participant():
        clock.call_at(1.0, lambda: 1 / 0)
        with pytest.raises(TaskFailed, match="ZeroDivisionError"):
            clock.sleep(2.0)


def test_non_participant_cannot_sleep_on_virtual_clock():
    with pytest.raises(RuntimeError, match="not a participant"):
        VirtualClock().sleep(1.0)


def test_wall_clock_is_monotonic_and_on_lsl_time():
    import pylsl

    clock = WallClock()
    samples = [clock.now() for _ in range(1000)]
    assert all(b >= a for a, b in itertools.pairwise(samples))
    assert abs(clock.now() - pylsl.local_clock()) < 0.01


def test_wall_clock_sleep_wait_and_timers():
    clock = WallClock()
    t0 = clock.now()
    clock.sleep(0.02)
    assert clock.now() - t0 >= 0.02
    event = clock.new_event()
    clock.call_later(0.01, event.set)
    assert clock.wait(event, timeout=5.0)
    task = clock.spawn(lambda: 42, "answer")
    assert clock.join(task, timeout=5.0) == 42


def test_ctrl_c_while_waiting_unwinds_holding_the_baton():
    """SIGINT lands in the main participant while another runs: its clean-up still works."""
    clock = VirtualClock()
    stop = clock.new_event()
    main_thread = threading.main_thread().ident
    ticks = []

    def worker():
        clock.sleep(1.0)
        signal.pthread_kill(main_thread, signal.SIGINT)
        while not clock.wait(stop, 0.1):
            ticks.append(clock.now())

    with pytest.raises(KeyboardInterrupt) as info, clock.participant():
        task = clock.spawn(worker, "worker")
        try:
            clock.sleep(1000.0)
        finally:
            stop.set()
            clock.join(task, timeout=10.0)  # raised "runs without holding the baton" before
    assert info.value.__context__ is None and task.done and task.error is None
    assert clock.now() < 1000.0


def test_wait_then_runs_where_a_participants_wait_would_return():
    """A thread-less wait (wait_then) wakes in the participants' order: by its event first,
    else by (deadline, when it began waiting), after the timers due by then."""
    clock, order = VirtualClock(), []
    event = clock.new_event()
    with clock.participant():
        def sleeper():
            clock.sleep(0.5)
            order.append(("sleeper", clock.now()))

        task = clock.spawn(sleeper, "sleeper")
        clock.wait_then(None, 0.5, lambda by_event: order.append(("timed", clock.now(),
                                                                  by_event)))
        clock.wait_then(event, 10.0, lambda by_event: order.append(("event", clock.now(),
                                                                    by_event)))
        clock.call_at(0.5, lambda: order.append(("timer", clock.now())))
        clock.call_at(0.25, event.set)
        clock.join(task, 5.0)
    # the spawned sleeper began waiting (at its first run) after the wait_then calls
    assert order == [("event", 0.25, True), ("timer", 0.5), ("timed", 0.5, False),
                     ("sleeper", 0.5)]


def test_a_failing_wait_then_callback_fails_the_participants():
    clock = VirtualClock()
    with clock.participant():
        clock.wait_then(None, 0.1, lambda _: 1 / 0)
        with pytest.raises(TaskFailed, match="wait callback failed"):
            clock.sleep(1.0)
    with pytest.raises(TaskFailed):
        clock.check()


def _periodic_timeline(as_callbacks: bool) -> list[tuple[str, float]]:
    """A periodic loop beside a participant that wakes at odd moments and stops it."""
    clock, seen = VirtualClock(), []
    stop = clock.new_event()

    def body() -> None:
        seen.append(("tick", clock.now()))

    def loop() -> None:
        while not clock.wait(stop, 0.02):
            body()

    with clock.participant():
        task = (spawn_periodic(clock, stop, 0.02, body, "periodic") if as_callbacks
                else clock.spawn(loop, "periodic"))
        for wake in (0.013, 0.04, 0.0575, 0.11):  # 0.04 coincides with a tick
            clock.sleep_until(wake)
            seen.append(("main", clock.now()))
        stop.set()
        assert clock.wait(task.done_event, 1.0)
        seen.append(("stopped", clock.now()))
    assert task.done and task.error is None
    return seen


def test_a_periodic_task_as_clock_callbacks_keeps_the_threads_timeline():
    threaded = _periodic_timeline(as_callbacks=False)
    assert [t for k, t in threaded if k == "tick"] == pytest.approx([0.02, 0.04, 0.06, 0.08, 0.1])
    assert _periodic_timeline(as_callbacks=True) == threaded


def test_a_periodic_tasks_failure_is_its_error_and_ends_it():
    clock, calls = VirtualClock(), []

    def body() -> None:
        calls.append(clock.now())
        if len(calls) == 2:
            raise ValueError("second push failed")

    with clock.participant():
        task = spawn_periodic(clock, clock.new_event(), 0.5, body, "failing")
        clock.sleep(3.0)
    assert calls == [0.5, 1.0] and task.done
    assert isinstance(task.error, ValueError)
    with pytest.raises(TaskFailed, match="second push failed"):
        task.join(0.0)


def _loop_timeline(as_callbacks: bool) -> list[tuple[str, float, bool]]:
    """A loop that waits a different time each round (and once, no time) beside a
    participant that wakes at odd moments and stops it; the loop runs once more, stopped."""
    clock, seen = VirtualClock(), []
    stop = clock.new_event()
    delays = iter([0.03, 0.0, 0.017, 0.05, 0.021, 0.1, 0.1])

    def first() -> float:
        seen.append(("first", clock.now(), False))
        return next(delays)

    def step(stopped: bool) -> float | None:
        seen.append(("step", clock.now(), stopped))
        return None if stopped else next(delays)

    def loop() -> None:
        delay = first()
        while delay is not None:
            delay = step(clock.wait(stop, delay))

    with clock.participant():
        task = (spawn_loop(clock, stop, first, step, "loop") if as_callbacks
                else clock.spawn(loop, "loop"))
        for wake in (0.013, 0.03, 0.0575, 0.13):  # 0.03 coincides with a round
            clock.sleep_until(wake)
            seen.append(("main", clock.now(), False))
        stop.set()
        assert clock.wait(task.done_event, 1.0)
        seen.append(("stopped", clock.now(), False))
    assert task.done and task.error is None
    return seen


def test_a_loop_as_clock_callbacks_keeps_the_threads_timeline():
    threaded = _loop_timeline(as_callbacks=False)
    assert [k for k, _, stopped in threaded if stopped] == ["step"]
    assert _loop_timeline(as_callbacks=True) == threaded


def test_a_loops_failure_is_its_error_and_ends_it():
    clock, calls = VirtualClock(), []

    def step(stopped: bool) -> float:
        calls.append(clock.now())
        if len(calls) == 3:
            raise ValueError("third round failed")
        return 0.25

    with clock.participant():
        task = spawn_loop(clock, clock.new_event(), lambda: 0.25, step, "failing")
        clock.sleep(3.0)
    assert calls == [0.25, 0.5, 0.75] and task.done
    with pytest.raises(TaskFailed, match="third round failed"):
        task.join(0.0)


def test_a_periodic_task_on_the_wall_clock_is_a_thread_that_stops():
    clock, calls = WallClock(), threading.Event()
    stop = clock.new_event()
    task = spawn_periodic(clock, stop, 0.001, calls.set, "wall")
    assert calls.wait(5.0)
    stop.set()
    assert task.join(5.0) is None
