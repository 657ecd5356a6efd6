"""The run-time rules without ROS, on a fake clock: the simulator's step loop and the controller's solve runner."""

import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from slip_core.control.command import Command, Controller
from slip_core.physics.params import PAPER_THETA0
from slip_core.runtime.monitoring import ERROR, OK, WARN
from slip_core.runtime.schedules import parse_lane_schedule, parse_perturb_schedule
from slip_core.runtime.sim_loop import LoopConfig, SimLoop
from slip_core.runtime.simulation import SimConfig, Simulator
from slip_core.runtime.solve_runner import SolveRunner, TransportMargin

NOMINAL = (PAPER_THETA0, 0.0, 10_000.0, 10_000.0)


def make_loop(**cfg) -> SimLoop:
    return SimLoop(Simulator(SimConfig()), LoopConfig(**cfg))


# ---------------------------------------------------------------------------------------- SimLoop
def test_command_before_deadline_is_applied_and_its_latency_recorded():
    loop = make_loop()
    p = loop.publish_apex(100.0)
    assert p.stamp == 100.0 and p.deadline == pytest.approx(100.0 + p.apex.budget)
    v = loop.on_command(100.004, 0, NOMINAL, "nlqr-p2")
    assert v.accepted and not v.step_now
    r = loop.on_deadline(p.deadline)
    assert r.outcome.controller == "nlqr-p2" and not r.outcome.deadline_missed
    assert r.outcome.command_latency == pytest.approx(0.004)
    assert loop.summary()["latency_p50_ms"] == pytest.approx(4.0, rel=1e-3)  # HdrHistogram: 3 digits
    # the next apex comes one step duration after this one, on the node clock
    assert r.next_delay == pytest.approx(100.0 + r.outcome.duration - p.deadline)


def test_late_command_is_not_applied_and_the_step_misses():
    loop = make_loop()
    p = loop.publish_apex(0.0)
    v = loop.on_command(p.deadline + 0.001, 0, NOMINAL)
    assert not v.accepted and v.late and "after its deadline" in v.reason
    r = loop.on_deadline(p.deadline + 0.002)
    assert r.outcome.deadline_missed and r.outcome.controller == "fallback:lqr"
    assert not r.machine_stall  # the timer fired 2 ms late: the machine was awake
    assert loop.summary()["late_commands"] == 1
    assert loop.summary()["deadline_lateness_max_ms"] == pytest.approx(2.0)


def test_command_for_a_past_step_is_late_and_a_duplicate_is_ignored():
    loop = make_loop()
    p = loop.publish_apex(0.0)
    assert loop.on_command(0.001, 0, NOMINAL, "first").accepted
    dup = loop.on_command(0.002, 0, (0.5, 0.0, 1e4, 1e4), "second")
    assert not dup.accepted and dup.reason == ""
    r = loop.on_deadline(p.deadline)
    assert r.outcome.controller == "first"
    loop.publish_apex(1.0)
    old = loop.on_command(1.001, 0, NOMINAL)
    assert not old.accepted and old.late and "late command for step 0" in old.reason


def test_invalid_command_is_rejected_with_its_reason_and_counted():
    loop = make_loop()
    p = loop.publish_apex(0.0)
    v = loop.on_command(0.001, 0, (math.nan, 0.0, 1e4, 1e4))
    assert not v.accepted and v.reason == "non-finite command"
    loop.on_malformed_command()
    r = loop.on_deadline(p.deadline)
    assert r.outcome.rejected and r.outcome.deadline_missed


def test_a_deadline_timer_that_fires_far_too_late_is_a_machine_stall():
    loop = make_loop(stall_threshold=0.020)
    p = loop.publish_apex(0.0)
    r = loop.on_deadline(p.deadline + 0.050)
    assert r.machine_stall and r.timer_late == pytest.approx(0.050)
    assert loop.summary()["machine_stall_misses"] == 1


def test_lockstep_steps_at_once_and_the_run_ends_after_its_steps():
    loop = make_loop(lockstep=True, max_steps=2)
    loop.publish_apex(0.0)
    assert loop.on_command(0.001, 0, NOMINAL).step_now
    r = loop.on_deadline(0.001)
    assert r.next_delay == 0.0
    loop.publish_apex(0.001)
    loop.on_command(0.002, 1, NOMINAL)
    r = loop.on_deadline(0.002)
    assert r.next_delay is None and loop.finished
    assert loop.on_deadline(0.003) is None  # nothing pending


def test_real_time_factor_scales_the_deadline():
    fast = make_loop(real_time_factor=2.0).publish_apex(0.0)
    real = make_loop().publish_apex(0.0)
    assert fast.delay == pytest.approx(real.delay / 2)


def test_scheduled_perturbation_is_applied_once_at_its_step():
    loop = SimLoop(Simulator(SimConfig()), LoopConfig(), {0: np.array([0.5, 0.0])})
    p = loop.publish_apex(0.0)
    assert p.apex.state[1] == pytest.approx(3.0)  # 2.5 + 0.5 m/s
    assert loop.sim.counts["perturbations"] == 1


def test_scheduled_and_random_perturbation_at_the_same_step_draw_once():
    cfg = SimConfig(perturb_every=1, perturb_std=(0.0, 0.05, 0.0, 0.0, 0.0))
    a = SimLoop(Simulator(cfg), LoopConfig(), {1: np.array([0.1, 0.0])})
    b = SimLoop(Simulator(cfg), LoopConfig())
    for loop in (a, b):
        p = loop.publish_apex(0.0)
        loop.on_command(0.001, 0, NOMINAL)
        loop.on_deadline(p.deadline)
    # the same random draw in both; the schedule adds exactly its 0.1 m/s on top
    assert a.publish_apex(1.0).apex.state[1] - b.publish_apex(1.0).apex.state[1] == pytest.approx(0.1)


def _step(loop, t, answer=True, late=0.0):
    """One step on the loop's own schedule: publish at t (+ late), answer 1 ms later; return the next apex time."""
    p = loop.publish_apex(t + late)
    if answer:
        loop.on_command(t + late + 0.001, p.apex.step, loop.sim.last_control, "ctl")
    r = loop.on_deadline(p.deadline)
    return p, r, p.deadline + r.next_delay


def test_diagnostic_level_follows_the_miss_ratio():
    loop = make_loop()
    assert loop.level()[0] == OK
    t = 0.0
    for k in range(40):  # one miss in 40 steps: WARN
        _, _, t = _step(loop, t, answer=k > 0)
    assert loop.level()[0] == WARN
    for _ in range(3):  # more than 5 %: ERROR
        _, _, t = _step(loop, t, answer=False)
    assert loop.level()[0] == ERROR


def test_the_next_apex_keeps_to_the_physical_schedule_and_a_late_timer_is_latency():
    loop = make_loop()
    p0, r0, t1 = _step(loop, 0.0)
    assert t1 == pytest.approx(r0.outcome.duration)  # one step of simulated time after the first apex
    p1, r1, _ = _step(loop, t1, late=0.004)  # the apex timer fired 4 ms late
    assert p1.apex_time == pytest.approx(t1) and p1.stamp == pytest.approx(t1 + 0.004)
    assert p1.deadline == pytest.approx(t1 + p1.apex.budget)  # the deadline does not move with the timer
    assert r1.outcome.command_latency == pytest.approx(0.005)  # measured from the physical apex time
    st = r1.stamps.stages()
    assert st["sim_timer"] == pytest.approx(0.004) and st["apex_to_command"] == pytest.approx(0.005)


def test_the_controllers_stamps_fill_the_breakdown():
    loop = make_loop()
    p = loop.publish_apex(10.0)
    stamps = {"apex_received": 10.0005, "solve_started": 10.0006, "solve_done": 10.0016, "command_published": 10.0018}
    loop.on_command(10.0021, 0, NOMINAL, "nlqr-p2", stamps)
    r = loop.on_deadline(p.deadline)
    st = r.stamps.stages()
    for k, v in {"dds_in": 0.0005, "queue": 0.0001, "solve": 0.001, "publish": 0.0002, "dds_out": 0.0003}.items():
        assert st[k] == pytest.approx(v, abs=1e-9), k
    assert st["apply"] == pytest.approx(p.deadline - 10.0021)
    # the controller node's own share and the rest (the simulator's timer, DDS both ways)
    assert st["in_controller"] == pytest.approx(0.0013, abs=1e-9)
    assert st["timer_and_dds"] == pytest.approx(st["apex_to_command"] - 0.0013, abs=1e-9)
    assert st["timer_and_dds"] == pytest.approx(st["sim_timer"] + st["dds_in"] + st["dds_out"], abs=1e-9)
    stages = loop.summary()["stages"]
    assert stages["in_controller"]["n"] == 1 and stages["in_controller"]["p50"] == pytest.approx(1.3, rel=1e-3)
    assert stages["solve"]["n"] == 1 and stages["solve"]["p50"] == pytest.approx(1.0, rel=1e-3)


def test_loop_config_refuses_nonsense():
    with pytest.raises(ValueError, match="real_time_factor"):
        LoopConfig(real_time_factor=0.0)
    with pytest.raises(ValueError, match="steps"):
        LoopConfig(max_steps=-5)


def test_schedules_parse_and_refuse_with_a_reason():
    assert list(parse_perturb_schedule("3:0.1:0.01, 7:0:0:0.02:0:0")) == [3, 7]
    assert parse_lane_schedule("10:0.2,20:-0.1") == {10: 0.2, 20: -0.1}
    for bad in ("3:0.1", "x:1:2", "-1:0:0", "2:nan:0"):
        with pytest.raises(ValueError, match="perturb_schedule item"):
            parse_perturb_schedule(bad)
    with pytest.raises(ValueError, match="lane_change item"):
        parse_lane_schedule("10")


# ------------------------------------------------------------------------------------ SolveRunner
class Clock:
    """A fake clock: the runner's node clock and perf clock both read it."""

    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def cmd(name: str, fallback: bool = False) -> Command:
    return Command.from_control((0.35, 0.0, 1e4, 1e4), controller=name, predicted_state=np.zeros(2), predicted_cost=0.0,
                                solve_time=0.0, fallback=fallback)


class Ctl(Controller):
    """A controller whose solve advances the fake clock by ``cost`` seconds (or raises)."""

    def __init__(self, clock: Clock, name: str, cost: float = 0.0, error: Exception | None = None) -> None:
        self.clock, self.name, self.cost, self.error = clock, name, cost, error
        self.calls = 0

    def solve(self, state, budget=math.inf) -> Command:
        self.calls += 1
        self.clock.t += self.cost
        if self.error:
            raise self.error
        return cmd(self.name)


class Deferred:
    """A submit that holds solves until the test runs them: the worker thread, under the test's control."""

    def __init__(self) -> None:
        self.jobs = []

    def __call__(self, solve, done) -> None:
        self.jobs.append((solve, done))

    def run(self, i: int = 0) -> None:
        solve, done = self.jobs.pop(i)
        try:
            c = solve()
        except Exception as e:  # noqa: BLE001
            done(None, e)
            return
        done(c, None)


def make_runner(clock, controller, margin=0.005):
    published, watchdogs = [], []
    submit = Deferred()
    r = SolveRunner(controller, Ctl(clock, "fallback"), published.append, watchdogs.append, TransportMargin(margin),
                    now=clock, perf=clock, submit=submit)
    return r, published, watchdogs, submit


def test_solve_in_time_is_published_with_the_watchdog_armed_at_the_budget():
    clock = Clock()
    r, pub, dogs, sub = make_runner(clock, Ctl(clock, "nlqr-p2", cost=0.002))
    r.on_apex(0, [2.5, 1.075], stamp=clock.t - 0.001, deadline=clock.t + 0.100)
    assert dogs == [pytest.approx(0.095)]  # 100 ms left minus the 5 ms transport margin
    sub.run()
    assert len(pub) == 1 and pub[0].command.controller == "nlqr-p2"
    assert not pub[0].fallback and not pub[0].missed
    assert pub[0].elapsed == pytest.approx(0.002) and pub[0].latency == pytest.approx(0.003)
    r.on_watchdog()  # the timer firing after the answer changes nothing
    assert len(pub) == 1 and r.monitor.counts["commands"] == 1


def test_the_runner_is_answering_from_the_hand_off_until_the_answer_or_the_watchdog():
    """What the controller node holds its diagnostics for: a solve on the worker, from the apex to its answer."""
    clock = Clock()
    r, pub, _, sub = make_runner(clock, Ctl(clock, "nlqr-exact", cost=0.002))
    assert not r.answering()
    r.on_apex(0, [2.5, 1.075], stamp=clock.t, deadline=clock.t + 0.1)
    assert r.answering() and pub == []
    sub.run()
    assert not r.answering() and len(pub) == 1
    r.on_apex(1, [2.5, 1.075], stamp=clock.t, deadline=clock.t + 0.1)
    assert r.answering()
    clock.t += 0.095
    r.on_watchdog()  # the fallback answers: the solve still running on the worker holds nothing up
    assert not r.answering() and pub[-1].fallback
    inline = SolveRunner(Ctl(clock, "nlqr-p2"), Ctl(clock, "fallback"), pub.append, lambda s: None,
                         TransportMargin(0.005), now=clock, perf=clock, inline=True)
    inline.on_apex(0, [2.5, 1.075], stamp=clock.t, deadline=clock.t + 0.1)
    assert not inline.answering()  # answered in the callback


def test_watchdog_firing_publishes_the_fallback_and_drops_the_late_solve():
    clock = Clock()
    r, pub, _, sub = make_runner(clock, Ctl(clock, "nlqr-exact", cost=0.2))
    r.on_apex(0, [2.5, 1.075], stamp=clock.t, deadline=clock.t + 0.1)
    clock.t += 0.095
    r.on_watchdog()
    assert len(pub) == 1 and pub[0].fallback and pub[0].missed
    assert pub[0].command.controller == "fallback" and "overran" in pub[0].reason
    sub.run()  # the solve finishes after the watchdog: never published
    assert len(pub) == 1 and r.monitor.counts["misses"] == 1


def test_answer_after_its_budget_but_before_the_watchdog_is_flagged_missed():
    clock = Clock()
    r, pub, _, sub = make_runner(clock, Ctl(clock, "nlqr-exact", cost=0.2))
    r.on_apex(0, [2.5, 1.075], stamp=clock.t, deadline=clock.t + 0.1)
    sub.run()
    assert pub[0].missed and not pub[0].fallback and pub[0].reason == "answered after its budget"


def test_a_newer_apex_supersedes_the_one_still_being_solved():
    clock = Clock()
    r, pub, _, sub = make_runner(clock, Ctl(clock, "nlqr-p2", cost=0.001))
    r.on_apex(0, [2.5, 1.075], stamp=clock.t, deadline=clock.t + 0.1)
    clock.t += 0.3
    r.on_apex(1, [2.4, 1.07], stamp=clock.t, deadline=clock.t + 0.1)
    sub.run(0)  # step 0's solve ends now: superseded, dropped
    sub.run(0)
    assert [a.job.step for a in pub] == [1]


def test_no_time_left_when_the_apex_arrives_gives_the_fallback_without_solving():
    clock = Clock()
    ctl = Ctl(clock, "nlqr-p2")
    r, pub, dogs, sub = make_runner(clock, ctl)
    r.on_apex(0, [2.5, 1.075], stamp=clock.t - 0.2, deadline=clock.t + 0.003)  # 3 ms left, 5 ms margin
    assert pub[0].fallback and "no time left" in pub[0].reason
    assert dogs == [] and sub.jobs == [] and ctl.calls == 0


def test_solver_error_is_answered_by_the_fallback():
    clock = Clock()
    r, pub, _, sub = make_runner(clock, Ctl(clock, "nlqr-p2", error=RuntimeError("boom")))
    r.on_apex(0, [2.5, 1.075], stamp=clock.t, deadline=clock.t + 0.1)
    sub.run()
    assert pub[0].fallback and "RuntimeError: boom" in pub[0].reason


def test_non_finite_apex_is_counted_as_bad_input_and_still_answered():
    clock = Clock()
    r, pub, _, sub = make_runner(clock, Ctl(clock, "nlqr-p2"))
    r.on_apex(0, [math.nan, 1.075], stamp=clock.t, deadline=clock.t + 0.1)
    sub.run()
    assert r.monitor.counts["bad_inputs"] == 1 and len(pub) == 1


def test_transport_margin_grows_to_the_measured_delivery_p99_but_at_most_half_the_time_left():
    m = TransportMargin(0.005, window=200, min_samples=20)
    for _ in range(19):
        assert m.update(0.012, 0.1) == 0.005  # too few samples: the floor
    assert m.update(0.012, 0.1) == pytest.approx(0.012)
    assert m.update(0.012, 0.016) == pytest.approx(0.008)  # half of the 16 ms left
    assert m.update(5.0, 0.1) == pytest.approx(0.012)  # not a delivery delay: ignored


def test_a_bounded_controller_is_answered_inline_without_watchdog_or_worker():
    clock = Clock()
    ctl = Ctl(clock, "nlqr-p2", cost=0.0005)
    ctl.bounded = True
    published, dogs = [], []
    r = SolveRunner(ctl, Ctl(clock, "fallback"), published.append, dogs.append, TransportMargin(0.005),
                    now=clock, perf=clock)
    assert r.inline and r.submit is None
    r.on_apex(0, [2.5, 1.075], stamp=clock.t - 0.001, deadline=clock.t + 0.1, received=clock.t)
    assert dogs == [] and len(published) == 1 and not published[0].fallback
    job = published[0].job
    assert job.solve_done - job.solve_started == pytest.approx(0.0005) and job.solve_started == job.received


def test_an_inline_solver_error_is_answered_by_the_fallback():
    clock = Clock()
    ctl = Ctl(clock, "nlqr-p2", error=ValueError("bad"))
    published = []
    r = SolveRunner(ctl, Ctl(clock, "fallback"), published.append, lambda b: None, TransportMargin(0.005),
                    now=clock, perf=clock, inline=True)
    r.on_apex(0, [2.5, 1.075], stamp=clock.t, deadline=clock.t + 0.1)
    assert published[0].fallback and "ValueError: bad" in published[0].reason


def test_busy_poll_window_and_period_estimate():
    from slip_core.runtime.spin import BusyPoll, PeriodEstimate

    bp = BusyPoll(lead=0.002, idle=0.1)
    assert bp.timeout(5.0) == 0.1  # no window: block
    bp.expect(at=5.3, until=5.5)
    assert bp.timeout(5.0) == pytest.approx(0.1) and bp.timeout(5.25) == pytest.approx(0.048)
    assert bp.timeout(5.299) == 0.0 and bp.timeout(5.4) == 0.0
    bp.clear(5.4)  # it came inside the window, after 0.102 s of polling
    assert bp.timeout(5.4) == 0.1
    bp.expect(at=6.3, until=6.5)
    bp.clear(6.25)  # it came before its window opened: the node was blocking
    bp.expect(at=7.3, until=7.5)
    bp.clear(7.6)  # it came after the window had closed
    bp.clear(8.0)  # it came with no window at all (no period yet)
    assert bp.summary() == {"events_in_poll_window": "1/4", "poll_ms_per_event": pytest.approx((102 + 202) / 4)}
    pe = PeriodEstimate()
    assert math.isnan(pe.add(1.0))
    assert pe.add(1.3) == pytest.approx(0.3)
    pe.add(10.0)  # a pause, not a period
    assert pe.period == pytest.approx(0.3)


def test_arrival_estimate_opens_the_command_window_at_the_earliest_recent_answer():
    from slip_core.runtime.spin import ArrivalEstimate, BusyPoll

    est = ArrivalEstimate(window=3)
    assert est.earliest() == 0.0  # nothing yet: the window opens with the apex
    for d in (0.009, 0.008, 0.011, -1.0, 5.0):  # the last two are not delays
        est.add(d)
    assert est.earliest() == 0.008
    est.add(0.010)  # 0.009 leaves the window, 0.008 is still in it
    assert est.earliest() == 0.008
    est.add(0.012)
    assert est.earliest() == 0.010
    bp = BusyPoll(lead=0.002)
    bp.expect(at=1.0 + est.earliest(), until=1.02)  # apex published at 1.0
    assert bp.timeout(1.001) == pytest.approx(0.007) and bp.timeout(1.0085) == 0.0
    # the simulator loop keeps it: a command accepted 9 ms after its apex went out makes the next one due then
    loop = make_loop(command_window="earliest")
    p = loop.publish_apex(10.0)
    assert p.command_due == 10.0  # no answer yet: due at once
    loop.on_command(10.009, 0, NOMINAL, "nlqr-exact")
    r = loop.on_deadline(p.deadline)
    p2 = loop.publish_apex(r.next_due)
    assert p2.command_due == pytest.approx(p2.stamp + 0.009)
    at_apex = SimLoop(Simulator(SimConfig()), LoopConfig(command_window="apex"))
    p = at_apex.publish_apex(10.0)
    at_apex.on_command(10.009, 0, NOMINAL, "nlqr-exact")
    p2 = at_apex.publish_apex(at_apex.on_deadline(p.deadline).next_due)
    assert p2.command_due == p2.stamp
    # the default never turns hot: the simulator blocks until DDS delivers the command
    never = make_loop()
    p = never.publish_apex(10.0)
    never.on_command(10.009, 0, NOMINAL, "nlqr-exact")
    p2 = never.publish_apex(never.on_deadline(p.deadline).next_due)
    assert p.command_due == p2.command_due == math.inf
    bp.expect(at=p2.command_due, until=p2.deadline)
    assert bp.timeout(p2.stamp) == bp.idle  # blocks (up to the idle cap) right up to the deadline
    with pytest.raises(ValueError, match="command_window must be one of earliest, apex, none"):
        LoopConfig(command_window="soon")


@pytest.mark.parametrize("fallback", ["lqr", "nominal", "hold_last"])
def test_simulator_fallback_after_the_controller_is_gone(fallback):
    """100 steps, the controller answers the first 10 only. The one-step LQR fallback keeps the hopper
    up from the reset state (2.5, 1.075) under perturbations; a constant 20 deg falls again and again."""
    cfg = SimConfig(fallback=fallback, perturb_every=5, perturb_std=(0.0, 0.05, 0.0, 0.0, 0.005))
    loop = SimLoop(Simulator(cfg), LoopConfig())
    t = 0.0
    for k in range(100):
        p = loop.publish_apex(t)
        if k < 10:
            from slip_core.control.factory import fallback_for
            from slip_core.physics.params import PAPER_2D

            c = fallback_for("2d", PAPER_2D).solve(p.apex.state[[1, 4]])
            loop.on_command(t + 0.001, k, c.control(), "dlqr")
        r = loop.on_deadline(p.deadline)
        t = p.deadline + r.next_delay
    falls = loop.sim.counts["falls"]
    assert loop.sim.counts["deadline_misses"] == 90
    if fallback == "lqr":
        assert falls == 0
    else:
        assert falls > 10  # the constant angle falls from the reset state at once, again and again


def test_freeze_probe_sees_a_stopped_machine_and_misses_are_attributed_by_it(tmp_path):
    """The probe, at SCHED_FIFO 99 as the bench runs it, is SIGSTOPped for 80 ms (as a frozen machine stops
    every process): it records a freeze covering that window; a miss whose step window overlaps it is the
    machine's, any other the stack's. Where the OS refuses the priority it probes anyway and says why."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    from slip_core.reports.freeze_probe import Freeze, attribute_misses, read_freezes

    out = tmp_path / "freezes.json"
    p = subprocess.Popen([sys.executable, "-m", "slip_core.reports.freeze_probe", str(out), "--priority", "99"])
    # imported and probing: as root the probe takes SCHED_FIFO just before its loop, so wait for that (a fixed 1 s
    # sleep lost the race once under load: the stop came before the loop, and no freeze was seen); else wait 1 s
    deadline = time.monotonic() + (30.0 if os.geteuid() == 0 else 1.0)
    while os.sched_getscheduler(p.pid) != os.SCHED_FIFO and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.05)  # into the loop
    fifo = os.sched_getscheduler(p.pid) == os.SCHED_FIFO
    p.send_signal(signal.SIGSTOP)
    stopped = time.time()  # the probe is stopped from here (the signal is sent) ...
    time.sleep(0.08)
    resumed = time.time()  # ... to here at least: the test itself may be preempted around either read
    p.send_signal(signal.SIGCONT)
    time.sleep(0.2)
    p.terminate()
    assert p.wait(timeout=10) == 0
    freezes = read_freezes(str(out))
    # the freeze was due (last wake-up + 1 ms) before the stop took hold, and the probe woke after it resumed;
    # 2 ms for the stop to land on the probe's CPU after kill() returns (an interrupt to that CPU)
    assert any(f.start <= stopped + 0.002 and f.end >= resumed and f.end - f.start >= 0.07 for f in freezes), freezes
    written = json.loads(out.read_text())
    assert written["wakeups"] > 100
    # root (as the nodes run here and in CI) takes SCHED_FIFO; anyone else is refused in one line and probes anyway
    assert fifo == (os.geteuid() == 0)
    assert written["scheduler"] == "SCHED_FIFO 99" if fifo else written["scheduler"].startswith(
        "normal (refused: sched_priority=99")
    fz = [Freeze(10.0, 10.03)]
    att = attribute_misses([(9.99, 10.2), (10.5, 10.7), (9.8, 10.0)], fz)
    assert att == {"misses": 3, "machine": 1, "stack": 2}  # touching the window's edge is not overlapping


# ---------------------------------------------------------------------------------------- the apex on the clock
def test_the_apex_is_waited_for_on_the_clock_and_other_callbacks_keep_out_of_its_guard():
    from slip_core.runtime.apex_clock import ApexClock

    c = ApexClock(spin=0.002, guard=0.005)
    assert not c.spin_now(0.0) and not c.quiet(0.0) and c.cap(0.0, 0.1) == 0.1  # nothing due
    c.arm(10.0)
    assert c.cap(9.9, 0.1) == pytest.approx(0.095) and not c.guarding(9.9)  # the wait ends where the guard starts
    assert c.cap(9.995, 0.1) == pytest.approx(0.003) and c.guarding(9.995)  # then where the clock wait starts
    assert c.cap(9.0, 0.1) == 0.1
    assert not c.quiet(9.99) and c.quiet(9.996) and not c.spin_now(9.997) and c.spin_now(9.9985)
    assert c.quiet(9.99, expected=0.006)  # a callback that takes 6 ms would still run at the guard
    assert c.cap(9.999, 0.1) == 0.0
    c.clear()
    assert not c.spin_now(10.0) and not c.guarding(10.0)


def test_a_deferring_callback_skips_the_time_before_an_expected_apex_but_not_an_apex_that_never_comes():
    from slip_core.runtime.apex_clock import ApexClock, CallbackLog

    now, ran = [0.0], []
    c, log = ApexClock(guard=0.005), CallbackLog()
    cb = c.deferring("diagnostics", lambda: ran.append(now[0]), log, lambda: now[0], overdue=0.05)
    for t in (1.0, 1.5):  # slow diagnostics: its p99 in the log widens the window it keeps out of
        log.ran("diagnostics", t, t + 0.02)
    c.arm(10.0)
    for t in (9.9, 9.98, 9.99, 10.0, 10.03, 10.06):
        now[0] = t
        cb()
    # 9.98 and later: it would still run at the guard (20 ms + 5 ms before the apex); once the apex is 50 ms
    # overdue (a run that ended, a pause) it runs again instead of waiting forever
    assert ran == [9.9, 10.06]
    assert log.deferred == {"diagnostics": 4} and log.summary()["deferred_ticks"] == {"diagnostics": 4}
    assert log.busy["diagnostics"].count == 2 + 2  # its runs are timed; a skipped tick is not a 0 ms run
    c.clear()
    now[0] = 11.0
    cb()
    assert ran[-1] == 11.0  # nothing expected: it runs


def test_a_deferring_callback_also_keeps_out_of_a_held_window():
    from slip_core.runtime.apex_clock import ApexClock, CallbackLog

    asked, ran = [], []
    c, log = ApexClock(), CallbackLog()
    t = [5.0]

    def held(now: float) -> bool:
        asked.append(now)
        return now < 6.0

    cb = c.deferring("markers", lambda: ran.append(1), log, lambda: t[0], hold=held)
    cb()  # the simulator awaits a command at 5.0: skipped
    t[0] = 6.0
    cb()
    assert ran == [1] and log.deferred == {"markers": 1}
    assert asked == [5.0, 6.0]  # asked at the clock reading that decides the tick


def test_the_simulator_loop_awaits_a_command_from_the_apex_until_one_is_taken_or_the_deadline_passes():
    from slip_core.runtime.sim_loop import SimLoop
    from slip_core.runtime.simulation import SimConfig, Simulator

    loop = SimLoop(Simulator(SimConfig()))
    assert not loop.awaiting_command(0.0)  # no apex published yet
    p = loop.publish_apex(100.0)
    assert loop.awaiting_command(100.0) and not loop.awaiting_command(p.deadline + 1e-6)
    theta, _, kc, kd = loop.sim.fallback_control()
    assert loop.on_command(100.002, p.apex.step, (theta, 0.0, kc, kd)).accepted
    assert not loop.awaiting_command(100.003)  # taken: the window closes


def test_a_late_apex_names_the_callback_it_waited_behind():
    from slip_core.runtime.apex_clock import NO_CALLBACK, CallbackLog
    from slip_core.runtime.spin import spin_until

    log = CallbackLog(late_threshold=0.0005)
    log.ran("diagnostics", 9.990, 9.992)
    log.ran("markers", 9.9995, 10.004)  # ran over the apex's due time
    assert log.attribute(10.0, 10.0002) == ""  # on time: nothing to name
    assert log.attribute(10.0, 10.004) == "markers"
    assert log.attribute(20.0, 20.003) == NO_CALLBACK  # late, and nothing ran: the wait itself
    s = log.summary()
    late = s["late_apex_causes"]["markers"]
    assert late["n"] == 1 and late["max"] == pytest.approx(4.0, rel=1e-3)  # HdrHistogram: 3 significant digits
    assert s["callbacks_ms"]["markers"]["max"] == pytest.approx(4.5, rel=1e-3)
    assert set(s["callbacks_ms"]) == {"diagnostics", "markers"}
    assert log.expected("markers") == pytest.approx(0.0045, rel=1e-3) and log.expected("never") == 0.0
    t = iter([0.0, 0.5, 0.9, 1.2])
    assert spin_until(1.0, lambda: next(t)) == 1.2  # returns the first clock reading at or past the time


def test_a_late_apex_is_named_for_where_its_threads_time_went_and_each_callback_counts_its_time_off_the_cpu():
    from slip_core.runtime.apex_clock import (
        EXECUTOR,
        NO_CALLBACK,
        OFF_CPU,
        PREEMPTED,
        STOLEN,
        ApexClock,
        CallbackLog,
    )
    from slip_core.runtime.thread_clock import ThreadMark, WaitSplit, split

    cpu, queued = [0.0], [0.0]
    log = CallbackLog(late_threshold=0.0005, cpu_clock=lambda: cpu[0], queue_clock=lambda: queued[0])
    log.ran("markers", 9.9995, 10.004)
    # a clock wait of 6 ms that ended 4 ms late (wall, CPU, queued, CPU in callbacks; s)
    assert log.attribute(10.0, 10.004, WaitSplit(0.006, 0.003, 0.0025, 0.0)) == PREEMPTED  # another thread had it
    assert log.attribute(10.0, 10.004, WaitSplit(0.006, 0.003, 0.0, 0.0)) == STOLEN  # off it, never queued: steal
    assert log.attribute(10.0, 10.004, WaitSplit(0.006, 0.003, math.nan, 0.0)) == OFF_CPU  # no run queue: no split
    assert log.attribute(10.0, 10.004, WaitSplit(0.006, 0.005, 0.0, 0.0)) == "markers"  # on the CPU: what overlapped
    assert log.attribute(20.0, 20.004, WaitSplit(0.006, 0.006, 0.0, 0.0)) == NO_CALLBACK
    # an executor wait of 50 ms that returned 4 ms late: asleep is not stolen; on the CPU outside callbacks is the
    # executor's own work; on it inside them is the callback's (overlap), as is queued time first of all
    assert log.attribute(20.0, 20.004, WaitSplit(0.050, 0.001, 0.0, 0.0), spun=False) == NO_CALLBACK
    assert log.attribute(20.0, 20.004, WaitSplit(0.050, 0.004, 0.0, 0.0), spun=False) == EXECUTOR
    assert log.attribute(20.0, 20.004, WaitSplit(0.050, 0.004, 0.0, 0.004), spun=False) == NO_CALLBACK
    assert log.attribute(20.0, 20.004, WaitSplit(0.050, 0.001, 0.003, 0.0), spun=False) == PREEMPTED
    assert log.attribute(10.0, 10.004, WaitSplit(0.050, 0.004, 0.0, 0.0), spun=False) == "markers"
    now = [1.0]

    def work() -> None:  # 5 ms of wall time, 2 ms of it on the CPU, 1 ms queued behind another thread
        now[0] += 0.005
        cpu[0] += 0.002
        queued[0] += 0.001

    before = log.mark(now[0])
    log.timed("diagnostics", work, lambda: now[0])()
    after = log.mark(now[0])
    # its CPU time counts as a callback's; the wall times (1.005 - 1.0) are within half an ulp of 1.0 of 5 ms
    w = split(before, after)
    assert tuple(w) == pytest.approx((0.005, 0.002, 0.001, 0.002), abs=math.ulp(1.0))
    assert w.not_queued == pytest.approx(0.002, abs=math.ulp(1.0))
    assert isinstance(before, ThreadMark) and before.in_callbacks == 0.0
    s = log.summary()
    assert s["callbacks_off_cpu_ms"]["diagnostics"]["max"] == pytest.approx(3.0, rel=1e-3)
    assert s["callbacks_preempted_ms"]["diagnostics"]["max"] == pytest.approx(1.0, rel=1e-3)
    assert "markers" not in s["callbacks_off_cpu_ms"]  # recorded without a CPU time: no claim about it
    assert s["late_apex_causes"][PREEMPTED]["n"] == 2 and s["late_apex_causes"][STOLEN]["n"] == 1
    c = ApexClock.leading(0.010)
    # others keep out 3 ms before it; 0.010 + 0.003 in float64: two rounded literals and one rounded sum, each
    # within half an ulp of 0.013, so within 2 ulps in all
    assert c.spin == 0.010 and c.guard == pytest.approx(0.013, abs=2 * math.ulp(0.013))


# ---------------------------------------------------------------------------------------- real-time scheduling
def test_real_time_settings_reach_every_thread_or_are_refused_in_one_line():
    import errno

    from slip_core.runtime.realtime import OsCalls, RealtimeRefused, RealtimeSettings, apply_realtime

    seen = []
    calls = OsCalls(threads=lambda: [11, 12], set_fifo=lambda t, p: seen.append(("fifo", t, p)),
                    set_affinity=lambda t, c: seen.append(("cpus", t, tuple(sorted(c)))),
                    available_cpus=lambda: {0, 1}, lock_memory=lambda: seen.append(("mlock",)))
    assert apply_realtime(RealtimeSettings(calls=calls)) == [] and seen == []  # all off by default
    done = apply_realtime(RealtimeSettings(80, True, "1", calls=calls))
    assert done == ["CPUs [1]", "memory locked", "SCHED_FIFO 80"]
    assert seen == [("cpus", 11, (1,)), ("cpus", 12, (1,)), ("mlock",), ("fifo", 11, 80), ("fifo", 12, 80)]

    def refuse(*_):
        raise PermissionError(errno.EPERM, "Operation not permitted")

    for settings, why in [(RealtimeSettings(80, calls=OsCalls(threads=lambda: [1], set_fifo=refuse)),
                           "sched_priority=80: the OS refuses SCHED_FIFO (needs CAP_SYS_NICE"),
                          (RealtimeSettings(lock_memory=True, calls=OsCalls(lock_memory=refuse)),
                           "lock_memory=true: the OS refuses mlockall (Operation not permitted"),
                          (RealtimeSettings(cpus="5", calls=OsCalls(available_cpus=lambda: {0, 1})),
                           "cpu_affinity='5': this machine has CPUs [0, 1], not [5]")]:
        with pytest.raises(RealtimeRefused) as e:
            apply_realtime(settings)
        assert e.value.strerror.startswith(why) and "\n" not in e.value.strerror


def test_main_thread_cpu_pins_the_calling_thread_alone_and_a_thread_it_starts_takes_the_node_cpus_back():
    """Real OS calls on a thread of this process: the pin reaches the caller only, and a worker it starts (which
    inherits the pin) takes back every CPU the process's threads have between them."""
    import threading

    from slip_core.runtime.realtime import OsCalls, RealtimeRefused, RealtimeSettings, apply_realtime, take_node_cpus

    every = os.sched_getaffinity(0)
    if len(every) < 2:
        pytest.skip("one CPU: a pin to it changes nothing")
    seen: dict[str, object] = {}

    def main_thread() -> None:
        seen["done"] = apply_realtime(RealtimeSettings(main_thread=str(min(every))))
        seen["main"] = os.sched_getaffinity(0)

        def worker() -> None:
            seen["inherited"] = os.sched_getaffinity(0)
            seen["taken"] = take_node_cpus()
            seen["worker"] = os.sched_getaffinity(0)

        w = threading.Thread(target=worker)
        w.start()
        w.join()

    t = threading.Thread(target=main_thread)
    t.start()
    t.join()
    assert seen["done"] == [f"main thread on CPU {min(every)}"] and seen["main"] == {min(every)}
    assert os.sched_getaffinity(0) == every  # the test's own thread is as it was
    assert seen["inherited"] == {min(every)} and seen["taken"] == seen["worker"] == every
    touched = []  # a CPU outside the node's own affinity: refused before anything is applied
    calls = OsCalls(threads=lambda: [7], available_cpus=lambda: {0, 1}, set_affinity=lambda t, c: touched.append(t))
    with pytest.raises(RealtimeRefused) as e:
        apply_realtime(RealtimeSettings(cpus="1", main_thread="0", calls=calls))
    assert e.value.strerror == "main_thread_cpu='0': CPU 0 is not one of the node's CPUs [1]" and touched == []


def test_main_thread_cpu_auto_puts_the_two_main_threads_apart_and_pins_nothing_on_one_cpu():
    from slip_core.runtime.realtime import OsCalls, RealtimeRefused, RealtimeSettings, apply_realtime, main_thread_cpu

    assert (main_thread_cpu("auto", "sim", {0, 1, 2, 3}), main_thread_cpu("auto", "controller", {0, 1, 2, 3})) == (0, 3)
    assert main_thread_cpu("auto", "sim", {2, 5}) == 2 and main_thread_cpu("auto", "controller", {2, 5}) == 5
    assert main_thread_cpu("auto", "sim", {1}) == main_thread_cpu("auto", "controller", {1}) == -1  # one CPU
    assert main_thread_cpu("any", "sim", {0, 1}) == -1 and main_thread_cpu("3", "controller", {0, 1}) == 3
    with pytest.raises(ValueError, match="main_thread_cpu 'x1': expected 'auto', 'any' or a CPU number"):
        main_thread_cpu("x1", "sim", {0, 1})
    pinned = []
    calls = OsCalls(threads=lambda: [7, 8], this_thread=lambda: 7, process_cpus=lambda: {0, 1},
                    set_affinity=lambda t, c: pinned.append((t, c)), available_cpus=lambda: {0, 1})
    for role, cpu in (("sim", 0), ("controller", 1)):  # the default, on a node of two CPUs
        pinned.clear()
        assert apply_realtime(RealtimeSettings(main_thread="auto", role=role, calls=calls)) == [
            f"main thread on CPU {cpu}"] and pinned == [(7, {cpu})]
    pinned.clear()  # with cpu_affinity naming one CPU, auto pins nothing more
    assert apply_realtime(RealtimeSettings(cpus="1", main_thread="auto", calls=calls)) == ["CPUs [1]"]
    assert pinned == [(7, {1}), (8, {1})]
    with pytest.raises(RealtimeRefused, match="main_thread_cpu 'one': expected"):
        apply_realtime(RealtimeSettings(main_thread="one", calls=calls))


def test_the_node_cpus_a_worker_takes_skip_a_thread_that_has_ended():
    from slip_core.runtime.realtime import OsCalls, take_node_cpus

    set_to = []

    def affinity(tid: int) -> set[int]:
        if tid == 12:
            raise ProcessLookupError(tid)
        return {0} if tid == 11 else {1, 2}

    calls = OsCalls(threads=lambda: [11, 12, 13], get_affinity=affinity, this_thread=lambda: 14,
                    set_affinity=lambda t, c: set_to.append((t, c)))
    assert take_node_cpus(calls) == {0, 1, 2} and set_to == [(14, {0, 1, 2})]


def test_the_recorder_can_run_every_thread_under_sched_idle_even_one_that_has_ended():
    from slip_core.runtime.realtime import OsCalls, run_in_background

    seen = []

    def set_idle(tid: int) -> None:
        if tid == 12:
            raise ProcessLookupError(tid)  # the thread ended since it was listed
        seen.append(tid)

    assert run_in_background(OsCalls(threads=lambda: [11, 12, 13], set_idle=set_idle)) == "SCHED_IDLE"
    assert seen == [11, 13]


def _in_a_child(code: str) -> subprocess.CompletedProcess:
    """Return the run of ``python -c code`` (what would change the test process itself runs in a child)."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_sched_idle_reaches_every_thread_and_one_started_later():
    """The real call, in a child process (the test's own would stay at SCHED_IDLE)."""
    code = ("import os, threading; from slip_core.runtime.realtime import run_in_background; run_in_background(); "
            "out = []; t = threading.Thread(target=lambda: out.append(os.sched_getscheduler(0))); t.start(); t.join(); "
            "print(os.sched_getscheduler(0) == os.SCHED_IDLE, out[0] == os.SCHED_IDLE)")
    r = _in_a_child(code)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["True", "True"]


def test_a_priority_boost_raises_the_thread_over_its_section_only_and_is_off_where_refused():
    import errno

    from slip_core.runtime.realtime import PriorityBoost

    state = {"policy": (os.SCHED_OTHER, 0)}
    calls = []

    def set_policy(policy: int, priority: int) -> None:
        calls.append((policy, priority))
        state["policy"] = (policy, priority)

    off = PriorityBoost(0, get_policy=lambda: state["policy"], set_policy=set_policy)
    with off.section():
        pass
    assert calls == [] and off.check() == "" and off.describe() == "off"
    b = PriorityBoost(50, get_policy=lambda: state["policy"], set_policy=set_policy)
    assert b.check() == "" and calls == [(os.SCHED_FIFO, 50), (os.SCHED_OTHER, 0)] and b.sections == 0
    calls.clear()
    with b.section():
        assert state["policy"] == (os.SCHED_FIFO, 50)
        b.enter()  # nested: the outer section holds it
        b.leave()  # an inner leave puts the policy back: the section ends here
        assert state["policy"] == (os.SCHED_OTHER, 0)
    assert calls == [(os.SCHED_FIFO, 50), (os.SCHED_OTHER, 0)] and b.sections == 1
    calls.clear()
    with pytest.raises(KeyError), b.section():  # a section that raises still puts the policy back
        {}["missing"]
    assert state["policy"] == (os.SCHED_OTHER, 0) and b.sections == 2
    even = PriorityBoost(50, "even", get_policy=lambda: state["policy"], set_policy=set_policy)
    calls.clear()
    for k in range(4):  # the same-run A/B: even steps boosted, odd ones their control
        with even.section(k):
            assert state["policy"] == ((os.SCHED_FIFO, 50) if k % 2 == 0 else (os.SCHED_OTHER, 0))
    assert even.sections == 2 and even.describe() == "SCHED_FIFO 50, even steps" and len(calls) == 4
    with pytest.raises(ValueError, match="boost_steps='odd': expected one of all, even"):
        PriorityBoost(50, "odd")
    state["policy"] = (os.SCHED_FIFO, 60)  # sched_priority above the boost: left as it is
    calls.clear()
    with b.section():
        assert state["policy"] == (os.SCHED_FIFO, 60)
    assert calls == [] and b.sections == 2

    def refuse(*_):
        raise PermissionError(errno.EPERM, "Operation not permitted")

    state["policy"] = (os.SCHED_OTHER, 0)
    r = PriorityBoost(50, get_policy=lambda: state["policy"], set_policy=refuse)
    why = r.check()
    assert why.startswith("boost_priority=50: the OS refuses SCHED_FIFO") and "\n" not in why
    assert not r.on and r.describe() == "refused by the OS"
    ran = []
    with r.section():  # off now: the body runs at the normal scheduler, no call is tried again
        ran.append(1)
    assert ran == [1] and r.sections == 0


def test_the_boost_reaches_the_real_threads_that_solve_and_answer_and_leaves_them_after():
    """The real calls, in a child (as root here; where the OS refuses, the refusal is one line and nothing moved):
    the runner's solve and its answer run boosted, in the callback (inline) and on the worker alike."""
    code = """
import math, os, threading
from slip_core.control.command import Command
from slip_core.runtime.realtime import PriorityBoost
from slip_core.runtime.solve_runner import SolveRunner, TransportMargin
def policy(): return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
class C:
    name, bounded, presolves = "c", False, False
    def __init__(self, seen): self.seen = seen
    def solve(self, state, budget=math.inf):
        self.seen.append(("solve", threading.get_ident(), policy()))
        return Command.from_control((0.1, 0, 1, 1), controller="c", predicted_state=[0, 0], predicted_cost=0,
                                    solve_time=0)
b = PriorityBoost(50)
why, out = b.check(), {}
for inline in (True, False):
    seen, done = [], threading.Event()
    def publish(a, seen=seen, done=done):
        seen.append(("answer", threading.get_ident(), policy()))
        done.set()
    r = SolveRunner(C(seen), C([]), publish, lambda s: None, TransportMargin(0.005), inline=inline,
                    section=b.section)
    r.on_apex(0, [2.5, 1.075], stamp=r.now(), deadline=r.now() + 1.0)
    done.wait(10)
    if not inline:
        seen.append(("worker after", None, r.submit.pool.submit(policy).result(10)))
    r.close()
    seen.append(("caller after", threading.get_ident(), policy()))
    out[inline] = [(what, tid == threading.get_ident(), p) for what, tid, p in seen]
print(repr((why, out)))
"""
    r = _in_a_child(code)
    assert r.returncode == 0, r.stderr
    why, out = eval(r.stdout.strip())  # noqa: S307 - the child's own repr of plain tuples
    normal, fifo = (os.SCHED_OTHER, 0), (os.SCHED_FIFO, 50)
    if why:  # no privilege: one line, and every section at the normal scheduler
        assert why.startswith("boost_priority=50: the OS refuses SCHED_FIFO") and "\n" not in why
        boosted = normal
    else:
        boosted = fifo
    assert out[True] == [("solve", True, boosted), ("answer", True, boosted), ("caller after", True, normal)]
    assert out[False] == [("solve", False, boosted), ("answer", False, boosted), ("worker after", False, normal),
                          ("caller after", True, normal)]


def test_histogram_percentiles_are_hdrhistograms_own_from_one_pass():
    """The one-pass numpy percentiles give exactly what HdrHistogram's own loop gives, at every percentile."""
    from slip_core.runtime.latency import LatencyHistogram

    rng = np.random.default_rng(7)
    for n in (1, 2, 17, 1000, 5000):
        h = LatencyHistogram()
        for v in np.concatenate([rng.exponential(0.003, n), rng.uniform(0, 2, n // 10)]):
            h.add(float(v))
        for q in (0, 1, 50, 90, 99, 99.9, 100):
            assert h.percentile(q) == h.h.get_value_at_percentile(q) * 1e-6, (n, q)
    assert math.isnan(LatencyHistogram().percentile(50))


def test_the_recorders_graph_polling_backs_off_while_nothing_new_appears():
    from slip_core.runtime.spin import PollBackoff

    b = PollBackoff(base=0.0625, longest=1.0)  # binary fractions: the sums are exact
    t, looks = 0.0, []
    while t < 4.0:  # a timer that takes each returned wait as its period; a settled graph: each look finds nothing
        looks.append(t)
        t += b.looked(found=False)
    assert looks == [0.0, 0.125, 0.375, 0.875, 1.875, 2.875, 3.875]  # doubling, capped at 1 s
    assert b.looked(found=True) == 0.0625  # a new topic: back to the fast rate
    with pytest.raises(ValueError):
        PollBackoff(base=0.5, longest=0.1)


def test_a_batch_recorder_wakes_mid_way_between_apexes_once_it_knows_their_period():
    from slip_core.runtime.spin import DrainSchedule

    d = DrainSchedule(period=0.25, phase=0.5)  # binary fractions: the sums are exact
    assert d.next_at(10.0) == 10.25  # no apex yet: every period
    d.heard(10.0)
    assert d.next_at(10.0) == 10.25  # one apex: no period yet
    d.heard(10.5)
    # the apex period is 0.5 s: the batch goes mid-way, 0.25 s after the last apex, and a period later after it
    assert [d.next_at(t) for t in (10.5, 10.625, 10.75, 10.8125)] == [10.75, 10.75, 10.75, 11.25]
    d.heard(11.0)
    assert d.next_at(11.0078125) == 11.25  # the next apex moves the point with it
    assert d.next_at(12.25) == 12.25  # apexes missed for a while: still mid-step on their rhythm
    assert d.next_at(12.5) == 12.75  # 3 periods without an apex (the simulator paused): every period again
    with pytest.raises(ValueError):
        DrainSchedule(period=0.0)
    with pytest.raises(ValueError):
        DrainSchedule(phase=1.0)


def test_a_stop_by_signal_is_clean_in_any_form_and_any_other_error_is_not():
    from slip_core.runtime.monitoring import stopped_by_shutdown

    class ContextInvalid(RuntimeError):  # what rclpy raises from a wait set or a graph query after shutdown
        pass

    assert stopped_by_shutdown(KeyboardInterrupt(), lambda: True)
    assert stopped_by_shutdown(ContextInvalid("context is not valid"), lambda: False)  # shut down: clean
    assert not stopped_by_shutdown(ContextInvalid("a real error"), lambda: True)  # still running: a bug
    assert not stopped_by_shutdown(SystemExit(3), lambda: False)


def test_a_solver_step_starts_only_where_the_longest_recent_one_would_still_end_inside_the_budget():
    from slip_core.numerics.budget import StepCost

    t = [10.0]
    cost = StepCost(window=2, clock=lambda: t[0])
    assert cost.seconds == 0.0 and cost.fits(10.0, 0.0)  # nothing timed yet: only the time spent counts

    def work(d: float) -> None:
        t[0] += d

    for d in (3.0, 1.0):
        cost.run(work, d)
    assert cost.seconds == 3.0  # the longest recent step
    assert cost.fits(10.0, 7.0)  # at 14: 14 + 3 - 10 against the budget
    cost.run(work, 1.0)
    assert cost.seconds == 1.0  # the 3 s step has left the window of two
    cost.run(work, 5.0)  # an outlier (a first call that compiled)
    assert not cost.fits(20.0, 4.9) and cost.seconds == 5.0  # refused: the oldest (1 s) is forgotten
    assert not cost.fits(20.0, 4.9) and cost.seconds == 0.0  # refused again: the outlier too
    assert cost.fits(20.0, 4.9)  # so the next step runs and is timed again


def test_newton_continuation_stops_before_a_jacobian_that_would_end_past_its_budget():
    from slip_core.numerics.budget import StepCost
    from slip_core.numerics.newton import newton_continuation

    t, calls = [0.0], []

    def residual_jac(x, u):  # a 1 s Jacobian of a map with no root: Newton never converges
        t[0] += 1.0
        calls.append(t[0])
        return np.array([1.0]), np.array([[0.0]])

    u, *_, why = newton_continuation(residual_jac, np.zeros(1), np.zeros(1), np.ones(1), budget=2.5,
                                     cost=StepCost(clock=lambda: t[0]))
    assert u is None and why == "budget exhausted"
    assert calls == [1.0, 2.0]  # a third would have ended at 3 s, past the 2.5 s budget


# ---------------------------------------------------------------------------------------- ProgressFile
def test_progress_file_hands_the_count_to_its_writer_and_set_never_waits_for_the_filesystem(tmp_path):
    import threading
    import time

    from slip_core.runtime.progress_file import ProgressFile, read_progress

    release = threading.Event()

    class Stalled(ProgressFile):  # its writes wait, as a truncation waits for the journal, until released
        def _write(self, steps: int) -> None:
            release.wait()
            super()._write(steps)

    path = str(tmp_path / "progress")
    pf = Stalled(path)
    for n in range(1, 200):  # the node's thread goes on while its writer is stuck
        pf.set(n)
    assert read_progress(path) == 0  # nothing written yet: the writer is still in its first write
    release.set()
    give_up = time.monotonic() + 60.0  # a hang guard, not a budget
    while read_progress(path) == 0 and time.monotonic() < give_up:
        time.sleep(0.01)
    assert 1 <= read_progress(path) <= 199  # one of the counts handed over, whole
    pf.set(500)
    pf.close(timeout=30.0)
    assert read_progress(path) == 500  # the latest count wins, and close writes it
    assert pf.error is None and not any(t.name == f"progress-file {path}" for t in threading.enumerate())


def test_progress_file_readers_see_whole_numbers_only_and_a_bad_path_is_one_line(tmp_path):
    import threading

    from slip_core.runtime.progress_file import ProgressFile, read_progress

    path = str(tmp_path / "progress")
    pf, seen, done = ProgressFile(path), [], threading.Event()

    def reader() -> None:
        while not done.is_set():
            seen.append(read_progress(path))

    t = threading.Thread(target=reader)
    t.start()
    for n in range(1, 3000):
        pf.set(n)
    pf.close(timeout=30.0)
    done.set()
    t.join()
    assert read_progress(path) == 2999
    assert seen == sorted(seen) and set(seen) <= set(range(3000))  # never a torn, larger or older number

    (tmp_path / "a-file").write_text("")  # a path under a file cannot be written (a missing folder is made)
    bad = ProgressFile(str(tmp_path / "a-file" / "progress"))
    bad.set(5)  # does not raise on the node's thread
    bad.close(timeout=30.0)
    assert bad.error is not None and "a-file" in bad.error and "\n" not in bad.error


# -------------------------------------------------------------------------------- lifecycle requests, on a fake clock
def test_a_transition_request_lost_at_first_contact_is_sent_again_and_an_answer_lost_counts_as_done():
    from slip_core.runtime.lifecycle_retry import TransitionRetry

    r = TransitionRetry("configure", retry_after=3.0, timeout=60.0, max_requests=3)
    r.sent(10.0)
    assert not r.ask_state(12.9) and r.ask_state(13.0)
    assert r.decide(13.0, "unconfigured") == "resend"  # the node never saw it
    r.sent(13.0)
    assert not r.ask_state(15.0) and r.ask_state(16.0)
    assert r.decide(16.0, "configuring") == "wait"  # it did: still working (a warm-up can take many seconds)
    assert not r.ask_state(18.0) and r.ask_state(19.0)  # asked again retry_after s later, not sent again
    assert r.decide(19.0, None) == "wait"  # busy in on_configure: its get_state is not answered either
    assert r.decide(22.0, "inactive") == "done"  # configured; only the answer was lost
    assert r.remaining(22.0) == 48.0  # 10 + 60 - 22: small integers, exact in float64


def test_a_transition_request_gives_up_after_its_timeout_or_its_requests():
    from slip_core.runtime.lifecycle_retry import TransitionRetry

    r = TransitionRetry("activate", retry_after=1.0, timeout=10.0, max_requests=2)
    r.sent(0.0)
    assert r.decide(1.0, "inactive") == "resend"
    r.sent(1.0)
    assert r.decide(2.0, "inactive") == "give up"  # two requests, neither arrived
    slow = TransitionRetry("configure", retry_after=1.0, timeout=10.0)
    slow.sent(0.0)
    assert slow.decide(9.9, "configuring") == "wait" and slow.decide(10.0, "configuring") == "give up"
    assert slow.decide(10.0, "inactive") == "done"  # the goal state wins even at the deadline
    with pytest.raises(ValueError, match="transition must be one of"):
        TransitionRetry("jump")
    with pytest.raises(ValueError, match="retry_after"):
        TransitionRetry("configure", retry_after=0.0)


def test_a_node_stuck_in_its_teardown_prints_where_and_exits_1_instead_of_waiting_for_sigkill():
    code = ("import time\nfrom slip_core.runtime.monitoring import limit_teardown\n"
            "def destroy_node():\n    time.sleep(600)\n"
            "limit_teardown(0.5)\ndestroy_node()\n")
    r = _in_a_child(code)
    assert r.returncode == 1, r.stderr
    assert "Timeout" in r.stderr and "destroy_node" in r.stderr, r.stderr  # the stuck call, named


def test_the_run_queue_clock_counts_the_time_another_process_held_this_threads_core():
    """Pinned to one core with a process that spins on it, a spinning thread spends a good part of its wall time
    queued (CFS shares the core about evenly), and CPU time plus queued time never exceed the wall time."""
    from slip_core.runtime.thread_clock import run_queue_time

    if not os.path.exists("/proc/thread-self/schedstat"):
        assert math.isnan(run_queue_time())  # not kept here: no claim
        return
    core = sorted(os.sched_getaffinity(0))[0]
    spin = (f"import os, time\nos.sched_setaffinity(0, {{{core}}})\nprint('spinning', flush=True)\n"
            "t0 = time.time()\nwhile time.time() - t0 < 1.5:\n    pass\n")
    hog = subprocess.Popen([sys.executable, "-c", spin], stdout=subprocess.PIPE, text=True)
    old = os.sched_getaffinity(0)
    try:
        assert hog.stdout.readline().strip() == "spinning"
        os.sched_setaffinity(0, {core})
        # the wall clock is read first at the start and last at the end, so whatever the other two count (a
        # preemption between two reads included) lies inside the wall time
        w0, c0, q0 = time.perf_counter(), time.thread_time(), run_queue_time()
        while time.perf_counter() - w0 < 0.4:
            pass
        queued = run_queue_time() - q0
        cpu = time.thread_time() - c0
        wall = time.perf_counter() - w0
    finally:
        os.sched_setaffinity(0, old)
        hog.wait(10)
    assert queued >= 0.2 * wall, (wall, cpu, queued)  # the hog had the core for much of it
    assert cpu + queued <= wall + 0.002, (wall, cpu, queued)  # the rest is steal or interrupts, never negative


def test_polls_in_a_row_are_one_executor_wait_and_a_late_apex_after_it_is_named_from_its_start():
    from slip_core.runtime.apex_clock import NO_CALLBACK, PREEMPTED, STOLEN, CallbackLog, ExecutorWait
    from slip_core.runtime.thread_clock import split

    cpu, queued = [0.0], [0.0]
    log = CallbackLog(late_threshold=0.0005, cpu_clock=lambda: cpu[0], queue_clock=lambda: queued[0])
    wait = ExecutorWait(log)
    assert wait.take() is None  # no wait under way (a blocking spin): nothing to split
    wait.entering(10.0, 0.05)  # a wait that may sleep
    wait.entering(10.05, 0.0)  # then polls: a new wait, that spins
    cpu[0] += 0.001
    wait.entering(10.051, 0.0)  # the same wait goes on
    cpu[0] += 0.001
    queued[0] += 0.004  # another thread had the core for 4 ms
    began, spun = wait.take()
    assert began.wall == 10.05 and spun and wait.take() is None
    w = split(began, log.mark(10.058))
    assert log.attribute(10.053, 10.058, w, spun=spun) == PREEMPTED
    wait.entering(20.0, 0.0)
    began, spun = wait.take()
    cpu[0] += 0.001  # 1 of 6 ms on the CPU, never queued, never asleep (it polled): the machine took the rest
    assert log.attribute(20.0, 20.006, split(began, log.mark(20.006)), spun=spun) == STOLEN
    wait.entering(30.0, 0.1)
    began, spun = wait.take()
    cpu[0] += 0.001  # asleep most of it: the wait returned late
    assert log.attribute(30.1, 30.106, split(began, log.mark(30.106)), spun=spun) == NO_CALLBACK
