"""A thread's own clocks: its time on a CPU, and its time runnable but waiting on a run queue for one.

A thread's wall time while it waits splits three ways: on a CPU (``time.thread_time``), runnable but queued
behind another thread of this machine (the kernel's schedstat ``run_delay``: preemption), and neither, which for
a thread that never sleeps (a busy wait) is time the hypervisor took its core (steal), interrupts, or a wait for
the GIL. Linux keeps ``run_delay`` in ``/proc/thread-self/schedstat``; where it cannot be read the run-queue
clock is NaN and the split is only on-CPU against off-CPU.
"""

from __future__ import annotations

import math
import threading
from typing import NamedTuple

#: Per thread: ``/proc/thread-self/schedstat`` is 'ns on a CPU, ns waiting on a run queue, timeslices'.
SCHEDSTAT = "/proc/thread-self/schedstat"

_local = threading.local()


def run_queue_time() -> float:
    """Return the calling thread's time runnable but waiting for a CPU so far (s), NaN where Linux does not say."""
    fh = getattr(_local, "fh", None)
    if fh is False:  # known unreadable on this thread
        return math.nan
    try:
        if fh is None:  # the file names the thread that opened it: one per thread, kept open (~4 us a read)
            fh = _local.fh = open(SCHEDSTAT, "rb", buffering=0)  # noqa: SIM115 - kept open for the thread's life
        fh.seek(0)
        return int(fh.read(128).split()[1]) * 1e-9
    except (OSError, ValueError, IndexError):
        _local.fh = False  # not readable here: do not try again on every call
        return math.nan


class ThreadMark(NamedTuple):
    """One reading of a thread's clocks (s): node clock, CPU time, run-queue time, CPU time in timed callbacks."""

    wall: float
    cpu: float
    queued: float
    in_callbacks: float = 0.0


class WaitSplit(NamedTuple):
    """Where a thread's wall time went between two marks (s)."""

    wall: float
    cpu: float  # on a CPU
    preempted: float  # runnable, queued behind another thread (NaN: not kept here)
    in_callbacks: float  # on a CPU inside timed callbacks

    @property
    def off_cpu(self) -> float:
        """Return the wall time not on a CPU (s): preempted, asleep, or taken by the hypervisor."""
        return max(0.0, self.wall - self.cpu)

    @property
    def not_queued(self) -> float:
        """Return the time off the CPU and not on a run queue (s; NaN when the run queue is not kept): for a thread
        that never sleeps, the hypervisor's steal, interrupts or a wait for the GIL."""
        return max(0.0, self.off_cpu - self.preempted) if math.isfinite(self.preempted) else math.nan


def split(earlier: ThreadMark, later: ThreadMark) -> WaitSplit:
    """Return where the wall time between two marks of one thread went (s)."""
    return WaitSplit(later.wall - earlier.wall, later.cpu - earlier.cpu, max(0.0, later.queued - earlier.queued),
                     later.in_callbacks - earlier.in_callbacks)
