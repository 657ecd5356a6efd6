"""slip_ping: measures the rclpy transport round trip (the floor under the controller's latency).

mode:=pong echoes every ApexState on /slip_ping/ping back on /slip_ping/pong, spun by
executor:=single (SingleThreadedExecutor) or executor:=events (rclpy.experimental.EventsExecutor);
mode:=ping sends ``count`` messages, one at a time, and writes the round-trip times (s; null for
a ping not answered within 1 s; it stops after 3 of those in a row) as JSON to ``out``.  busy:=true
polls with a zero timeout (a core kept awake) instead of blocking in the wait.
"""

from __future__ import annotations

import json
import os
import sys
import time

import rclpy
import rclpy.node
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from slip_msgs.msg import ApexState

QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)


def main(args: list[str] | None = None) -> int:
    """Run as pong (until shut down) or ping (count round trips, then exit)."""
    rclpy.init(args=args if args is not None else sys.argv)
    node = rclpy.create_node("slip_ping")
    node.declare_parameters("", [("mode", "ping", ParameterDescriptor(description="ping or pong")),
                                 ("count", 1000, ParameterDescriptor(description="round trips to time")),
                                 ("out", "", ParameterDescriptor(description="JSON output file")),
                                 ("period", 0.0, ParameterDescriptor(description="idle time between pings, s")),
                                 ("executor", "single", ParameterDescriptor(description="pong: 'single' or 'events'")),
                                 ("busy", False, ParameterDescriptor(
                                     description="poll with a short timeout instead of blocking (both modes)")),
                                 ("poll_timeout", 0.0, ParameterDescriptor(
                                     description="busy: the wait's timeout, s (0: yield the core between polls)"))])
    busy = bool(node.get_parameter("busy").value)
    poll_timeout = float(node.get_parameter("poll_timeout").value)

    def poll(ex_or_node) -> None:
        if isinstance(ex_or_node, rclpy.node.Node):
            rclpy.spin_once(ex_or_node, timeout_sec=poll_timeout)
        else:
            ex_or_node.spin_once(timeout_sec=poll_timeout)
        if poll_timeout == 0.0:
            os.sched_yield()
    mode = node.get_parameter("mode").value
    try:
        if mode == "pong":
            pub = node.create_publisher(ApexState, "/slip_ping/pong", QOS)
            node.create_subscription(ApexState, "/slip_ping/ping", pub.publish, QOS)
            if node.get_parameter("executor").value == "events":
                from rclpy.experimental import EventsExecutor

                ex = EventsExecutor()
            else:
                ex = SingleThreadedExecutor()
            ex.add_node(node)  # after the entities exist
            if busy:
                while rclpy.ok():
                    poll(ex)
            else:
                ex.spin()
            return 0
        pub = node.create_publisher(ApexState, "/slip_ping/ping", QOS)
        got: list[int] = []
        node.create_subscription(ApexState, "/slip_ping/pong", lambda m: got.append(int(m.step)), QOS)
        end = time.monotonic() + 30
        while (pub.get_subscription_count() == 0 or node.count_publishers("/slip_ping/pong") == 0) \
                and time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        time.sleep(0.5)
        rtts: list[float | None] = []
        unanswered = 0
        period = float(node.get_parameter("period").value)
        for k in range(int(node.get_parameter("count").value) + 20):
            if period > 0:
                time.sleep(period)
            t0 = time.perf_counter()
            pub.publish(ApexState(step=k))
            deadline = t0 + 1.0
            while (not got or got[-1] != k) and time.perf_counter() < deadline:
                if busy:
                    poll(node)
                else:
                    rclpy.spin_once(node, timeout_sec=0.01)
            answered = bool(got) and got[-1] == k
            unanswered = 0 if answered else unanswered + 1
            if k >= 20 or not answered:  # the first ones warm the connection
                rtts.append(time.perf_counter() - t0 if answered else None)
            if unanswered >= 3:
                break
        with open(node.get_parameter("out").value, "w", encoding="utf-8") as fh:
            json.dump(rtts, fh)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
