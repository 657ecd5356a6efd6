"""Real-time scheduling of a node process, the way ros2_control and realtime_tools set it up.

Three settings, each off by default: a SCHED_FIFO priority for every thread of the process (those
started later inherit it), memory locking (``mlockall``: no page fault on the control path) and a CPU
affinity. ``apply_realtime`` applies them at start-up and raises :class:`RealtimeRefused` with one
line where the OS does not allow one (no CAP_SYS_NICE and no rtprio limit, an affinity outside the
machine, a memlock limit too low). The OS calls are passed in, so the refusals are tested without
changing the test process.
"""

from __future__ import annotations

import ctypes
import errno
import os
from collections.abc import Callable
from dataclasses import dataclass, field

MCL_CURRENT, MCL_FUTURE = 1, 2


class RealtimeRefused(OSError):
    """The OS does not allow a real-time setting; the message says which, and what would allow it."""


def parse_cpus(text: str) -> set[int]:
    """Return the CPU set of '0', '0,1' or '0-3' (empty for ''); ValueError naming a bad part."""
    out: set[int] = set()
    for part in (p.strip() for p in text.split(",") if p.strip()):
        lo, _, hi = part.partition("-")
        if not lo.isdigit() or (hi and not hi.isdigit()):
            raise ValueError(f"cpu_affinity {text!r}: expected CPU numbers like '1' or '0,1' or '0-3'")
        out.update(range(int(lo), int(hi or lo) + 1))
    return out


def _mlockall(flags: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(flags) != 0:
        e = ctypes.get_errno()
        raise OSError(e, os.strerror(e))


@dataclass(frozen=True)
class OsCalls:
    """The OS calls apply_realtime makes (the real ones by default)."""

    threads: Callable[[], list[int]] = lambda: [int(t) for t in os.listdir("/proc/self/task")]
    set_fifo: Callable[[int, int], None] = lambda tid, prio: os.sched_setscheduler(
        tid, os.SCHED_FIFO, os.sched_param(prio))
    set_affinity: Callable[[int, set[int]], None] = lambda tid, cpus: os.sched_setaffinity(tid, cpus)
    available_cpus: Callable[[], set[int]] = lambda: set(range(os.cpu_count() or 1))
    lock_memory: Callable[[], None] = lambda: _mlockall(MCL_CURRENT | MCL_FUTURE)
    set_idle: Callable[[int], None] = lambda tid: os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))


def _each_thread(call: Callable[[int], None], tid: int) -> None:
    """Apply call to thread tid; a thread that ended since it was listed is skipped."""
    try:
        call(tid)
    except ProcessLookupError:
        pass  # the thread ended since it was listed


@dataclass(frozen=True)
class RealtimeSettings:
    """What a node asks of the scheduler: all off by default."""

    priority: int = 0  # SCHED_FIFO priority 1..99 for every thread (nodes: 1..98; 99 is the freeze probe's); 0 = normal
    lock_memory: bool = False  # mlockall(MCL_CURRENT | MCL_FUTURE)
    cpus: str = ""  # CPU affinity, '0' or '0,1' or '0-1'; '' = any CPU
    calls: OsCalls = field(default_factory=OsCalls, compare=False, repr=False)

    @classmethod
    def from_parameters(cls, get: Callable[[str], object]) -> RealtimeSettings:
        """Return the settings a node's sched_priority, lock_memory and cpu_affinity parameters give."""
        return cls(int(get("sched_priority")), bool(get("lock_memory")), str(get("cpu_affinity")))


def apply_realtime(s: RealtimeSettings) -> list[str]:
    """Apply the settings to this process; return what was applied (one phrase each), RealtimeRefused if refused."""
    done = []
    if s.cpus:
        cpus = parse_cpus(s.cpus)
        missing = cpus - s.calls.available_cpus()
        if missing or not cpus:
            raise RealtimeRefused(errno.EINVAL, f"cpu_affinity={s.cpus!r}: this machine has CPUs "
                                                f"{sorted(s.calls.available_cpus())}, not {sorted(missing)}")
        for tid in s.calls.threads():
            _each_thread(lambda t: s.calls.set_affinity(t, cpus), tid)
        done.append(f"CPUs {sorted(cpus)}")
    if s.lock_memory:
        try:
            s.calls.lock_memory()
        except OSError as e:
            why = e.strerror or str(e)
            raise RealtimeRefused(e.errno or errno.EPERM, f"lock_memory=true: the OS refuses mlockall ({why}; needs "
                                  "CAP_IPC_LOCK or a memlock limit: ulimit -l unlimited)") from None
        done.append("memory locked")
    if s.priority:
        try:
            for tid in s.calls.threads():
                _each_thread(lambda t: s.calls.set_fifo(t, s.priority), tid)
        except PermissionError:
            raise RealtimeRefused(errno.EPERM, f"sched_priority={s.priority}: the OS refuses SCHED_FIFO (needs "
                                  "CAP_SYS_NICE or an rtprio limit: ulimit -r, or /etc/security/limits.conf)") from None
        done.append(f"SCHED_FIFO {s.priority}")
    return done


def run_in_background(calls: OsCalls | None = None) -> str:
    """Put every thread of this process under SCHED_IDLE (threads started later inherit it); return the phrase.

    A SCHED_IDLE thread runs only on a core that no normal or real-time thread wants, and never preempts one
    when it wakes, which ``nice`` alone does not promise (a niced thread that slept still preempts on waking).
    Lowering a policy needs no privilege.
    """
    calls = calls or OsCalls()
    for tid in calls.threads():
        _each_thread(calls.set_idle, tid)
    return "SCHED_IDLE"
