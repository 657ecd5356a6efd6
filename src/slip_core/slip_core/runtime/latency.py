"""Where each millisecond of the apex-to-command path goes: stamps on one clock, stages, HdrHistograms.

Every step carries eight stamps on the node clock (system time, shared by the processes of one
machine), from the apex's *physical* time, when the hopper was at its apex in simulated real time,
to the step being applied.  The first stage, ``sim_timer``, is how late the simulator published
the apex; measuring from the physical time keeps a late timer in the latency instead of hiding it
(no coordinated omission).  Histograms are HdrHistograms (constant cost per sample, fixed memory
however long the run), in microseconds with three significant digits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from hdrh.histogram import HdrHistogram

#: The stamps of one step, in path order (StepOutcome.msg has a Time field for each).
STAMPS = ("apex_time", "apex_published", "apex_received", "solve_started", "solve_done", "command_published",
          "command_received", "applied")
#: The stages between consecutive stamps.
STAGES = ("sim_timer", "dds_in", "queue", "solve", "publish", "dds_out", "apply")
#: apex (physical time) -> command received by the simulator: the latency the deadline is about.
APEX_TO_COMMAND = "apex_to_command"
#: apex_to_command split in two per step: the controller node's own share (queue + solve + publish, from
#: the apex reaching its callback to the command leaving) and the rest (the simulator's timer and DDS both
#: ways), the share that the floor's round trip and timer lateness measure.
IN_CONTROLLER, TIMER_AND_DDS = "in_controller", "timer_and_dds"
#: Everything a breakdown summarises, in this order.
SUMMARISED = (*STAGES, APEX_TO_COMMAND, IN_CONTROLLER, TIMER_AND_DDS)

_LOWEST_US, _HIGHEST_US, _DIGITS = 1, 600_000_000, 3


@dataclass(frozen=True)
class Stamps:
    """The eight stamps of one step (node clock, s); NaN where a stage did not happen."""

    apex_time: float = math.nan
    apex_published: float = math.nan
    apex_received: float = math.nan
    solve_started: float = math.nan
    solve_done: float = math.nan
    command_published: float = math.nan
    command_received: float = math.nan
    applied: float = math.nan

    def stages(self) -> dict[str, float]:
        """Return each stage's duration (s), apex_to_command and its two shares; NaN where a stamp is missing."""
        v = [getattr(self, f.name) for f in fields(self)]
        out = {s: v[i + 1] - v[i] for i, s in enumerate(STAGES)}
        out[APEX_TO_COMMAND] = self.command_received - self.apex_time
        out[IN_CONTROLLER] = self.command_published - self.apex_received
        out[TIMER_AND_DDS] = out[APEX_TO_COMMAND] - out[IN_CONTROLLER]
        return out


def time_to_seconds(t) -> float:
    """Return a builtin_interfaces/Time (anything with sec, nanosec) as s; NaN when absent or zero (not stamped)."""
    if t is None or not (t.sec or t.nanosec):
        return math.nan
    return t.sec + t.nanosec * 1e-9


def set_time(t, seconds: float) -> None:
    """Set a builtin_interfaces/Time (sec, nanosec) from s; leave it zero (not stamped) when NaN."""
    if math.isfinite(seconds):
        t.sec, t.nanosec = divmod(int(round(seconds * 1e9)), 1_000_000_000)


class LatencyHistogram:
    """An HdrHistogram of durations given in seconds (kept in microseconds, 1 us .. 600 s, 3 digits)."""

    def __init__(self) -> None:
        self.h = HdrHistogram(_LOWEST_US, _HIGHEST_US, _DIGITS)

    def add(self, seconds: float) -> None:
        """Record one duration (s); non-finite values are ignored, negative ones count as 0."""
        if math.isfinite(seconds):
            self.h.record_value(min(_HIGHEST_US, max(_LOWEST_US, round(seconds * 1e6))))

    @property
    def count(self) -> int:
        """Return the number of recorded durations."""
        return int(self.h.get_total_count())

    def percentile(self, q: float) -> float:
        """Return the q-th percentile (s), NaN when empty."""
        return self.percentiles((q,))[0]

    def percentiles(self, qs) -> list[float]:
        """Return the qs-th percentiles (s) in one numpy pass over the counts; NaN when empty.

        The values are HdrHistogram's own (``get_value_at_percentile``), whose pure-Python loop runs over
        every bucket once per percentile: a node's diagnostics ask dozens of them with the executor blocked,
        and an apex due then waited for it (docs/reproduction.md, "Real time: the apex on the clock").
        """
        n = self.count
        if not n:
            return [math.nan] * len(qs)
        top = self.h.get_counts_array_index(self.h.max_value) + 1  # no count above the largest value's bucket
        cum = np.cumsum(np.frombuffer(self.h.counts, dtype=np.uint64)[:top])
        out = []
        for q in qs:
            target = max(int(min(q, 100.0) * n / 100 + 0.5), 1)
            value = self.h.get_value_from_index(int(cum.searchsorted(np.uint64(target))))
            out.append((self.h.get_highest_equivalent_value(value) if q else
                        self.h.get_lowest_equivalent_value(value)) * 1e-6)
        return out

    @property
    def max(self) -> float:
        """Return the largest duration (s), NaN when empty."""
        return self.h.get_max_value() * 1e-6 if self.count else math.nan

    def summary_ms(self) -> dict:
        """Return {p50, p99, p99.9, max (ms), n}: the worst cases next to the usual; None when empty."""
        ms = lambda v: None if not math.isfinite(v) else round(v * 1e3, 4)  # noqa: E731
        p50, p99, p999 = self.percentiles((50, 99, 99.9))
        return {"p50": ms(p50), "p99": ms(p99), "p99.9": ms(p999), "max": ms(self.max), "n": self.count}


class Breakdown:
    """One histogram per stage, one for apex_to_command and one for each of its two shares."""

    def __init__(self) -> None:
        self.hist = {s: LatencyHistogram() for s in SUMMARISED}

    def add(self, stamps: Stamps) -> dict[str, float]:
        """Record a step's stages; return them (s)."""
        st = stamps.stages()
        for k, v in st.items():
            self.hist[k].add(v)
        return st

    def summary_ms(self) -> dict:
        """Return {stage: {p50, p99, max (ms), n}} for every stage, apex_to_command and its shares."""
        return {k: h.summary_ms() for k, h in self.hist.items()}
