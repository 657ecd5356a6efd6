"""Calls a service as `ros2 service call` does: call_service.py TYPE NAME REQUEST_YAML; prints the response as JSON."""

import importlib
import json
import sys

import rclpy
import yaml


def main() -> int:
    type_name, name, request = sys.argv[1], sys.argv[2], yaml.safe_load(sys.argv[3]) or {}
    pkg, kind, cls = type_name.split("/")
    srv = getattr(importlib.import_module(f"{pkg}.{kind}"), cls)
    rclpy.init()
    node = rclpy.create_node("call_service")
    client = node.create_client(srv, name)
    if not client.wait_for_service(timeout_sec=30.0):
        print(json.dumps({"error": f"no service {name}"}))
        return 1
    req = srv.Request()
    for k, v in request.items():
        setattr(req, k, v)
    fut = client.call_async(req)
    rclpy.spin_until_future_complete(node, fut, timeout_sec=30.0)
    res = fut.result()
    print(json.dumps({f: getattr(res, f) for f in res.get_fields_and_field_types()}))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
