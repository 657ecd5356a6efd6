"""The stack's topics, their message types and QoS: one place for the nodes, the recorder and the bags."""

from __future__ import annotations

from dataclasses import dataclass

APEX_STATE = "/slip/apex_state"
TOUCHDOWN_COMMAND = "/slip/touchdown_command"
STEP_OUTCOME = "/slip/step_outcome"
PERTURB = "/slip/perturb"
LANE_CHANGE = "/slip/lane_change"
DIAGNOSTICS = "/diagnostics"
ROSOUT = "/rosout"
MARKERS = "/slip/markers"

#: The recorded topics and their ROS 2 type names (the recorder and the bag readers use this map).
TOPICS = {
    APEX_STATE: "slip_msgs/msg/ApexState",
    TOUCHDOWN_COMMAND: "slip_msgs/msg/TouchdownCommand",
    STEP_OUTCOME: "slip_msgs/msg/StepOutcome",
    DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
    ROSOUT: "rcl_interfaces/msg/Log",
}

#: The demo's recording selection (slip_recorder's topic_regex): the stack's topics, /diagnostics, /rosout.
DEMO_TOPIC_REGEX = r"^/(slip/.*|diagnostics|rosout)$"


@dataclass(frozen=True)
class QosSpec:
    """A QoS profile as plain data (the nodes build rclpy's QoSProfile from it)."""

    depth: int = 10
    reliable: bool = True
    keep_last: bool = True


#: Every stack topic: reliable, keep-last 10 (a step's messages must not be dropped).
STACK_QOS = QosSpec()
