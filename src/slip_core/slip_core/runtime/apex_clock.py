"""When the simulator publishes an apex: on the clock, not on the executor, and what delayed it when late.

The simulator knows each apex's time exactly (the step map gives it), so the last stretch before it
is waited on the clock (:class:`ApexClock`), outside the executor: no timer dispatch, no other
callback in the way. Its other callbacks (markers, diagnostics) do not start in the ``guard`` before
an apex. :class:`CallbackLog` keeps what ran on the executor and when, so a late apex names the
callback it waited behind (the simulator's apex, and the controller's apex callback after the apex
was published), or says its thread was off the CPU (the hypervisor's steal shows there: a thread's CPU
time leaves it out). The node passes times in, so both are tested with a fake clock.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from .latency import LatencyHistogram

#: The name of a late apex's cause when no callback overlapped it: the wait itself (the OS, the GIL).
NO_CALLBACK = "none (the wait itself)"
#: The name of a late apex's cause when its thread was off the CPU for most of the lateness while it waited on the
#: clock: the hypervisor took the core (steal), another thread had it, or the thread waited for the GIL.
OFF_CPU = "off the CPU (steal, preemption, the GIL)"
#: The share of an apex's lateness spent off the CPU that makes it OFF_CPU's.
OFF_CPU_SHARE = 0.5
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
        """Return the executor's wait timeout (s), cut so that the wait ends when the clock wait starts."""
        return max(0.0, min(timeout, self.due - self.spin - now))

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
    _recent: deque = field(default_factory=deque, init=False)
    causes: dict[str, LatencyHistogram] = field(default_factory=dict, init=False)  # cause -> lateness (s)
    busy: dict[str, LatencyHistogram] = field(default_factory=dict, init=False)  # callback -> its durations (s)
    deferred: dict[str, int] = field(default_factory=dict, init=False)  # callback -> ticks skipped near an apex
    off_cpu: dict[str, LatencyHistogram] = field(default_factory=dict, init=False)  # callback -> s not on a CPU

    def ran(self, name: str, start: float, end: float, cpu: float = math.nan) -> None:
        """Record one callback's run (s on the node clock) and, given its thread's CPU time ``cpu`` (s), how long
        it was off the CPU."""
        self._recent.append((name, start, end))
        if len(self._recent) > self.window:
            self._recent.popleft()
        _histogram(self.busy, name).add(end - start)
        if math.isfinite(cpu):
            _histogram(self.off_cpu, name).add(max(0.0, end - start - cpu))

    def timed(self, name: str, fn: Callable, clock: Callable[[], float]) -> Callable:
        """Return fn wrapped so that each run is recorded under ``name``, timed by ``clock`` (s) and ``cpu_clock``."""
        def run(*args):
            t0, c0 = clock(), self.cpu_clock()
            try:
                return fn(*args)
            finally:
                self.ran(name, t0, clock(), self.cpu_clock() - c0)
        return run

    def attribute(self, due: float, happened: float, off_cpu: float = 0.0) -> str:
        """Return (and count) what a late event waited behind: OFF_CPU when its thread was off the CPU (``off_cpu``
        s, while it waited on the clock) for most of the lateness, else the callback that overlapped [due, happened]
        most, else NO_CALLBACK (the executor's wait returned late)."""
        late = happened - due
        if late <= self.late_threshold:
            return ""
        if off_cpu >= OFF_CPU_SHARE * late:
            _histogram(self.causes, OFF_CPU).add(late)
            return OFF_CPU
        best, overlap = NO_CALLBACK, 0.0
        for name, start, end in self._recent:
            o = min(end, happened) - max(start, due)
            if o > overlap:
                best, overlap = name, o
        _histogram(self.causes, best).add(late)
        return best

    def expected(self, name: str) -> float:
        """Return how long a callback tends to take (s): its p99 so far, 0 before its first run."""
        h = self.busy.get(name)
        return h.percentile(99) if h is not None and h.count else 0.0

    def summary(self) -> dict:
        """Return {'late_apex_causes': {cause: {n, p99, max ms}}, 'callbacks_ms': {name: {p50, p99, p99.9, max, n}},
        'callbacks_off_cpu_ms': the same of each callback's time off the CPU, 'deferred_ticks': {name: count}}."""
        return {"late_apex_causes": {k: v.summary_ms() for k, v in sorted(self.causes.items())},
                "callbacks_ms": {k: v.summary_ms() for k, v in sorted(self.busy.items())},
                "callbacks_off_cpu_ms": {k: v.summary_ms() for k, v in sorted(self.off_cpu.items())},
                "deferred_ticks": dict(sorted(self.deferred.items()))}


def _histogram(hists: dict[str, LatencyHistogram], name: str) -> LatencyHistogram:
    """Return hists[name], made on first use (not ``setdefault``: a new HdrHistogram costs ~0.3 ms)."""
    h = hists.get(name)
    if h is None:
        h = hists[name] = LatencyHistogram()
    return h
