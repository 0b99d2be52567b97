"""Session clocks: one time base for EEG samples, events and protocol waits.

Protocol and simulator code never calls ``time.time``/``time.sleep``; it asks a
:class:`Clock`. :class:`WallClock` runs in real time on LSL's ``local_clock`` (the
clock LSL timestamps EEG samples with), so markers and EEG share one time base.
:class:`VirtualClock` runs simulations as fast as the CPU allows: time only advances
when every participant is waiting, and participants run one at a time in a fixed
order, so the same seed gives the same session every run.
"""

from __future__ import annotations

import heapq
import itertools
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol

from errloop.core.runtime.errors import ErrloopError
from errloop.core.runtime.thread_state import cpu_time, where

__all__ = [
    "Clock",
    "ClockEvent",
    "DeadlockError",
    "Task",
    "TaskFailed",
    "VirtualClock",
    "WallClock",
    "lsl_local_clock",
    "spawn_loop",
    "spawn_periodic",
]


class DeadlockError(ErrloopError, RuntimeError):
    """Every participant of a virtual clock waits for an event that nobody can set, or the
    one holding the baton is blocked outside the clock."""


#: Real seconds the baton's holder may stay blocked outside a virtual clock before the
#: clock gives up (see :class:`VirtualClock`).
STALL_S = 30.0


class TaskFailed(ErrloopError, RuntimeError):
    """A background task raised; the original exception is the ``__cause__``."""


class ClockEvent(Protocol):
    """A flag a participant can wait on with :meth:`Clock.wait`."""

    def set(self) -> None: ...

    def clear(self) -> None: ...

    def is_set(self) -> bool: ...


def lsl_local_clock() -> Callable[[], float]:
    """Return LSL's ``local_clock`` (the EEG time base); monotonic time if pylsl is absent.

    liblsl's local_clock is the steady clock in seconds, the same base as ``time.monotonic``
    on Linux, so the fallback keeps timestamps comparable.
    """
    try:
        import pylsl
    except ImportError:  # pragma: no cover - pylsl is a hard dependency
        return time.monotonic
    return pylsl.local_clock


class Task:
    """Handle on a background participant; :meth:`join` re-raises what it raised."""

    def __init__(self, name: str, done_event: ClockEvent) -> None:
        self.name = name
        self.done_event = done_event  # set on the task's clock when it finishes
        self._done = threading.Event()
        self._error: BaseException | None = None
        self._result: Any = None

    def _finish(self, result: Any = None, error: BaseException | None = None) -> None:
        self._result, self._error = result, error
        self.done_event.set()
        self._done.set()

    def _outcome(self) -> Any:
        if self._error is not None:
            raise TaskFailed(f"task {self.name!r} failed: {self._error!r}") from self._error
        return self._result

    @property
    def done(self) -> bool:
        return self._done.is_set()

    @property
    def error(self) -> BaseException | None:
        return self._error

    def join(self, timeout: float) -> Any:
        """Wait in real time, from outside the clock; re-raise as :class:`TaskFailed`.

        Participants of a virtual clock use :meth:`Clock.join` instead.
        """
        if not self._done.wait(timeout):
            raise TimeoutError(f"task {self.name!r} did not finish within {timeout} s")
        return self._outcome()


class Clock(ABC):
    """What protocol, devices and simulators use for time."""

    #: True when time follows the wall clock (hardware sessions).
    realtime: bool

    @abstractmethod
    def now(self) -> float:
        """Current session time in seconds."""

    @abstractmethod
    def sleep_until(self, t: float) -> None:
        """Block the calling participant until session time ``t``."""

    def sleep(self, duration: float) -> None:
        """Block the calling participant for ``duration`` seconds of session time."""
        if duration < 0:
            raise ValueError(f"sleep duration must be >= 0, got {duration}")
        self.sleep_until(self.now() + duration)

    @abstractmethod
    def new_event(self) -> ClockEvent:
        """An event usable with :meth:`wait` on this clock."""

    @abstractmethod
    def wait(self, event: ClockEvent, timeout: float) -> bool:
        """Wait until ``event`` is set or ``timeout`` seconds pass; True if it was set."""

    @abstractmethod
    def call_at(self, t: float, callback: Callable[[], None]) -> None:
        """Run ``callback`` (short, non-blocking) at session time ``t``."""

    def call_later(self, delay: float, callback: Callable[[], None]) -> None:
        self.call_at(self.now() + delay, callback)

    @abstractmethod
    def spawn(self, target: Callable[[], Any], name: str) -> Task:
        """Run ``target`` as a background participant of this clock."""

    def join(self, task: Task, timeout: float) -> Any:
        """Wait (in session time) for ``task``; re-raise its failure as :class:`TaskFailed`."""
        if not self.wait(task.done_event, timeout):
            raise TimeoutError(f"task {task.name!r} did not finish within {timeout} s")
        task._done.wait(1.0)  # the thread records its outcome right after setting the event
        return task._outcome()

    @abstractmethod
    def participant(self) -> Any:
        """Context manager that makes the calling thread a participant."""

    def check(self) -> None:
        """Raise the first failure of a timer callback, if any."""


# --------------------------------------------------------------------------- wall clock


class WallClock(Clock):
    """Real time on LSL's ``local_clock``; waits are real waits."""

    realtime = True

    def __init__(self, time_source: Callable[[], float] | None = None) -> None:
        self._time = time_source or lsl_local_clock()
        self._timers: list[tuple[float, int, Callable[[], None]]] = []
        self._timer_cond = threading.Condition()
        self._timer_thread: threading.Thread | None = None
        self._timer_error: BaseException | None = None
        self._seq = itertools.count()

    def now(self) -> float:
        return self._time()

    def sleep_until(self, t: float) -> None:
        self.check()
        stop = threading.Event()
        while (remaining := t - self.now()) > 0:
            stop.wait(remaining)

    def new_event(self) -> ClockEvent:
        return threading.Event()

    def wait(self, event: ClockEvent, timeout: float) -> bool:
        self.check()
        if not isinstance(event, threading.Event):
            raise TypeError("WallClock.wait needs an event made by WallClock.new_event()")
        return event.wait(timeout)

    def call_at(self, t: float, callback: Callable[[], None]) -> None:
        self.check()
        with self._timer_cond:
            heapq.heappush(self._timers, (t, next(self._seq), callback))
            if self._timer_thread is None:
                self._timer_thread = threading.Thread(
                    target=self._run_timers, name="errloop-wallclock-timers", daemon=True
                )
                self._timer_thread.start()
            self._timer_cond.notify()

    def _run_timers(self) -> None:
        while True:
            with self._timer_cond:
                while True:
                    if self._timers:
                        delay = self._timers[0][0] - self.now()
                        if delay <= 0:
                            _, _, callback = heapq.heappop(self._timers)
                            break
                        self._timer_cond.wait(delay)
                    else:
                        self._timer_cond.wait(1.0)
            try:
                callback()
            except BaseException as exc:  # surfaced by check()
                self._timer_error = self._timer_error or exc

    def check(self) -> None:
        if self._timer_error is not None:
            raise TaskFailed(f"a clock timer callback failed: {self._timer_error!r}") from (
                self._timer_error
            )

    def spawn(self, target: Callable[[], Any], name: str) -> Task:
        task = Task(name, threading.Event())

        def run() -> None:
            try:
                task._finish(result=target())
            except BaseException as exc:
                task._finish(error=exc)

        threading.Thread(target=run, name=name, daemon=True).start()
        return task

    @contextmanager
    def participant(self) -> Iterator[None]:
        yield


# ------------------------------------------------------------------------ virtual clock


class _VirtualEvent:
    """Event whose ``set`` is seen by the virtual scheduler."""

    def __init__(self, clock: VirtualClock) -> None:
        self._clock = clock
        self._flag = False
        #: the participants waiting on it, by order: a ``set`` makes them runnable
        self._waiting: dict[int, _Participant] = {}

    def set(self) -> None:
        with self._clock._lock:
            if self._flag:
                return  # its waiters were made runnable when it was set
            self._flag = True
            for p in self._waiting.values():
                self._clock._woke(p)

    def clear(self) -> None:
        with self._clock._lock:
            self._flag = False

    def is_set(self) -> bool:
        return self._flag


@dataclass
class _Participant:
    name: str
    order: int
    wake: threading.Condition  # notified when it gets the baton, is aborted or made a watcher
    deadline: float | None = None  # None: not waiting on time
    event: _VirtualEvent | None = None
    waiting: bool = False
    ticket: int = 0  # order in which it started waiting (ties)
    woken_by_event: bool = False
    aborted: BaseException | None = field(default=None, repr=False)
    #: a participant without a thread (:meth:`VirtualClock.wait_then`): run when woken
    callback: Callable[[bool], None] | None = field(default=None, repr=False)
    thread: int | None = None  # ident of its thread, once it runs


class VirtualClock(Clock):
    """Discrete-event time: advances only when every participant waits.

    Exactly one participant runs at a time (it holds the baton). When it waits, the
    scheduler hands the baton to the participant whose event is set (first to wait
    first), else runs due timers and advances time to the earliest deadline. If nobody
    can ever wake up, every participant gets a :class:`DeadlockError`.

    The scheduler runs on the thread that gives the baton up, timers included, and wakes
    only the thread that receives it (each participant waits on a condition of its own):
    a participant whose own deadline comes first keeps running without a thread switch,
    and the others sleep through it.

    A participant that blocks outside the clock while it holds the baton (an OS lock held
    by a participant that waits on the clock, a queue, a socket) stops time for good. The
    waiting participants watch for that: when the holder has spent no CPU time and handed
    nothing over for ``stall_s`` real seconds, every waiting participant gets a
    :class:`DeadlockError` that names the holder and where it is blocked, so a session ends
    with that error instead of hanging (POSIX thread CPU clocks; ``stall_s=None`` turns the
    watch off). A holder that computes, however long, is never taken for blocked.
    """

    realtime = False

    def __init__(self, start: float = 0.0, stall_s: float | None = STALL_S) -> None:
        self._now = float(start)
        self._stall_s = stall_s
        self._handovers = 0
        #: the participants that keep the stall watch: the two earliest with a thread still
        #: on the clock (two, as the holder may be one; every participant waking to look,
        #: not two a second, slowed sessions by ~10 %)
        self._watchers: frozenset[int] = frozenset()  # their orders
        #: (holder's order, hand-overs, its CPU time) when first seen so, and when
        self._blocked: tuple[tuple[int, int, float], float] | None = None
        self._lock = threading.RLock()  # re-entrant: timer callbacks set events
        self._participants: dict[int, _Participant] = {}  # by thread ident
        self._pending: dict[str, _Participant] = {}  # spawned, thread not yet started
        self._waiters: dict[int, _Participant] = {}  # waits of wait_then, by order
        self._active: _Participant | None = None
        self._timers: list[tuple[float, int, Callable[[], None]]] = []
        #: the waits, filed by deadline and (once their event is set) by ticket; an entry
        #: whose wait has ended since is dropped when it comes to the top
        self._due: list[tuple[float, int, int, int, _Participant]] = []
        self._woken: list[tuple[int, int, int, _Participant]] = []
        self._entry = itertools.count()  # ties of equal keys (a reclaimed wait's ticket -1)
        self._seq = itertools.count()
        self._order = itertools.count()
        self._timer_error: BaseException | None = None

    # -- public API -------------------------------------------------------------------

    def now(self) -> float:
        return self._now

    def new_event(self) -> ClockEvent:
        return _VirtualEvent(self)

    def sleep_until(self, t: float) -> None:
        self._block(deadline=max(t, self._now), event=None)

    def wait(self, event: ClockEvent, timeout: float) -> bool:
        if not isinstance(event, _VirtualEvent) or event._clock is not self:
            raise TypeError("VirtualClock.wait needs an event made by this clock's new_event()")
        if timeout < 0:
            raise ValueError(f"timeout must be >= 0, got {timeout}")
        if event.is_set():
            return True
        # An infinite timeout waits on the event alone; if nobody can set it, that is a deadlock.
        deadline = self._now + timeout if math.isfinite(timeout) else None
        return self._block(deadline=deadline, event=event)

    def call_at(self, t: float, callback: Callable[[], None]) -> None:
        with self._lock:
            heapq.heappush(self._timers, (max(t, self._now), next(self._seq), callback))

    def wait_then(self, event: ClockEvent | None, timeout: float,
                  callback: Callable[[bool], None]) -> None:
        """Wait as a participant without a thread: ``callback(woken_by_event)`` (short,
        non-blocking) runs when ``event`` is set or ``timeout`` passes, at the moment and in
        the order a participant's :meth:`wait` (or :meth:`sleep`, ``event`` None) begun
        now would return. A task's loop written as such callbacks keeps the task's
        timeline exactly and wakes no thread; ``timeout`` 0 with no event: runnable now,
        as a task just spawned."""
        if event is not None and (not isinstance(event, _VirtualEvent) or event._clock is not self):
            raise TypeError("wait_then needs an event made by this clock's new_event()")
        if timeout < 0:
            raise ValueError(f"timeout must be >= 0, got {timeout}")
        with self._lock:
            p = _Participant(name="wait_then", order=next(self._order), wake=None,  # type: ignore[arg-type]
                             callback=callback)
            p.waiting, p.event, p.ticket = True, event, next(self._seq)
            p.deadline = self._now + timeout if math.isfinite(timeout) else None
            self._waiters[p.order] = p
            self._started_waiting(p)

    def check(self) -> None:
        if self._timer_error is not None:
            raise TaskFailed(f"a clock timer callback failed: {self._timer_error!r}") from (
                self._timer_error
            )

    def spawn(self, target: Callable[[], Any], name: str) -> Task:
        task = Task(name, self.new_event())
        with self._lock:
            p = self._new_participant(name)
            self._enqueue_runnable(p)
            self._pending[name + f"#{p.order}"] = p
        key = name + f"#{p.order}"

        def run() -> None:
            with self._lock:
                p = self._pending.pop(key)
                p.thread = threading.get_ident()
                self._participants[p.thread] = p
                self._elect_watchers()
            try:
                with self._lock:
                    if self._active is None:
                        self._schedule()
                    self._await_baton(p)
                task._finish(result=target())
            except BaseException as exc:
                task._finish(error=exc)
            finally:
                self._leave()

        threading.Thread(target=run, name=name, daemon=True).start()
        return task

    @contextmanager
    def participant(self, name: str = "main") -> Iterator[None]:
        ident = threading.get_ident()
        with self._lock:
            if ident in self._participants:
                raise RuntimeError("this thread is already a participant of the clock")
            p = self._new_participant(name)
            p.thread = ident
            self._participants[ident] = p
            self._elect_watchers()
            self._enqueue_runnable(p)
            if self._active is None:
                self._schedule()
        try:
            with self._lock:
                self._await_baton(p)
            yield
        finally:
            self._leave()

    # -- scheduling -------------------------------------------------------------------

    def _new_participant(self, name: str) -> _Participant:
        return _Participant(name=name, order=next(self._order),
                            wake=threading.Condition(self._lock))

    def _me(self) -> _Participant:
        p = self._participants.get(threading.get_ident())
        if p is None:
            raise RuntimeError(
                "VirtualClock: this thread is not a participant; run it with clock.spawn() "
                "or inside `with clock.participant():`"
            )
        return p

    def _all(self) -> list[_Participant]:
        return [*self._participants.values(), *self._pending.values(), *self._waiters.values()]

    def _enqueue_runnable(self, p: _Participant) -> None:
        p.waiting, p.deadline, p.event, p.ticket = True, self._now, None, next(self._seq)
        self._started_waiting(p)

    def _started_waiting(self, p: _Participant) -> None:
        """File a participant that has begun a wait (its fields set): under its deadline,
        and with its event, woken at once if that is set already."""
        if p.deadline is not None:
            heapq.heappush(self._due, (p.deadline, p.ticket, p.order, next(self._entry), p))
        if p.event is not None:
            p.event._waiting[p.order] = p
            if p.event._flag:
                self._woke(p)

    def _woke(self, p: _Participant) -> None:
        """``p``'s event was set while it waits (lock held)."""
        heapq.heappush(self._woken, (p.ticket, p.order, next(self._entry), p))

    def _stopped_waiting(self, p: _Participant) -> None:
        p.waiting = False
        if p.event is not None:
            p.event._waiting.pop(p.order, None)

    def _first_woken(self) -> _Participant | None:
        """The participant woken by its event that waits longest (lowest ticket), if any;
        entries of waits that ended or were cleared are dropped here."""
        woken = self._woken
        while woken:
            ticket, _, _, p = woken[0]
            if p.waiting and p.ticket == ticket and p.event is not None and p.event._flag:
                return p
            heapq.heappop(woken)
        return None

    def _first_due(self) -> _Participant | None:
        """The waiting participant with the earliest deadline (then lowest ticket), if any."""
        due = self._due
        while due:
            deadline, ticket, _, _, p = due[0]
            if p.waiting and p.ticket == ticket and p.deadline == deadline:
                return p
            heapq.heappop(due)
        return None

    def _block(self, deadline: float | None, event: _VirtualEvent | None) -> bool:
        with self._lock:
            me = self._me()
            if self._active is not me:
                raise RuntimeError(f"participant {me.name!r} runs without holding the baton")
            me.waiting, me.deadline, me.event = True, deadline, event
            me.ticket, me.woken_by_event = next(self._seq), False
            self._started_waiting(me)
            self._active = None
            try:
                self._schedule()
            except BaseException:  # Ctrl-C while handing the baton on
                self._reclaim_baton(me)
                raise
            self._await_baton(me)
            return me.woken_by_event

    def _await_baton(self, me: _Participant) -> None:
        try:
            while self._active is not me and me.aborted is None:
                if self._stall_s is None or me.order not in self._watchers:
                    me.wake.wait()
                elif not me.wake.wait(min(1.0, self._stall_s / 4)):
                    self._watch_holder()
        except BaseException:  # Ctrl-C while waiting: take the baton back, then raise
            self._reclaim_baton(me)
            raise
        if me.aborted is not None:
            raise me.aborted

    def _reclaim_baton(self, me: _Participant) -> None:
        """Make ``me`` runnable now and wait for the baton (KeyboardInterrupt lands here).

        The interrupted participant then unwinds holding the baton, so its clean-up
        (``finally`` blocks that stop tasks and close devices) still runs on the clock.
        """
        if self._active is me or me.aborted is not None:
            return
        if me.waiting:
            self._stopped_waiting(me)
            me.waiting, me.deadline, me.event, me.ticket = True, self._now, None, -1
            self._started_waiting(me)
        if self._active is None:
            self._schedule()
        self._wake_all()  # in case the interrupt cut a hand-over short
        while self._active is not me and me.aborted is None:
            me.wake.wait()

    def _elect_watchers(self) -> None:
        """Re-elect the two watchers (lock held); a newly elected one that already waits
        without a timeout is woken, so it waits again with one."""
        elected = sorted(self._participants.values(), key=lambda p: p.order)[:2]
        before, self._watchers = self._watchers, frozenset(p.order for p in elected)
        for p in elected:
            if p.order not in before:
                p.wake.notify()

    def _leave(self) -> None:
        with self._lock:
            me = self._participants.pop(threading.get_ident(), None)
            if me is not None and me.order in self._watchers:
                self._elect_watchers()
            if me is not None and self._active is me:
                self._active = None
                self._schedule()

    def _schedule(self) -> None:
        """Hand the baton on (caller holds the lock and nobody holds the baton)."""
        while True:
            # the first woken by its event (lowest ticket), else the first due (lowest
            # deadline, then ticket), else the timers; kept in heaps, so a hand-over costs
            # the same however many participants wait
            nxt = self._first_woken()
            if nxt is not None:
                nxt.woken_by_event = True
                if nxt.callback is not None:
                    if not self._run_waiter(nxt):
                        return
                    continue
                self._hand_to(nxt)
                return
            first = self._first_due()
            if first is None and not any(p.waiting for p in self._all()):
                return
            if self._timers and (first is None or self._timers[0][0] <= first.deadline):
                t, _, callback = heapq.heappop(self._timers)
                self._now = max(self._now, t)
                try:
                    callback()
                except Exception as exc:  # a KeyboardInterrupt is the participant's
                    self._timer_error = self._timer_error or exc
                    self._abort_all(TaskFailed(f"a clock timer callback failed: {exc!r}"))
                    return
                continue
            if first is None:
                names = ", ".join(p.name for p in self._all() if p.waiting)
                self._abort_all(DeadlockError(f"virtual clock deadlock: {names} wait forever"))
                return
            self._now = max(self._now, first.deadline)  # type: ignore[arg-type]
            if first.callback is not None:
                if not self._run_waiter(first):
                    return
                continue
            self._hand_to(first)
            return

    def _run_waiter(self, p: _Participant) -> bool:
        """Run the callback of a wait_then() that woke; False if it failed (all aborted)."""
        del self._waiters[p.order]
        self._stopped_waiting(p)
        callback = p.callback
        assert callback is not None
        try:
            callback(p.woken_by_event)
        except Exception as exc:  # as a timer's
            self._timer_error = self._timer_error or exc
            self._abort_all(TaskFailed(f"a clock wait callback failed: {exc!r}"))
            return False
        return True

    def _hand_to(self, p: _Participant) -> None:
        self._stopped_waiting(p)
        p.deadline, p.event = None, None
        self._active = p
        self._handovers += 1
        p.wake.notify()

    def _watch_holder(self) -> None:
        """One look of the stall watch (a waiting participant's, lock held): has the baton's
        holder spent no CPU time, with no hand-over, since it was first seen so?"""
        holder = self._active
        spent = None if holder is None or holder.thread is None else cpu_time(holder.thread)
        if holder is None or spent is None:
            self._blocked = None
            return
        seen = (holder.order, self._handovers, spent)
        now = time.monotonic()
        if self._blocked is None or self._blocked[0] != seen:
            self._blocked = (seen, now)
            return
        if now - self._blocked[1] >= self._stall_s:
            self._abort_all(DeadlockError(
                f"virtual clock stalled: {holder.name!r} holds the baton but has been blocked "
                f"outside the clock for {now - self._blocked[1]:.0f} s, at "
                f"{where(holder.thread)}; in virtual time, wait with the clock's events and "
                f"locks, never an OS lock, queue or socket that a clock participant holds"))

    def _abort_all(self, error: BaseException) -> None:
        for p in self._all():
            if p.waiting:
                p.aborted = error
                self._stopped_waiting(p)
        self._waiters.clear()  # no thread to raise in: their waits end
        self._wake_all()

    def _wake_all(self) -> None:
        for p in self._all():
            if p.callback is None:
                p.wake.notify()


def spawn_periodic(clock: Clock, stop: ClockEvent, period: float, body: Callable[[], None],
                   name: str) -> Task:
    """``while not clock.wait(stop, period): body()`` as a task of ``clock``.

    On a :class:`VirtualClock` the loop runs as clock callbacks
    (:meth:`VirtualClock.wait_then`) instead of a thread: the same waits at the same
    moments, so the timeline is the task's, but no thread hand-off per period. ``body``
    must then not block (it runs where the clock schedules). The task ends when ``stop``
    is set; what ``body`` raises ends it too and is the task's error.
    """
    def step(stopped: bool) -> float | None:
        if stopped:
            return None
        body()
        return period

    return spawn_loop(clock, stop, lambda: period, step, name)


def spawn_loop(clock: Clock, stop: ClockEvent, first: Callable[[], float],
               step: Callable[[bool], float | None], name: str) -> Task:
    """``delay = first()``, then ``delay = step(clock.wait(stop, delay))`` until ``step``
    returns None, as a task of ``clock``: a loop whose every wait is for ``stop`` or a time.

    On a :class:`VirtualClock` it runs as clock callbacks, as :func:`spawn_periodic` does
    (``first`` and ``step`` must then not block); what they raise is the task's error.
    """
    if not isinstance(clock, VirtualClock):
        def loop() -> None:
            delay: float | None = first()
            while delay is not None:
                delay = step(clock.wait(stop, delay))
        return clock.spawn(loop, name)
    task = Task(name, clock.new_event())

    def run(call: Callable[[], float | None]) -> None:
        try:
            delay = call()
        except BaseException as exc:  # noqa: BLE001 - the task's error, as a thread's
            task._finish(error=exc)
            return
        if delay is None:
            task._finish()
        else:
            clock.wait_then(stop, delay, lambda stopped: run(lambda: step(stopped)))

    clock.wait_then(None, 0.0, lambda _: run(first))
    return task
