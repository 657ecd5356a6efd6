"""Linear-quadratic regulators on the exact map linearised at the fixed point (Bhounsule et al., sec. 3.2.1).

``OneStepLQR`` (controller ``dlqr``) is the paper's: it minimises the one-step cost
(A dx + B du)' Q (A dx + B du) + du' R du, a finite-horizon regulator of horizon 1, so
K = (B' Q B + R)^-1 B' Q A.  ``InfiniteHorizonLQR`` (controller ``dlqr-dare``) is the textbook
discrete LQR: K from the stabilising solution P of the discrete algebraic Riccati equation
(scipy.linalg.solve_discrete_are).  Both clip to the control bounds; docs/reproduction.md shows
the two side by side on the 90 initial conditions.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..physics.gaits import linearize_2d
from .command import Command, Controller
from .regulator import Regulator, valid_state


class OneStepLQR(Controller):
    """One-step (horizon 1) discrete LQR on the linearised exact map, clipped to the bounds."""

    bounded = True  # closed form: microseconds, answered inline by the runtime

    def __init__(self, reg: Regulator, name: str = "dlqr") -> None:
        self.reg, self.name = reg, name
        lin = linearize_2d(reg.params, reg.x0, reg.u0, reg.control_names)
        self.A, self.B = lin.A, lin.B
        self.Q = np.diag(reg.weights.state)
        s = reg.u_scale
        self.R = np.diag(np.resize(np.asarray(reg.weights.control, dtype=float), len(s)) / s**2)
        self.K = self.gain()

    def gain(self) -> np.ndarray:
        """Return K (n_u, n_x) with du = -K dx minimising the one-step cost."""
        return np.linalg.solve(self.B.T @ self.Q @ self.B + self.R, self.B.T @ self.Q @ self.A)

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the clipped LQR command for the apex state (vx, z)."""
        t0 = time.perf_counter()
        reg = self.reg
        s = valid_state(state)
        if s is None:
            return reg.command(self.name, reg.u0, reg.x0, math.nan, t0, fallback=True,
                               reason="non-finite or invalid state")
        dx = s - reg.x0
        u = np.clip(reg.u0 - self.K @ dx, reg.bounds[:, 0], reg.bounds[:, 1])
        x_pred = reg.x0 + self.A @ dx + self.B @ (u - reg.u0)
        cost = float(reg.cost(x_pred[None, :], u[None, :])[0])
        return reg.command(self.name, u, x_pred, cost, t0)


class InfiniteHorizonLQR(OneStepLQR):
    """Infinite-horizon discrete LQR: the gain from the discrete algebraic Riccati equation, clipped."""

    def __init__(self, reg: Regulator, name: str = "dlqr-dare") -> None:
        super().__init__(reg, name)

    def gain(self) -> np.ndarray:
        """Return K = (R + B' P B)^-1 B' P A with P the stabilising DARE solution."""
        from scipy.linalg import solve_discrete_are

        self.P = solve_discrete_are(self.A, self.B, self.Q, self.R)
        return np.linalg.solve(self.R + self.B.T @ self.P @ self.B, self.B.T @ self.P @ self.A)
