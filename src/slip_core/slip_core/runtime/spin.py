"""When a node should keep its core awake: busy-poll the executor around the events it expects.

A blocking executor sleeps in the kernel until DDS wakes it, and after an idle gap (the gait spaces
apexes ~0.3 s apart) that wake-up is what dominates the round trip on a VM.  ``BusyPoll`` keeps a
window: from ``lead`` s before an expected event until the event has come (or ``until``), the node
polls with a zero timeout; elsewhere it blocks.  The node passes times in, so it is tested with a
fake clock.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

SPIN_MODES = ("blocking", "busy_poll")


@dataclass
class BusyPoll:
    """A hot window on the node clock (s): poll inside it, block (at most ``idle`` s) outside."""

    lead: float = 0.002  # s before an expected event to start polling
    idle: float = 0.1  # s: the longest blocking wait (so shutdown and new windows are seen)
    hot_from: float = field(default=math.inf, init=False)
    hot_until: float = field(default=-math.inf, init=False)
    caught: int = field(default=0, init=False)  # events that came inside their window
    missed: int = field(default=0, init=False)  # events that came with no window open (before it, after it, none)
    polled: float = field(default=0.0, init=False)  # s spent inside windows, up to each event: a core kept awake

    def expect(self, at: float, until: float) -> None:
        """Poll from ``lead`` s before ``at`` until the event is cleared, or ``until`` at the latest."""
        self.hot_from, self.hot_until = at - self.lead, until

    def clear(self, now: float | None = None) -> None:
        """The expected event has come (at ``now``, s: counted as caught or missed by the window): block until the
        next window."""
        if now is not None:
            hot = self.hot_from <= now <= self.hot_until
            self.caught, self.missed = self.caught + hot, self.missed + (not hot)
            if now >= self.hot_from:
                self.polled += min(now, self.hot_until) - self.hot_from
        self.hot_from, self.hot_until = math.inf, -math.inf

    def summary(self) -> dict:
        """Return {events_in_poll_window: "caught/all", poll_ms_per_event: ms polled per event (None before any)}."""
        n = self.caught + self.missed
        return {"events_in_poll_window": f"{self.caught}/{n}",
                "poll_ms_per_event": round(1e3 * self.polled / n, 3) if n else None}

    def timeout(self, now: float) -> float:
        """Return the executor's wait timeout (s) for now: 0 inside the window, else up to its start."""
        if self.hot_from <= now <= self.hot_until:
            return 0.0
        if now < self.hot_from:
            return min(self.idle, self.hot_from - now)
        return self.idle


@dataclass
class PollBackoff:
    """How long to wait before the next look for something new (a recorder's topics on the graph), s.

    ``base`` s after a look that found something, then twice as long after each look that found nothing, up
    to ``longest`` s: a graph that has settled costs a wake-up a second, not twenty. The caller's timer takes
    ``interval`` as its period.
    """

    base: float = 0.05
    longest: float = 1.0
    interval: float = field(default=0.0, init=False)

    def __post_init__(self) -> None:
        if not 0 < self.base <= self.longest:
            raise ValueError(f"poll backoff: expected 0 < base ({self.base}) <= longest ({self.longest})")
        self.interval = self.base

    def looked(self, found: bool) -> float:
        """Record a look; return the wait before the next one (s): ``base`` if it found something, else backed off."""
        self.interval = self.base if found else min(self.longest, 2.0 * self.interval)
        return self.interval


@dataclass
class WarmKeeping:
    """When a controller solves the last apex again while it waits for the next (the answer is discarded).

    Keeps the solver's code and data in cache for the real apex. ``every_poll`` (keep_warm): at every
    poll of the hot window; else (warm_up): once, as the window opens. Each solve gets ``budget`` s, and
    none starts unless it is expected to end (``expected`` s, its p99 so far) before the apex is published
    (``until``, node clock): a real apex never waits behind a warming solve it could have been spared.
    """

    every_poll: bool = False
    budget: float = 0.002
    until: float = math.inf  # node clock (s): when the next apex is published; no warming solve runs then
    expected: float = 0.002  # s: how long a warming solve tends to take (its p99 so far; the budget before any)
    _hot: bool = field(default=False, init=False)

    def arm(self, apex_at: float, expected: float) -> None:
        """Expect the next apex at ``apex_at`` (node clock, s), and warming solves of about ``expected`` s."""
        self.until, self.expected = apex_at, expected

    def due(self, timeout: float, ready: bool, now: float = -math.inf) -> bool:
        """Return True when a warming solve should run at ``now`` (s), before an executor wait of ``timeout`` s
        (0: hot window).

        ``ready``: the controller can solve (configured for warming, active, an apex seen).
        """
        hot = timeout == 0.0
        go = ready and hot and (self.every_poll or not self._hot) and now + self.expected <= self.until
        self._hot = hot
        return go


#: An announced apex time (a StepOutcome's next_apex_time) is believed from this far in the past (s: delivery
#: delay, lockstep's "now") to this far ahead (s: a gait's step is well under it); a replayed or stale one is not.
ANNOUNCED_WINDOW = (-0.05, 5.0)


def announced_apex(at: float, now: float, window: tuple[float, float] = ANNOUNCED_WINDOW) -> float:
    """Return the announced next-apex time ``at`` (node clock, s) if it is plausible at ``now``, else NaN."""
    return at if math.isfinite(at) and window[0] <= at - now <= window[1] else math.nan


@dataclass
class PeriodEstimate:
    """The apex period, from consecutive apex stamps (s): an exponential average of plausible gaps."""

    alpha: float = 0.2
    max_gap: float = 2.0
    period: float = math.nan
    _last: float = field(default=math.nan, init=False)

    def add(self, stamp: float) -> float:
        """Record an apex stamp; return the period estimate (NaN until two plausible stamps)."""
        gap = stamp - self._last
        self._last = stamp
        if 0.0 < gap < self.max_gap:
            self.period = gap if math.isnan(self.period) else (1 - self.alpha) * self.period + self.alpha * gap
        return self.period


@dataclass
class DrainSchedule:
    """When a recorder that sleeps between batches next takes what DDS has queued for it (s, system clock).

    Once apexes come, mid-way between them: ``phase`` of the apex period after the last apex was received, so
    the batch's Python (~1 ms per executor wake-up here) never runs beside an apex's solve on a 2-core machine.
    Every ``period`` s before the first two apexes, and when they stop for ``stale`` periods. The reception
    stamps come from DDS, so the bag's times do not depend on when the batch is taken.
    """

    period: float = 0.25
    phase: float = 0.5
    stale: float = 3.0
    apexes: PeriodEstimate = field(default_factory=PeriodEstimate)
    last_apex: float = field(default=math.nan, init=False)

    def __post_init__(self) -> None:
        if not self.period > 0 or not 0 < self.phase < 1:
            raise ValueError(f"drain schedule: expected period > 0 ({self.period}) and 0 < phase < 1 ({self.phase})")

    def heard(self, received: float) -> None:
        """Record one apex message's reception time (s)."""
        self.apexes.add(received)
        self.last_apex = received if math.isnan(self.last_apex) else max(self.last_apex, received)

    def next_at(self, now: float) -> float:
        """Return when to take the next batch (s): the next mid-step point after ``now``, else ``period`` s on."""
        p = self.apexes.period
        if math.isnan(p) or not now - self.last_apex < self.stale * p:
            return now + self.period
        at = self.last_apex + self.phase * p
        return at + p * max(0, math.ceil((now - at) / p))


@dataclass
class ArrivalEstimate:
    """When an answer tends to come after its request: the shortest of the last ``window`` delays (s).

    The simulator opens its command window that long after the apex instead of at once, so while a
    slow solve runs (the exact NLQR) its core is free for the solver; an earlier answer still
    wakes the blocking wait.
    """

    window: int = 16
    max_delay: float = 1.0
    _recent: deque = field(default_factory=deque, init=False)

    def add(self, delay: float) -> None:
        """Record one request-to-answer delay (s); implausible ones are ignored."""
        if 0.0 <= delay < self.max_delay:
            self._recent.append(delay)
            if len(self._recent) > self.window:
                self._recent.popleft()

    def earliest(self) -> float:
        """Return the shortest recent delay (s), 0 before the first."""
        return min(self._recent) if self._recent else 0.0


def spin_until(t: float, clock) -> float:
    """Busy-wait until ``clock()`` reaches t (s); return the clock then (for the last stretch before an event)."""
    now = clock()
    while now < t:
        now = clock()
    return now
