"""The closed loop on the exact map: a controller stepping a hopper from one apex, step by step.

:func:`rollout` is what the offline evaluation (``slip eval``) and the basin sweeps
(``slip sweep basin``) run per initial condition; :class:`Rollout` is its record, with the
convergence rule of Bhounsule et al. sec. 5 (every component within 1 % of x*).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..physics.failures import Failure
from ..physics.params import SlipParams
from ..physics.plant import Plant

N_STEPS = 5
CONVERGED_TOL = 0.01
#: Solve budget per step in the offline evaluation: the apex-to-touchdown time at the fixed point.
DEFAULT_BUDGET = 0.1416


@dataclass
class Rollout:
    """One initial condition under one controller: per-step states, commands and timings."""

    controller: str
    initial: tuple[float, float]
    states: list  # apex states (vx, z), including the initial one
    commands: list  # (theta, phi, k_c, k_d) per step
    costs: list
    solve_times: list  # s
    deadlines: list  # s, apex-to-touchdown time per step
    fallbacks: list
    failure: str  # Failure name, NONE when all steps succeeded
    presolved: list = field(default_factory=list)  # per step: answered from a pre-solve

    @property
    def stabilized(self) -> bool:
        """Return True when all steps succeeded."""
        return self.failure == Failure.NONE.name

    def converged(self, x_star: np.ndarray, tol: float = CONVERGED_TOL) -> bool:
        """Return True when the final apex is within tol (relative, per component) of x_star."""
        if not self.stabilized:
            return False
        x = np.asarray(self.states[-1])
        return bool(np.all(np.abs(x - x_star) <= tol * np.abs(x_star)))

    def steps_to_converge(self, x_star: np.ndarray, tol: float = CONVERGED_TOL) -> int | None:
        """Return the first step after which the apex stays within tol of x_star, or None."""
        for k in range(1, len(self.states)):
            if all(np.all(np.abs(np.asarray(s) - x_star) <= tol * np.abs(x_star)) for s in self.states[k:]):
                return k if self.stabilized else None
        return None


def rollout(ctl, x0: tuple[float, float], params: SlipParams, n_steps: int = N_STEPS,
            budget: float = DEFAULT_BUDGET, plant: Plant | None = None) -> Rollout:
    """Return the rollout of n_steps steps from x0 with the controller in the loop.

    The steps are the exact map of ``params``, or (``plant``) the true hopper's, which the controller
    sees through the plant's sensing noise.  The states recorded are the true ones.
    """
    plant = plant or Plant()
    ctl.reset()
    x = np.array(x0, dtype=float)
    r = Rollout(ctl.name, (float(x0[0]), float(x0[1])), [x.tolist()], [], [], [], [], [], Failure.NONE.name)
    for k in range(n_steps):
        cmd = ctl.solve(plant.sense(x, k), budget)
        r.presolved.append(cmd.reason.startswith("pre-solved"))
        if ctl.presolves:  # pre-solving: for the apex this command predicts, before it comes
            ctl.prepare(cmd)
        r.commands.append(list(cmd.control()))
        r.costs.append(cmd.predicted_cost)
        r.solve_times.append(cmd.solve_time)
        r.fallbacks.append(cmd.fallback)
        res = plant.step(x, cmd.control(), params, k)
        r.deadlines.append(res.t_touchdown)
        if not res.success:
            r.failure = res.failure.name
            break
        x = res.apex_2d
        r.states.append(x.tolist())
    return r
