"""slip_sim: steps the true SLIP dynamics in real time and asks for a command at every apex.

Topics: publishes /slip/apex_state, /slip/step_outcome, /diagnostics; subscribes
/slip/touchdown_command and /slip/perturb (std_msgs/Float64MultiArray: (dvx, dz) or
(dx, dvx, dy, dvy, dz), applied at the next apex).  The physics and the rules live in
slip_core.runtime (Simulator, SimLoop: deadlines, which command counts, machine stalls); this
node declares parameters, owns the timers and translates messages.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

import numpy as np
import rcl_interfaces.msg as rcl_msg
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

from slip_core.physics.maps import step
from slip_core.runtime import topics
from slip_core.runtime.apex_clock import ApexClock, CallbackLog, ExecutorWait
from slip_core.runtime.latency import STAMPS, set_time, time_to_seconds
from slip_core.runtime.monitoring import freeze_heap, ignore_further_interrupts, limit_teardown, stopped_by_shutdown
from slip_core.runtime.parameters import SIM_PARAMETERS, ros_descriptor, startup_values
from slip_core.runtime.progress_file import ProgressFile
from slip_core.runtime.realtime import PriorityBoost, RealtimeRefused, RealtimeSettings, apply_realtime
from slip_core.runtime.settings import LiveSettings, SimSettings
from slip_core.runtime.sim_loop import SimLoop
from slip_core.runtime.simulation import SimConfig
from slip_core.runtime.spin import BusyPoll, spin_until
from slip_core.runtime.thread_clock import ThreadMark, split
from slip_core.runtime.visual import FrameQueue, leg_direction, step_frames
from slip_msgs.msg import ApexState, StepOutcome, TouchdownCommand
from slip_msgs.srv import Perturb

#: Python's GIL switch interval (s) in the node: 5 ms by default, so a thread that holds the GIL (a solve on
#: the worker) could delay the executor's watchdog or a message by that long.
SWITCH_INTERVAL = 0.0005

QOS = QoSProfile(depth=topics.STACK_QOS.depth, reliability=ReliabilityPolicy.RELIABLE,
                 history=HistoryPolicy.KEEP_LAST)


PARAMETERS = [(p.name, p.default, ros_descriptor(p, rcl_msg)) for p in SIM_PARAMETERS]


class SlipSim(Node):
    """ROS 2 adapter of slip_core.simulation.Simulator."""

    def __init__(self) -> None:
        super().__init__("slip_sim")
        # every value checked against its table entry before anything is declared or created
        overrides = {k: p.value for k, p in self._parameter_overrides.items()}
        values = startup_values(SIM_PARAMETERS, overrides, "slip_sim")
        self.declare_parameters("", [(n, values[n], d) for n, _, d in PARAMETERS], ignore_override=True)
        # one frozen snapshot of every setting; a run-time change proposes a new one, swapped in before an apex
        self.live = LiveSettings(SimSettings.from_values(values))
        s = self.live.current
        self.loop = SimLoop.from_settings(s)  # the gait defaults, the simulator and its schedule: slip_core
        self.sim = self.loop.sim
        self.run_id = s.run_id or time.strftime("run-%Y%m%d-%H%M%S")
        self.summary_path = s.summary_path
        self.progress = ProgressFile(s.progress_path) if s.progress_path else None
        self.wait_for_controller = s.wait_for_controller
        step(self.sim.state, self.sim.fallback_control(), self.cfg.params)  # compile before any endpoint exists
        self.pub_apex = self.create_publisher(ApexState, topics.APEX_STATE, QOS)
        self.pub_outcome = self.create_publisher(StepOutcome, topics.STEP_OUTCOME, QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, QOS)
        # every callback is timed (CallbackLog), so a late apex names what it waited behind
        self.apex_clock, self.cb_log = ApexClock.leading(s.apex_lead), CallbackLog()
        self.sub_cmd = self.create_subscription(TouchdownCommand, topics.TOUCHDOWN_COMMAND,
                                                self._timed("command", self.on_command), QOS)
        self.create_subscription(Float64MultiArray, topics.PERTURB, self._timed("perturb", self.on_perturb), QOS)
        self.markers = s.markers
        self.marker_rate = s.marker_rate
        self.frames, self.footholds, self._viz_apex, self._commanded = FrameQueue(), [], None, {}
        self.pub_markers = None
        if self.markers:
            self.pub_markers = self.create_publisher(MarkerArray, topics.MARKERS, QOS)
            self.create_timer(1.0 / (self.marker_rate * self.loop.cfg.real_time_factor),
                              self._deferrable("markers", self.publish_markers))
        self.create_service(Trigger, "~/reset", self._timed("reset", self.on_reset))
        self.create_service(Perturb, "~/perturb", self._timed("perturb", self.on_perturb_service))
        self.create_timer(s.diagnostics_period,
                          self._deferrable("diagnostics", self.publish_diagnostics))
        self.done = False
        self._event_due = 0.0
        self._event_cb = None
        self._event = self.create_timer(1.0, self._timed("deadline", self._on_event), autostart=False)
        self._t_start = time.monotonic()
        self._matched_at: float | None = None
        self.settle = s.startup_settle
        self.expected_subscribers = s.expected_subscribers
        self._start_timer = self.create_timer(0.05, self._timed("start", self._wait_then_start))
        self.spin_mode = s.spin
        self.poll = BusyPoll()
        self.boost = PriorityBoost(s.boost_priority, s.boost_steps)  # SCHED_FIFO from an apex's guard to its publish
        self.add_on_set_parameters_callback(self._on_set_parameters)
        c = self.loop.cfg
        self.get_logger().info(f"slip_sim ready: model {s.model}, run {self.run_id}, real_time_factor "
                               f"{c.real_time_factor}, lockstep {c.lockstep}, steps {c.max_steps or 'unlimited'}")

    @property
    def cfg(self) -> SimConfig:
        """Return the simulator's configuration now (run-time changes replace it at a step boundary)."""
        return self.sim.cfg

    # ------------------------------------------------------------------ helpers
    def _one_shot(self, delay: float, cb) -> None:
        """Arm the single event timer to call cb once after delay (s); re-arming replaces it."""
        self._event_cb = cb
        self._event_due = self._wall() + max(delay, 0.0)
        self._event.cancel()
        self._event.timer_period_ns = max(int(delay * 1e9), 50_000)
        self._event.reset()

    def _timed(self, name: str, fn):
        """Return fn wrapped so that each run is logged with its start and end (CallbackLog)."""
        return self.cb_log.timed(name, fn, time.time)

    def _deferrable(self, name: str, fn):
        """Return fn timed (CallbackLog), and skipped when it would still run at an apex's guard or while a command
        is awaited (it runs at its next period instead; the skipped ticks are counted). The node clock is the
        system clock (the simulator is the time source), so the loop's deadlines compare with time.time()."""
        return self.apex_clock.deferring(name, fn, self.cb_log, time.time, hold=self.loop.awaiting_command)

    def fire_apex(self, waited: ThreadMark, spun: bool = True) -> None:
        """Publish the due apex now and name what made it late, from where the main thread's time went since
        ``waited`` (its clocks when the wait that crossed the apex began: the clock wait, or the executor's, which
        ``spun`` if it only polled)."""
        due = self.apex_clock.due
        self.apex_clock.clear()
        now = self.cb_log.mark(time.time())
        self.loop.timer_fired(now.wall, due)
        self.cb_log.attribute(due, now.wall, split(waited, now), spun=spun)
        self.publish_apex()
        self.cb_log.finish("apex", now, time.time)

    def _on_event(self) -> None:
        self._event.cancel()
        self.loop.timer_fired(self._wall(), self._event_due)
        cb, self._event_cb = self._event_cb, None
        if cb is not None:
            cb()

    def _wall(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    # ------------------------------------------------------------------ apex / deadline
    def _wait_then_start(self) -> None:
        # matched endpoints (DDS level), not just graph discovery: the first apex must not wait for a match
        ready = (self.pub_apex.get_subscription_count() >= self.expected_subscribers
                 and self.sub_cmd.get_publisher_count() > 0)
        now = time.monotonic()
        if ready and self._matched_at is None:
            self._matched_at = now  # discovery done; let the connections settle before the first apex
        settled = self._matched_at is not None and now - self._matched_at >= self.settle
        if settled or now - self._t_start > self.wait_for_controller:
            if not ready:
                self.get_logger().warning("no controller found; starting anyway (every step will use the fallback)")
            self._start_timer.cancel()
            self.publish_apex()

    def _on_set_parameters(self, params) -> SetParametersResult:
        """Validate every change (reason on refusal); accepted ones apply before the next apex."""
        why = self.live.propose_all((p.name, p.value) for p in params)
        if why:
            return SetParametersResult(successful=False, reason=why)
        return SetParametersResult(successful=True)

    def publish_apex(self) -> None:
        """Publish the current apex and arm its deadline (run-time parameter changes apply first)."""
        if self.live.pending():
            changes = self.live.swap()
            self.loop.reconfigure(self.live.current)
            self.get_logger().info(f"from step {self.sim.step_index}: {changes}")
        now_ns = self.get_clock().now().nanoseconds
        p = self.loop.publish_apex(now_ns * 1e-9)
        a = p.apex
        deadline_ns = now_ns + int(p.delay * 1e9)
        msg = ApexState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(now_ns, 1_000_000_000)
        msg.header.frame_id = "world"
        msg.step = a.step
        msg.run_id = self.run_id
        msg.x, msg.vx, msg.y, msg.vy, msg.z = (float(v) for v in a.state)
        msg.deadline.sec, msg.deadline.nanosec = divmod(deadline_ns, 1_000_000_000)
        set_time(msg.apex_time, p.apex_time)
        self._viz_apex = (a.state.copy(), p.apex_time)
        msg.time_to_touchdown = a.time_to_touchdown
        self.pub_apex.publish(msg)
        self.poll.expect(p.command_due, p.deadline)  # block until commands tend to come, then stay awake for it
        self._one_shot(p.delay, self.on_deadline)

    def on_command(self, msg: TouchdownCommand) -> None:
        """Hand a command to the loop; log why it is not taken."""
        now = self._wall()
        try:
            control = (float(msg.touchdown_angle), float(msg.azimuth), float(msg.stiffness_compression),
                       float(msg.stiffness_decompression))
            step_k = int(msg.step)
            stamps = {"apex_received": time_to_seconds(msg.apex_received),
                      "solve_started": time_to_seconds(msg.solve_started),
                      "solve_done": time_to_seconds(msg.solve_done),
                      "command_published": time_to_seconds(msg.header.stamp)}
        except (TypeError, ValueError, AttributeError):
            self.loop.on_malformed_command()
            return
        v = self.loop.on_command(now, step_k, control, msg.controller, stamps)
        if v.accepted:
            self.poll.clear()
        if v.reason and v.late:
            self.get_logger().warning(f"{v.reason}: ignored")
        elif v.reason:
            self.get_logger().warning(f"step {self.sim.step_index}: command rejected: {v.reason}")
        if v.step_now:
            self._one_shot(0.0, self.on_deadline)

    def on_deadline(self) -> None:
        """Step with what the loop took, publish the outcome, schedule the next apex."""
        r = self.loop.on_deadline(self._wall())
        if r is None:
            return
        out = r.outcome
        if r.next_due is not None:  # arm the next apex first: nothing below may delay it
            self.apex_clock.arm(r.next_due)  # the main loop waits for it on the clock and publishes it
        if out.deadline_missed:
            stall = (f" (machine stall: this deadline timer itself fired {r.timer_late * 1e3:.0f} ms late)"
                     if r.machine_stall else "")
            self.get_logger().warning(f"step {out.step}: deadline missed, applied fallback {self.cfg.fallback}{stall}")
        self.publish_outcome(out, r.stamps, r.next_due)
        if self.markers and self._viz_apex is not None:  # after the outcome: off the step's critical path
            state, apex_time = self._viz_apex
            frames = step_frames(state, out.control, self.cfg.params, self.marker_rate, self.cfg.plant)
            self.frames.add(frames, apex_time, self.loop.cfg.real_time_factor, out.step)
            self._commanded[out.step] = out.control
        if self.progress is not None:
            self.progress.set(self.sim.step_index)  # handed to a writer thread: no file I/O on the step's path
        if out.failure:
            self.get_logger().warning(f"step {out.step}: fell ({out.failure.name})"
                                   + ("; reset to the initial state" if out.reset else ""))
        if r.next_due is None:
            self.finish()

    # ------------------------------------------------------------------ markers
    def publish_markers(self) -> None:
        """Publish every frame that is due as a MarkerArray stamped with its physical time."""
        for phys, f, k in self.frames.due(self._wall()):
            if f.stance and (not self.footholds or self.footholds[-1][0] != k):
                self.footholds = (self.footholds + [(k, f.foot)])[-200:]
            control = self._commanded.get(k)
            self.pub_markers.publish(self._marker_array(phys, f, k, control))
        for k in [k for k in self._commanded if k < self.sim.step_index - 2]:
            del self._commanded[k]

    def _marker_array(self, phys: float, f, k: int, control) -> MarkerArray:
        def marker(mid: int, kind: int, rgba, scale) -> Marker:
            m = Marker()
            set_time(m.header.stamp, phys)
            m.header.frame_id = "world"
            m.ns, m.id, m.type, m.action = "slip", mid, kind, Marker.ADD
            m.pose.orientation.w = 1.0
            m.scale.x, m.scale.y, m.scale.z = scale
            m.color.r, m.color.g, m.color.b, m.color.a = rgba
            return m

        pt = lambda v: Point(x=float(v[0]), y=float(v[1]), z=float(v[2]))  # noqa: E731
        body = marker(0, Marker.SPHERE, (0.1, 0.3, 0.9, 1.0), (0.12, 0.12, 0.12))
        body.pose.position = pt(f.body)
        leg = marker(1, Marker.LINE_LIST, (0.4, 0.4, 0.4, 1.0), (0.025, 0.0, 0.0))
        leg.points = [pt(f.body), pt(f.foot)]
        foot = marker(2, Marker.SPHERE, (0.1, 0.1, 0.1, 1.0) if f.stance else (0.6, 0.6, 0.6, 1.0),
                      (0.05, 0.05, 0.05))
        foot.pose.position = pt(f.foot)
        track = marker(3, Marker.LINE_STRIP, (0.1, 0.7, 0.2, 1.0), (0.02, 0.0, 0.0))
        track.points = [pt(p) for _, p in self.footholds]
        arrow = marker(4, Marker.ARROW, (1.0, 0.5, 0.0, 0.8), (0.02, 0.04, 0.06))
        if control is not None:
            end = tuple(b + d for b, d in zip(f.body, self.cfg.params.leg_length
                                              * leg_direction(control[0], control[1])))
            arrow.points = [pt(f.body), pt(end)]
        else:
            arrow.action = Marker.DELETE
        text = marker(5, Marker.TEXT_VIEW_FACING, (1.0, 1.0, 1.0, 1.0), (0.0, 0.0, 0.1))
        text.pose.position = pt((f.body[0], f.body[1], f.body[2] + 0.3))
        text.text = f"step {k}" + (f"  theta {math.degrees(control[0]):.1f} deg" if control is not None else "")
        return MarkerArray(markers=[body, leg, foot, track, arrow, text])

    def publish_outcome(self, out, stamps=None, next_apex: float | None = None) -> None:
        """Publish a StepOutcome for one step, with its latency stamps when a command was applied and the next
        apex's time (node clock, s) when one follows."""
        m = StepOutcome()
        m.header.stamp = self.get_clock().now().to_msg()
        m.header.frame_id = "world"
        m.step = out.step
        m.run_id = self.run_id
        m.success = out.success
        m.failure = int(out.failure)
        m.failure_detail = out.failure.detail
        m.touchdown_angle, m.azimuth, m.stiffness_compression, m.stiffness_decompression = out.control
        m.controller = out.controller
        m.fallback_applied = out.fallback_applied
        m.deadline_missed = out.deadline_missed
        m.rejected = out.rejected
        m.command_latency = float(out.command_latency)
        ns = out.next_state
        m.next_x, m.next_vx, m.next_y, m.next_vy, m.next_z = (float(v) for v in ns)
        if stamps is not None:
            for name in STAMPS:
                set_time(getattr(m, name), getattr(stamps, name))
        if next_apex is not None:
            set_time(m.next_apex_time, next_apex)
        self.pub_outcome.publish(m)

    def on_perturb(self, msg: Float64MultiArray) -> None:
        """Queue a perturbation for the next apex (bad messages are logged and dropped)."""
        try:
            self.sim.inject(np.asarray(msg.data, dtype=float))
        except ValueError as e:
            self.get_logger().warning(f"perturbation ignored: {e}")

    def on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """~/reset: the apex after the step under way is the initial state (counted as a reset)."""
        self.sim.request_reset()
        response.success = True
        response.message = f"reset to {list(self.cfg.initial_state)} after step {self.sim.step_index}"
        return response

    def on_perturb_service(self, request: Perturb.Request, response: Perturb.Response) -> Perturb.Response:
        """~/perturb: queue a perturbation for the next apex; refused (with the reason) if malformed."""
        try:
            self.sim.inject(np.asarray(request.delta, dtype=float))
            response.accepted, response.message = True, f"applied at apex {self.sim.step_index + 1}"
        except ValueError as e:
            response.accepted, response.message = False, str(e)
        return response

    # ------------------------------------------------------------------ health / exit
    def summary(self) -> dict:
        """Return the run's counts and command-latency / timer-lateness percentiles (ms)."""
        return {"run_id": self.run_id, **self.loop.summary(), **self.cb_log.summary(),
                "boost": self.boost.describe(), "boosted_sections": self.boost.sections}

    def publish_diagnostics(self) -> None:
        """Publish the simulator's counters on /diagnostics."""
        s = self.summary()
        level, message = self.loop.level()
        st = DiagnosticStatus(name="slip_sim: steps", hardware_id=self.run_id, level=bytes([level]), message=message)
        st.values = [KeyValue(key=k, value=str(v)) for k, v in s.items()
                     if k not in ("final_state", "latency_ms_last", "stages", "late_apex_causes", "callbacks_ms",
                                  "callbacks_off_cpu_ms", "callbacks_preempted_ms", "deferred_ticks")]
        st.values += [KeyValue(key=f"{stage}_{q}_ms", value=str(v[q]))
                      for stage, v in s["stages"].items() for q in ("p50", "p99", "p99.9", "max")]
        st.values += [KeyValue(key=f"late_apex_cause_{k}", value=f"{v['n']} (max {v['max']} ms)")
                      for k, v in s["late_apex_causes"].items()]
        st.values += [KeyValue(key=f"deferred_ticks_{k}", value=str(v)) for k, v in s["deferred_ticks"].items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self.pub_diag.publish(arr)

    def write_summary(self) -> dict:
        """Write the JSON summary if a path was given; return it."""
        s = self.summary()
        if self.summary_path:
            with open(self.summary_path, "w", encoding="utf-8") as fh:
                json.dump(s, fh, indent=2)
        return s

    def finish(self) -> None:
        """Publish final diagnostics, write the summary, and stop spinning."""
        self.publish_diagnostics()
        if self.progress is not None:
            self.progress.close()
            if self.progress.error:
                self.get_logger().warning(self.progress.error)
        self.get_logger().info(f"done: {json.dumps(self.write_summary())}")
        self.done = True


def main(args: list[str] | None = None) -> int:
    """Run the simulator node until its steps are done or it is shut down."""
    rclpy.init(args=args if args is not None else sys.argv)
    try:
        node = SlipSim()
    except (ValueError, OSError) as e:  # StartupRefused: one line naming each refused value
        rclpy.logging.get_logger("slip_sim").error(f"refusing to start: {e}")
        rclpy.try_shutdown()
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):  # a signal during start-up: no traceback
        rclpy.try_shutdown()
        return 130
    try:  # every thread exists now (DDS's too): the real-time settings reach them all
        rt = apply_realtime(RealtimeSettings.from_parameters(node.live.current.value, "sim"))
    except RealtimeRefused as e:
        node.get_logger().error(f"refusing to start: {e.strerror}")
        node.destroy_node()
        rclpy.try_shutdown()
        return 2
    if rt:
        node.get_logger().info(f"real-time: {', '.join(rt)}")
    boost = node.boost
    if boost.check():  # the OS refuses it: one line, and the apex goes out at the normal scheduler
        node.get_logger().warning(boost.refused)
    sys.setswitchinterval(SWITCH_INTERVAL)  # another thread hands the GIL to the executor within 0.5 ms
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    busy = node.spin_mode == "busy_poll"
    clock = node.apex_clock
    wait = ExecutorWait(node.cb_log)  # the main thread's clocks when its executor wait began
    try:
        freeze_heap()  # no 30 ms full-GC pauses at run time (inside the try: a Ctrl-C here is no traceback)
        while rclpy.ok() and not node.done:
            now = time.time()
            if clock.spin_now(now):  # the last stretch before an apex: on the clock, outside the executor
                boost.enter(node.sim.step_index)  # (already, from the guard, unless the executor's wait crossed it)
                executor = wait.take()
                if executor is not None and now >= clock.due:  # the executor's wait crossed the apex: it woke late
                    node.fire_apex(*executor)
                else:
                    waited = node.cb_log.mark(now)
                    spin_until(clock.due, time.time)
                    node.fire_apex(waited)
                boost.leave()
                continue
            t = clock.cap(now, node.poll.timeout(now) if busy else 0.1)
            if clock.guarding(now):  # the apex's critical section: its last wait, wake-up and publish are boosted
                boost.enter(node.sim.step_index)
            else:  # (an apex re-armed later, or none due: the section has not begun)
                boost.leave()
            wait.entering(now, t)
            ex.spin_once(timeout_sec=t)
            if t == 0.0:
                os.sched_yield()  # let DDS's own threads in: they deliver what the poll is waiting for
        if node.done:  # let the last messages leave before the process ends
            end = time.monotonic() + 0.3
            while time.monotonic() < end:
                ex.spin_once(timeout_sec=0.05)
    except BaseException as e:  # noqa: BLE001 - a stop by signal in any of its forms is clean; anything else is not
        if not stopped_by_shutdown(e, rclpy.ok):
            raise
        ignore_further_interrupts()
        node.write_summary()
    finally:
        ignore_further_interrupts()
        limit_teardown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
