"""Round-trip helper, run as its own process: `pub` publishes fixed messages, `sub` prints them as JSON."""

import json
import math
import sys
import time

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy

from slip_msgs.msg import ApexState, StepOutcome, TouchdownCommand

TYPES = {"apex": ApexState, "command": TouchdownCommand, "outcome": StepOutcome}
QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def to_dict(msg):
    out = {}
    for name in msg.get_fields_and_field_types():
        v = getattr(msg, name)
        out[name] = to_dict(v) if hasattr(v, "get_fields_and_field_types") else v
    return out


def fill(msg, seed):
    """Give every field a distinct non-default value."""
    k = seed
    for name, typ in msg.get_fields_and_field_types().items():
        k += 1
        v = getattr(msg, name)
        if hasattr(v, "get_fields_and_field_types"):
            fill(v, k * 10)
        elif typ == "string":
            setattr(msg, name, f"{name}-{k}")
        elif typ == "boolean":
            setattr(msg, name, k % 2 == 0)
        elif typ.startswith(("uint", "int", "octet")):
            setattr(msg, name, (k * 7) % 200 + 1 if typ in ("uint8", "octet", "int8") else k * 1_000_003)
        elif typ.startswith(("double", "float")):
            setattr(msg, name, math.pi * k)
    if hasattr(msg, "sec"):
        msg.sec, msg.nanosec = 1_700_000_000 + seed, 123_456_789 + seed
    return msg


def main():
    mode = sys.argv[1]
    rclpy.init()
    node = rclpy.create_node(f"roundtrip_{mode}")
    if mode == "pub":
        pubs = {k: node.create_publisher(t, f"/roundtrip/{k}", QOS) for k, t in TYPES.items()}
        msgs = {k: fill(t(), i * 100) for i, (k, t) in enumerate(TYPES.items())}
        print(json.dumps({k: to_dict(m) for k, m in msgs.items()}), flush=True)
        end = time.monotonic() + 30
        while time.monotonic() < end:
            for k, p in pubs.items():
                p.publish(msgs[k])
            rclpy.spin_once(node, timeout_sec=0.1)
    else:
        got = {}
        for k, t in TYPES.items():
            node.create_subscription(t, f"/roundtrip/{k}", lambda m, k=k: got.setdefault(k, to_dict(m)), QOS)
        end = time.monotonic() + 30
        while len(got) < len(TYPES) and time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.1)
        print(json.dumps(got), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
