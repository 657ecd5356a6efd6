"""A light freeze probe beside a real-time run, and the rule that puts a deadline miss down to the machine.

The floor's busy loop sees every freeze but takes a whole core, which a two-core stack cannot spare
while it runs.  This probe sleeps 1 ms at a time and records every wake-up that came later than a
threshold: the scheduler did not run it, so the machine was frozen for the others too.  It costs
about 1 % of a core.  Windows are on the system clock (``time.time``), the clock of the step stamps.

A miss is the machine's only where the probe froze inside the step's window (apex to the step being
applied); every other miss is the stack's.  Run it as ``python -m slip_core.reports.freeze_probe OUT``
and stop it with SIGTERM: it then writes OUT (JSON).
"""

from __future__ import annotations

import json
import signal
import sys
import time
from dataclasses import dataclass

#: A wake-up this late (s) is a freeze: the floor's threshold (a 5 ms freeze makes a machine not quiet).
FREEZE_THRESHOLD = 0.005
#: The probe's sleep (s).
PERIOD = 0.001


@dataclass(frozen=True)
class Freeze:
    """One window (system clock, s) in which the probe was due to wake but did not run."""

    start: float
    end: float


def probe(out_path: str, threshold: float = FREEZE_THRESHOLD, period: float = PERIOD) -> None:
    """Sleep ``period`` s at a time until SIGTERM; then write the freezes (wake-ups over threshold late) to out_path."""
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    freezes: list[list[float]] = []
    wakeups = 0
    t_start = time.time()
    while not stop:
        due = time.time() + period
        time.sleep(period)
        woke = time.time()
        wakeups += 1
        if woke - due > threshold:
            freezes.append([due, woke])
    with open(out_path, "w", encoding="utf-8") as fh:
        json.dump({"threshold_s": threshold, "period_s": period, "start": t_start, "end": time.time(),
                   "wakeups": wakeups, "freezes": freezes}, fh)


def read_freezes(path: str) -> list[Freeze]:
    """Return the freezes a probe wrote to path."""
    with open(path, encoding="utf-8") as fh:
        return [Freeze(float(a), float(b)) for a, b in json.load(fh)["freezes"]]


def machine_caused(window: tuple[float, float], freezes: list[Freeze]) -> bool:
    """Return True when a freeze overlaps the step's window (apex time, applied; system clock, s)."""
    a, b = window
    return any(f.start < b and f.end > a for f in freezes)


def attribute_misses(windows: list[tuple[float, float]], freezes: list[Freeze]) -> dict:
    """Return how many of the missed steps' windows the machine froze in, and how many are the stack's."""
    machine = sum(machine_caused(w, freezes) for w in windows)
    return {"misses": len(windows), "machine": machine, "stack": len(windows) - machine}


if __name__ == "__main__":
    probe(sys.argv[1], *(float(v) for v in sys.argv[2:4]))
