"""slip_lifecycle: drive a managed node through transitions, as ``ros2 lifecycle set`` does, and wait for each.

Usage: slip_lifecycle NODE TRANSITION [TRANSITION ...] [--timeout S] (e.g. /slip_controller configure activate).
A request that gets no answer within 3 s is checked against the node's state: one that never arrived (the node
is still in the transition's start state) is sent again, one whose answer was lost (the node is in the goal
state) counts as done. Exits 0 when every transition succeeded and prints the final state; 1 with one line
naming the transition the node refused (its log says why: a model that does not verify, for one); 2 on bad
usage; 3 with one line when the node did not answer within ``--timeout`` s (default 120) for each transition;
130 on Ctrl-C.
"""

from __future__ import annotations

import sys
import time

import rclpy
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState

from slip_core.runtime.lifecycle_retry import TransitionRetry
from slip_core.runtime.monitoring import stopped_by_shutdown

TRANSITIONS = {"configure": Transition.TRANSITION_CONFIGURE, "activate": Transition.TRANSITION_ACTIVATE,
               "deactivate": Transition.TRANSITION_DEACTIVATE, "cleanup": Transition.TRANSITION_CLEANUP,
               "shutdown": Transition.TRANSITION_INACTIVE_SHUTDOWN}
#: s to wait for a get_state answer (a node busy in a transition answers it only afterwards)
STATE_ANSWER = 2.0


def _call(node, client, request, timeout: float):
    """Return the service's answer, or None (the pending request dropped) if none came within timeout s."""
    fut = client.call_async(request)
    rclpy.spin_until_future_complete(node, fut, timeout_sec=timeout)
    if fut.done():
        return fut.result()
    client.remove_pending_request(fut)
    return None


def _state(node, get) -> str | None:
    """Return the node's state label, or None if it did not answer within STATE_ANSWER s."""
    answer = _call(node, get, GetState.Request(), STATE_ANSWER)
    return answer.current_state.label if answer is not None else None


def _transition(node, change, get, target: str, name: str, timeout: float) -> int:
    """Run one transition, sending it again while it is lost; return 0 (done), 1 (refused) or 3 (no answer)."""
    req = ChangeState.Request()
    req.transition.id = TRANSITIONS[name]
    retry = TransitionRetry(name, retry_after=min(3.0, timeout), timeout=timeout)
    fut = change.call_async(req)
    retry.sent(time.monotonic())
    while True:
        now = time.monotonic()
        rclpy.spin_until_future_complete(node, fut, timeout_sec=min(retry.retry_after, retry.remaining(now)))
        if fut.done():
            return 0 if fut.result().success else 1
        if not retry.ask_state(time.monotonic()):
            continue
        state = _state(node, get)
        decision = retry.decide(time.monotonic(), state)
        if decision == "done":
            change.remove_pending_request(fut)
            return 0
        if decision == "give up":
            change.remove_pending_request(fut)
            print(f"slip_lifecycle: {target}: no answer to {name} within {timeout:g} s ({retry.requests} requests, "
                  f"state {state or 'unknown'})", file=sys.stderr)
            return 3
        if decision == "resend":
            print(f"slip_lifecycle: {target}: {name} not answered in {retry.retry_after:g} s and still {state}: "
                  "sending it again", file=sys.stderr)
            change.remove_pending_request(fut)
            fut = change.call_async(req)
            retry.sent(time.monotonic())


def _parse(args: list[str]) -> tuple[str, list[str], float] | None:
    """Return (node, transitions, timeout s) from the command line, or None if it is not valid."""
    timeout = 120.0
    if "--timeout" in args:
        i = args.index("--timeout")
        try:
            timeout = float(args[i + 1])
        except (IndexError, ValueError):
            return None
        args = args[:i] + args[i + 2:]
    if len(args) < 2 or any(t not in TRANSITIONS for t in args[1:]) or not timeout > 0:
        return None
    return args[0].rstrip("/"), args[1:], timeout


def main(argv: list[str] | None = None) -> int:
    """Run the transitions in order; return 0 on success, 1 when one is refused, 2 on bad usage, 3 on no answer
    (130 on Ctrl-C)."""
    parsed = _parse(list(sys.argv[1:] if argv is None else argv))
    if parsed is None:
        print(f"usage: slip_lifecycle NODE {{{'|'.join(TRANSITIONS)}}} ... [--timeout S]", file=sys.stderr)
        return 2
    target, transitions, timeout = parsed
    rclpy.init()
    node = rclpy.create_node("slip_lifecycle")
    try:
        return _run(node, target, transitions, timeout)
    except BaseException as e:  # noqa: BLE001 - Ctrl-C while it waits, in any of its forms: no traceback
        if not stopped_by_shutdown(e, rclpy.ok):
            raise
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def _run(node, target: str, transitions: list[str], timeout: float) -> int:
    """Run the transitions on ``target``; return main's exit code."""
    change = node.create_client(ChangeState, f"{target}/change_state")
    get = node.create_client(GetState, f"{target}/get_state")
    end = time.monotonic() + timeout
    if not (change.wait_for_service(timeout_sec=timeout)
            and get.wait_for_service(timeout_sec=max(0.1, end - time.monotonic()))):
        print(f"slip_lifecycle: {target} offers no lifecycle services (waited {timeout:g} s)", file=sys.stderr)
        return 3
    for name in transitions:
        rc = _transition(node, change, get, target, name, timeout)
        if rc == 1:
            print(f"slip_lifecycle: {target}: transition {name} failed", file=sys.stderr)
        if rc:
            return rc
    print(f"{target}: {_state(node, get) or 'unknown'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
