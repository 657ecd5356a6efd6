"""Real-time scheduling of a node process, the way ros2_control and realtime_tools set it up.

Four settings: a SCHED_FIFO priority for every thread of the process (those started later inherit it),
memory locking (``mlockall``: no page fault on the control path), a CPU affinity, each off by default, and
a CPU for the main thread alone (``main_thread_cpu``: the thread that runs the node's callbacks; DDS's
threads keep the node's CPUs, and a thread the node starts later takes them back with
:func:`take_node_cpus`). The last one is on by default ('auto', :func:`main_thread_cpu`): on two CPUs or
more the simulator's main thread and the controller's never share a core. ``apply_realtime`` applies them
at start-up and raises :class:`RealtimeRefused` with one line where the OS does not allow one (no
CAP_SYS_NICE and no rtprio limit, an affinity outside the machine, a memlock limit too low). The OS calls
are passed in, so the refusals are tested without changing the test process.

A fifth, :class:`PriorityBoost`, is narrower: SCHED_FIFO for one thread over one critical section
(the simulator's, from the guard before an apex to its publish; the controller's solve and command), its
own policy back after it. Nothing of the node waits on another thread inside such a section, so a
boosted thread cannot starve the DDS threads it depends on, as a whole process at SCHED_FIFO that
busy-polls for a message can.
"""

from __future__ import annotations

import ctypes
import errno
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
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
    this_thread: Callable[[], int] = threading.get_native_id
    process_cpus: Callable[[], set[int]] = lambda: os.sched_getaffinity(0)
    get_affinity: Callable[[int], set[int]] = os.sched_getaffinity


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
    main_thread: str = "any"  # the calling (main) thread alone on a CPU: 'auto', 'any' or a CPU (main_thread_cpu)
    role: str = "controller"  # which node asks ('sim' or 'controller'): where 'auto' puts its main thread
    calls: OsCalls = field(default_factory=OsCalls, compare=False, repr=False)

    @classmethod
    def from_parameters(cls, get: Callable[[str], object], role: str) -> RealtimeSettings:
        """Return the settings a node's sched_priority, lock_memory, cpu_affinity and main_thread_cpu give."""
        return cls(int(get("sched_priority")), bool(get("lock_memory")), str(get("cpu_affinity")),
                   str(get("main_thread_cpu")), role)


#: ``main_thread_cpu``'s words: on two CPUs or more, the simulator's main thread on the node's lowest CPU and the
#: controller's on its highest; or not pinned.
MAIN_THREAD_AUTO, MAIN_THREAD_ANY = "auto", "any"


def main_thread_cpu(text: str, role: str, cpus: set[int]) -> int:
    """Return the CPU for the main thread of a node in ``role`` ('sim' or 'controller') with CPUs ``cpus``; -1 for
    none (not pinned). ValueError naming a bad value.

    'auto' pins only where the node has two CPUs or more: the simulator's main thread on the lowest, the
    controller's on the highest. Apart, neither busy thread can preempt the other on a core that the kernel
    would not move it from while the other core idles (session 27's A/B: the simulator's apex p99 0.14 against
    0.71-0.88 ms, nlqr-p2's end-to-end p99 lower in every pair). 'any' pins nothing; a number is that CPU.
    """
    t = str(text).strip()
    if t == MAIN_THREAD_ANY:
        return -1
    if t == MAIN_THREAD_AUTO:
        if len(cpus) < 2:
            return -1
        return min(cpus) if role == "sim" else max(cpus)
    if not t.isdigit():
        raise ValueError(f"main_thread_cpu {text!r}: expected 'auto', 'any' or a CPU number like '1'")
    return int(t)


def apply_realtime(s: RealtimeSettings) -> list[str]:
    """Apply the settings to this process; return what was applied (one phrase each), RealtimeRefused if refused."""
    done = []
    cpus = parse_cpus(s.cpus) if s.cpus else set()
    if s.cpus:
        missing = cpus - s.calls.available_cpus()
        if missing or not cpus:
            raise RealtimeRefused(errno.EINVAL, f"cpu_affinity={s.cpus!r}: this machine has CPUs "
                                                f"{sorted(s.calls.available_cpus())}, not {sorted(missing)}")
    allowed = cpus or s.calls.process_cpus()
    # the values are checked before anything is applied, so a bad one leaves the process as it was; the OS's
    # own refusals (mlockall, SCHED_FIFO) can only come from trying, after the CPUs are set (the node then exits)
    try:
        main = main_thread_cpu(s.main_thread, s.role, allowed)
    except ValueError as e:
        raise RealtimeRefused(errno.EINVAL, str(e)) from None
    if main >= 0 and main not in allowed:
        raise RealtimeRefused(errno.EINVAL, f"main_thread_cpu={s.main_thread!r}: CPU {main} is not one of the "
                                            f"node's CPUs {sorted(allowed)}")
    if cpus:
        for tid in s.calls.threads():
            _each_thread(lambda t: s.calls.set_affinity(t, cpus), tid)
        done.append(f"CPUs {sorted(cpus)}")
    if main >= 0:
        s.calls.set_affinity(s.calls.this_thread(), {main})
        done.append(f"main thread on CPU {main}")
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


def take_node_cpus(calls: OsCalls | None = None) -> set[int]:
    """Give the calling thread every CPU the process's threads have between them; return that set.

    A thread inherits its starter's affinity, so one that a main thread pinned by ``main_thread_cpu`` starts
    would share that one CPU with it: the node's workers call this first, to run where DDS's threads may.
    Without a pin it changes nothing.
    """
    calls = calls or OsCalls()
    cpus: set[int] = set()
    for tid in calls.threads():
        try:
            cpus |= calls.get_affinity(tid)
        except ProcessLookupError:
            pass  # the thread ended since it was listed
    if cpus:
        calls.set_affinity(calls.this_thread(), cpus)
    return cpus


def run_in_background(calls: OsCalls | None = None) -> str:
    """Put every thread of this process under SCHED_IDLE (threads started later inherit it); return the phrase.

    A SCHED_IDLE thread never preempts a normal one when it wakes, which ``nice`` alone does not promise (a
    niced thread that slept still preempts on waking). It ranks below the normal threads of its own scheduling
    group only: with the kernel's autogroup on, a group is a session, so a recorder in a session of its own
    competes with the nodes as an equal (``io.launcher`` starts every node in its session for that reason). And
    even inside the group, the EEVDF scheduler (Linux 6.6 on) lets a burst that has become eligible run to the
    next tick, 4 ms at HZ=250, on the core of a normal thread that is running (``slip bench --only machine``:
    ``sched_idle_bursts``). Lowering a policy needs no privilege.
    """
    calls = calls or OsCalls()
    for tid in calls.threads():
        _each_thread(calls.set_idle, tid)
    return "SCHED_IDLE"


def _thread_policy() -> tuple[int, int]:
    """Return the calling thread's (scheduling policy, priority)."""
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


def _set_thread_policy(policy: int, priority: int) -> None:
    """Set the calling thread's scheduling policy and priority."""
    os.sched_setscheduler(0, policy, os.sched_param(priority))


#: The default ``boost_priority``: 0 (off) until the bench shows the boost better end to end.
BOOST_PRIORITY = 0
#: Which steps a boost covers: every one, or the even ones only (a same-run A/B whose control is the odd steps:
#: both halves see the same machine, as two runs on a VM whose steal changes by the minute do not).
BOOST_STEPS = ("all", "even")
#: The policies a boost leaves as they are when their priority is at least the boost's.
_REAL_TIME = (os.SCHED_FIFO, os.SCHED_RR)


@dataclass
class PriorityBoost:
    """SCHED_FIFO ``priority`` for the calling thread inside :meth:`section`, its own policy back after (0: off).

    A thread already at a real-time priority of at least ``priority`` (``sched_priority``) is left as it is.
    Where the OS refuses, :meth:`check` says why in one line and the boost stays off: the node runs as before.
    """

    priority: int = 0
    steps: str = "all"  # one of BOOST_STEPS
    get_policy: Callable[[], tuple[int, int]] = _thread_policy
    set_policy: Callable[[int, int], None] = _set_thread_policy
    refused: str = ""  # why the OS refused the boost ('' when it did not)
    sections: int = 0  # sections run boosted
    _local: threading.local = field(default_factory=threading.local, init=False, repr=False)

    @property
    def on(self) -> bool:
        """Return True when sections are boosted (a priority is set and the OS has not refused it)."""
        return self.priority > 0 and not self.refused

    def describe(self) -> str:
        """Return the boost as a summary says it: 'off', 'SCHED_FIFO <priority>' or 'refused by the OS'."""
        if self.refused or not self.priority:
            return "refused by the OS" if self.refused else "off"
        return f"SCHED_FIFO {self.priority}" + (", even steps" if self.steps == "even" else "")

    def check(self) -> str:
        """Boost the calling thread once and put it back; return why the OS refuses ('' when it allows, or off)."""
        if self.on and (saved := self._raise()):
            self.set_policy(*saved)
        return self.refused

    def __post_init__(self) -> None:
        if self.steps not in BOOST_STEPS:
            raise ValueError(f"boost_steps={self.steps!r}: expected one of {', '.join(BOOST_STEPS)}")

    def covers(self, step: int) -> bool:
        """Return True when the critical section of apex ``step`` is boosted."""
        return self.on and (self.steps == "all" or step % 2 == 0)

    def enter(self, step: int = 0) -> None:
        """Raise the calling thread to SCHED_FIFO ``priority`` until :meth:`leave` when the boost covers ``step``
        (nested calls: the first one holds it)."""
        if not self.covers(step) or getattr(self._local, "saved", None) is not None:
            return
        saved = self._raise()
        if saved is not None:
            self._local.saved = saved
            self.sections += bool(saved)

    def _raise(self) -> tuple[int, int] | tuple[()] | None:
        """Raise the calling thread; return its policy to put back (() when it was already as high), None if refused."""
        saved = self.get_policy()
        if saved[0] in _REAL_TIME and saved[1] >= self.priority:
            return ()
        try:
            self.set_policy(os.SCHED_FIFO, self.priority)
        except PermissionError:
            self.refused = (f"boost_priority={self.priority}: the OS refuses SCHED_FIFO (needs CAP_SYS_NICE or an "
                            "rtprio limit: ulimit -r); the critical sections run at the normal scheduler")
            return None
        return saved

    def leave(self) -> None:
        """Put the calling thread's own policy back (nothing when it was not raised)."""
        saved, self._local.saved = getattr(self._local, "saved", None), None
        if saved:
            self.set_policy(*saved)

    @contextmanager
    def section(self, step: int = 0) -> Iterator[None]:
        """Run the body boosted (when it covers ``step``), and the thread's own policy back after it, however it
        ends."""
        self.enter(step)
        try:
            yield
        finally:
            self.leave()
