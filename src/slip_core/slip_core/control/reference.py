"""Constant-control laws: the declared fallback that answers the reference gait's control."""

from __future__ import annotations

import math

import numpy as np

from .command import Command, Controller


class ConstantControl(Controller):
    """A declared fallback that always answers the same control (e.g. the reference gait's)."""

    bounded = True

    def __init__(self, control, x_pred, name: str = "reference") -> None:
        self.u = tuple(float(v) for v in control)
        self.x_pred = np.asarray(x_pred, dtype=float)
        self.name = name

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the constant control (rad, N/m), marked as a fallback."""
        return Command.from_control(self.u, controller=self.name, predicted_state=self.x_pred, predicted_cost=math.nan,
                                    solve_time=0.0, fallback=True, reason="reference control")
