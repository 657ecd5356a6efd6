"""A fallback checked on the exact map: the primary's answer if its step succeeds and lands where it can
be trusted again, else a backup's.

The deadbeat controller's fallback outside its law's domain is a stiffness NLQR on a surrogate.  At
a few apexes its answer fails on the real map, or succeeds into a state the surrogate has never seen
(from (1.0, 0.95) it slows the hopper to 0.39 m/s, below its training data, and the hopper falls two
steps later).  One exact step (tens of microseconds) tells, and the backup, the exact-map NLQR, which
respects the remaining budget, answers instead.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from ..physics.maps import step
from ..physics.params import SlipParams
from .command import Command, Controller


class ExactChecked(Controller):
    """Answers with ``primary`` when its command succeeds on the exact map, else with ``backup``."""

    def __init__(self, primary: Controller, backup: Controller, params: SlipParams,
                 trusted: Callable[[np.ndarray], bool] = lambda x: True) -> None:
        self.primary, self.backup, self.params, self.trusted = primary, backup, params, trusted
        self.name = primary.name
        self.bounded = primary.bounded  # the backup only runs within the budget left

    def children(self) -> tuple[Controller, ...]:
        """Return the primary and the backup."""
        return (self.primary, self.backup)

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the primary's command if its exact step succeeds, else the backup's (with the reason)."""
        t0 = time.perf_counter()
        c = self.primary.solve(state, budget)
        s = np.asarray(state, dtype=float).ravel()
        try:
            r = step(s, c.control(), self.params)
        except ValueError:  # a malformed state: the primary's (fallback) answer stands
            return c
        if r.success and self.trusted(r.apex_2d):
            return c
        b = self.backup.solve(s, budget - (time.perf_counter() - t0))
        why = (f"{self.primary.name}'s command " + ("lands outside its model's domain" if r.success else
                                                     "fails on the exact map") + f": {self.backup.name}")
        return replace(b, controller=self.name, solve_time=time.perf_counter() - t0, fallback=True,
                       reason=why + (f" ({b.reason})" if b.reason else ""))
