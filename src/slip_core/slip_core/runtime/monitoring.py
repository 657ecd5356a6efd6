"""Deadline-miss monitoring: counters, latency histograms and diagnostic levels (no ROS here).

``Rolling`` (a short window, for the transport-margin policy that must follow the recent past)
is the only sorted window left; every run-long percentile is an HdrHistogram (runtime.latency).
"""

from __future__ import annotations

import faulthandler
import gc
import math
import signal
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .latency import LatencyHistogram

OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels


def freeze_heap() -> int:
    """Move every object alive now out of the garbage collector's reach; return how many there were.

    With numpy, scipy, numba, scikit-learn and rclpy loaded a full collection scans every object
    alive and pauses the process for tens of ms, often enough to set a real-time node's p99.  Called once
    after start-up, later collections only scan what the node allocates since.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def ignore_further_interrupts() -> None:
    """From now on, ignore SIGINT: the node is already shutting down and must finish its clean-up.

    A Ctrl-C in a terminal signals every process of the launch's group, and the launch then signals
    each node once more; the second SIGINT must not cut a bag's last flush or a summary in half.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)


#: s a node's clean-up may take once it stops (the launch escalates SIGINT to SIGTERM after 5 s).
TEARDOWN_LIMIT = 4.0


def limit_teardown(seconds: float = TEARDOWN_LIMIT) -> None:
    """From now on, give the process ``seconds`` s to end: past that, print every thread's stack and exit 1.

    A node stuck in its clean-up (a middleware call that never returns) would otherwise sit through the
    launch's SIGTERM until its SIGKILL, 15 s later, and say nothing about where it was.
    """
    faulthandler.dump_traceback_later(seconds, exit=True)


def stopped_by_shutdown(exc: BaseException, ok: Callable[[], bool]) -> bool:
    """Return True when ``exc`` ends a node's spin cleanly: a Ctrl-C, or any error raised once the middleware's
    context is shut down (``ok()`` False: a signal shut it down between the executor's check and its wait, or
    under a callback's graph query), as rclpy then raises RCLError or ExternalShutdownException."""
    return isinstance(exc, KeyboardInterrupt) or (isinstance(exc, Exception) and not ok())


class Rolling:
    """The last ``window`` values of a quantity, with percentiles (NaN when empty)."""

    def __init__(self, window: int = 1000) -> None:
        self.values: deque[float] = deque(maxlen=window)
        self.count = 0
        self.max = -math.inf

    def add(self, v: float) -> None:
        """Record one value."""
        if math.isfinite(v):
            self.values.append(v)
            self.count += 1
            self.max = max(self.max, v)

    def percentile(self, q: float) -> float:
        """Return the q-th percentile of the window (NaN when empty)."""
        return float(np.percentile(np.fromiter(self.values, float), q)) if self.values else math.nan


@dataclass(frozen=True)
class Thresholds:
    """Levels for the diagnostics: miss ratio (0..1) and solve time p99 (s)."""

    warn_miss_ratio: float = 0.001
    error_miss_ratio: float = 0.05
    warn_solve_p99: float = 0.050
    error_solve_p99: float = 0.100

    @classmethod
    def from_settings(cls, s) -> Thresholds:
        """Return the diagnostics levels of a settings snapshot (ControllerSettings)."""
        return cls(s.warn_miss_ratio, s.error_miss_ratio, s.warn_solve_p99, s.error_solve_p99)


class DeadlineMonitor:
    """Counts answers, misses and fallbacks; keeps solve-time and latency percentiles."""

    def __init__(self, thresholds: Thresholds = Thresholds()) -> None:
        self.thresholds = thresholds
        self.solve = LatencyHistogram()  # apex arrival -> answer published, s
        self.latency = LatencyHistogram()  # apex stamp -> answer published, s
        self.counts = {"apexes": 0, "commands": 0, "misses": 0, "fallbacks": 0, "bad_inputs": 0}
        self.missed_steps: deque[int] = deque(maxlen=50)
        self.overruns: dict[str, int] = {}  # controller -> answers after its budget (ros2_control's "overrun")

    def record(self, step: int, solve_time: float, latency: float, *, missed: bool, fallback: bool,
               controller: str = "") -> None:
        """Record one answered apex (``missed``: answered after its budget, an overrun of ``controller``)."""
        self.counts["commands"] += 1
        self.solve.add(solve_time)
        self.latency.add(latency)
        if missed:
            self.counts["misses"] += 1
            self.missed_steps.append(step)
            self.overruns[controller] = self.overruns.get(controller, 0) + 1
        if fallback:
            self.counts["fallbacks"] += 1

    def level(self) -> tuple[int, str]:
        """Return (level, message) from the thresholds."""
        n = max(1, self.counts["commands"])
        ratio = self.counts["misses"] / n
        p99 = self.solve.percentile(99)
        t = self.thresholds
        if ratio >= t.error_miss_ratio or (math.isfinite(p99) and p99 >= t.error_solve_p99):
            return ERROR, f"deadline misses {ratio:.1%}, solve p99 {p99 * 1e3:.2f} ms"
        if ratio >= t.warn_miss_ratio or (math.isfinite(p99) and p99 >= t.warn_solve_p99):
            return WARN, f"deadline misses {ratio:.1%}, solve p99 {p99 * 1e3:.2f} ms"
        return OK, f"{self.counts['commands']} commands, no deadline trouble"

    def values(self) -> dict[str, str]:
        """Return the key/value pairs published on /diagnostics."""
        ms = lambda v: f"{v * 1e3:.3f}" if math.isfinite(v) else "nan"  # noqa: E731
        d = {k: str(v) for k, v in self.counts.items()}
        for name, h in (("solve", self.solve), ("latency", self.latency)):
            for q in (50, 99, 99.9):
                d[f"{name}_p{q:g}_ms"] = ms(h.percentile(q))
            d[f"{name}_max_ms"] = ms(h.max)
        d["missed_steps"] = ",".join(str(s) for s in self.missed_steps)
        d.update({f"overruns_{name or 'unnamed'}": str(n) for name, n in sorted(self.overruns.items())})
        return d
