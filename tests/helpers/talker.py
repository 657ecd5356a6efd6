"""Publishes std_msgs/String on each topic given, 20 times a second, for a number of seconds."""

import sys
import time

import rclpy
from std_msgs.msg import String


def main():
    seconds, names = float(sys.argv[1]), sys.argv[2:]
    rclpy.init()
    node = rclpy.create_node("talker")
    pubs = [node.create_publisher(String, t, 10) for t in names]
    end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < end:
        for p in pubs:
            p.publish(String(data=f"{k}"))
        k += 1
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
