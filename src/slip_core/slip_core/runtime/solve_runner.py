"""The controller node's solve runner: one apex at a time, a budget, a watchdog and a declared fallback.

The node hands each apex to :meth:`SolveRunner.on_apex` and calls :meth:`SolveRunner.on_watchdog`
when the timer it armed fires; the runner decides what is published and when.  A controller whose
solve is bounded well inside any budget (``controller.bounded``: the LQRs, the surrogate NLQRs, the
tabulated deadbeat law, the exact NLQR on one control) is answered inline, in the apex callback, with no
hand-off and no watchdog.
Any other solve runs through ``submit`` (by default a one-thread pool, so the executor is never
blocked); whichever of the solve and the watchdog comes first answers the apex, and a newer apex
supersedes an older one.
Clocks are passed in, so every branch is tested with a fake clock (tests/test_runtime.py).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field

from ..control.command import Command, Controller
from ..control.exploration import Exploration
from .monitoring import DeadlineMonitor, Rolling, Thresholds
from .realtime import take_node_cpus

#: An apex delivery delay outside [0, this) s cannot be one (a clock across machines is off): ignored.
MAX_DELIVERY_DELAY = 1.0


@dataclass
class Job:
    """One apex being answered (times: ``stamp``/``deadline`` on the node clock, ``t0`` on the perf clock, s)."""

    step: int
    state: list[float]
    stamp: float
    deadline: float
    budget: float
    t0: float
    received: float = math.nan  # node clock: the apex reached the callback
    t_started: float | None = None  # perf clock
    solve_started: float = math.nan  # node clock
    solve_done: float = math.nan  # node clock
    answered: bool = False


@dataclass(frozen=True, kw_only=True)
class Answer:
    """What the node publishes for a job: the command, and whether it is a fallback or missed its budget."""

    job: Job
    command: Command
    fallback: bool
    missed: bool
    reason: str
    elapsed: float  # s from the apex's arrival to this answer (perf clock)
    latency: float  # s from the apex stamp to this answer (node clock)


class TransportMargin:
    """The time reserved for the command's way back: the larger of a floor and the measured delivery p99.

    The p99 is taken over the last ``window`` apex delivery delays once ``min_samples`` are in,
    and never reserves more than half the time left.
    """

    def __init__(self, floor: float, window: int = 200, min_samples: int = 20, every: int = 10) -> None:
        self.floor = float(floor)
        self.min_samples = min_samples
        self.every = every  # recompute the p99 every this many samples (a sort of the window costs ~30 us)
        self.delivery = Rolling(window)
        self.margin = self.floor
        self._p99 = 0.0

    def update(self, delay: float, time_left: float) -> float:
        """Record one apex delivery delay (s); return the margin (s) to reserve for this apex."""
        if 0.0 <= delay < MAX_DELIVERY_DELAY:
            self.delivery.add(delay)
            n = self.delivery.count
            if n >= self.min_samples and (n - self.min_samples) % self.every == 0:
                self._p99 = self.delivery.percentile(99)
        self.margin = max(self.floor, min(self._p99, 0.5 * max(time_left, 0.0)))
        return self.margin


Submit = Callable[[Callable[[], Command], Callable[[Command | None, BaseException | None], None]], None]


class WorkerThread:
    """Runs solves on one background thread: ``submit(solve, done)`` calls ``done(command, error)`` there."""

    def __init__(self) -> None:
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="solve", initializer=take_node_cpus)

    def __call__(self, solve: Callable[[], Command], done) -> None:
        """Start solve() on the worker; done(result, None) or done(None, error) follows on the worker."""
        fut = self.pool.submit(solve)
        fut.add_done_callback(lambda f: done(None, f.exception()) if f.exception() else done(f.result(), None))

    def close(self) -> None:
        """Stop the worker without waiting for a running solve."""
        self.pool.shutdown(wait=False, cancel_futures=True)


@dataclass(frozen=True, kw_only=True)
class Tuning:
    """The runner's run-time tuning: transport-margin floor (s), diagnostics levels, slow-answer log threshold (s)."""

    transport_margin: float
    thresholds: Thresholds
    slow_answer: float

    @classmethod
    def from_settings(cls, s) -> Tuning:
        """Return the tuning of a settings snapshot (ControllerSettings): every dynamic entry but the controller."""
        return cls(transport_margin=s.transport_margin, thresholds=Thresholds.from_settings(s),
                   slow_answer=s.slow_answer_log)


@dataclass
class SolveRunner:
    """Answers each apex with the controller's command or, when that cannot be in time, the fallback's."""

    controller: Controller
    fallback: Controller
    publish: Callable[[Answer], None]
    arm_watchdog: Callable[[float], None]  # (s from now) the node fires on_watchdog() then
    margin: TransportMargin
    monitor: DeadlineMonitor = field(default_factory=DeadlineMonitor)
    now: Callable[[], float] = time.time  # node clock, s (the apex stamps' clock)
    perf: Callable[[], float] = time.perf_counter
    submit: Submit | None = None  # default: a WorkerThread
    inline: bool | None = None  # answer in the callback; default: the controller's ``bounded``
    pending: Job | None = None
    explore: Exploration = field(default_factory=Exploration)  # dither on every published command (default none)
    section: Callable[[int], AbstractContextManager] = lambda step: nullcontext()  # around a step's solve + answer

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        if self.inline is None:
            self.inline = self.controller.bounded
        if self.submit is None and not self.inline:
            self.submit = WorkerThread()

    def retune(self, tuning: Tuning) -> None:
        """Apply a new tuning from the next apex on (the node calls it at a step boundary)."""
        self.margin.floor = tuning.transport_margin
        self.monitor.thresholds = tuning.thresholds

    def set_controller(self, controller: Controller, inline: bool | None = None) -> None:
        """Answer from the next apex on with controller (inline by default when its solve is ``bounded``)."""
        with self._lock:
            self.controller = controller
            self.inline = controller.bounded if inline is None else inline
            if self.submit is None and not self.inline:
                self.submit = WorkerThread()

    # ------------------------------------------------------------------ events
    def on_apex(self, step: int, state: list[float], stamp: float, deadline: float,
                received: float | None = None) -> Job:
        """Start answering an apex; return its job.

        ``stamp``, ``deadline`` and ``received`` (when the apex reached the callback) are node-clock s.
        """
        t0 = self.perf()
        now = self.now() if received is None else received
        margin = self.margin.update(now - stamp, deadline - now)
        job = Job(int(step), list(state), stamp, deadline, deadline - now - margin, t0, received=now)
        self.monitor.counts["apexes"] += 1
        if not all(math.isfinite(v) for v in state):
            self.monitor.counts["bad_inputs"] += 1
        with self._lock:
            if self.pending is not None and not self.pending.answered:
                self.pending.answered = True  # a newer apex supersedes the old one: never published
            self.pending = job
        if job.budget <= 0:
            self._answer_fallback(job, "no time left when the apex arrived")
            return job
        if self.inline:
            self._answer(job)
            return job
        self.arm_watchdog(job.budget)
        self.submit(lambda: self._answer(job), lambda _, err: err is None or self._on_solved(job, None, err))
        return job

    def answering(self) -> bool:
        """Return True while an apex handed to the worker is not yet answered (a solve or its fallback to come)."""
        job = self.pending
        return job is not None and not job.answered

    def on_watchdog(self) -> None:
        """The budget of the pending apex ran out: answer it with the fallback unless it is answered."""
        job = self.pending
        if job is not None:
            self._answer_fallback(job, "solve overran its budget")

    # ------------------------------------------------------------------ internals
    def _answer(self, job: Job) -> None:
        """Solve the job and answer it (in the callback, or on the worker), inside its step's ``section``."""
        with self.section(job.step):
            try:
                cmd, err = self._solve(job), None
            except Exception as e:  # noqa: BLE001 - a solver bug must not kill the node
                cmd, err = None, e
            self._on_solved(job, cmd, err)

    def _solve(self, job: Job) -> Command:
        job.t_started = self.perf()
        job.solve_started = self.now()
        try:
            return self.controller.solve(job.state, job.budget - (job.t_started - job.t0))
        finally:
            job.solve_done = self.now()

    def _on_solved(self, job: Job, cmd: Command | None, err: BaseException | None) -> None:
        if err is not None or cmd is None:
            self._answer_fallback(job, f"solver error: {type(err).__name__}: {err}")
            return
        if not self._claim(job):
            return  # the watchdog (or a newer apex) came first
        elapsed = self.perf() - job.t0
        late = elapsed > job.budget
        self._emit(job, cmd, fallback=cmd.fallback, missed=late,
                   reason="answered after its budget" if late else cmd.reason, elapsed=elapsed)
        if self.controller.presolves:  # pre-solve the next apex now that the command is out (off the hot path)
            try:
                self.controller.prepare(cmd)
            except Exception:  # noqa: BLE001 - a failed pre-solve only means a full solve next time
                pass

    def _answer_fallback(self, job: Job, reason: str) -> None:
        if not self._claim(job):
            return
        if math.isnan(job.solve_started):  # the fallback is this answer's solve
            job.solve_started = self.now()
        cmd = self.fallback.solve(job.state, math.inf)
        job.solve_done = self.now()
        self._emit(job, cmd, fallback=True, missed=True, reason=reason, elapsed=self.perf() - job.t0)

    def _claim(self, job: Job) -> bool:
        with self._lock:
            if job.answered:
                return False
            job.answered = True
            return True

    def _emit(self, job: Job, cmd: Command, *, fallback: bool, missed: bool, reason: str, elapsed: float) -> None:
        latency = self.now() - job.stamp
        self.monitor.record(job.step, elapsed, latency, missed=missed, fallback=fallback,
                            controller=self.controller.name)
        self.publish(Answer(job=job, command=self.explore.apply(cmd, job.step), fallback=fallback, missed=missed,
                            reason=reason, elapsed=elapsed, latency=latency))

    def close(self) -> None:
        """Stop the worker (if the runner made it)."""
        close = getattr(self.submit, "close", None)
        if close is not None:
            close()
