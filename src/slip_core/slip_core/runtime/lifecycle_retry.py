"""When to send a managed node's transition request again: a request can be lost at first contact.

A service client's ``wait_for_service`` says the server is there once the client has matched it, but the
server may not yet have matched the client: a request sent then can be lost, and its answer never comes
(launch_ros waits for it without a limit; CI met that twice). ``TransitionRetry`` decides from what the
node says its state is: still the transition's start state after ``retry_after`` s without an answer
means the request never arrived, so it is sent again; the goal state means it arrived and only the answer
was lost; a state in between means the node is still working on it. The caller passes times in (s), so
it is tested with a fake clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

#: transition -> (the state it starts from, the state it ends in), as lifecycle_msgs labels them.
TRANSITION_STATES = {"configure": ("unconfigured", "inactive"), "activate": ("inactive", "active"),
                     "deactivate": ("active", "inactive"), "cleanup": ("inactive", "unconfigured"),
                     "shutdown": ("inactive", "finalized")}


@dataclass
class TransitionRetry:
    """One transition request: when to ask the node's state, and whether to send the request again."""

    transition: str
    retry_after: float = 3.0  # s without an answer before the node's state is asked
    timeout: float = 120.0  # s in all, from the first request, before giving up
    max_requests: int = 5  # requests in all (the first one included)
    started: float = field(default=math.nan, init=False)
    sent_at: float = field(default=math.nan, init=False)
    requests: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if self.transition not in TRANSITION_STATES:
            raise ValueError(f"transition must be one of {', '.join(TRANSITION_STATES)}, got {self.transition!r}")
        if not (0 < self.retry_after <= self.timeout and self.max_requests >= 1):
            raise ValueError(f"expected 0 < retry_after ({self.retry_after}) <= timeout ({self.timeout}) "
                             f"and max_requests ({self.max_requests}) >= 1")

    def sent(self, now: float) -> None:
        """Record that the request was sent at ``now`` (s)."""
        if self.requests == 0:
            self.started = now
        self.sent_at, self.requests = now, self.requests + 1

    def ask_state(self, now: float) -> bool:
        """Return True when the request has waited ``retry_after`` s without an answer: ask the node's state."""
        return now - self.sent_at >= self.retry_after

    def decide(self, now: float, state: str | None) -> str:
        """Return what to do at ``now`` given the node's state label (None: it did not answer either).

        "done" (the goal state: the transition happened, only its answer was lost), "resend" (still the start
        state: the request never arrived), "wait" (in between, or no answer: ask again after ``retry_after``
        s), or "give up" (``timeout`` s have passed, or ``max_requests`` went unanswered).
        """
        start, goal = TRANSITION_STATES[self.transition]
        if state == goal:
            return "done"
        if now - self.started >= self.timeout:
            return "give up"
        if state == start:
            return "resend" if self.requests < self.max_requests else "give up"
        self.sent_at = now  # the next look at the state comes retry_after s from now
        return "wait"

    def remaining(self, now: float) -> float:
        """Return the s left before ``timeout`` (0 when it has passed)."""
        return max(0.0, self.started + self.timeout - now)
