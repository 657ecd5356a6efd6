"""The answer type of every controller, the `Controller` contract, and the one way to mark a fallback."""

from __future__ import annotations

import copy
import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True, kw_only=True)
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

    @classmethod
    def from_control(cls, u, *, controller: str, predicted_state, predicted_cost: float, solve_time: float,
                     fallback: bool = False, reason: str = "") -> Command:
        """Return the Command of the control vector u = (theta, phi, k_c, k_d) (rad, rad, N/m, N/m)."""
        return cls(touchdown_angle=float(u[0]), azimuth=float(u[1]), stiffness_compression=float(u[2]),
                   stiffness_decompression=float(u[3]), controller=controller,
                   predicted_state=np.asarray(predicted_state, dtype=float), predicted_cost=float(predicted_cost),
                   solve_time=float(solve_time), fallback=fallback, reason=reason)

    def control(self) -> tuple[float, float, float, float]:
        """Return (theta, phi, k_c, k_d) in rad, rad, N/m, N/m."""
        return (self.touchdown_angle, self.azimuth, self.stiffness_compression, self.stiffness_decompression)


class Controller(ABC):
    """The contract between a controller and the runtime: ``solve``, ``reset`` and the hooks it declares.

    A subclass sets ``name``, implements ``solve`` (it never raises for a bad state: NaN or out-of-domain
    states get the declared fallback) and overrides what it supports. The capabilities are declared,
    as controller_interface's hooks and scikit-learn's tags are, so the runtime asks instead of probing:

    - ``bounded``: one solve costs a fixed, small time, so the runtime answers inline (else on a worker
      guarded by a watchdog);
    - ``presolves``: ``prepare(command)`` pre-solves for the apex a command predicts (the runtime calls
      it once the command is out);
    - ``lane_changes``: ``set_lane(y)`` moves the reference lane (3D);
    - ``state_fields``: the attributes a solve may change (warm start, plan, counters). ``save_state``
      copies exactly these, deeply, so ``probe`` can solve without leaving a trace;
    - ``children()``: the controllers it wraps or falls back to (their state is saved with its own);
    - ``stats()``: counters for the node's diagnostics (e.g. pre-solve hits).
    """

    name: str = ""
    bounded: bool = False
    presolves: bool = False
    lane_changes: bool = False
    state_fields: tuple[str, ...] = ()
    fallback: Controller | None = None  # the declared fallback, where the controller has one

    @abstractmethod
    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the command for the apex state within ``budget`` seconds."""

    def reset(self) -> None:
        """Forget warm-start state (this controller's and its children's)."""
        for c in self.children():
            c.reset()

    def children(self) -> tuple[Controller, ...]:
        """Return the controllers this one wraps or falls back to (default: its declared fallback)."""
        return () if self.fallback is None else (self.fallback,)

    def prepare(self, command: Command) -> None:  # noqa: B027 - a hook with a do-nothing default, not abstract
        """Pre-solve for the apex ``command`` predicts (only where ``presolves``; default: nothing)."""

    def set_lane(self, y: float) -> None:
        """Move the reference lane to y (m); only where ``lane_changes``."""
        raise NotImplementedError(f"{self.name} has no reference lane")

    def stats(self) -> dict[str, int]:
        """Return the controller's counters for diagnostics (default: none)."""
        return {}

    def save_state(self) -> list:
        """Return a deep copy of the declared state of this controller and its children (for restore_state)."""
        return [(c, {f: copy.deepcopy(getattr(c, f)) for f in c.state_fields}) for c in controller_tree(self)]

    def restore_state(self, saved: list) -> None:
        """Put back what save_state returned."""
        for c, values in saved:
            for f, v in values.items():
                setattr(c, f, v)


def as_fallback(fallback: Controller, state, name: str, reason: str, t0: float,
                budget: float = math.inf) -> Command:
    """Return the fallback's command for ``state``, marked as ``name``'s fallback with the reason.

    The solve time (s) runs from ``t0`` (``time.perf_counter``) so it includes the primary's attempt;
    the fallback's own reason, if any, follows in parentheses.
    """
    c = fallback.solve(state, budget)
    why = f"{reason} ({c.reason})" if c.reason else reason
    return replace(c, controller=name, solve_time=time.perf_counter() - t0, fallback=True, reason=why)


def controller_tree(ctl: Controller) -> list[Controller]:
    """Return ctl and every controller it wraps or falls back to (``children()``, recursively), once each."""
    out, seen, todo = [], set(), [ctl]
    while todo:
        c = todo.pop(0)
        if id(c) not in seen:
            seen.add(id(c))
            out.append(c)
            todo.extend(c.children())
    return out


def probe(ctl: Controller, state, budget: float) -> Command:
    """Return ctl's command for state without changing ctl (its declared state is saved and restored).

    For warming caches ahead of a real apex: the next real solve starts from exactly the state it would
    have had, so a recorded run replays bit for bit.
    """
    saved = ctl.save_state()
    try:
        return ctl.solve(state, budget)
    finally:
        ctl.restore_state(saved)
