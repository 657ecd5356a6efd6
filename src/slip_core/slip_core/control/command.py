"""The answer type of every controller, the `Controller` protocol, and the one way to mark a fallback."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Command:
    """A controller's answer for one step: controls (rad, N/m), prediction, cost and solve time (s)."""

    touchdown_angle: float
    azimuth: float
    stiffness_compression: float
    stiffness_decompression: float
    controller: str
    predicted_state: np.ndarray
    predicted_cost: float
    solve_time: float
    fallback: bool = False
    reason: str = ""

    def control(self) -> tuple[float, float, float, float]:
        """Return (theta, phi, k_c, k_d) in rad, rad, N/m, N/m."""
        return (self.touchdown_angle, self.azimuth, self.stiffness_compression, self.stiffness_decompression)


class Controller(Protocol):
    """What the runtime needs of a controller: a name, ``reset()`` and ``solve(state, budget_s)``.

    ``solve`` never raises for a bad state: NaN or out-of-domain states get the declared fallback.
    """

    name: str

    def reset(self) -> None:
        """Forget warm-start state."""

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the command for the apex state within ``budget`` seconds."""


def as_fallback(fallback: Controller, state, name: str, reason: str, t0: float,
                budget: float = math.inf) -> Command:
    """Return the fallback's command for ``state``, marked as ``name``'s fallback with the reason.

    The solve time (s) runs from ``t0`` (``time.perf_counter``) so it includes the primary's attempt;
    the fallback's own reason, if any, follows in parentheses.
    """
    c = fallback.solve(state, budget)
    why = f"{reason} ({c.reason})" if c.reason else reason
    return replace(c, controller=name, solve_time=time.perf_counter() - t0, fallback=True, reason=why)
