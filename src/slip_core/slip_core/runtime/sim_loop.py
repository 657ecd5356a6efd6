"""The simulator node's step cycle, without ROS: publish an apex, take the first valid command, step at the deadline.

:class:`SimLoop` owns the rules with a clock in them: the deadline of each apex (the step's budget
scaled by the real-time factor), which command counts (the first valid one for the current step,
received before the deadline), what a miss is and whether the machine froze (the deadline timer
itself fired ``stall_threshold`` late), and when the next apex is due.  The node owns the timer and
the topics and passes the time in, so every rule is tested with a fake clock (tests/test_runtime.py).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .latency import Breakdown, LatencyHistogram, Stamps
from .monitoring import ERROR, OK, WARN
from .schedules import parse_perturb_schedule
from .simulation import Apex, ModelDefaults, Outcome, SimConfig, Simulator
from .spin import ArrivalEstimate

#: Share of missed deadlines at which the simulator's diagnostics turn ERROR (any miss is a WARN).
ERROR_MISS_RATIO = 0.05


#: When the simulator's wait for a command turns hot (busy-polled): see LoopConfig.command_window.
COMMAND_WINDOWS = ("earliest", "apex", "none")


@dataclass(frozen=True)
class LoopConfig:
    """Timing of the simulator loop (s, on the node clock)."""

    real_time_factor: float = 1.0  # simulated seconds per wall second
    lockstep: bool = False  # step as soon as the command arrives instead of at the deadline
    stall_threshold: float = 0.020  # a deadline timer this late means the machine froze
    max_steps: int = 0  # 0 = unlimited
    # when the wait for a command turns hot: 'none' (never: it blocks until DDS delivers the command, and the
    # cores are the solve's and the recorder's), 'earliest' recent answer delay, or 'apex' (at once)
    command_window: str = "none"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.real_time_factor) and self.real_time_factor > 0):
            raise ValueError(f"real_time_factor must be a positive finite number, got {self.real_time_factor!r}")
        if self.max_steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.max_steps!r}")
        if self.command_window not in COMMAND_WINDOWS:
            raise ValueError(f"command_window must be one of {', '.join(COMMAND_WINDOWS)}, got {self.command_window!r}")

    @classmethod
    def from_settings(cls, s) -> LoopConfig:
        """Return the loop timing of a settings snapshot (SimSettings)."""
        return cls(real_time_factor=s.real_time_factor, lockstep=s.lockstep, stall_threshold=s.stall_threshold,
                   max_steps=s.steps, command_window=s.command_window)


@dataclass(frozen=True)
class PublishedApex:
    """An apex to publish now: its content, its physical time, stamp and deadline (node clock, s), the timer delay."""

    apex: Apex
    apex_time: float  # when the hopper was at this apex in simulated real time
    stamp: float  # now: when the message goes out
    deadline: float  # apex_time + the step's budget (a late timer shortens the time left, as in physics)
    delay: float  # s from now until the deadline (0 when it has passed)
    command_due: float  # when the wait for its command turns hot: stamp + the earliest recent answer delay (or
    # stamp; inf: never)


@dataclass(frozen=True)
class CommandVerdict:
    """What became of one received command."""

    accepted: bool
    reason: str = ""  # why it was not taken ('' when accepted, or when it is a duplicate)
    late: bool = False
    step_now: bool = False  # lockstep: fire the deadline at once


@dataclass(frozen=True)
class StepReport:
    """What happened at a deadline: the outcome, whether the miss was a machine stall, and what comes next."""

    outcome: Outcome
    timer_late: float  # s by which the deadline timer fired late
    machine_stall: bool  # a miss while the machine was frozen
    next_delay: float | None  # s until the next apex; None when the run is over
    stamps: Stamps | None = None  # the step's latency stamps (None when no valid command arrived)
    next_due: float | None = None  # node clock: the next apex's physical time (arm the timer for it)


@dataclass
class SimLoop:
    """The step/deadline state machine of the simulator node."""

    sim: Simulator
    cfg: LoopConfig = field(default_factory=LoopConfig)
    schedule: dict[int, np.ndarray] = field(default_factory=dict)  # step -> perturbation applied at that apex
    defaults: ModelDefaults | None = None  # the model's defaults a new settings snapshot is read with

    @classmethod
    def from_settings(cls, s) -> SimLoop:
        """Return the loop, its simulator and its scheduled perturbations of a settings snapshot (SimSettings)."""
        d = ModelDefaults.of(s.model)
        return cls(Simulator(SimConfig.from_settings(s, d)), LoopConfig.from_settings(s),
                   parse_perturb_schedule(s.perturb_schedule), defaults=d)

    def __post_init__(self) -> None:
        self.schedule = dict(self.schedule)
        self.latency = LatencyHistogram()  # apex (physical time) -> command received, s
        self.latency_last: deque[float] = deque(maxlen=1000)  # the raw last values, for benches
        self.timer_lateness = LatencyHistogram()  # how late our own timers fire: the machine's floor
        self.breakdown = Breakdown()
        self.answer_delay = ArrivalEstimate()  # apex published -> its command accepted, the recent ones
        self.machine_stall_misses = 0
        self.late_commands = 0
        self.deadline_lateness_max = 0.0  # s: how late the step was taken after its deadline, at most
        self._awaiting: tuple[int, float] | None = None  # (step, deadline)
        self._received: tuple[tuple[float, float, float, float], str, float, dict] | None = None
        self._rejected = False
        self._apex_time = 0.0  # physical time of the current apex
        self._published = 0.0
        self._due: float | None = None  # physical time of the next apex

    @property
    def finished(self) -> bool:
        """Return True when the run is over (a fall with on_fall=stop, or the step count reached)."""
        m = self.cfg.max_steps
        return self.sim.stopped or bool(m and self.sim.step_index >= m)

    def timer_fired(self, now: float, due: float) -> None:
        """Record how late one of the node's timers fired (s)."""
        self.timer_lateness.add(max(0.0, now - due))

    # ------------------------------------------------------------------ run-time changes
    def reconfigure(self, settings) -> None:
        """Read a new settings snapshot (SimSettings); call between steps (the node does so before an apex).

        Everything is derived again from the snapshot, so a parameter made dynamic in the table is applied
        here without a list of names to keep in step; the start-up-only entries are unchanged by construction.
        """
        if self.defaults is None:
            self.defaults = ModelDefaults.of(self.sim.cfg.model)
        self.cfg = LoopConfig.from_settings(settings)
        self.sim.cfg = SimConfig.from_settings(settings, self.defaults)

    # ------------------------------------------------------------------ apex
    def publish_apex(self, now: float) -> PublishedApex:
        """Return the apex to publish now (a scheduled perturbation applied first) and arm its deadline.

        The apex's physical time is when the previous step said it would be (now for the first apex and
        in lockstep); the deadline counts from it, so a timer that fires late costs the controller time.
        """
        k = self.sim.step_index
        if k in self.schedule:
            self.sim.perturb_now(self.schedule.pop(k))
        a = self.sim.apex()
        apex_time = now if self._due is None or self.cfg.lockstep else min(self._due, now)
        deadline = apex_time + a.budget / self.cfg.real_time_factor
        self._apex_time, self._published = apex_time, now
        self._awaiting = (a.step, deadline)
        self._received, self._rejected = None, False
        due = now + {"earliest": self.answer_delay.earliest(), "apex": 0.0, "none": math.inf}[self.cfg.command_window]
        return PublishedApex(a, apex_time, now, deadline, max(0.0, deadline - now), due)

    def awaiting_command(self, now: float) -> bool:
        """Return True while the current apex's command is awaited at ``now`` (s): published, none taken, before
        its deadline (the node's other callbacks keep out of that window)."""
        return self._awaiting is not None and self._received is None and now <= self._awaiting[1]

    # ------------------------------------------------------------------ commands
    def on_command(self, now: float, step: int, control: tuple[float, float, float, float],
                   controller: str = "", stamps: dict[str, float] | None = None) -> CommandVerdict:
        """Take the step's first valid command received before its deadline; say why any other is not taken.

        ``stamps`` are the controller's (apex_received, solve_started, solve_done, command_published; s).
        """
        if self._awaiting is None or step < self._awaiting[0]:
            self.late_commands += 1
            return CommandVerdict(False, f"late command for step {step} (current {self.sim.step_index})", late=True)
        if self._received is not None:
            return CommandVerdict(False)  # already have this step's command
        reason = self.sim.check(step, control)
        if reason:
            self._rejected = True
            return CommandVerdict(False, reason)
        delay = self.sim.cfg.plant.delay / self.cfg.real_time_factor  # the leg needs this long to act on it
        if now > self._awaiting[1] - delay:
            self.late_commands += 1
            why = "its deadline" if delay == 0 else f"its deadline minus the actuation delay ({delay * 1e3:g} ms)"
            return CommandVerdict(False, f"command for step {step} arrived after {why}", late=True)
        latency = now - self._apex_time
        st = dict(stamps or {}, command_received=now)
        self._received = (tuple(float(v) for v in control), controller, latency, st)
        self.latency.add(latency)
        self.latency_last.append(latency)
        self.answer_delay.add(now - self._published)
        return CommandVerdict(True, step_now=self.cfg.lockstep)

    def on_malformed_command(self) -> None:
        """Count a command whose fields could not be read (it counts as a rejection for this step)."""
        self._rejected = True

    # ------------------------------------------------------------------ deadline
    def on_deadline(self, now: float) -> StepReport | None:
        """Step with the command received (or the fallback); return the report, or None if no apex is pending."""
        if self._awaiting is None:
            return None
        deadline = self._awaiting[1]
        self._awaiting = None
        late = max(0.0, now - deadline)
        self.deadline_lateness_max = max(self.deadline_lateness_max, late)
        stall = False
        stamps = None
        if self._received is not None:
            control, controller, latency, st = self._received
            out = self.sim.advance(control, controller, self._rejected, latency)
            stamps = Stamps(apex_time=self._apex_time, apex_published=self._published, applied=now,
                            **{k: float(v) for k, v in st.items() if k in Stamps.__dataclass_fields__})
            self.breakdown.add(stamps)
        else:
            out = self.sim.advance(None, "", self._rejected)
            if late >= self.cfg.stall_threshold:
                stall = True
                self.machine_stall_misses += 1
        self._due = now if self.cfg.lockstep else self._apex_time + out.duration / self.cfg.real_time_factor
        nxt = None if self.finished else max(0.0, self._due - now)
        return StepReport(out, late, stall, nxt, stamps, None if self.finished else self._due)

    # ------------------------------------------------------------------ summary
    def level(self) -> tuple[int, str]:
        """Return the diagnostic level (OK/WARN/ERROR) and a one-line message of the run so far."""
        c = self.sim.counts
        misses = c["deadline_misses"]
        ratio = misses / max(1, c["steps"])
        level = ERROR if ratio > ERROR_MISS_RATIO else (WARN if misses else OK)
        return level, f"{c['steps']} steps, {c['falls']} falls, {misses} deadline misses"

    def summary(self) -> dict:
        """Return the run's counts and latency / timer-lateness percentiles (ms)."""
        ms = lambda v: None if not math.isfinite(v) else v * 1e3  # noqa: E731
        c = dict(self.sim.counts)
        c.update(late_commands=self.late_commands, latency_p50_ms=ms(self.latency.percentile(50)),
                 latency_p99_ms=ms(self.latency.percentile(99)), latency_max_ms=ms(self.latency.max),
                 latency_n=self.latency.count, machine_stall_misses=self.machine_stall_misses,
                 timer_lateness_p50_ms=ms(self.timer_lateness.percentile(50)),
                 timer_lateness_p99_ms=ms(self.timer_lateness.percentile(99)),
                 timer_lateness_max_ms=ms(self.timer_lateness.max),
                 deadline_lateness_max_ms=ms(self.deadline_lateness_max),
                 final_state=[float(v) for v in self.sim.state],
                 stages=self.breakdown.summary_ms(),
                 latency_ms_last=[round(v * 1e3, 4) for v in self.latency_last])
        c["latency_p99.9_ms"] = ms(self.latency.percentile(99.9))  # the worst cases next to the usual
        return c
