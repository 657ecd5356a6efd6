"""Deadbeat control (Carver, Cowan, Guckenheimer): solve F(x, u) = x* by Newton with continuation.

2D sagittal law.  With energy conserved in flight and stance, the only way to change the
energy is the stiffness switch at the bottom: dE = 1/2 (k_d - k_c) delta^2.  The law uses
u = (theta, s) with the synergy k_c = k*(1 - s), k_d = k*(1 + s) (k_c + k_d = 2 k*, a
linear synergy in the sense of Carver et al.'s Fig. 4): both energy-adding and
energy-removing perturbations are corrected, and the solution is unique, so it can be
tabulated.  ``compare_parameterisations`` is the evidence for this choice against
u = (theta, k_d) with k_c fixed and the minimum-norm u = (theta, k_c, k_d).

Newton's method with continuation (Carver et al., sec. II E): walk from the reference
(x*, u*) along the segment to the perturbed apex; after a failed Newton solve halve the
increment, after a fast one (<= 3 iterations) grow it by 30 %.  The law g(x) is tabulated
offline on a grid of apex states (``slip_core.learning.laws``), stored by
``slip_core.artifacts.laws`` and read at run time by bilinear interpolation; outside its domain the
controller falls back to a stiffness NLQR on a surrogate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..artifacts.laws import DeadbeatLaw
from ..numerics.differences import FD_STEP, fd_points, fd_residual_jac
from ..numerics.newton import newton_continuation
from ..physics.gaits import fixed_point_2d
from ..physics.maps import step, step_batch
from ..physics.params import PAPER_2D, PAPER_THETA0, PAPER_VX, PAPER_Z, SlipParams
from .command import Command, Controller, as_fallback

#: Stiffness bounds of the deadbeat law, N/m: 0.25 k* .. 4 k* (k* = 10 kN/m in the paper).
STIFFNESS_BOUNDS = (2_500.0, 40_000.0)
THETA_BOUNDS = (math.radians(1.0), math.radians(75.0))


@dataclass(frozen=True)
class Parameterisation:
    """How the solver's unknowns map to (theta, phi, k_c, k_d)."""

    name: str
    n: int
    to_full: Callable[[np.ndarray, float], np.ndarray]  # (N, n), k* -> (N, 4)
    reference: Callable[[float, float], np.ndarray]  # theta*, k* -> u*


def _synergy(u, k):
    return np.column_stack([u[:, 0], np.zeros(len(u)), k * (1 - u[:, 1]), k * (1 + u[:, 1])])


def _kd_only(u, k):
    return np.column_stack([u[:, 0], np.zeros(len(u)), np.full(len(u), k), k * u[:, 1]])


def _both(u, k):
    return np.column_stack([u[:, 0], np.zeros(len(u)), k * u[:, 1], k * u[:, 2]])


PARAMETERISATIONS = {
    "synergy": Parameterisation("synergy", 2, _synergy, lambda th, k: np.array([th, 0.0])),
    "kd": Parameterisation("kd", 2, _kd_only, lambda th, k: np.array([th, 1.0])),
    "minnorm": Parameterisation("minnorm", 3, _both, lambda th, k: np.array([th, 1.0, 1.0])),
}


@dataclass
class NewtonResult:
    """Outcome of one deadbeat solve."""

    u: np.ndarray | None  # solver unknowns, None when it failed
    control: np.ndarray | None  # (theta, phi, k_c, k_d)
    iterations: int
    continuation_steps: int
    residual: float
    reason: str = ""

    @property
    def ok(self) -> bool:
        """Return True when a correcting control was found."""
        return self.u is not None


def _in_bounds(full: np.ndarray) -> np.ndarray:
    th, kc, kd = full[:, 0], full[:, 2], full[:, 3]
    return ((th >= THETA_BOUNDS[0]) & (th <= THETA_BOUNDS[1]) & (kc >= STIFFNESS_BOUNDS[0])
            & (kc <= STIFFNESS_BOUNDS[1]) & (kd >= STIFFNESS_BOUNDS[0]) & (kd <= STIFFNESS_BOUNDS[1]))


class Deadbeat2D:
    """One-step deadbeat solver of the 2D map to the fixed point x* (vx, z)."""

    def __init__(self, params: SlipParams = PAPER_2D, x_star: np.ndarray | None = None,
                 theta_star: float = PAPER_THETA0, parameterisation: str = "synergy") -> None:
        self.params = params
        self.theta_star = theta_star
        self.x_star = (fixed_point_2d(params, theta_star, z=1.038 * params.leg_length).state
                       if x_star is None else np.asarray(x_star, dtype=float))
        self.par = PARAMETERISATIONS[parameterisation]
        self.u_star = self.par.reference(theta_star, params.stiffness)

    def residual_jac(self, x: np.ndarray, u: np.ndarray):
        """Return F(x, u) - x* and its Jacobian w.r.t. u (central differences), or (None, None)."""
        us = fd_points(u, FD_STEP)
        full = self.par.to_full(us, self.params.stiffness)
        if not np.all(_in_bounds(full)):
            return None, None
        res = step_batch(np.broadcast_to(x, (len(us), 2)), full, self.params, parallel=False)
        if np.any(res.codes != 0):
            return None, None
        return fd_residual_jac(res.apex_2d, self.x_star, FD_STEP)

    def solve(self, x: np.ndarray, budget: float = math.inf) -> NewtonResult:
        """Return the deadbeat control correcting apex x (vx, z) to x* in one step."""
        x = np.asarray(x, dtype=float)
        if not np.all(np.isfinite(x)):
            return NewtonResult(None, None, 0, 0, math.nan, "non-finite state")
        u, it, st, res, why = newton_continuation(self.residual_jac, self.x_star, self.u_star, x, budget=budget)
        if u is None:
            return NewtonResult(None, None, it, st, res, why)
        full = self.par.to_full(u[None, :], self.params.stiffness)[0]
        return NewtonResult(u, full, it, st, res)


def compare_parameterisations(params: SlipParams = PAPER_2D) -> dict:
    """Return, per parameterisation, how many of the paper's 90 initial conditions admit a law."""
    out = {}
    for name in PARAMETERISATIONS:
        db = Deadbeat2D(params, parameterisation=name)
        solved = []
        for vx in PAPER_VX:
            for z in PAPER_Z:
                solved.append(db.solve(np.array([vx, z])).ok)
        out[name] = {"solved": int(np.sum(solved)), "of": len(solved)}
    return out


class DeadbeatController(Controller):
    """Reads the tabulated law; outside its domain answers with the declared fallback (a stiffness NLQR)."""

    name = "deadbeat"

    def __init__(self, law: DeadbeatLaw, fallback: Controller, params: SlipParams) -> None:
        self.law, self.fallback, self.params = law, fallback, params
        self.bounded = fallback.bounded  # the law read itself is microseconds
        self.x_star = np.asarray(law.header["x_star"])

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the law's command, or the fallback's (with the reason) where the law has no valid answer.

        The interpolated command is checked with one exact step (tens of microseconds): near the edge of
        the law's domain an interpolation between solved grid points can fail on the real map.
        """
        t0 = time.perf_counter()
        u = self.law(state)
        if u is None:
            return as_fallback(self.fallback, state, self.name, "state outside the deadbeat law's domain", t0, budget)
        if not step(np.asarray(state, dtype=float), tuple(u), self.params).success:
            return as_fallback(self.fallback, state, self.name, "the law's interpolated command fails on the exact map",
                               t0, budget)
        return Command.from_control(u, controller=self.name, predicted_state=self.x_star.copy(), predicted_cost=0.0,
                                    solve_time=time.perf_counter() - t0)
