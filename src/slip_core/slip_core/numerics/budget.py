"""A solve's time budget: start a solver step only where it is likely to end inside the budget.

A solver that checks its clock only before each step overruns its budget by up to one step; in the 3D
deadbeat polish a step is a Jacobian (nine two-step rollouts: 1.5 ms in-process, 3-6 ms on two shared
cores) against a budget of ~7 ms. :class:`StepCost` remembers how long the last few steps of one kind
took, so the solver can stop before a step that would end past the budget and answer with what it has.
It is a memory of the machine's speed, not solver state: under an infinite budget it changes no answer.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

#: How many recent durations a StepCost keeps; it answers with their longest.
COST_WINDOW = 8


class StepCost:
    """The longest of the last ``window`` durations (s, on ``clock``) of one kind of solver step."""

    def __init__(self, window: int = COST_WINDOW, clock: Callable[[], float] = time.perf_counter) -> None:
        self._recent: deque[float] = deque(maxlen=window)
        self.clock = clock

    @property
    def seconds(self) -> float:
        """Return the longest recent duration (s; 0 before any step was timed)."""
        return max(self._recent, default=0.0)

    def fits(self, t0: float, budget: float) -> bool:
        """Return True when one more step, started now, likely ends within ``budget`` s of ``t0`` (s, same clock).

        A refusal forgets the oldest duration: a slow outlier (a first call that loaded compiled code) cannot keep
        every later step from running, and after ``window`` refusals the next step runs and is timed again.
        """
        if self.clock() - t0 + self.seconds <= budget:
            return True
        if self._recent:
            self._recent.popleft()
        return False

    def run(self, fn: Callable[..., T], *args) -> T:
        """Return fn(*args), with its duration recorded."""
        t = self.clock()
        try:
            return fn(*args)
        finally:
            self._recent.append(self.clock() - t)
