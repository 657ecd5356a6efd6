"""slip_lifecycle: drive a managed node through transitions, as ``ros2 lifecycle set`` does, and wait for each.

Usage: slip_lifecycle NODE TRANSITION [TRANSITION ...] (e.g. /slip_controller configure activate).
Exits 0 when every transition succeeded and prints the final state; exits 1 with one line naming the
transition that failed (the node's log says why: a model that does not verify, for one).
"""

from __future__ import annotations

import sys

import rclpy
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState

TRANSITIONS = {"configure": Transition.TRANSITION_CONFIGURE, "activate": Transition.TRANSITION_ACTIVATE,
               "deactivate": Transition.TRANSITION_DEACTIVATE, "cleanup": Transition.TRANSITION_CLEANUP,
               "shutdown": Transition.TRANSITION_INACTIVE_SHUTDOWN}


def main(argv: list[str] | None = None) -> int:
    """Run the transitions in order; return 0 on success, 1 on the first failure, 2 on bad usage."""
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) < 2 or any(t not in TRANSITIONS for t in args[1:]):
        print(f"usage: slip_lifecycle NODE {{{'|'.join(TRANSITIONS)}}} ...", file=sys.stderr)
        return 2
    target = args[0].rstrip("/")
    rclpy.init()
    node = rclpy.create_node("slip_lifecycle")
    try:
        change = node.create_client(ChangeState, f"{target}/change_state")
        get = node.create_client(GetState, f"{target}/get_state")
        if not (change.wait_for_service(timeout_sec=60.0) and get.wait_for_service(timeout_sec=10.0)):
            print(f"slip_lifecycle: {target} offers no lifecycle services", file=sys.stderr)
            return 1
        for name in args[1:]:
            req = ChangeState.Request()
            req.transition.id = TRANSITIONS[name]
            fut = change.call_async(req)
            rclpy.spin_until_future_complete(node, fut, timeout_sec=120.0)
            if fut.result() is None or not fut.result().success:
                print(f"slip_lifecycle: {target}: transition {name} failed", file=sys.stderr)
                return 1
        fut = get.call_async(GetState.Request())
        rclpy.spin_until_future_complete(node, fut, timeout_sec=10.0)
        print(f"{target}: {fut.result().current_state.label if fut.result() else 'unknown'}")
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
