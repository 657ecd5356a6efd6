"""slip_replay: republishes a recorded bag's messages with their original timing (or faster).

Messages are republished serialized, exactly as recorded; ``rate`` scales time (2.0 = twice as
fast, 0 = as fast as possible); ``topics`` selects topics (default: the apex stream, so a
controller can be re-run against it).
"""

from __future__ import annotations

import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Log, ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from slip_core.io.bags import BagError, read_raw
from slip_msgs.msg import ApexState, StepOutcome, TouchdownCommand

QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
TYPES = {"slip_msgs/msg/ApexState": ApexState, "slip_msgs/msg/TouchdownCommand": TouchdownCommand,
         "slip_msgs/msg/StepOutcome": StepOutcome, "diagnostic_msgs/msg/DiagnosticArray": DiagnosticArray,
         "rcl_interfaces/msg/Log": Log}


def main(args: list[str] | None = None) -> int:
    """Replay the bag, then exit."""
    rclpy.init(args=args if args is not None else sys.argv)
    node = Node("slip_replay")
    node.declare_parameters("", [
        ("bag", "", ParameterDescriptor(description="bag directory or .mcap file")),
        ("rate", 1.0, ParameterDescriptor(description="time scale (0 = as fast as possible)")),
        ("topics", "/slip/apex_state", ParameterDescriptor(description="comma-separated topics to replay")),
        ("wait_for_subscribers", 5.0, ParameterDescriptor(description="wait this long for subscribers, s")),
    ])
    g = lambda n: node.get_parameter(n).value  # noqa: E731
    topics = [t for t in g("topics").split(",") if t]
    rate = float(g("rate"))
    pubs: dict = {}
    n = 0
    try:
        msgs = list(read_raw(g("bag"), topics))
        for topic, type_name, _, _ in msgs:
            if topic not in pubs and type_name in TYPES:
                pubs[topic] = node.create_publisher(TYPES[type_name], topic, QOS)
        end = time.monotonic() + float(g("wait_for_subscribers"))
        while time.monotonic() < end and not all(p.get_subscription_count() for p in pubs.values()):
            rclpy.spin_once(node, timeout_sec=0.05)
        t0_bag, t0 = (msgs[0][2] if msgs else 0), time.monotonic()
        for topic, _, log_time, data in msgs:
            if topic not in pubs:
                continue
            if rate > 0:
                delay = (log_time - t0_bag) * 1e-9 / rate - (time.monotonic() - t0)
                if delay > 0:
                    time.sleep(delay)
            pubs[topic].publish(data)
            n += 1
        rclpy.spin_once(node, timeout_sec=0.2)
        print(f"slip_replay: published {n} messages on {sorted(pubs)}")
    except BagError as e:
        print(f"slip_replay: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
