"""Publishes std_msgs/String on each topic given, 20 times a second, for a number of seconds.

``--subscribers=N`` first waits (up to 60 s) until every topic has N matched subscriptions, so recorders
that are still starting miss nothing of the timed stretch; it prints "publishing" as the stretch begins.
"""

import sys
import time

import rclpy
from std_msgs.msg import String


def main():
    seconds, names = float(sys.argv[1]), [a for a in sys.argv[2:] if not a.startswith("--")]
    wanted = next((int(a.split("=", 1)[1]) for a in sys.argv[2:] if a.startswith("--subscribers=")), 0)
    rclpy.init()
    node = rclpy.create_node("talker")
    pubs = [node.create_publisher(String, t, 10) for t in names]
    give_up = time.monotonic() + 60.0
    while any(p.get_subscription_count() < wanted for p in pubs):
        if time.monotonic() > give_up:
            sys.exit(f"talker: fewer than {wanted} subscribers after 60 s")
        rclpy.spin_once(node, timeout_sec=0.05)
    print("publishing", flush=True)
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
