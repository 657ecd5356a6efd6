"""slip_recorder: records the run's topics into a rosbag2 MCAP bag (slip_core.bags).

Subscribes to the slip topics, /diagnostics and /rosout with raw (serialized) callbacks, so
recording never deserializes and never blocks the control loop; a timer flushes the open
chunk every ``flush_period`` seconds, so a crash or ``kill -9`` loses at most that much.
"""

from __future__ import annotations

import json
import os
import sys

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, Log, ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from slip_core.artifacts.files import default_models_dir
from slip_core.io.bags import BagWriter, qos_profiles
from slip_core.runtime import topics
from slip_core.runtime.monitoring import freeze_heap
from slip_core.runtime.topics import TOPICS
from slip_msgs.msg import ApexState, StepOutcome, TouchdownCommand

QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
TYPES = {topics.APEX_STATE: ApexState, topics.TOUCHDOWN_COMMAND: TouchdownCommand,
         topics.STEP_OUTCOME: StepOutcome, topics.DIAGNOSTICS: DiagnosticArray, topics.ROSOUT: Log}


PARAMETERS = [
    ("bag_dir", "", ParameterDescriptor(description="bag directory to create (must not exist)")),
    ("run_id", "", ParameterDescriptor(description="run identifier, stored as metadata")),
    ("run_parameters", "{}", ParameterDescriptor(description="JSON of the run's parameters, stored")),
    ("models_dir", default_models_dir(),
     ParameterDescriptor(description="models directory whose manifest is stored with the bag")),
    ("ready_path", "", ParameterDescriptor(
        description="write this file once every slip topic has a matched publisher (launch ordering)")),
    ("nice", 10, ParameterDescriptor(
        description="lower this process's CPU priority by this much (os.nice): the control loop "
                    "comes first when the cores are busy",
        integer_range=[IntegerRange(from_value=0, to_value=19, step=1)])),
    ("flush_period", 0.5, ParameterDescriptor(
        description="flush the open chunk this often, s (bounds what a crash loses)",
        floating_point_range=[FloatingPointRange(from_value=0.01, to_value=60.0, step=0.0)])),
]


class Recorder(Node):
    """Writes every message of the run's topics to one bag."""

    def __init__(self) -> None:
        super().__init__("slip_recorder")
        self.declare_parameters("", PARAMETERS)
        g = lambda n: self.get_parameter(n).value  # noqa: E731
        bag_dir = g("bag_dir") or os.path.join("bags", g("run_id") or "run")
        meta = {"slip_run": {"run_id": g("run_id"), "parameters": g("run_parameters")}}
        manifest = os.path.join(g("models_dir"), "manifest.json")
        if os.path.isfile(manifest):
            with open(manifest, encoding="utf-8") as fh:
                meta["slip_models"] = {"manifest": fh.read()}
        self.bag = BagWriter(bag_dir, meta)
        self.subs = {}
        for topic, type_name in TOPICS.items():
            depth = 1000 if topic == "/rosout" else 10
            self.bag.add_topic(topic, type_name, qos_profiles(depth))
            self.subs[topic] = self.create_subscription(TYPES[topic], topic, self._cb(topic), QOS, raw=True)
        self.create_timer(g("flush_period"), self.bag.flush)
        self.ready_path = g("ready_path")
        if self.ready_path:
            self._ready_timer = self.create_timer(0.05, self._check_ready)
        self.get_logger().info(f"recording {len(TOPICS)} topics to {bag_dir}")

    def _check_ready(self) -> None:
        # the controller's commands are what a too-early start would lose: wait for its publisher
        if self.subs["/slip/touchdown_command"].get_publisher_count() > 0:
            with open(self.ready_path, "w", encoding="ascii") as fh:
                fh.write("ready\n")
            self._ready_timer.cancel()

    def _cb(self, topic: str):
        def cb(data: bytes, info) -> None:
            self.bag.write(topic, data, int(info["received_timestamp"]), int(info["source_timestamp"]))
        return cb


def main(args: list[str] | None = None) -> int:
    """Record until shut down; close the bag cleanly on SIGINT."""
    rclpy.init(args=args if args is not None else sys.argv)
    try:
        node = Recorder()
    except (ValueError, OSError) as e:
        print(f"slip_recorder: error: {e}", file=sys.stderr)
        rclpy.try_shutdown()
        return 2
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    os.nice(int(node.get_parameter("nice").value))
    freeze_heap()
    try:
        ex.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.bag.close()
        print(json.dumps({"bag": node.bag.dir, "messages": {t: v.count for t, v in node.bag.topics.items()}}))
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
