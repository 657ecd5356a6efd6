"""A stand-in managed node whose first change_state request is never answered, as if it had been lost.

deaf_lifecycle.py NAME COUNT_FILE: serves NAME/change_state and NAME/get_state. The first change_state request
is held without an answer (what a lost request looks like to the client); the node stays 'unconfigured'. Each
later one applies: configure -> 'inactive', activate -> 'active'. COUNT_FILE gets the number of change_state
requests seen, after each.
"""

import sys
import threading

import rclpy
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor

GOAL = {Transition.TRANSITION_CONFIGURE: "inactive", Transition.TRANSITION_ACTIVATE: "active"}


def main() -> int:
    name, count_file = sys.argv[1], sys.argv[2]
    rclpy.init()
    node = rclpy.create_node(name.strip("/").replace("/", "_") + "_deaf")
    state, seen, held = ["unconfigured"], [0], threading.Event()

    def change(request, response):
        seen[0] += 1
        with open(count_file, "w") as fh:
            fh.write(str(seen[0]))
        if seen[0] == 1:
            held.wait()  # never answered while the node runs
            return response
        state[0] = GOAL.get(request.transition.id, state[0])
        response.success = True
        return response

    def get(request, response):
        response.current_state.label = state[0]
        return response

    group = ReentrantCallbackGroup()
    node.create_service(ChangeState, f"{name}/change_state", change, callback_group=group)
    node.create_service(GetState, f"{name}/get_state", get, callback_group=group)
    ex = MultiThreadedExecutor(num_threads=4)
    ex.add_node(node)
    try:
        ex.spin()
    except (KeyboardInterrupt, rclpy.executors.ExternalShutdownException):
        pass
    finally:
        held.set()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
