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


def _controller_tree(ctl: object, seen: set[int] | None = None) -> list[object]:
    """Return ctl and every controller reachable through its attributes (wrappers, fallbacks), once each."""
    seen = set() if seen is None else seen
    if id(ctl) in seen or not hasattr(ctl, "__dict__"):
        return []
    seen.add(id(ctl))
    out = [ctl]
    for v in vars(ctl).values():
        if hasattr(v, "solve") and hasattr(v, "__dict__"):
            out += _controller_tree(v, seen)
    return out


def probe(ctl: Controller, state, budget: float) -> Command:
    """Return ctl's command for state without changing ctl (warm starts and counters are restored after).

    For warming caches ahead of a real apex: the next real solve starts from exactly the state it would
    have had, so a recorded run replays bit for bit.
    """
    saved = [(c, dict(vars(c))) for c in _controller_tree(ctl)]
    try:
        return ctl.solve(state, budget)
    finally:
        for c, d in saved:
            vars(c).clear()
            vars(c).update(d)
