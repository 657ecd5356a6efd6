"""The one-step regulator problem of Bhounsule et al. (eq. 5): target, reference control, weights, bounds."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ..physics.gaits import fixed_point_2d
from ..physics.maps import expand_controls
from ..physics.params import PAPER_THETA0, ControlBounds, RegulatorWeights, SlipParams
from .command import Command


@dataclass(frozen=True)
class Regulator:
    """The one-step regulator problem: target x0, reference u0, weights and control bounds."""

    params: SlipParams
    x0: np.ndarray  # (vx, z) fixed point
    control_names: tuple[str, ...]
    u0: np.ndarray
    bounds: np.ndarray  # (n_u, 2)
    weights: RegulatorWeights = field(default_factory=RegulatorWeights)
    #: Restrict theta to l0 cos(theta) <= z (the leg must reach the ground). The paper's
    #: optimiser had only the box bounds; ``slip eval --bounds-only`` reproduces that.
    enforce_touchdown: bool = True

    def __post_init__(self) -> None:
        # derived once: the cost is evaluated thousands of times per second
        scale = np.array([self.params.stiffness if n.startswith("stiffness") else 1.0 for n in self.control_names])
        object.__setattr__(self, "u_scale", scale)
        object.__setattr__(self, "_q", np.asarray(self.weights.state, dtype=float))
        object.__setattr__(self, "_r", np.resize(np.asarray(self.weights.control, dtype=float),
                                                 len(self.control_names)) / scale**2)

    @property
    def state_weights(self) -> np.ndarray:
        """Return Q's diagonal as :meth:`cost` applies it (per state, 1 / state unit squared)."""
        return self._q

    @property
    def control_weights(self) -> np.ndarray:
        """Return R's diagonal as :meth:`cost` applies it, per control (1 / control unit squared: stiffness scaled)."""
        return self._r

    def cost(self, x_next: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Return the one-step costs (N,) of predicted next states (N, 2) and controls (N, n_u).

        J = dx' Q dx + du' R du with du in scaled units (rad, k / k_nominal); R repeats its last
        entry for extra controls.
        """
        dx = x_next - self.x0
        du = u - self.u0
        return (dx * dx) @ self._q + (du * du) @ self._r

    def residuals(self, x_next: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Return the weighted residuals (N, n_x + n_u) whose squares sum, row by row, to :meth:`cost`."""
        return np.column_stack([(x_next - self.x0) * np.sqrt(self._q), (u - self.u0) * np.sqrt(self._r)])

    def bounds_for(self, z: float) -> np.ndarray | None:
        """Return the control box for an apex at height z (m), touchdown limit applied; None if empty."""
        b = self.bounds.copy()
        if self.enforce_touchdown and "touchdown_angle" in self.control_names:
            i = self.control_names.index("touchdown_angle")
            ratio = min(1.0, float(z) / self.params.leg_length)
            b[i, 0] = max(b[i, 0], math.acos(ratio) + 1e-9)
            if b[i, 0] > b[i, 1]:
                return None
        return b

    def full(self, u: np.ndarray) -> np.ndarray:
        """Return (N, 4) full controls for (N, n_u) controls."""
        return expand_controls(u, self.control_names, self.params)

    def command(self, name: str, u: np.ndarray, x_pred: np.ndarray, cost: float, t0: float, *,
                fallback: bool = False, reason: str = "") -> Command:
        """Return a Command for control u with the solve time (s) measured from t0 (perf clock)."""
        f = self.full(np.asarray(u, dtype=float)[None, :])[0]
        dt = time.perf_counter() - t0
        return Command.from_control(f, controller=name, predicted_state=x_pred, predicted_cost=cost, solve_time=dt,
                                    fallback=fallback, reason=reason)


def paper_regulator(params: SlipParams, control_names: tuple[str, ...] = ("touchdown_angle",),
                    bounds: ControlBounds | None = None, theta0: float = PAPER_THETA0,
                    enforce_touchdown: bool = True) -> Regulator:
    """Return the paper's regulator: fixed point at theta0 (z held at 1.038 l0), Q = diag(1, 100), R = 0.1."""
    x0 = np.array(_paper_fixed_point(params, float(theta0)))
    b = bounds or ControlBounds()
    u0 = np.array([theta0 if n == "touchdown_angle" else (0.0 if n == "azimuth" else params.stiffness)
                   for n in control_names])
    return Regulator(params, x0, tuple(control_names), u0, b.for_names(tuple(control_names)),
                     enforce_touchdown=enforce_touchdown)


@lru_cache(maxsize=16)
def _paper_fixed_point(params: SlipParams, theta0: float) -> tuple[float, float]:
    """Return the fixed point (vx m/s, z m) at theta0 with z held at 1.038 l0, solved once per parameters."""
    fp = fixed_point_2d(params, theta0, z=1.038 * params.leg_length)
    return float(fp.state[0]), float(fp.state[1])


def valid_state(state, size: int = 2) -> np.ndarray | None:
    """Return the state as a float array of ``size`` entries; None if malformed, non-finite or z <= 0."""
    s = np.asarray(state, dtype=float).ravel()
    if s.size != size or not np.all(np.isfinite(s)) or s[-1] <= 0:
        return None
    return s
