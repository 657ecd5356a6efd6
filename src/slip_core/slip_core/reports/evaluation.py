"""Offline evaluation of the controllers on the paper's 90 initial conditions (Bhounsule et al. sec. 5).

Each initial condition runs 5 steps on the exact map with the controller in the loop;
stabilised = no failure in 5 steps; converged = every component within 1 % of the
regulator's fixed point after step 5.  Initial conditions are spread over the cores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..control.factory import make_controller
from ..learning.parallel import parallel_map
from ..physics.failures import Failure
from ..physics.maps import step
from ..physics.params import PAPER_2D, PAPER_VX, PAPER_Z, SlipParams

PAPER_STABILISED = {"dlqr": 48.89, "nlqr-p2": 91.11, "nlqr-gp": 82.22, "nlqr-nn": 93.0, "nlqr-exact": 96.67}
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
            budget: float = DEFAULT_BUDGET) -> Rollout:
    """Return the rollout of n_steps exact steps from x0 with the controller in the loop."""
    ctl.reset()
    x = np.array(x0, dtype=float)
    r = Rollout(ctl.name, (float(x0[0]), float(x0[1])), [x.tolist()], [], [], [], [], [], Failure.NONE.name)
    for _ in range(n_steps):
        cmd = ctl.solve(x, budget)
        r.presolved.append(cmd.reason.startswith("pre-solved"))
        if hasattr(ctl, "prepare"):  # pre-solving: for the apex this command predicts, before it comes
            ctl.prepare(cmd)
        r.commands.append(list(cmd.control()))
        r.costs.append(cmd.predicted_cost)
        r.solve_times.append(cmd.solve_time)
        r.fallbacks.append(cmd.fallback)
        res = step(x, cmd.control(), params)
        r.deadlines.append(res.t_touchdown)
        if not res.success:
            r.failure = res.failure.name
            break
        x = res.apex_2d
        r.states.append(x.tolist())
    return r


_WORKER: dict = {}


def _init_worker(names, models_dir, params_dict, enforce_touchdown, presolve=False):
    params = SlipParams.from_dict(params_dict)
    _WORKER["params"] = params
    _WORKER["ctl"] = {n: make_controller(n, models_dir, params, enforce_touchdown=enforce_touchdown, presolve=presolve)
                      for n in names}


def _run_ic(args):
    name, x0 = args
    return rollout(_WORKER["ctl"][name], x0, _WORKER["params"])


def initial_conditions() -> list[tuple[float, float]]:
    """Return the paper's 90 initial conditions (vx 0.5..5 by 0.5, z 0.95..1.15 by 0.025)."""
    return [(float(vx), float(z)) for vx in PAPER_VX for z in PAPER_Z]


def evaluate(names: list[str], models_dir: str, params: SlipParams = PAPER_2D, progress: bool = True,
             workers: int | None = None, enforce_touchdown: bool = True,
             presolve: bool = False) -> dict[str, list[Rollout]]:
    """Return {controller: rollouts over the 90 initial conditions}, run in parallel."""
    for n in names:  # fail fast, in this process, on an unknown name or a bad model file
        make_controller(n, models_dir, params)
    ics = initial_conditions()
    jobs = [(n, x0) for n in names for x0 in ics]
    out: dict[str, list[Rollout]] = {n: [] for n in names}
    init = (names, models_dir, params.to_dict(), enforce_touchdown, presolve)
    for r in parallel_map(_run_ic, jobs, desc="evaluating", unit="run", progress=progress, workers=workers,
                          initializer=_init_worker, initargs=init, chunksize=5):
        out[r.controller].append(r)
    return out


def summarise(results: dict[str, list[Rollout]], x_star: np.ndarray) -> dict:
    """Return per-controller percentages and solve-time percentiles (the ``--json`` document)."""
    out = {}
    for name, rs in results.items():
        times = np.array([t for r in rs for t in r.solve_times]) * 1e3
        dl = np.array([d for r in rs for d in r.deadlines if math.isfinite(d)]) * 1e3
        conv_steps = [r.steps_to_converge(x_star) for r in rs]
        out[name] = {
            "stabilized_pct": 100.0 * np.mean([r.stabilized for r in rs]),
            "converged_pct": 100.0 * np.mean([r.converged(x_star) for r in rs]),
            "converged_within_2_steps_pct": 100.0 * np.mean([s is not None and s <= 2 for s in conv_steps]),
            "solve_p50_ms": float(np.percentile(times, 50)),
            "solve_p99_ms": float(np.percentile(times, 99)),
            "deadline_p50_ms": float(np.percentile(dl, 50)) if dl.size else math.nan,
            "deadline_min_ms": float(dl.min()) if dl.size else math.nan,
            "fallback_pct": 100.0 * np.mean([f for r in rs for f in r.fallbacks]),
            "presolved_pct": 100.0 * np.mean([p for r in rs for p in r.presolved]) if rs[0].presolved else 0.0,
            "paper_stabilized_pct": PAPER_STABILISED.get(name),
            "n": len(rs),
        }
    return out
