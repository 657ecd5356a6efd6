"""Sets parameters of a running node as `ros2 param set` does (the node's set_parameters service).

Usage: set_params.py NODE NAME=VALUE [NAME=VALUE ...]; VALUE is read as YAML (0.5 -> double, true -> bool).
Prints one JSON line per parameter: {"name", "successful", "reason"}.
"""

import json
import sys

import rclpy
import yaml
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient


def main() -> int:
    node_name, pairs = sys.argv[1], [a.split("=", 1) for a in sys.argv[2:]]
    rclpy.init()
    node = rclpy.create_node("set_params")
    client = AsyncParameterClient(node, node_name)
    if not client.wait_for_services(timeout_sec=20.0):
        print(json.dumps({"error": f"no parameter services on {node_name}"}), flush=True)
        return 1
    params = [Parameter(k, value=yaml.safe_load(v)) for k, v in pairs]
    future = client.set_parameters(params)
    rclpy.spin_until_future_complete(node, future, timeout_sec=20.0)
    for p, r in zip(params, future.result().results):
        print(json.dumps({"name": p.name, "successful": r.successful, "reason": r.reason}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
