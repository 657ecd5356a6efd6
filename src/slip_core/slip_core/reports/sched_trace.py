"""What ran on each core while a step waited: the kernel's context switches beside a real-time run.

``SchedTrace`` records the scheduler's ``sched_switch`` events (tracefs, on the monotonic clock) while
a run goes. ``stage_shares`` then takes one stage of every recorded step (``in_controller``: the apex
reaching the controller's callback to its command leaving) and says how long each thread ran on the
cores inside that window, and how long a core sat idle, for the slow steps against the others. That
is how session 18 found the controller's solve time-slicing with the simulator's command-window
spinner and with the recorder on one core while the other core was idle (docs/reproduction.md).
Threads are named by the node whose process they belong to (``thread_roles``). Linux only; where
tracefs cannot be written (no root, not mounted) ``SchedTrace`` refuses in one line.
"""

from __future__ import annotations

import math
import os
import re
import time
from bisect import bisect_right
from collections import Counter, defaultdict
from collections.abc import Iterable
from typing import NamedTuple

#: Where tracefs is mounted on current kernels.
TRACEFS = "/sys/kernel/tracing"
#: The event recorded: every context switch, with the thread switched out and the one switched in.
SWITCH_EVENT = "events/sched/sched_switch/enable"
#: The name of an idle core's task (pid 0) in the shares.
IDLE = "idle"
#: The thread id of a span the trace cannot attribute: a switch out of a thread that the core's last switch did not
#: switch in, so a switch between them was lost (seen on this VM under load), and who ran when is unknown.
LOST = -1

_LINE = re.compile(r"^\s*.+?-\d+\s+\[(?P<cpu>\d+)\]\s+\S+\s+(?P<ts>\d+\.\d+):\s+sched_switch:\s+(?P<rest>.*)$")
_SWITCH = re.compile(r"prev_comm=(?P<prev_comm>.*?) prev_pid=(?P<prev>\d+) prev_prio=\d+ prev_state=\S+ ==> "
                     r"next_comm=(?P<next_comm>.*?) next_pid=(?P<next>\d+) next_prio=\d+")


class TraceRefused(OSError):
    """tracefs cannot be written here: the message says why, in one line."""


class Run(NamedTuple):
    """One thread on one core from ``start`` to ``end`` (monotonic clock, s)."""

    start: float
    end: float
    tid: int
    comm: str


class SchedTrace:
    """Records sched_switch into ``out_path`` (the raw trace text) from ``__enter__`` to ``__exit__``.

    ``offset`` (s) is the node clock (``time.time``) minus the trace's monotonic clock, taken on entry.
    The tracefs settings it changes (clock, buffer size, the event) are put back on exit.
    """

    def __init__(self, out_path: str, tracefs: str = TRACEFS, buffer_kb: int = 100_000) -> None:
        self.out_path, self.tracefs, self.buffer_kb = out_path, tracefs, buffer_kb
        self.offset = math.nan
        self._saved: dict[str, str] = {}

    def _path(self, name: str) -> str:
        return os.path.join(self.tracefs, name)

    def _write(self, name: str, value) -> None:
        with open(self._path(name), "w", encoding="ascii") as fh:
            fh.write(str(value))

    def __enter__(self) -> SchedTrace:
        if why := tracefs_refusal(self.tracefs):
            raise TraceRefused(why)
        for name in ("trace_clock", "buffer_size_kb", SWITCH_EVENT):
            with open(self._path(name), encoding="ascii") as fh:
                text = fh.read().strip()
            if name == "trace_clock":  # '[local] global ...': the bracketed one is in use
                text = re.search(r"\[(\w+)\]", text).group(1)
            elif name == "buffer_size_kb":  # an unused buffer reads '7 (expanded: 1408)': the number to write
                text = text.split()[0]
            self._saved[name] = text
        self._write("tracing_on", 0)
        self._write("trace_clock", "mono")
        self._write("buffer_size_kb", self.buffer_kb)
        self._write("trace", "")
        self._write(SWITCH_EVENT, 1)
        self.offset = clock_offset()
        self._write("tracing_on", 1)
        return self

    def __exit__(self, *exc) -> None:
        self._write("tracing_on", 0)
        try:
            with open(self._path("trace"), encoding="ascii", errors="replace") as src, \
                    open(self.out_path, "w", encoding="ascii", errors="replace") as dst:
                for line in src:
                    dst.write(line)
        finally:
            for name, value in self._saved.items():
                self._write(name, value)


def tracefs_refusal(tracefs: str = TRACEFS) -> str:
    """Return why the scheduler cannot be traced here, in one line ('' when it can)."""
    path = os.path.join(tracefs, SWITCH_EVENT)
    if os.access(path, os.W_OK):
        return ""
    return (f"cannot trace the scheduler: {path} is not writable (as root: mount -t tracefs nodev {tracefs})")


def clock_offset(samples: int = 21) -> float:
    """Return time.time() minus CLOCK_MONOTONIC (s): the median over ``samples`` bracketed readings."""
    offs = []
    for _ in range(samples):
        a = time.time()
        m = time.clock_gettime(time.CLOCK_MONOTONIC)
        b = time.time()
        offs.append(0.5 * (a + b) - m)
    return sorted(offs)[samples // 2]


def parse_switches(lines: Iterable[str]) -> dict[int, list[Run]]:
    """Return each core's runs (sorted by start) from the text of a sched_switch trace; a core's first run starts
    at -inf, its last ends at the trace's last event. Where a switch was lost (the thread switched out is not the one
    the core last switched in), the span since the core's last switch is the LOST thread's."""
    runs: dict[int, list[Run]] = defaultdict(list)
    current: dict[int, tuple[float, int, str]] = {}
    last = -math.inf
    for line in lines:
        m = _LINE.match(line)
        if not m or not (s := _SWITCH.match(m["rest"])):
            continue
        cpu, ts = int(m["cpu"]), float(m["ts"])
        last = max(last, ts)
        if cpu in current:
            start, tid, comm = current[cpu]
            lost = tid != int(s["prev"])
            runs[cpu].append(Run(start, ts, LOST, "lost switch") if lost else Run(start, ts, tid, comm))
        else:  # the first switch on a core: what ran before it started with the trace
            runs[cpu].append(Run(-math.inf, ts, int(s["prev"]), s["prev_comm"]))
        current[cpu] = (ts, int(s["next"]), s["next_comm"])
    for cpu, (start, tid, comm) in current.items():  # what each core ran last, until the trace's last event
        runs[cpu].append(Run(start, last, tid, comm))
    return {cpu: sorted(rs) for cpu, rs in runs.items()}


def thread_roles(pids: dict[str, int], proc: str = "/proc") -> dict[int, str]:
    """Return {thread id: '<node>:<thread name>'} for every thread of each node's process (its main: ':main')."""
    roles = {}
    for node, pid in pids.items():
        try:
            tids = os.listdir(os.path.join(proc, str(pid), "task"))
        except OSError:
            continue  # the process has ended
        for t in tids:
            try:
                with open(os.path.join(proc, str(pid), "task", t, "comm"), encoding="utf-8") as fh:
                    name = fh.read().strip()
            except OSError:
                continue
            roles[int(t)] = f"{node}:main" if int(t) == pid else f"{node}:{name}"
    return roles


def core_shares(runs: dict[int, list[Run]], t0: float, t1: float) -> Counter:
    """Return {(cpu, tid): s} that each thread ran on each core inside [t0, t1] (monotonic clock, s)."""
    out: Counter = Counter()
    for cpu, rs in runs.items():
        i = max(0, bisect_right(rs, t0, key=lambda r: r.start) - 1)  # the run under way at t0
        while i < len(rs) and rs[i].start < t1:
            overlap = min(t1, rs[i].end) - max(t0, rs[i].start)
            if overlap > 0:
                out[(cpu, rs[i].tid)] += overlap
            i += 1
    return out


def stage_shares(windows: list[tuple[float, float]], runs: dict[int, list[Run]], roles: dict[int, str],
                 offset: float, slow: float, names: dict[int, str] | None = None) -> dict:
    """Return what ran inside each stage window (node clock, s), the slow ones (longer than ``slow`` s) against
    the rest: the mean ms per window of each thread (by role; an idle core as 'idle', any other thread by its
    name) and of the busiest thread besides the windows' own, and the slow windows' count."""
    names = names or {}
    groups: dict[str, Counter] = {"slow": Counter(), "rest": Counter()}
    counts = Counter()
    for a, b in windows:
        if not (math.isfinite(a) and math.isfinite(b)) or b < a:
            continue
        group = "slow" if b - a > slow else "rest"
        counts[group] += 1
        groups[group]["window"] += b - a
        for (_, tid), sec in core_shares(runs, a - offset, b - offset).items():
            groups[group][_name(tid, roles, names)] += sec
    out: dict = {"slow_threshold_ms": round(slow * 1e3, 3), "windows": dict(counts)}
    for group, acc in groups.items():
        n = counts[group]
        out[group] = {k: round(1e3 * v / n, 3) for k, v in acc.most_common() if n and 1e3 * v / n >= 0.005}
    return out


def _name(tid: int, roles: dict[int, str], names: dict[int, str]) -> str:
    """A thread's name in the shares: its role, 'idle' for a core's idle task, else its comm and id."""
    if tid == 0:
        return IDLE
    if tid == LOST:
        return "unattributed (a lost switch)"
    return roles.get(tid) or f"{names.get(tid, '?')}[{tid}]"


def comm_names(runs: dict[int, list[Run]]) -> dict[int, str]:
    """Return {thread id: its name as the trace gives it} for every thread that ran."""
    return {r.tid: r.comm for rs in runs.values() for r in rs}
