"""slip_controller: answers every ApexState with a TouchdownCommand before the step's deadline.

A managed (lifecycle) node, the ros2_control convention for controllers: *configure* loads and verifies
the model and warms it up, *activate* starts answering, *deactivate* stops answering (the simulator's
fallback takes over and counts the misses), *cleanup* releases the controller and its endpoints.
With ``autostart`` (the default) the node configures and activates itself; with ``autostart:=false``
``ros2 lifecycle set`` or the launch file drives the transitions.

The rules live in slip_core.runtime.solve_runner.SolveRunner: the solve runs on a worker thread
with a budget of ``deadline - now - transport_margin``, and a watchdog publishes the declared
fallback (the controller factory's ``fallback_for``: one-step LQR in 2D, the reference gait's
control in 3D) at the budget if the solve has not answered, so the executor is never blocked and a
command always leaves in time.  This node declares parameters, owns the watchdog timer and
translates messages.  Health (misses, fallbacks, solve-time and latency percentiles) goes to
/diagnostics with levels set by parameters.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

import rcl_interfaces.msg as rcl_msg
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

from slip_core.control.command import probe
from slip_core.control.exploration import Exploration
from slip_core.control.factory import fallback_for, make_controller, warm_up
from slip_core.physics.params import PAPER_2D, SPRINTER_3D
from slip_core.runtime import topics
from slip_core.runtime.apex_clock import ApexClock, CallbackLog, ExecutorWait
from slip_core.runtime.latency import set_time, time_to_seconds
from slip_core.runtime.monitoring import (
    DeadlineMonitor,
    freeze_heap,
    ignore_further_interrupts,
    limit_teardown,
    stopped_by_shutdown,
)
from slip_core.runtime.parameters import CONTROLLER_PARAMETERS, StartupRefused, ros_descriptor, startup_values
from slip_core.runtime.realtime import PriorityBoost, RealtimeRefused, RealtimeSettings, apply_realtime
from slip_core.runtime.schedules import parse_lane_schedule
from slip_core.runtime.settings import ControllerSettings, LiveSettings
from slip_core.runtime.solve_runner import Answer, SolveRunner, TransportMargin, Tuning
from slip_core.runtime.spin import BusyPoll, PeriodEstimate, WarmKeeping, announced_apex
from slip_core.runtime.switching import ControllerSwitch
from slip_core.runtime.thread_clock import split
from slip_msgs.msg import ApexState, StepOutcome, TouchdownCommand

#: Python's GIL switch interval (s) in the node: 5 ms by default, so a thread that holds the GIL (a solve on
#: the worker) could delay the executor's watchdog or a message by that long.
SWITCH_INTERVAL = 0.0005

QOS = QoSProfile(depth=topics.STACK_QOS.depth, reliability=ReliabilityPolicy.RELIABLE,
                 history=HistoryPolicy.KEEP_LAST)


PARAMETERS = [(p.name, p.default, ros_descriptor(p, rcl_msg)) for p in CONTROLLER_PARAMETERS]


#: An apex that reaches the apex callback later than this after it was published (s) is put down to what ran.
APEX_DELIVERY_LATE = 0.001
#: How late an expected apex may be (s) before the diagnostics stop waiting for it (a run that ended, a pause).
DIAGNOSTICS_OVERDUE = 0.05


class SlipController(LifecycleNode):
    """ROS 2 adapter of the slip_core controllers with deadline monitoring (a managed node)."""

    def __init__(self) -> None:
        super().__init__("slip_controller")
        # every value checked against its table entry before anything is declared or created
        overrides = {k: p.value for k, p in self._parameter_overrides.items()}
        values = startup_values(CONTROLLER_PARAMETERS, overrides, "slip_controller")
        self.declare_parameters("", [(n, values[n], d) for n, _, d in PARAMETERS], ignore_override=True)
        # one frozen snapshot of every setting; a run-time change proposes a new one, swapped in at an apex
        self.live = LiveSettings(ControllerSettings.from_values(values))
        s = self.live.current
        self.model = s.model
        self.params = SPRINTER_3D if self.model == "3d" else PAPER_2D
        self.name = s.controller  # the controller answering now (a switch changes it at an apex)
        self.autostart = s.autostart
        self.stall = s.test_stall
        self.summary_path = s.summary_path
        self.tuning = Tuning.from_settings(s)
        self.lane_schedule = parse_lane_schedule(s.lane_change)
        self.spin_mode = s.spin
        self.answer_mode = s.answer
        keep_warm = s.keep_warm and self.model == "2d"
        self.warming = WarmKeeping(every_poll=keep_warm)
        self.poll_lead = 0.004 if (s.warm_up or keep_warm) else 0.002  # s of polling before an expected apex
        self.poll = BusyPoll(lead=self.poll_lead)
        self.boost = PriorityBoost(s.boost_priority, s.boost_steps)  # SCHED_FIFO over each apex's solve and command
        self.period = PeriodEstimate()  # the next apex until the simulator announces it (its StepOutcome)
        self.announced_apexes = 0  # apexes expected at the time the simulator announced
        self.last_state: list[float] | None = None  # the last apex answered: what a warming solve solves again
        self.fallback_label = "reference control" if self.model == "3d" else "one-step LQR"
        self.active = False
        self.ctl = self.runner = self.switch = self.fallback = self.monitor = None
        self.pub_cmd = self.pub_diag = self._watchdog = None
        self.diagnostics_tick = None  # the diagnostics timer's callback (deferring), once configured
        self.warm_up = False  # configured for warming solves (inline answers of a controller that does not presolve)
        self.inactive_apexes = 0
        self._endpoints: list = []
        self.configure_error = ""  # why the last configure failed ('' when it did not)
        self._summary_written = False
        # every callback timed; an apex that reaches on_apex late names what ran since it was published
        self.cb_log = CallbackLog(late_threshold=APEX_DELIVERY_LATE)
        self.wait = ExecutorWait(self.cb_log)  # the main loop's executor wait, for what a late apex waited behind
        self._warm_probe = self.cb_log.timed("keep_warm", probe, time.time)
        self.next_apex = ApexClock()  # when the next apex is expected: diagnostics keep out of the time before it
        self.add_on_set_parameters_callback(self.cb_log.timed("parameters", self._on_set_parameters, time.time))

    # ------------------------------------------------------------------ lifecycle
    def _build(self, name: str):
        s = self.live.current
        return make_controller(name, s.models_dir, self.params, stall=s.test_solve_delay, model=self.model,
                               presolve=s.presolve, threads=s.solver_threads)

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Load and verify the model, warm it up, create the endpoints (FAILURE, with the reason, if it cannot)."""
        s = self.live.current
        try:
            self.ctl = self._build(self.name)
        except (ValueError, OSError) as e:  # ModelFileError is a ValueError
            self.configure_error = str(e)
            self.get_logger().error(f"refusing to configure: {e}")
            return TransitionCallbackReturn.FAILURE
        self.fallback = fallback_for(self.model, self.params)
        monitor = DeadlineMonitor(self.tuning.thresholds)
        # warm up (numba compiles on a fresh checkout) before any endpoint exists: a matched
        # subscription must mean a controller that can answer at once
        warm_up(self.ctl, self.model)
        warm_up(self.fallback, self.model)
        self.pub_cmd = self.create_publisher(TouchdownCommand, topics.TOUCHDOWN_COMMAND, QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, QOS)
        self._watchdog = self.create_timer(1.0, self.cb_log.timed("watchdog", self._on_watchdog, time.time),
                                           autostart=False)
        self.runner = SolveRunner(self.ctl, self.fallback, self._publish, self._arm_watchdog,
                                  TransportMargin(self.tuning.transport_margin), monitor, now=self._now,
                                  inline=None if self.answer_mode == "auto" else self.answer_mode == "inline",
                                  explore=Exploration(s.explore_sigma, s.explore_sigma_k, s.explore_seed),
                                  section=self.boost.section)
        self.monitor = self.runner.monitor
        self.warm_up = ((s.warm_up or self.warming.every_poll) and self.runner.inline and not self.ctl.presolves)
        self.switch = ControllerSwitch(self._build, model=self.model)
        self.diagnostics_tick = self.next_apex.deferring(
            "diagnostics", self.publish_diagnostics, self.cb_log, time.time, overdue=DIAGNOSTICS_OVERDUE,
            hold=self._solving)
        self._endpoints = [
            self.pub_cmd, self.pub_diag, self._watchdog,
            self.create_subscription(ApexState, topics.APEX_STATE, self.cb_log.timed("apex", self.on_apex, time.time),
                                     QOS),
            self.create_subscription(Float64, topics.LANE_CHANGE,
                                     self.cb_log.timed("lane_change", self.on_lane_change, time.time), QOS),
            self.create_timer(s.diagnostics_period, self.diagnostics_tick)]
        if s.announced_apex:  # the simulator's outcomes say when the next apex comes
            self._endpoints.append(self.create_subscription(
                StepOutcome, topics.STEP_OUTCOME, self.cb_log.timed("outcome", self.on_outcome, time.time), QOS))
        mode = "inline" if self.runner.inline else "worker + watchdog"
        self.get_logger().info(f"slip_controller configured: {self.name} ({self.model}, {mode}, spin "
                               f"{self.spin_mode}), models {s.models_dir}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start answering apexes."""
        self.active = True
        self.get_logger().info(f"slip_controller ready: active, answering with {self.name}")
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop answering: the simulator's fallback takes over (it counts the misses)."""
        self.active = False
        self.get_logger().info("slip_controller inactive: not answering (the simulator's fallback applies)")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release the controller and the endpoints (configure again to resume)."""
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Write the summary and release everything."""
        self.write_summary()
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def _release(self) -> None:
        self.active = False
        for e in self._endpoints:
            destroy = {"Publisher": self.destroy_publisher, "Subscription": self.destroy_subscription,
                       "Timer": self.destroy_timer}.get(type(e).__name__)
            if destroy is not None:
                destroy(e)
        self._endpoints = []
        if self.runner is not None:
            self.runner.close()
        self.ctl = self.runner = self.switch = None

    # ------------------------------------------------------------------ parameters
    def _on_set_parameters(self, params) -> SetParametersResult:
        """Validate every change (reason on refusal); accepted ones apply at the next apex."""
        why = self.live.propose_all((p.name, p.value) for p in params)
        if why:
            return SetParametersResult(successful=False, reason=why)
        for p in params:
            if p.name == "controller" and p.value != self.name:
                if self.switch is None:  # not configured: configure builds the new one
                    self.name = p.value
                    continue
                self.switch.request(p.value)  # load, verify and warm off the hot path
                self.get_logger().info(f"switching to {p.value}: building it; the swap comes at an apex")
        return SetParametersResult(successful=True)

    def _apply_changes(self) -> None:
        """At an apex (a step boundary): swap in a built controller and apply the other accepted changes."""
        sw = self.switch.take()
        if sw is not None:
            if sw.controller is None:
                self.get_logger().error(f"switch to {sw.name} failed, keeping {self.name}: {sw.error}")
            else:
                inline = None if self.answer_mode == "auto" else self.answer_mode == "inline"
                self.runner.set_controller(sw.controller, inline)
                self.ctl, self.name = sw.controller, sw.name
                self.monitor.counts["switches"] = self.monitor.counts.get("switches", 0) + 1
                self.get_logger().info(f"now answering with {sw.name} (built in {sw.build_seconds * 1e3:.0f} ms, "
                                       f"{'inline' if self.runner.inline else 'worker + watchdog'})")
        if self.live.pending():
            self.live.swap()
            self.tuning = Tuning.from_settings(self.live.current)
            self.runner.retune(self.tuning)

    def _solving(self, now: float) -> bool:
        """Return True while the worker solves an apex: a diagnostics publish then would take the GIL from it."""
        return self.runner is not None and self.runner.answering()

    def _now(self) -> float:
        return time.time()  # the node clock: system time, as the ROS clock without use_sim_time

    def _attribute(self, stamp: float, received: float) -> None:
        """Name what an apex published at ``stamp`` and taken up at ``received`` (s) waited behind, from where the
        main thread's time went over the executor wait it came in (none known under a blocking spin)."""
        began = self.wait.take()
        if began is None:
            self.cb_log.attribute(stamp, received)
            return
        mark, spun = began
        self.cb_log.attribute(stamp, received, split(mark, self.cb_log.mark(received)), spun=spun)

    # ------------------------------------------------------------------ per apex
    def on_apex(self, msg: ApexState) -> None:
        """Hand the apex to the solve runner (a malformed message is counted and dropped)."""
        received = self._now()
        self.poll.clear(received)  # counted: inside the poll window, or not
        if not self.active:
            self.inactive_apexes += 1
            return
        if self.switch.requested is not None or self.live.pending():
            self._apply_changes()
        if self.stall > 0:
            time.sleep(self.stall)  # test hook: a hung controller
        try:
            deadline = msg.deadline.sec + msg.deadline.nanosec * 1e-9
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            if self.model == "3d":
                state = [float(msg.x), float(msg.vx), float(msg.y), float(msg.vy), float(msg.z)]
            else:
                state = [float(msg.vx), float(msg.z)]
            step_k = int(msg.step)
            self._attribute(stamp, received)  # what the apex waited behind, if it came late
        except Exception as e:  # noqa: BLE001 - a malformed message must not kill the node
            self.get_logger().error(f"bad apex message ignored: {e}")
            self.monitor.counts["bad_inputs"] += 1
            return
        if step_k in self.lane_schedule:
            self.on_lane_change(Float64(data=self.lane_schedule.pop(step_k)))
        period = self.period.add(stamp)
        self.last_state = state
        self.runner.on_apex(step_k, state, stamp, deadline, received)
        if math.isfinite(period):  # the next apex is due about one period after this one (its outcome says when)
            self._expect_apex(stamp + period, stamp + 1.5 * period)

    def on_outcome(self, msg: StepOutcome) -> None:
        """Expect the next apex when the simulator announces it (its StepOutcome's next_apex_time), not a period on."""
        try:
            at = announced_apex(time_to_seconds(msg.next_apex_time), self._now())
        except (TypeError, ValueError, AttributeError):  # a malformed outcome: the period estimate stays
            return
        if self.active and math.isfinite(at):
            self.announced_apexes += 1
            self._expect_apex(at, at + DIAGNOSTICS_OVERDUE)

    def _expect_apex(self, at: float, until: float) -> None:
        """Get ready for an apex published at ``at`` (node clock, s): poll from before it (until ``until`` at the
        latest), warming solves only while one ends before it, diagnostics out of its way."""
        expected = self.cb_log.expected("keep_warm") or self.warming.budget  # a warming solve's p99 so far
        self.warming.arm(at, expected)
        self.poll.lead = self.poll_lead + (expected if self.warm_up else 0.0)
        self.poll.expect(at, until)
        self.next_apex.arm(at)

    def keep_solver_warm(self, timeout: float) -> None:
        """Before an executor wait of ``timeout`` s: solve the last apex again when warming is due (no trace left)."""
        ready = self.warm_up and self.active and self.last_state is not None
        now = time.time()
        if self.warming.due(timeout, ready, now):
            # warm the caches, change no state; timed as a callback (its CPU and queued time too)
            self._warm_probe(self.ctl, self.last_state, self.warming.budget)

    def _arm_watchdog(self, budget: float) -> None:
        self._watchdog.cancel()
        self._watchdog.timer_period_ns = max(int(budget * 1e9), 50_000)
        self._watchdog.reset()

    def _on_watchdog(self) -> None:
        self._watchdog.cancel()
        self.runner.on_watchdog()

    def on_lane_change(self, msg: Float64) -> None:
        """Move the reference lane to y* = msg.data (m); 3D deadbeat only."""
        if not self.ctl.lane_changes or not math.isfinite(msg.data):
            self.get_logger().warning(f"lane change to {msg.data} ignored (needs a 3D controller with a lane)")
            return
        self.ctl.set_lane(msg.data)
        self.get_logger().info(f"reference lane is now y* = {msg.data:.3f} m")

    def _publish(self, a: Answer) -> None:
        """Translate the runner's answer into a TouchdownCommand (called on the worker or the executor)."""
        cmd, job = a.command, a.job
        m = TouchdownCommand()
        m.header.stamp = self.get_clock().now().to_msg()
        m.header.frame_id = "world"
        m.step = job.step
        m.touchdown_angle = cmd.touchdown_angle
        m.azimuth = cmd.azimuth
        m.stiffness_compression = cmd.stiffness_compression
        m.stiffness_decompression = cmd.stiffness_decompression
        m.controller = self.name
        m.solve_time = a.elapsed
        m.predicted_cost = float(cmd.predicted_cost) if math.isfinite(cmd.predicted_cost) else math.nan
        m.fallback = bool(a.fallback)
        set_time(m.apex_received, job.received)
        set_time(m.solve_started, job.solve_started)
        set_time(m.solve_done, job.solve_done)
        self.pub_cmd.publish(m)
        log = self.get_logger()
        if a.fallback and a.missed and a.reason != "answered after its budget":
            log.warning(f"step {job.step}: {a.reason}; published the {self.fallback_label} fallback")
        elif a.missed:
            log.warning(f"step {job.step}: answered {1e3 * (a.elapsed - job.budget):.2f} ms after its budget")
        if a.elapsed > self.tuning.slow_answer:
            queued = (job.t_started or job.t0) - job.t0
            log.warning(f"step {job.step}: slow answer {a.elapsed * 1e3:.2f} ms (queued {queued * 1e3:.2f} ms, "
                        f"solve {cmd.solve_time * 1e3:.2f} ms)")

    # ------------------------------------------------------------------ health / exit
    def summary(self) -> dict:
        """Return the controller's counts and percentiles."""
        d = {"controller": self.name}
        if self.runner is None:
            return {**d, "state": "unconfigured", "inactive_apexes": str(self.inactive_apexes)}
        d.update(self.monitor.values())
        tm = self.runner.margin
        d["transport_margin_ms"] = f"{tm.margin * 1e3:.3f}"
        d["apex_delivery_p99_ms"] = f"{tm.delivery.percentile(99) * 1e3:.3f}"
        d["answer"] = "inline" if self.runner.inline else "worker"
        d["spin"] = self.spin_mode
        d["boost"], d["boosted_sections"] = self.boost.describe(), str(self.boost.sections)
        d["inactive_apexes"] = str(self.inactive_apexes)
        d["announced_apexes"] = str(self.announced_apexes)
        w = self.poll.summary()  # how well the next apex was expected: caught in the window, and its cost
        d["apexes_in_poll_window"], d["poll_ms_per_apex"] = w["events_in_poll_window"], str(w["poll_ms_per_event"])
        d.update((k, str(v)) for k, v in self.ctl.stats().items())
        d.update(self.cb_log.summary())  # late_apex_causes, callbacks_ms, deferred_ticks
        return d

    def publish_diagnostics(self) -> None:
        """Publish the deadline monitor on /diagnostics (the 3D fallback is the reference gait's control)."""
        level, message = self.monitor.level()
        st = DiagnosticStatus(name=f"slip_controller: {self.name}", hardware_id=self.name, level=bytes([level]),
                              message=message)
        d = self.summary()
        nested = {k: d.pop(k, {}) for k in ("late_apex_causes", "callbacks_ms", "callbacks_off_cpu_ms",
                                            "callbacks_preempted_ms", "deferred_ticks")}
        st.values = [KeyValue(key=k, value=str(v)) for k, v in d.items()]
        st.values += [KeyValue(key=f"late_apex_cause_{k}", value=f"{v['n']} (max {v['max']} ms)")
                      for k, v in nested["late_apex_causes"].items()]
        st.values += [KeyValue(key=f"callback_{k}_p99_ms", value=str(v["p99"]))
                      for k, v in nested["callbacks_ms"].items()]
        st.values += [KeyValue(key=f"callback_{k}_off_cpu_p99_ms", value=str(v["p99"]))
                      for k, v in nested["callbacks_off_cpu_ms"].items()]
        st.values += [KeyValue(key=f"callback_{k}_preempted_p99_ms", value=str(v["p99"]))
                      for k, v in nested["callbacks_preempted_ms"].items()]
        st.values += [KeyValue(key=f"deferred_ticks_{k}", value=str(v)) for k, v in nested["deferred_ticks"].items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self.pub_diag.publish(arr)

    def write_summary(self) -> None:
        """Write the JSON summary if a path was given (once: at shutdown or exit)."""
        if self.summary_path and not self._summary_written:
            self._summary_written = True
            with open(self.summary_path, "w", encoding="utf-8") as fh:
                json.dump(self.summary(), fh, indent=2)


def main(args: list[str] | None = None) -> int:
    """Run the controller node; refuse to start (exit 1) if its model cannot be loaded."""
    rclpy.init(args=args if args is not None else sys.argv)
    try:
        node = SlipController()
        if node.autostart:
            node.trigger_configure()
            if node.runner is None:  # on_configure logged the reason, once
                node.destroy_node()
                rclpy.try_shutdown()
                return 1
            node.trigger_activate()
    except StartupRefused as e:  # one line naming each refused value and what it accepts
        rclpy.logging.get_logger("slip_controller").error(f"refusing to start: {e}")
        rclpy.try_shutdown()
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):  # a signal during start-up: no traceback
        rclpy.try_shutdown()
        return 130
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:  # every thread exists now (DDS's too): the real-time settings reach them all
        rt = apply_realtime(RealtimeSettings.from_parameters(node.live.current.value, "controller"))
    except RealtimeRefused as e:
        node.get_logger().error(f"refusing to start: {e.strerror}")
        node.destroy_node()
        rclpy.try_shutdown()
        return 1
    if rt:
        node.get_logger().info(f"real-time: {', '.join(rt)}")
    if node.boost.check():  # the OS refuses it: one line, and every apex is answered at the normal scheduler
        node.get_logger().warning(node.boost.refused)
    sys.setswitchinterval(SWITCH_INTERVAL)  # another thread hands the GIL to the executor within 0.5 ms
    try:
        freeze_heap()  # no 30 ms full-GC pauses at run time (inside the try: a Ctrl-C here is no traceback)
        if node.spin_mode == "busy_poll":
            while rclpy.ok():
                t = node.poll.timeout(time.time())
                node.keep_solver_warm(t)
                node.wait.entering(time.time(), t)
                ex.spin_once(timeout_sec=t)
                if t == 0.0:
                    os.sched_yield()  # let DDS's own threads in: they deliver what the poll is waiting for
        else:
            ex.spin()
    except BaseException as e:  # noqa: BLE001 - a stop by signal in any of its forms is clean; anything else is not
        if not stopped_by_shutdown(e, rclpy.ok):
            raise
    finally:
        ignore_further_interrupts()
        limit_teardown()
        node.write_summary()
        if node.runner is not None:
            node.runner.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
