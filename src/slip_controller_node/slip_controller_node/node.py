"""slip_controller: answers every ApexState with a TouchdownCommand before the step's deadline.

The solve (a slip_core controller) runs on a worker thread with a budget of
``deadline - now - transport_margin``; a watchdog timer on the executor publishes the declared
fallback (DLQR) at the budget if the solve has not answered, so the executor is never blocked
and a command always leaves in time.  Health (misses, fallbacks, solve-time and latency
percentiles) goes to /diagnostics with levels set by parameters.
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

from slip_core.controllers import (
    CONTROLLER_NAMES,
    CONTROLLER_NAMES_3D,
    DLQR,
    ConstantControl,
    make_controller,
    paper_regulator,
)
from slip_core.monitoring import DeadlineMonitor, Rolling, Thresholds, freeze_heap
from slip_core.params import PAPER_2D, SPRINTER_3D
from slip_msgs.msg import ApexState, TouchdownCommand

QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)


def _desc(text: str, lo: float | None = None, hi: float | None = None) -> ParameterDescriptor:
    d = ParameterDescriptor(description=text)
    if lo is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    return d


PARAMETERS = [
    ("controller", "nlqr-p2", _desc(f"2D: {', '.join(CONTROLLER_NAMES)}; 3D: {', '.join(CONTROLLER_NAMES_3D)}")),
    ("model", "2d", _desc("'2d' or '3d'")),
    ("models_dir", os.environ.get("SLIP_MODELS", "models"), _desc("directory with manifest.json and the models")),
    ("transport_margin", 0.005, _desc("least time reserved for the answer to reach the simulator, s; the node "
                                      "reserves the p99 of the measured apex delivery delay when that is larger",
                                      0.0, 0.5)),
    ("executor", "single", _desc("'single' (SingleThreadedExecutor); rclpy.experimental.EventsExecutor "
                                 "(rclpy 9.1.2) stops dispatching and spins a core once a peer matches, "
                                 "so it is not offered (slip bench --only ros measures it)")),
    ("warn_miss_ratio", 0.001, _desc("WARN when the share of missed budgets reaches this", 0.0, 1.0)),
    ("error_miss_ratio", 0.05, _desc("ERROR when the share of missed budgets reaches this", 0.0, 1.0)),
    ("warn_solve_p99", 0.050, _desc("WARN when the solve time p99 reaches this, s", 0.0, 10.0)),
    ("error_solve_p99", 0.100, _desc("ERROR when the solve time p99 reaches this, s", 0.0, 10.0)),
    ("diagnostics_period", 1.0, _desc("period of /diagnostics, s", 0.05, 60.0)),
    ("summary_path", "", _desc("write a JSON summary here at exit")),
    ("slow_answer_log", 0.005, _desc("log answers slower than this, with where the time went, s", 0.0, 10.0)),
    ("lane_change", "", _desc("3D: scheduled reference-lane changes 'step:y[,step:y]' (also topic /slip/lane_change)")),
    ("test_stall", 0.0, _desc("TEST ONLY: sleep this long in the apex callback (blocks the node), s", 0.0, 60.0)),
    ("test_solve_delay", 0.0, _desc("TEST ONLY: sleep this long inside every solve, s", 0.0, 60.0)),
]


class SlipController(Node):
    """ROS 2 adapter of the slip_core controllers with deadline monitoring."""

    def __init__(self) -> None:
        super().__init__("slip_controller")
        self.declare_parameters("", PARAMETERS)
        g = lambda n: self.get_parameter(n).value  # noqa: E731
        self.model = g("model")
        params = SPRINTER_3D if self.model == "3d" else PAPER_2D
        name = g("controller")
        self.ctl = make_controller(name, g("models_dir"), params, stall=g("test_solve_delay"), model=self.model)
        if self.model == "3d":
            from slip_core.analysis import fit_sprinter_gait

            gait = fit_sprinter_gait()
            self.fallback = ConstantControl(gait.control(), gait.state())
        else:
            self.fallback = DLQR(paper_regulator(params))
        self.name = name
        self.margin_floor = float(g("transport_margin"))
        self.margin = self.margin_floor
        self.delivery = Rolling(200)  # apex stamp -> this callback, s: the measured transport delay
        self.stall = float(g("test_stall"))
        self.summary_path = g("summary_path")
        self.executor_kind = g("executor")
        self.slow_answer = float(g("slow_answer_log"))
        self.lane_schedule = {int(a): float(b) for a, b in (it.split(":") for it in g("lane_change").split(",") if it)}
        self.monitor = DeadlineMonitor(Thresholds(g("warn_miss_ratio"), g("error_miss_ratio"), g("warn_solve_p99"),
                                                  g("error_solve_p99")))
        # warm up (numba compiles on a fresh checkout) before any endpoint exists: a matched
        # subscription must mean a controller that can answer at once
        warm = [0.0, 8.2215, 0.0, 0.0, 0.886] if self.model == "3d" else [2.04, 1.038]
        self.ctl.solve(warm, math.inf)
        self.ctl.reset()
        self.fallback.solve(warm, math.inf)
        self.pub_cmd = self.create_publisher(TouchdownCommand, "/slip/touchdown_command", QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", QOS)
        self.create_subscription(ApexState, "/slip/apex_state", self.on_apex, QOS)
        self.create_subscription(Float64, "/slip/lane_change", self.on_lane_change, QOS)
        self.create_timer(g("diagnostics_period"), self.publish_diagnostics)
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="solve")
        self.lock = threading.Lock()
        self.pending: dict | None = None  # the apex being answered
        self._watchdog = self.create_timer(1.0, self._on_watchdog, autostart=False)
        self.get_logger().info(f"slip_controller ready: {name} ({self.model}), models {g('models_dir')}")

    # ------------------------------------------------------------------ per apex
    def on_apex(self, msg: ApexState) -> None:
        """Start the solve for this apex and arm the watchdog at its budget."""
        if self.stall > 0:
            time.sleep(self.stall)  # test hook: a hung controller
        try:
            t_now = self.get_clock().now().nanoseconds * 1e-9
            deadline = msg.deadline.sec + msg.deadline.nanosec * 1e-9
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            if self.model == "3d":
                state = [float(msg.x), float(msg.vx), float(msg.y), float(msg.vy), float(msg.z)]
            else:
                state = [float(msg.vx), float(msg.z)]
            self._measure_transport(t_now - stamp, deadline - t_now)
            budget = deadline - t_now - self.margin
            job = {"step": int(msg.step), "stamp": stamp, "state": state, "budget": budget, "answered": False,
                   "t0": time.perf_counter()}
        except Exception as e:  # noqa: BLE001 - a malformed message must not kill the node
            self.get_logger().error(f"bad apex message ignored: {e}")
            self.monitor.counts["bad_inputs"] += 1
            return
        self.monitor.counts["apexes"] += 1
        if job["step"] in self.lane_schedule:
            self.on_lane_change(Float64(data=self.lane_schedule.pop(job["step"])))
        if not all(math.isfinite(v) for v in state):
            self.monitor.counts["bad_inputs"] += 1
        with self.lock:
            if self.pending is not None and not self.pending["answered"]:
                self.pending["answered"] = True  # a newer apex supersedes the old one
            self.pending = job
        if budget <= 0:
            self._answer_fallback(job, "no time left when the apex arrived")
            return
        self._watchdog.cancel()
        self._watchdog.timer_period_ns = max(int(budget * 1e9), 50_000)
        self._watchdog.reset()
        fut = self.pool.submit(self._solve, job)
        fut.add_done_callback(lambda f, job=job: self._on_solved(job, f))

    def _measure_transport(self, delay: float, time_left: float) -> None:
        """Update the reserved transport margin (s) from this apex's delivery delay."""
        if 0.0 <= delay < 1.0:  # a clock across machines may be off: ignore what cannot be a delivery delay
            self.delivery.add(delay)
        p99 = self.delivery.percentile(99) if self.delivery.count >= 20 else 0.0
        self.margin = max(self.margin_floor, min(p99, 0.5 * max(time_left, 0.0)))

    def _solve(self, job: dict):
        job["t_started"] = time.perf_counter()
        return self.ctl.solve(job["state"], job["budget"] - (job["t_started"] - job["t0"]))

    def on_lane_change(self, msg: Float64) -> None:
        """Move the reference lane to y* = msg.data (m); 3D deadbeat only."""
        target = getattr(self.ctl, "inner", self.ctl)
        if not hasattr(target, "set_lane") or not math.isfinite(msg.data):
            self.get_logger().warn(f"lane change to {msg.data} ignored (needs the 3D deadbeat controller)")
            return
        target.set_lane(msg.data)
        self.get_logger().info(f"reference lane is now y* = {msg.data:.3f} m")

    def _on_solved(self, job: dict, fut) -> None:
        try:
            cmd = fut.result()
        except Exception as e:  # noqa: BLE001 - a solver bug must not kill the node
            self.get_logger().error(f"step {job['step']}: solver raised {type(e).__name__}: {e}")
            self._answer_fallback(job, "solver error")
            return
        with self.lock:
            if job["answered"]:
                return  # the watchdog already answered with the fallback
            job["answered"] = True
        self._publish(job, cmd)

    def _on_watchdog(self) -> None:
        self._watchdog.cancel()
        job = self.pending
        if job is not None:
            self._answer_fallback(job, "solve overran its budget")

    def _answer_fallback(self, job: dict, reason: str) -> None:
        with self.lock:
            if job["answered"]:
                return
            job["answered"] = True
        cmd = self.fallback.solve(job["state"], math.inf)
        self.get_logger().warn(f"step {job['step']}: {reason}; published the DLQR fallback")
        self._publish(job, cmd, fallback=True, missed=True)

    def _publish(self, job: dict, cmd, fallback: bool = False, missed: bool = False) -> None:
        m = TouchdownCommand()
        now = self.get_clock().now()
        m.header.stamp = now.to_msg()
        m.header.frame_id = "world"
        m.step = job["step"]
        m.touchdown_angle = cmd.touchdown_angle
        m.azimuth = cmd.azimuth
        m.stiffness_compression = cmd.stiffness_compression
        m.stiffness_decompression = cmd.stiffness_decompression
        m.controller = self.name
        solve_time = time.perf_counter() - job["t0"]
        m.solve_time = solve_time
        m.predicted_cost = float(cmd.predicted_cost) if math.isfinite(cmd.predicted_cost) else math.nan
        m.fallback = bool(fallback or cmd.fallback)
        self.pub_cmd.publish(m)
        if not missed and solve_time > job["budget"]:
            missed = True
            self.get_logger().warn(f"step {job['step']}: answered {1e3 * (solve_time - job['budget']):.2f} ms "
                                   "after its budget")
        latency = now.nanoseconds * 1e-9 - job["stamp"]
        if solve_time > self.slow_answer:
            queued = job.get("t_started", job["t0"]) - job["t0"]
            self.get_logger().warn(f"step {job['step']}: slow answer {solve_time * 1e3:.2f} ms (queued "
                                   f"{queued * 1e3:.2f} ms, solve {cmd.solve_time * 1e3:.2f} ms)")
        self.monitor.record(job["step"], solve_time, latency, missed, m.fallback)

    # ------------------------------------------------------------------ health / exit
    def summary(self) -> dict:
        """Return the controller's counts and percentiles."""
        d = {"controller": self.name, "executor": self.executor_kind}
        d.update(self.monitor.values())
        d["transport_margin_ms"] = f"{self.margin * 1e3:.3f}"
        d["apex_delivery_p99_ms"] = f"{self.delivery.percentile(99) * 1e3:.3f}"
        return d

    def publish_diagnostics(self) -> None:
        """Publish the deadline monitor on /diagnostics (the 3D fallback is the reference gait's control)."""
        level, message = self.monitor.level()
        st = DiagnosticStatus(name=f"slip_controller: {self.name}", hardware_id=self.name, level=bytes([level]),
                              message=message)
        st.values = [KeyValue(key=k, value=str(v)) for k, v in self.summary().items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self.pub_diag.publish(arr)

    def write_summary(self) -> None:
        """Write the JSON summary if a path was given."""
        if self.summary_path:
            with open(self.summary_path, "w", encoding="utf-8") as fh:
                json.dump(self.summary(), fh, indent=2)


def main(args: list[str] | None = None) -> int:
    """Run the controller node; refuse to start (exit 1) if its model cannot be loaded."""
    rclpy.init(args=args if args is not None else sys.argv)
    try:
        node = SlipController()
    except (ValueError, OSError) as e:  # ModelFileError is a ValueError
        print(f"slip_controller: refusing to start: {e}", file=sys.stderr)
        rclpy.try_shutdown()
        return 1
    if node.executor_kind != "single":
        node.get_logger().warn(f"executor {node.executor_kind!r} is not supported; using SingleThreadedExecutor")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    freeze_heap()  # no 30 ms full-GC pauses at run time
    try:
        ex.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.write_summary()
        node.pool.shutdown(wait=False, cancel_futures=True)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
