"""A light freeze probe beside a real-time run, and the rule that puts a deadline miss down to the machine.

The floor's busy loop sees every freeze but takes a whole core, which a two-core stack cannot spare
while it runs.  This probe sleeps 1 ms at a time and records every wake-up that came more than a
threshold after it was due (the wake-up before it plus the sleep): the scheduler did not run it, so the
machine was frozen for the others too.  It costs about 1 % of a core.  Windows are on the system clock
(``time.time``), the clock of the step stamps.

A miss is the machine's only where the probe froze inside the step's window (apex to the step being
applied); every other miss is the stack's.  Run it as ``python -m slip_core.reports.freeze_probe OUT``
and stop it with SIGTERM: it then writes OUT (JSON).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

from ..runtime.realtime import RealtimeRefused, RealtimeSettings, apply_realtime

#: A wake-up this late (s) is a freeze: the floor's threshold (a 5 ms freeze makes a machine not quiet).
FREEZE_THRESHOLD = 0.005
#: The probe's sleep (s).
PERIOD = 0.001


@dataclass(frozen=True)
class Freeze:
    """One window (system clock, s) in which the probe was due to wake but did not run."""

    start: float
    end: float


def probe(out_path: str, threshold: float = FREEZE_THRESHOLD, period: float = PERIOD, priority: int = 0) -> None:
    """Sleep ``period`` s at a time until SIGTERM; then write the freezes (wake-ups over threshold late) to out_path.

    With ``priority`` the probe runs under SCHED_FIFO at that priority, above every node: a freeze it still
    sees is the kernel's or the hypervisor's, not another process's. Where the OS refuses, it probes on the
    normal scheduler and writes why.
    """
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    scheduler = "normal"
    if priority:
        try:
            scheduler = ", ".join(apply_realtime(RealtimeSettings(priority=priority)))
        except RealtimeRefused as e:
            scheduler = f"normal (refused: {e.strerror})"
    freezes: list[list[float]] = []
    wakeups = 0
    t_start = last = time.time()
    while not stop:
        time.sleep(period)
        woke = time.time()
        wakeups += 1
        # late against the last wake-up, not against a 'due' read before the sleep: a stop that lands
        # between the wake-up and the next read would otherwise be lost
        if woke - (last + period) > threshold:
            freezes.append([last + period, woke])
        last = woke
    with open(out_path, "w", encoding="utf-8") as fh:
        json.dump({"threshold_s": threshold, "period_s": period, "start": t_start, "end": time.time(),
                   "wakeups": wakeups, "scheduler": scheduler, "freezes": freezes}, fh)


def read_probe(path: str) -> tuple[list[Freeze], str]:
    """Return (the freezes, the scheduler it ran under) that a probe wrote to path."""
    with open(path, encoding="utf-8") as fh:
        doc = json.load(fh)
    return [Freeze(float(a), float(b)) for a, b in doc["freezes"]], doc.get("scheduler", "normal")


def read_freezes(path: str) -> list[Freeze]:
    """Return the freezes a probe wrote to path."""
    return read_probe(path)[0]


def machine_caused(window: tuple[float, float], freezes: list[Freeze]) -> bool:
    """Return True when a freeze overlaps the step's window (apex time, applied; system clock, s)."""
    a, b = window
    return any(f.start < b and f.end > a for f in freezes)


def attribute_misses(windows: list[tuple[float, float]], freezes: list[Freeze]) -> dict:
    """Return how many of the missed steps' windows the machine froze in, and how many are the stack's."""
    machine = sum(machine_caused(w, freezes) for w in windows)
    return {"misses": len(windows), "machine": machine, "stack": len(windows) - machine}


class FreezeProbe:
    """The probe in a process of its own for the length of a ``with`` block; its freezes go to ``path``."""

    def __init__(self, path: str | os.PathLike, priority: int = 0) -> None:
        self.path = os.fspath(path)
        self.priority = priority  # SCHED_FIFO priority of the probe; 0 = the normal scheduler
        self._proc: subprocess.Popen | None = None

    def __enter__(self) -> FreezeProbe:
        self._proc = subprocess.Popen([sys.executable, "-m", "slip_core.reports.freeze_probe", self.path,
                                       "--priority", str(self.priority)])
        return self

    def __exit__(self, *exc) -> None:
        if self._proc is not None:
            self._proc.terminate()
            self._proc.wait(timeout=30)


def misses_against_freezes(bag: str | None, freezes_file: str) -> dict:
    """Return the probe's view of a recorded run and whose each deadline miss was (the machine's or the stack's)."""
    from ..io.bags import read_bag
    from ..runtime.latency import time_to_seconds
    from ..runtime.topics import APEX_STATE, STEP_OUTCOME, absolute

    try:
        freezes, scheduler = read_probe(freezes_file)
    except (OSError, ValueError, KeyError) as e:  # the probe died: say so, keep the run's figures
        return {"probe": f"no probe output ({type(e).__name__}: {e})"}
    worst = max(((f.end - f.start) * 1e3 for f in freezes), default=0.0)
    out = {"probe_scheduler": scheduler, "probe_freezes": len(freezes), "probe_freeze_max_ms": worst,
           "freeze_threshold_ms": FREEZE_THRESHOLD * 1e3}
    if bag:
        msgs = read_bag(bag).messages
        apexes = {int(a.step): a for a in msgs.get(absolute(APEX_STATE), [])}
        missed = [int(o.step) for o in msgs.get(absolute(STEP_OUTCOME), []) if o.deadline_missed]
        # a missed step's outcome carries no stamps: its window is the apex's, physical time to deadline
        windows = [(time_to_seconds(apexes[k].apex_time), time_to_seconds(apexes[k].deadline)) for k in missed
                   if k in apexes]
        out["misses"] = attribute_misses(windows, freezes)
        out["missed_steps"] = missed
    return out


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="python -m slip_core.reports.freeze_probe", description=__doc__.split("\n")[0])
    ap.add_argument("out", help="where to write the freezes (JSON) on SIGTERM")
    ap.add_argument("--threshold", type=float, default=FREEZE_THRESHOLD, help="a wake-up this late is a freeze, s")
    ap.add_argument("--period", type=float, default=PERIOD, help="the probe's sleep, s")
    ap.add_argument("--priority", type=int, default=0, help="SCHED_FIFO priority (0: the normal scheduler)")
    a = ap.parse_args()
    probe(a.out, a.threshold, a.period, a.priority)
