"""Oracles: controllers that know the plant's true model (the upper bound a learned model can approach).

``nlqr-exact@plant`` and ``nlqr-exact-kd@plant`` are the exact-map NLQRs whose predictor steps the
true hopper (:meth:`slip_core.physics.plant.Plant.true_params`: its mass, leg, spring and damping;
not its noise or ground, which nobody can predict).  ``deadbeat@plant`` solves the deadbeat
correction on that true map online (Newton with continuation, tens of ms), falling back to
``nlqr-exact-kd@plant``.  All of them aim at the nominal model's target x*: the task stays "hop at
x*", whatever the hopper really is.

On an engine plant (``--plant engine=mujoco``) the true map is the engine itself: ``nlqr-exact@plant``
and ``nlqr-exact-kd@plant`` then first solve on the analytic map of the true parameters and search the
engine's own steps around that answer (:class:`EngineNLQR`; each candidate is one engine hop, so
this is an offline ceiling, run with ``--budget inf``).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from ..physics.params import SlipParams
from ..physics.plant import Plant, engine_hopper
from .command import Command, Controller, as_fallback
from .deadbeat2d import Deadbeat2D
from .lqr import OneStepLQR
from .nlqr import EXACT_GLOBAL_SEARCH, EXACT_SEARCH_2U, NLQR, ZoomSearch, exact_predictor
from .regulator import Regulator, paper_regulator, valid_state

ORACLE_NAMES = ("nlqr-exact@plant", "nlqr-exact-kd@plant", "deadbeat@plant")


def make_oracle(name: str, nominal: SlipParams, plant: Plant, enforce_touchdown: bool = True) -> Controller:
    """Return the named oracle for a plant (ValueError for an unknown name)."""
    true = plant.true_params(nominal)
    if name in ("nlqr-exact@plant", "nlqr-exact-kd@plant"):
        kd = "-kd" in name
        names = ("touchdown_angle", "stiffness_decompression") if kd else ("touchdown_angle",)
        reg = paper_regulator(nominal, names, enforce_touchdown=enforce_touchdown)
        truth = replace(reg, params=true)  # the same target and weights, the true map to predict with
        search = EXACT_SEARCH_2U if kd else EXACT_GLOBAL_SEARCH  # the ceiling: always the whole grid
        analytic = NLQR(truth, name, exact_predictor(truth), lambda s: True, search,
                        fallback=OneStepLQR(paper_regulator(nominal, enforce_touchdown=enforce_touchdown)),
                        bounded=False)
        if plant.engine == "exact":
            return analytic
        return EngineNLQR(truth, name, engine_predictor(truth, plant), analytic)
    if name == "deadbeat@plant":
        x_star = paper_regulator(nominal).x0
        return OnlineDeadbeat(Deadbeat2D(true, x_star=x_star), make_oracle("nlqr-exact-kd@plant", nominal, plant))
    raise ValueError(f"unknown oracle {name!r}; known: {', '.join(ORACLE_NAMES)}")


class OnlineDeadbeat(Controller):
    """The 2D deadbeat correction solved at every apex on a given map; its fallback where none exists."""

    name = "deadbeat@plant"
    bounded = False

    def __init__(self, solver: Deadbeat2D, fallback: Controller) -> None:
        self.solver, self.fallback = solver, fallback

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the one-step deadbeat command for the apex, or the fallback's."""
        t0 = time.perf_counter()
        s = valid_state(state)
        if s is None:
            return as_fallback(self.fallback, state, self.name, "invalid apex state", t0, budget)
        r = self.solver.solve(s, budget)
        if not r.ok:
            return as_fallback(self.fallback, s, self.name, f"no deadbeat correction ({r.reason})", t0, budget)
        u = r.control
        return Command.from_control(u, controller=self.name, predicted_state=np.array(self.solver.x_star, dtype=float),
                                    predicted_cost=0.0, solve_time=time.perf_counter() - t0)


def engine_predictor(reg: Regulator, plant: Plant):
    """Return predict(state, controls) -> (x_next, success) stepping the plant's engine hopper (no noise)."""
    hopper = engine_hopper(reg.params, plant.engine_settings())

    def predict(state, controls):
        full = reg.full(controls)
        out = np.full((len(full), 2), np.nan)
        ok = np.zeros(len(full), dtype=bool)
        for i, u in enumerate(full):
            r = hopper.step([0.0, state[0], 0.0, 0.0, state[1]], u)
            out[i], ok[i] = r.apex_2d, r.success
        return out, ok

    return predict


class EngineNLQR(Controller):
    """The NLQR on an engine: the analytic map's answer, then a zoom over the engine's own steps around it."""

    bounded = False
    #: Half-width of the engine search around the analytic answer, per control (rad, N/m).
    HALF_WIDTH = (math.radians(4.0), 2_000.0)
    #: The engine search: 17 candidates per control, then 2 x 9 (a 0.5 deg grid, then ~0.01 deg); on (theta, k_d)
    #: 9 x 3, then 2 x (5 x 3): 57 engine hops a solve (an engine hop is ~60 ms: 3-4 s a solve, offline).
    SEARCH = ZoomSearch(points=(17, 9, 9))
    SEARCH_2U = ZoomSearch(points=((9, 3), (5, 3), (5, 3)))

    def __init__(self, reg: Regulator, name: str, predict, analytic: NLQR) -> None:
        self.reg, self.name, self._predict = reg, name, predict
        self.analytic = analytic
        self.fallback = analytic

    def reset(self) -> None:
        """Forget the analytic solver's warm start."""
        self.analytic.reset()

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the engine-searched command for the apex, or the analytic map's where the engine finds nothing."""
        t0 = time.perf_counter()
        s = valid_state(state)
        if s is None:
            return as_fallback(self.fallback, state, self.name, "invalid apex state", t0, budget)
        first = self.analytic.solve(s, budget)
        if first.fallback:
            return first
        u0 = np.array([first.touchdown_angle] if len(self.reg.control_names) == 1 else
                      [first.touchdown_angle, first.stiffness_decompression])
        box = self.reg.bounds_for(s[-1])
        half = np.asarray(self.HALF_WIDTH[:len(u0)])
        local = np.column_stack([np.maximum(box[:, 0], u0 - half), np.minimum(box[:, 1], u0 + half)])
        search = self.SEARCH if len(u0) == 1 else self.SEARCH_2U
        u, x_pred, j = search.run(lambda grid: self._predict(s, grid), self.reg, t0, budget, u0, local)[:3]
        if u is None or not math.isfinite(j):
            return first
        return self.reg.command(self.name, u, x_pred, j, t0)
