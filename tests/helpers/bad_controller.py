"""A misbehaving controller process: answers every apex with a NaN command and a wrong-step command."""

import math
import time

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy

from slip_msgs.msg import ApexState, TouchdownCommand

QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def main():
    rclpy.init()
    node = rclpy.create_node("bad_controller")
    pub = node.create_publisher(TouchdownCommand, "/slip/touchdown_command", QOS)

    def on_apex(msg):
        nan = TouchdownCommand(step=msg.step, touchdown_angle=math.nan, stiffness_compression=1e4,
                               stiffness_decompression=1e4, controller="bad")
        wrong = TouchdownCommand(step=msg.step + 5, touchdown_angle=0.35, stiffness_compression=1e4,
                                 stiffness_decompression=1e4, controller="bad")
        pub.publish(nan)
        pub.publish(wrong)

    node.create_subscription(ApexState, "/slip/apex_state", on_apex, QOS)
    end = time.monotonic() + 120
    try:
        while time.monotonic() < end and rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)
    except KeyboardInterrupt:
        pass
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
