"""Step failure codes; the values are the StepOutcome.msg constants."""

from __future__ import annotations

from enum import IntEnum


class Failure(IntEnum):
    """Why a step did not reach the next apex (0 = it did)."""

    NONE = 0
    FELL_BACKWARD = 1  # horizontal speed negative at lift-off (paper condition 1)
    BODY_BELOW_GROUND = 2  # body height below zero during stance (paper condition 2)
    TAKEOFF_DOWNWARD = 3  # vertical speed negative at lift-off (paper condition 3)
    APEX_TOO_LOW = 4  # next apex below min_apex_height_ratio * l0 (paper condition 4)
    NO_TOUCHDOWN = 5  # apex too low for the leg angle, or the leg extends at contact
    LEG_COLLAPSED = 6  # body reached the foot (leg shorter than collapse_ratio * l0)
    NON_FINITE = 7  # NaN or inf in the state or the control
    STANCE_TIMEOUT = 8  # no lift-off within the stance time limit
    FOOT_SLIPPED = 9  # the foot slid along the ground in stance (an engine plant's friction; never the map)

    @property
    def detail(self) -> str:
        """Return a one-line human description of the failure."""
        return _DETAIL[self]


_DETAIL = {
    Failure.NONE: "step completed",
    Failure.FELL_BACKWARD: "horizontal speed negative at lift-off (fell backward)",
    Failure.BODY_BELOW_GROUND: "body went below the ground during stance",
    Failure.TAKEOFF_DOWNWARD: "vertical speed negative at lift-off",
    Failure.APEX_TOO_LOW: "next apex lower than the minimum apex height",
    Failure.NO_TOUCHDOWN: "no touchdown possible: apex too low for this leg angle",
    Failure.LEG_COLLAPSED: "leg collapsed: the body reached the foot",
    Failure.NON_FINITE: "non-finite state or control",
    Failure.STANCE_TIMEOUT: "no lift-off within the stance time limit",
    Failure.FOOT_SLIPPED: "the foot slipped: friction could not hold the leg force",
}
