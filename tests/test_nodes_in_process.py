"""Each node in the test's own process, the way ros2_controllers tests a controller without hardware: messages
handed to its callbacks, what it publishes caught, parameters set through rclpy, no executor and no other process."""

import math
import time

import pytest
import rclpy
from rclpy.parameter import Parameter
from ros_tools import wait_progress

from conftest import MODELS
from slip_core.runtime.latency import time_to_seconds
from slip_msgs.msg import ApexState, StepOutcome, TouchdownCommand

pytestmark = pytest.mark.ros  # it needs the workspace's rclpy and messages, not other processes


@pytest.fixture
def ros():
    rclpy.init(args=["slip_test"])
    yield
    rclpy.try_shutdown()


def _start(overrides: dict) -> None:
    rclpy.try_shutdown()
    args = ["slip_test", "--ros-args"]
    for k, v in overrides.items():
        args += ["-p", f"{k}:={v}"]
    rclpy.init(args=args)


def _caught(publisher) -> list:
    sent = []
    publisher.publish = sent.append
    return sent


def _stamp(field, t: float) -> None:
    field.sec, field.nanosec = int(t), int((t % 1.0) * 1e9)


def _apex(step: int, vx: float, z: float, budget: float = 0.1) -> ApexState:
    m = ApexState(step=step, vx=vx, z=z)
    now = time.time()
    _stamp(m.header.stamp, now)
    _stamp(m.deadline, now + budget)
    return m


def _active_controller():
    """Return an nlqr-p2 controller node, configured and active, in this process."""
    from slip_controller_node.node import SlipController

    _start({"controller": "nlqr-p2", "models_dir": MODELS, "autostart": "false"})
    node = SlipController()
    node.trigger_configure()
    node.trigger_activate()
    return node


def test_the_controller_node_answers_each_apex_and_applies_a_change_at_the_next(ros):
    node = _active_controller()
    try:
        sent = _caught(node.pub_cmd)
        node.on_apex(_apex(0, 2.3, 1.06))  # nlqr-p2 is bounded: answered inline, in the callback
        assert [m.step for m in sent] == [0] and not sent[0].fallback and sent[0].controller == "nlqr-p2"
        assert math.radians(5) < sent[0].touchdown_angle < math.radians(75)
        node.on_apex(_apex(1, math.nan, 1.06))  # a NaN apex: the declared fallback, the node keeps going
        assert sent[1].step == 1 and sent[1].fallback and math.isfinite(sent[1].touchdown_angle)
        # a refused change names the reason; an accepted one waits for the next apex
        r = node.set_parameters([Parameter("models_dir", value="/elsewhere")])[0]
        assert not r.successful and "read-only while the node runs" in r.reason
        assert node.set_parameters([Parameter("transport_margin", value=0.02)])[0].successful
        assert node.runner.margin.floor == 0.005
        node.on_apex(_apex(2, 2.4, 1.07))
        assert node.runner.margin.floor == 0.02 and node.live.current.transport_margin == 0.02
        assert int(node.summary()["apexes"]) == 3
    finally:
        node.destroy_node()


def test_the_controller_node_names_what_a_late_apex_waited_behind_and_times_its_warming_solves(ros):
    node = _active_controller()
    try:
        _caught(node.pub_cmd)
        node.on_apex(_apex(0, 2.3, 1.06))
        node.keep_solver_warm(0.0)  # the hot window (timeout 0): a warming solve of the last apex
        late = _apex(1, 2.3, 1.06)
        t = time.time()
        _stamp(late.header.stamp, t - 0.006)  # published 6 ms ago, while a 4 ms diagnostics publish ran
        node.cb_log.ran("diagnostics", t - 0.005, t - 0.001)
        node.on_apex(late)
        d = node.summary()
        assert d["late_apex_causes"]["diagnostics"]["n"] == 1
        assert d["late_apex_causes"]["diagnostics"]["max"] >= 5.0  # ms: at least the 6 ms less the wait's start
        assert d["callbacks_ms"]["keep_warm"]["n"] == 1
        # through the subscription's own callback: the apex is timed, and so is its time off the CPU (wall time less
        # the thread's CPU time), never negative and never more than the callback's whole time
        apex_sub = next(s for s in node.subscriptions if s.topic_name.endswith("apex_state"))
        node.wait.entering(time.time(), 0.0)  # as the main loop does before it polls
        apex_sub.callback(_apex(2, 2.3, 1.06))
        assert node.wait.take() is None  # the apex ended that wait: the next starts anew
        d = node.summary()
        off, whole = d["callbacks_off_cpu_ms"]["apex"], d["callbacks_ms"]["apex"]
        assert off["n"] == whole["n"] == 1 and 0.0 <= off["max"] <= whole["max"] * 1.001  # HdrHistogram: 3 digits
        # of the time off the CPU, the part queued behind another thread (its clocks are read inside the wall span,
        # and the histograms round monotonically, so it can never show more)
        queued = d["callbacks_preempted_ms"]["apex"]
        assert queued["n"] == 1 and queued["max"] <= off["max"]
    finally:
        node.destroy_node()


def test_the_controller_node_holds_its_diagnostics_while_the_worker_solves_an_apex(ros):
    """A diagnostics tick while a handed-off solve runs is deferred (counted), not run beside it; once the apex is
    answered the next tick publishes."""
    from slip_core.runtime.solve_runner import Job

    node = _active_controller()
    try:
        diag = _caught(node.pub_diag)
        node.next_apex.clear()  # no apex expected: only the solve can hold the tick
        tick = node.diagnostics_tick
        node.runner.pending = Job(0, [2.5, 1.075], time.time(), time.time() + 0.1, 0.09, time.perf_counter())
        tick()
        assert diag == [] and node.cb_log.deferred.get("diagnostics") == 1
        node.runner.pending.answered = True
        tick()
        assert len(diag) == 1 and node.cb_log.deferred.get("diagnostics") == 1
    finally:
        node.destroy_node()


def test_the_controller_node_expects_the_apex_the_simulator_announces_and_warms_only_before_it(ros):
    node = _active_controller()
    try:
        _caught(node.pub_cmd)
        node.on_apex(_apex(0, 2.3, 1.06))

        def outcome(at: float) -> StepOutcome:
            m = StepOutcome(step=0)
            _stamp(m.next_apex_time, at)
            return m

        soon = time.time() + 0.0005  # published in 0.5 ms: no warming solve (p99 2 ms so far) ends before it
        node.on_outcome(outcome(soon))
        assert node.next_apex.due == pytest.approx(soon, abs=1e-6) and node.warming.until == node.next_apex.due
        assert node.poll.hot_from == pytest.approx(soon - node.poll.lead) and node.poll.lead > node.poll_lead
        node.keep_solver_warm(0.0)
        assert "keep_warm" not in node.summary()["callbacks_ms"]
        later = time.time() + 4.0
        node.on_outcome(outcome(later))
        node.keep_solver_warm(0.0)  # the hot window, with time for a solve before the apex
        assert node.summary()["callbacks_ms"]["keep_warm"]["n"] == 1
        node.on_outcome(outcome(time.time() - 30.0))  # stale (a replayed bag's): the expectation stays
        node.on_outcome(StepOutcome(step=1))  # no next apex (the run's last step): likewise
        assert node.next_apex.due == pytest.approx(later, abs=1e-6) and node.summary()["announced_apexes"] == "2"
    finally:
        node.destroy_node()


def test_a_settled_recorder_wakes_as_its_backoff_says_and_comes_back_for_a_new_topic(ros, tmp_path):
    """The look's timer itself backs off (each executor wake-up is ~1.4 ms of Python), not only the look."""
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64

    from slip_bringup.recorder import Recorder

    _start({"bag_dir": str(tmp_path / "bag"), "topic_regex": "^/slip_test_late$", "models_dir": MODELS,
            "discovery_period": 0.05, "discovery_max_period": 0.4})
    rec = Recorder()
    looks = []
    discover = rec._discover
    rec._discover = lambda: looks.append(time.monotonic()) or discover()
    ex = SingleThreadedExecutor()
    ex.add_node(rec)
    try:
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        # a 50 ms timer would have looked 40 times; doubling from 0.05 to 0.4 s: at 0.1, 0.3, 0.7, 1.1, ...
        assert 3 <= len(looks) <= 8, looks
        assert rec._discovery_timer.timer_period_ns == 400_000_000
        other = rclpy.create_node("slip_test_publisher")
        other.create_publisher(Float64, "/slip_test_late", 10)
        ex.add_node(other)
        end = time.monotonic() + 10.0
        while "/slip_test_late" not in rec.subs and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        assert "/slip_test_late" in rec.subs  # recorded once it appears, at most one longest period late
        assert rec._discovery_timer.timer_period_ns == 50_000_000  # and looking fast again
    finally:
        rec.bag.close()
        ex.shutdown()


def test_a_batch_recorder_takes_all_that_dds_queued_in_one_batch_with_the_times_it_arrived(ros, tmp_path):
    """drain_period > 0: nothing is taken until the batch; then every queued message, stamped when DDS got it."""
    from rclpy.executors import SingleThreadedExecutor

    from slip_bringup.recorder import Recorder
    from slip_core.io.bags import read_bag

    _start({"bag_dir": str(tmp_path / "bag"), "topics": ["/slip/apex_state"], "models_dir": MODELS,
            "drain_period": 0.25})
    rec = Recorder()
    other = rclpy.create_node("slip_test_publisher")
    pub = other.create_publisher(ApexState, "/slip/apex_state", 10)
    ex = SingleThreadedExecutor()
    ex.add_node(rec)
    try:
        end = time.monotonic() + 30.0
        while "/slip/apex_state" not in rec.subs and time.monotonic() < end:  # batches until a look finds it
            time.sleep(0.05)
            rec.take_batch(ex)
        while not pub.get_subscription_count() and time.monotonic() < end:  # DDS's discovery, no spin needed
            time.sleep(0.05)
        sent = []
        for k in range(6):
            pub.publish(ApexState(step=k))
            sent.append(time.time())
            time.sleep(0.1)
        assert not rec.bag.topics["/slip/apex_state"].count  # queued in DDS, not taken
        assert rec.take_batch(ex) >= 6  # one batch takes them all
        assert rec.bag.topics["/slip/apex_state"].count == 6
        assert rec.drain.apexes.period == pytest.approx(0.1, abs=0.05)  # the apex rhythm, from DDS's stamps
        assert rec.drain.last_apex == pytest.approx(sent[-1], abs=0.05)  # not the batch's time, 0.1 s later
    finally:
        rec.bag.close()
        ex.shutdown()
        other.destroy_node()
    got = read_bag(str(tmp_path / "bag"))
    assert [m.step for m in got.messages["/slip/apex_state"]] == list(range(6))
    gaps = [(b - a) * 1e-9 for a, b in zip(got.log_times["/slip/apex_state"], got.log_times["/slip/apex_state"][1:])]
    assert min(gaps) > 0.02  # each stamped as it arrived, 0.1 s apart, not all at the batch (µs apart)


def test_the_simulator_node_steps_with_the_command_it_takes_and_the_fallback_on_a_miss(ros, tmp_path):
    from slip_sim_node.node import SlipSim

    _start({"steps": 3, "lockstep": "true", "progress_path": str(tmp_path / "progress")})
    node = SlipSim()
    try:
        apexes, outcomes = _caught(node.pub_apex), _caught(node.pub_outcome)
        node.publish_apex()
        a = apexes[-1]
        assert a.step == 0 and (a.vx, a.z) == pytest.approx((2.5, 1.075))
        theta, _, kc, kd = node.sim.fallback_control()  # the one-step LQR's answer for this apex: it steps
        cmd = TouchdownCommand(step=0, touchdown_angle=theta, stiffness_compression=kc, stiffness_decompression=kd,
                               controller="test")
        node.on_command(cmd)
        node.on_deadline()
        out = outcomes[-1]
        assert out.step == 0 and out.controller == "test" and not out.deadline_missed and out.failure == 0
        assert out.touchdown_angle == theta
        assert wait_progress(str(tmp_path / "progress"), 1) == 1  # its writer thread writes the count
        assert math.isfinite(node.apex_clock.due)  # lockstep: the next apex is due at once, on the apex clock
        # the outcome announces it, for the controller to be ready then
        assert time_to_seconds(out.next_apex_time) == pytest.approx(node.apex_clock.due, abs=1e-6)
        node.fire_apex(node.cb_log.mark(time.time()))  # as the main loop does after its clock wait
        assert apexes[-1].step == 1
        s = node.cb_log.summary()  # the apex's publish timed on the main thread's clocks, queued time included
        assert s["callbacks_preempted_ms"]["apex"]["n"] == s["callbacks_ms"]["apex"]["n"] == 1
        node.on_command(TouchdownCommand(step=1, touchdown_angle=math.nan))  # refused: the fallback answers
        node.on_deadline()
        assert outcomes[-1].step == 1 and outcomes[-1].deadline_missed and outcomes[-1].controller == "fallback:lqr"
        assert node.sim.counts["rejected"] == 1
    finally:
        node.destroy_node()
