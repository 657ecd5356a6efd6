"""The stack's topics, their message types and QoS: one place for the nodes, the recorder and the bags."""

from __future__ import annotations

import re
from dataclasses import dataclass

# Relative names, as ROS nodes declare them: a node started in a namespace (``namespace:=hopper1`` on the
# launch, ``--ros-args -r __ns:=/hopper1`` on ``ros2 run``) publishes /hopper1/slip/apex_state and
# /hopper1/diagnostics, so several hoppers share one ROS graph without a message crossing. In the root
# namespace they are the names the stack always had (/slip/apex_state, /diagnostics).
APEX_STATE = "slip/apex_state"
TOUCHDOWN_COMMAND = "slip/touchdown_command"
STEP_OUTCOME = "slip/step_outcome"
PERTURB = "slip/perturb"
LANE_CHANGE = "slip/lane_change"
DIAGNOSTICS = "diagnostics"
MARKERS = "slip/markers"
ROSOUT = "/rosout"  # absolute in ROS 2: every node's log, whatever its namespace

#: The stack's own topics, relative (what a namespace prefixes).
STACK_TOPICS = (APEX_STATE, TOUCHDOWN_COMMAND, STEP_OUTCOME, PERTURB, LANE_CHANGE, DIAGNOSTICS, MARKERS)


def normalize_namespace(namespace: str) -> str:
    """Return a namespace as ROS spells it resolved: '' for the root, else '/a/b' (no trailing slash)."""
    parts = [p for p in (namespace or "").split("/") if p]
    for p in parts:
        if not (p[0].isalpha() or p[0] == "_") or not all(c.isalnum() or c == "_" for c in p):
            raise ValueError(f"namespace {namespace!r}: each part must be letters, digits and '_', "
                             "not starting with a digit")
    return "".join("/" + p for p in parts)


def absolute(name: str, namespace: str = "") -> str:
    """Return the resolved topic name of a relative stack topic in a namespace ('' = the root)."""
    return name if name.startswith("/") else f"{normalize_namespace(namespace)}/{name}"


def split_namespace(topic: str) -> tuple[str, str]:
    """Return (namespace, root name) of a resolved stack topic; ('', topic) for any other topic."""
    for name in STACK_TOPICS:
        if topic.endswith("/" + name):
            return topic[: -len(name) - 1], "/" + name
    return "", topic


def recording_regex(namespace: str = "") -> str:
    """Return the demo's recording selection for a namespace: the stack's topics there (and /rosout at the root)."""
    ns = normalize_namespace(namespace)
    if not ns:
        return r"^/(slip/.*|diagnostics|rosout)$"
    return "^" + re.escape(ns) + r"/(slip/.*|diagnostics)$"


#: The stack's topics as the root namespace spells them (/slip/apex_state, /diagnostics, ...).
STACK_ROOT_NAMES = frozenset(absolute(name) for name in STACK_TOPICS)


#: The recorded topics (root names, as ``read_bag`` keys them) and their ROS 2 type names.
TOPICS = {
    absolute(APEX_STATE): "slip_msgs/msg/ApexState",
    absolute(TOUCHDOWN_COMMAND): "slip_msgs/msg/TouchdownCommand",
    absolute(STEP_OUTCOME): "slip_msgs/msg/StepOutcome",
    absolute(DIAGNOSTICS): "diagnostic_msgs/msg/DiagnosticArray",
    ROSOUT: "rcl_interfaces/msg/Log",
}

#: The demo's recording selection in the root namespace (slip_recorder's topic_regex).
DEMO_TOPIC_REGEX = recording_regex()


@dataclass(frozen=True)
class QosSpec:
    """A QoS profile as plain data (the nodes build rclpy's QoSProfile from it)."""

    depth: int = 10
    reliable: bool = True
    keep_last: bool = True


#: Every stack topic: reliable, keep-last 10 (a step's messages must not be dropped).
STACK_QOS = QosSpec()
