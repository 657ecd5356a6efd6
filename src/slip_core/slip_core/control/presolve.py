"""Pre-solving: solve for the next apex before it happens, correct to first order when it comes.

After a command goes out, the controller's own model predicts the next apex x^ (the command's
``predicted_state``).  ``prepare`` solves for x^ and for x^ +- h e_i (off the hot path, in the time
between the command and the next apex) and keeps u(x^) and the sensitivity du/dx by central
differences.  At the real apex x, ``solve`` answers u(x^) + du/dx (x - x^) when x lies inside a
trust region around x^ (per component, relative to the state's scale), and solves again outside it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from .command import Command, Controller


@dataclass
class _Prepared:
    x_hat: np.ndarray
    command: Command
    u: np.ndarray  # (4,) control at x_hat
    du_dx: np.ndarray  # (4, n) sensitivity


class PreSolving(Controller):
    """Wraps a controller: answers from a pre-solve with a first-order correction inside a trust region."""

    presolves = True
    state_fields = ("_prep", "hits", "misses")

    def __init__(self, inner: Controller, trust: float = 0.01, step: float = 1e-2,
                 scale: tuple[float, ...] = (1.0, 0.1)) -> None:
        self.inner, self.trust, self.step = inner, trust, step
        self.scale = np.asarray(scale, dtype=float)  # m/s, m: the trust region is trust * scale per component
        self.name = inner.name
        self.bounded, self.lane_changes = inner.bounded, inner.lane_changes
        self._prep: _Prepared | None = None
        self.hits = self.misses = 0

    def children(self) -> tuple[Controller, ...]:
        """Return the wrapped controller."""
        return (self.inner,)

    def reset(self) -> None:
        """Forget the pre-solve and the inner controller's warm start."""
        self._prep = None
        self.inner.reset()

    def set_lane(self, y: float) -> None:
        """Move the wrapped controller's reference lane (m)."""
        self.inner.set_lane(y)

    def stats(self) -> dict[str, int]:
        """Return the pre-solve hits and misses (and the wrapped controller's counters)."""
        return {**self.inner.stats(), "presolve_hits": self.hits, "presolve_misses": self.misses}

    def prepare(self, command: Command) -> None:
        """Pre-solve for the apex this command predicts (call after the command is out)."""
        self._prep = None
        x_hat = np.asarray(command.predicted_state, dtype=float).ravel()
        if command.fallback or x_hat.size != self.scale.size or not np.all(np.isfinite(x_hat)):
            return
        c0 = self.inner.solve(x_hat)
        if c0.fallback:
            return
        cols = []
        for i in range(x_hat.size):
            h = self.step * self.scale[i]
            cp = self.inner.solve(x_hat + h * np.eye(x_hat.size)[i])
            cm = self.inner.solve(x_hat - h * np.eye(x_hat.size)[i])
            if cp.fallback or cm.fallback:
                return
            cols.append((np.array(cp.control()) - np.array(cm.control())) / (2 * h))
        self._prep = _Prepared(x_hat, c0, np.array(c0.control()), np.column_stack(cols))

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the corrected pre-solve inside the trust region, else the inner controller's solve."""
        t0 = time.perf_counter()
        p = self._prep
        self._prep = None
        s = np.asarray(state, dtype=float).ravel()
        if p is not None and s.shape == p.x_hat.shape and np.all(np.isfinite(s)) \
                and np.all(np.abs(s - p.x_hat) <= self.trust * self.scale):
            self.hits += 1
            u = p.u + p.du_dx @ (s - p.x_hat)
            return replace(p.command, touchdown_angle=float(u[0]), azimuth=float(u[1]),
                           stiffness_compression=float(u[2]), stiffness_decompression=float(u[3]),
                           solve_time=time.perf_counter() - t0, reason="pre-solved, first-order correction")
        self.misses += 1
        return self.inner.solve(state, budget)
