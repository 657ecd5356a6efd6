"""Oracles: controllers that know the plant's true model (the upper bound a learned model can approach).

``nlqr-exact@plant`` and ``nlqr-exact-kd@plant`` are the exact-map NLQRs whose predictor steps the
true hopper (:meth:`slip_core.physics.plant.Plant.true_params`: its mass, leg, spring and damping;
not its noise or ground, which nobody can predict).  ``deadbeat@plant`` solves the deadbeat
correction on that true map online (Newton with continuation, tens of ms), falling back to
``nlqr-exact-kd@plant``.  All of them aim at the nominal model's target x*: the task stays "hop at
x*", whatever the hopper really is.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from ..physics.params import SlipParams
from ..physics.plant import Plant
from .command import Command, Controller, as_fallback
from .deadbeat2d import Deadbeat2D
from .lqr import OneStepLQR
from .nlqr import EXACT_SEARCH, EXACT_SEARCH_2U, NLQR, exact_predictor
from .regulator import paper_regulator, valid_state

ORACLE_NAMES = ("nlqr-exact@plant", "nlqr-exact-kd@plant", "deadbeat@plant")


def make_oracle(name: str, nominal: SlipParams, plant: Plant, enforce_touchdown: bool = True) -> Controller:
    """Return the named oracle for a plant (ValueError for an unknown name)."""
    true = plant.true_params(nominal)
    if name in ("nlqr-exact@plant", "nlqr-exact-kd@plant"):
        kd = "-kd" in name
        names = ("touchdown_angle", "stiffness_decompression") if kd else ("touchdown_angle",)
        reg = paper_regulator(nominal, names, enforce_touchdown=enforce_touchdown)
        truth = replace(reg, params=true)  # the same target and weights, the true map to predict with
        return NLQR(truth, name, exact_predictor(truth), lambda s: True, EXACT_SEARCH_2U if kd else EXACT_SEARCH,
                    fallback=OneStepLQR(paper_regulator(nominal, enforce_touchdown=enforce_touchdown)), bounded=False)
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
