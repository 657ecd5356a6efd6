"""When the simulator publishes an apex: on the clock, not on the executor, and what delayed it when late.

The simulator knows each apex's time exactly (the step map gives it), so the last stretch before it
is waited on the clock (:class:`ApexClock`), outside the executor: no timer dispatch, no other
callback in the way. Its other callbacks (markers, diagnostics) do not start in the ``guard`` before
an apex. :class:`CallbackLog` keeps what ran on the executor and when, so a late apex names the
callback it waited behind (the simulator's apex, and the controller's apex callback after the apex
was published), or says where its thread's time went instead (:mod:`.thread_clock`): queued behind another
thread of this machine, off the CPU and not queued while it spun (the hypervisor's steal: a thread's CPU
time leaves it out), or inside the executor's own work. The node passes times in, so both are tested with
fake clocks.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from .latency import LatencyHistogram
from .thread_clock import ThreadMark, WaitSplit, run_queue_time

#: The name of a late apex's cause when nothing else explains it: the executor's wait returned late (its thread
#: slept past the timeout: the OS's or the hypervisor's wake-up), or, while the thread polled on a CPU, the message
#: itself came late (the transport).
NO_CALLBACK = "none (the wait itself)"
#: A late apex whose thread sat runnable on a run queue for most of the lateness: another thread of this machine
#: had the core (a node's own, the recorder, any process).
PREEMPTED = "preempted (another thread had the core)"
#: A late apex whose thread, spinning on the clock, was off the CPU and not queued for most of the lateness: the
#: hypervisor took the core (steal), an interrupt did, or the thread waited for the GIL.
STOLEN = "off the CPU, not queued (steal, interrupts, the GIL)"
#: A late apex whose thread was off the CPU for most of the lateness where the run queue is not kept (no split).
OFF_CPU = "off the CPU (steal, preemption, the GIL)"
#: A late apex whose executor wait returned late while its thread was on a CPU outside any timed callback: the
#: executor's own work (rclpy's wait set and dispatch).
EXECUTOR = "the executor's own work (rclpy)"
#: The share of an apex's lateness that makes it one cause's.
CAUSE_SHARE = 0.5
#: How much earlier than the clock wait (s) deferrable callbacks stop starting: the guard's margin over the lead.
GUARD_MARGIN = 0.003
#: The default clock wait before an apex (s): the simulator's ``apex_lead``.
APEX_LEAD = 0.002


@dataclass
class ApexClock:
    """The next apex's due time (node clock, s) and the windows around it."""

    spin: float = APEX_LEAD  # s before the apex: leave the executor and wait on the clock
    guard: float = APEX_LEAD + GUARD_MARGIN  # s before the apex: other callbacks do not start
    due: float = field(default=math.inf, init=False)

    @classmethod
    def leading(cls, lead: float) -> ApexClock:
        """Return a clock that waits the last ``lead`` s before an apex on the clock, its guard GUARD_MARGIN earlier."""
        return cls(spin=lead, guard=lead + GUARD_MARGIN)

    def arm(self, due: float) -> None:
        """Publish the next apex at ``due`` (node clock, s)."""
        self.due = due

    def clear(self) -> None:
        """No apex is due (the run is over, or not started)."""
        self.due = math.inf

    def spin_now(self, now: float) -> bool:
        """Return True when the apex is close enough to wait for it on the clock."""
        return self.due - now <= self.spin

    def cap(self, now: float, timeout: float) -> float:
        """Return the executor's wait timeout (s), cut so that the wait ends when the guard starts (the apex's
        critical section: the node boosts its thread there) and, inside the guard, when the clock wait starts."""
        edge = self.due - self.guard if now < self.due - self.guard else self.due - self.spin
        return max(0.0, min(timeout, edge - now))

    def guarding(self, now: float) -> bool:
        """Return True inside the guard before a due apex: the apex's critical section (nothing deferrable starts)."""
        return now >= self.due - self.guard  # (as cap compares: the two agree at the guard's edge)

    def quiet(self, now: float, expected: float = 0.0, overdue: float = math.inf) -> bool:
        """Return True when a deferrable callback that takes ``expected`` s would still run at the apex's guard
        (or the apex is due and at most ``overdue`` s late: a node that only expects apexes stops waiting)."""
        return -overdue <= self.due - now <= self.guard + expected

    def deferring(self, name: str, fn: Callable[[], object], log: CallbackLog, clock: Callable[[], float],
                  overdue: float = math.inf, hold: Callable[[float], bool] | None = None) -> Callable[[], None]:
        """Return fn timed into ``log`` under ``name``, and skipped (counted as deferred there) while it would
        still run at an apex's guard (its own p99 in ``log`` counts), or while ``hold(now)`` is True at the
        ``clock()`` reading it is given (the simulator: a command is awaited)."""
        timed = log.timed(name, fn, clock)

        def run() -> None:
            now = clock()
            if (hold is not None and hold(now)) or self.quiet(now, log.expected(name), overdue):
                log.deferred[name] = log.deferred.get(name, 0) + 1
            else:
                timed()
        return run


@dataclass
class CallbackLog:
    """The last callbacks a node ran (name, start, end on the node clock), what each late event waited behind, and
    how long each callback's thread was off the CPU while it ran (its wall time less its thread's CPU time)."""

    window: int = 64
    late_threshold: float = 0.0005  # s: an event later than this is attributed
    cpu_clock: Callable[[], float] = time.thread_time  # s: the calling thread's CPU time (steal is not in it)
    queue_clock: Callable[[], float] = run_queue_time  # s: the calling thread's time runnable, waiting for a CPU
    _recent: deque = field(default_factory=deque, init=False)
    causes: dict[str, LatencyHistogram] = field(default_factory=dict, init=False)  # cause -> lateness (s)
    busy: dict[str, LatencyHistogram] = field(default_factory=dict, init=False)  # callback -> its durations (s)
    deferred: dict[str, int] = field(default_factory=dict, init=False)  # callback -> ticks skipped near an apex
    off_cpu: dict[str, LatencyHistogram] = field(default_factory=dict, init=False)  # callback -> s not on a CPU
    preempted: dict[str, LatencyHistogram] = field(default_factory=dict, init=False)  # callback -> s queued
    in_callbacks: float = field(default=0.0, init=False)  # s of CPU time inside the callbacks timed so far

    def mark(self, wall: float) -> ThreadMark:
        """Return the calling thread's clocks now (``wall``: the node clock's reading, s, taken just before)."""
        return ThreadMark(wall, self.cpu_clock(), self.queue_clock(), self.in_callbacks)

    def ran(self, name: str, start: float, end: float, cpu: float = math.nan, queued: float = math.nan) -> None:
        """Record one callback's run (s on the node clock) and, given its thread's CPU time ``cpu`` and run-queue
        time ``queued`` over it (s), how long it was off the CPU and how much of that another thread had its core."""
        self._recent.append((name, start, end))
        if len(self._recent) > self.window:
            self._recent.popleft()
        _histogram(self.busy, name).add(end - start)
        if math.isfinite(cpu):
            self.in_callbacks += cpu
            _histogram(self.off_cpu, name).add(max(0.0, end - start - cpu))
        if math.isfinite(queued):
            _histogram(self.preempted, name).add(max(0.0, queued))

    def timed(self, name: str, fn: Callable, clock: Callable[[], float]) -> Callable:
        """Return fn wrapped so that each run is recorded under ``name``, timed by ``clock`` (s), ``cpu_clock`` and
        ``queue_clock``."""
        def run(*args):
            start = self.mark(clock())
            try:
                return fn(*args)
            finally:
                self.finish(name, start, clock)
        return run

    def finish(self, name: str, start: ThreadMark, clock: Callable[[], float]) -> None:
        """Record a callback that began at ``start`` (its thread's clocks then) and ends now on ``clock`` (s)."""
        queued = self.queue_clock()  # read in reverse: the CPU and run-queue spans lie inside the wall span
        cpu = self.cpu_clock()
        self.ran(name, start.wall, clock(), cpu - start.cpu, queued - start.queued)

    def attribute(self, due: float, happened: float, wait: WaitSplit | None = None, *, spun: bool = True) -> str:
        """Return (and count) what a late event waited behind, from where its thread's time went over the ``wait``
        that crossed ``due`` (``spun``: the thread never slept in it, a clock wait or polls): PREEMPTED when it sat
        queued for most of the lateness; in a wait that spun, STOLEN when it was off the CPU and not queued for
        most of it (OFF_CPU where the run queue is not kept); else the callback that overlapped [due, happened]
        most; else, after a wait that may have slept, EXECUTOR when its thread was on a CPU outside the callbacks
        for most of it; else NO_CALLBACK."""
        late = happened - due
        if late <= self.late_threshold:
            return ""
        cause = self._cause(due, happened, wait, spun, CAUSE_SHARE * late)
        _histogram(self.causes, cause).add(late)
        return cause

    def _cause(self, due: float, happened: float, wait: WaitSplit | None, spun: bool, share: float) -> str:
        """Return the cause ``attribute`` names (``share``: the part of the lateness, s, that makes a cause)."""
        if wait is not None and wait.preempted >= share:
            return PREEMPTED
        if wait is not None and spun:
            rest = wait.not_queued
            if math.isfinite(rest) and rest >= share:
                return STOLEN
            if not math.isfinite(rest) and wait.off_cpu >= share:
                return OFF_CPU
        best, overlap = NO_CALLBACK, 0.0
        for name, start, end in self._recent:
            o = min(end, happened) - max(start, due)
            if o > overlap:
                best, overlap = name, o
        if best == NO_CALLBACK and wait is not None and not spun and wait.cpu - wait.in_callbacks >= share:
            return EXECUTOR
        return best

    def expected(self, name: str) -> float:
        """Return how long a callback tends to take (s): its p99 so far, 0 before its first run."""
        h = self.busy.get(name)
        return h.percentile(99) if h is not None and h.count else 0.0

    def summary(self) -> dict:
        """Return {'late_apex_causes': {cause: {n, p99, max ms}}, 'callbacks_ms': {name: {p50, p99, p99.9, max, n}},
        'callbacks_off_cpu_ms': the same of each callback's time off the CPU, 'callbacks_preempted_ms': of its time
        queued behind another thread, 'deferred_ticks': {name: count}}."""
        return {"late_apex_causes": {k: v.summary_ms() for k, v in sorted(self.causes.items())},
                "callbacks_ms": {k: v.summary_ms() for k, v in sorted(self.busy.items())},
                "callbacks_off_cpu_ms": {k: v.summary_ms() for k, v in sorted(self.off_cpu.items())},
                "callbacks_preempted_ms": {k: v.summary_ms() for k, v in sorted(self.preempted.items())},
                "deferred_ticks": dict(sorted(self.deferred.items()))}


@dataclass
class ExecutorWait:
    """The executor wait a node's main loop is in: its thread's clocks when the wait began, and whether it spins
    (a poll, timeout 0, never sleeps) or may sleep. Polls in a row are one wait; any other entry starts a new one."""

    log: CallbackLog
    began: ThreadMark | None = field(default=None, init=False)
    spun: bool = field(default=False, init=False)

    def entering(self, wall: float, timeout: float) -> None:
        """Note that the loop enters an executor wait of ``timeout`` s at ``wall`` (node clock, s)."""
        polling = timeout <= 0.0
        if self.began is None or not (polling and self.spun):
            self.began, self.spun = self.log.mark(wall), polling

    def take(self) -> tuple[ThreadMark, bool] | None:
        """Return (the clocks when the current wait began, whether it spun) and forget it; None if none is under way."""
        out = (self.began, self.spun) if self.began is not None else None
        self.began = None
        return out


def _histogram(hists: dict[str, LatencyHistogram], name: str) -> LatencyHistogram:
    """Return hists[name], made on first use (not ``setdefault``: a new HdrHistogram costs ~0.3 ms)."""
    h = hists.get(name)
    if h is None:
        h = hists[name] = LatencyHistogram()
    return h
