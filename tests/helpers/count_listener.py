"""Counts ApexState messages for a while, then prints the count and the steps seen as JSON."""

import json
import sys
import time

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy

from slip_msgs.msg import ApexState


def main():
    seconds = float(sys.argv[1])
    rclpy.init()
    node = rclpy.create_node("count_listener")
    steps = []
    node.create_subscription(ApexState, "/slip/apex_state", lambda m: steps.append(int(m.step)),
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    print("ready", flush=True)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps({"count": len(steps), "steps": steps}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
