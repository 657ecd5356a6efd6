"""The one place that knows every controller: names, how each is built, and its declared fallback.

Every controller answers ``solve(state, budget_s)`` with a :class:`~slip_core.control.command.Command`
and never raises for a bad state (see :class:`~slip_core.control.command.Controller`).

- ``dlqr``: one-step LQR on the map linearised at the fixed point (Bhounsule et al. 3.2.1);
  ``dlqr-dare``: the infinite-horizon (Riccati) LQR on the same linearisation.
- ``nlqr-<model>``: one-step NLQR (eq. 5) on a surrogate; ``nlqr-exact`` on the exact map.
  Fallback: ``dlqr``.
- ``deadbeat``: the offline law of :mod:`slip_core.control.deadbeat2d` read by interpolation;
  outside the law's domain ``nlqr-nn-kd``, checked by one exact step, else ``nlqr-exact``.
- 3D model: ``deadbeat`` (law, online Newton where the budget allows, then ``nlqr-nn-3d`` on a coarser grid);
  ``deadbeat-branches`` (the same, and before the NLQR the law's other branches from their stored
  solutions); ``nlqr-p2-3d``, ``nlqr-nn-3d``
  (fallback: the reference gait's control).

Loading a controller imports only the run-time layers: no scikit-learn, tqdm, matplotlib or trainer.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

from ..artifacts.laws import LAW_NAME_2D, load_law
from ..artifacts.surrogate import load_model
from ..physics.maps import RowThreads
from ..physics.params import SPRINTER_3D, SlipParams
from .command import Command, Controller
from .lqr import InfiniteHorizonLQR, OneStepLQR
from .nlqr import (
    EXACT_SEARCH,
    EXACT_SEARCH_2U,
    FALLBACK_SEARCH_4U,
    NLQR,
    P2_SEARCH,
    SURROGATE_SEARCH,
    SURROGATE_SEARCH_2U,
    SURROGATE_SEARCH_4U,
    GaussNewtonSearch,
    NetworkSearch,
    SprinterNLQR,
    ZoomSearch,
    exact_predictor,
    surrogate_predictor,
)
from .reference import ConstantControl
from .regulator import paper_regulator

CONTROLLER_NAMES = ("dlqr", "nlqr-p2", "nlqr-gp", "nlqr-nn", "nlqr-exact", "deadbeat",
                    "nlqr-p2-kd", "nlqr-gp-kd", "nlqr-nn-kd", "dlqr-dare", "nlqr-exact-kd")
CONTROLLER_NAMES_3D = ("deadbeat", "deadbeat-branches", "nlqr-p2-3d", "nlqr-nn-3d")
#: The fallback each 2D controller declares (``None``: it has none, it is a closed-form law).
FALLBACKS = {"dlqr": None, "dlqr-dare": None, "deadbeat": "nlqr-nn-kd",
             **{n: "dlqr" for n in CONTROLLER_NAMES if n.startswith("nlqr-")}}


#: Apexes whose solves reach every branch a controller takes in a run: at the gait and, in 3D, 1 cm below
#: it, where no deadbeat law exists and the NLQR on the surrogate answers (compiling it there, not at step 10).
WARM_STATES = {"2d": ((2.04, 1.038),), "3d": ((0.0, 8.2215, 0.0, 0.0, 0.886), (0.0, 8.2215, 0.0, 0.0, 0.876))}


def warm_up(ctl: Controller, model: str = "2d") -> None:
    """Solve each warm-up apex of the model with no budget (numba compiles, caches fill); then reset."""
    for state in WARM_STATES[model]:
        ctl.solve(list(state), math.inf)
    ctl.reset()


def make_controller(name: str, models_dir: str, params: SlipParams, stall: float = 0.0,
                    enforce_touchdown: bool = True, model: str = "2d", presolve: bool = False,
                    threads: int = 1) -> Controller:
    """Return the named controller with its fallbacks, loading (and verifying) its models from models_dir.

    ``stall`` (s) is a test hook: the controller sleeps that long in every solve.
    ``enforce_touchdown=False`` gives the paper's box-only constraint set.
    ``presolve=True`` wraps a 2D controller in :class:`~slip_core.control.presolve.PreSolving`.
    ``threads`` > 1 spreads the exact map's candidates over that many threads (same answers, sooner).
    """
    rows = RowThreads(threads) if threads > 1 else None
    ctl = (_make_3d(name, models_dir) if model == "3d"
           else _make_2d(name, models_dir, params, enforce_touchdown, rows))
    if presolve and model == "2d":
        from .presolve import PreSolving

        ctl = PreSolving(ctl)
    return Stalling(ctl, stall) if stall > 0 else ctl


def _make_2d(name: str, models_dir: str, params: SlipParams, enforce_touchdown: bool,
             rows: RowThreads | None = None) -> Controller:
    def reg_for(names=("touchdown_angle",)):
        return paper_regulator(params, names, enforce_touchdown=enforce_touchdown)

    if name == "dlqr":
        return OneStepLQR(reg_for())
    if name == "dlqr-dare":
        return InfiniteHorizonLQR(reg_for())
    if name == "deadbeat":
        from .checked import ExactChecked
        from .deadbeat2d import DeadbeatController

        surrogate = _make_2d(FALLBACKS["deadbeat"], models_dir, params, enforce_touchdown)
        law = load_law(LAW_NAME_2D, models_dir, params)
        fallback = ExactChecked(surrogate, _make_2d("nlqr-exact", models_dir, params, enforce_touchdown, rows), params,
                                trusted=lambda x: law(x) is not None or surrogate.model.in_domain(x))
        return DeadbeatController(law, fallback, params)
    if name in ("nlqr-exact", "nlqr-exact-kd"):
        kd = name.endswith("-kd")
        reg = reg_for(("touchdown_angle", "stiffness_decompression") if kd else ("touchdown_angle",))
        search = EXACT_SEARCH_2U if kd else EXACT_SEARCH
        # one control: the certified local path takes 3-5 ms and the global grid ~10, budget-checked between calls,
        # so it is answered inline; in two invocations of session 22 that beat the worker at p99 and max end to end
        # (docs/reproduction.md). On (theta, k_d) the global grid alone is 1440 angles: worker and watchdog.
        return NLQR(reg, name, exact_predictor(reg, rows), lambda s: True, search, fallback=OneStepLQR(reg_for()),
                    bounded=not kd)
    if name in CONTROLLER_NAMES and name.startswith("nlqr-"):
        model_name = name[len("nlqr-"):]
        model = load_model(model_name, models_dir, params)
        if model.state_names != ("vx", "z"):
            raise ValueError(f"model {model_name} is not a 2D (vx, z) model")
        reg = reg_for(model.control_names)
        if len(model.control_names) > 1:
            search = SURROGATE_SEARCH_2U
        elif model.kind == "p2":  # a polynomial of degree 2 has its cost's exact minimum
            search = P2_SEARCH
        elif model.kind == "nn":  # the zoom search's stages in one compiled call
            search = NetworkSearch(SURROGATE_SEARCH, model.nn_layers())
        else:
            search = SURROGATE_SEARCH
        return NLQR(reg, name, surrogate_predictor(model), lambda s: model.in_domain(s, margin=0.1), search,
                    fallback=OneStepLQR(reg_for()), model=model)
    raise ValueError(f"unknown controller {name!r}; known: {', '.join(CONTROLLER_NAMES)}")


def _make_3d(name: str, models_dir: str) -> Controller:
    if name in ("deadbeat", "deadbeat-branches"):
        from .deadbeat3d import DeadbeatController3D

        nlqr = _sprinter_nlqr("nlqr-nn-3d", models_dir, FALLBACK_SEARCH_4U)
        return DeadbeatController3D.from_dir(models_dir, nlqr=nlqr, branches=name == "deadbeat-branches")
    if name in ("nlqr-p2-3d", "nlqr-nn-3d"):
        return _sprinter_nlqr(name, models_dir)
    raise ValueError(f"the 3D model runs {', '.join(CONTROLLER_NAMES_3D)}, not {name!r}")


def _sprinter_nlqr(name: str, models_dir: str,
                  search: ZoomSearch | GaussNewtonSearch = SURROGATE_SEARCH_4U) -> SprinterNLQR:
    """Return the named 3D surrogate NLQR (nlqr-p2-3d, nlqr-nn-3d) with its search."""
    from ..physics.gaits import fit_sprinter_gait

    return SprinterNLQR(load_model(name[len("nlqr-"):], models_dir, SPRINTER_3D), name, fit_sprinter_gait(), search)


def fallback_for(model: str, params: SlipParams) -> Controller:
    """Return the fallback the controller node publishes when a solve cannot answer in time.

    2D: the one-step LQR (closed form, microseconds).  3D: the sprinter's reference control.
    """
    if model == "3d":
        from ..physics.gaits import fit_sprinter_gait

        g = fit_sprinter_gait()
        return ConstantControl(g.control(), g.state())
    return OneStepLQR(paper_regulator(params))


class Stalling(Controller):
    """Test hook: wraps a controller and sleeps ``stall`` seconds inside every solve."""

    bounded = False  # it overruns by construction: the runtime must guard it with the watchdog

    def __init__(self, inner: Controller, stall: float) -> None:
        self.inner, self.stall, self.name = inner, stall, inner.name
        self.presolves, self.lane_changes = inner.presolves, inner.lane_changes

    def children(self) -> tuple[Controller, ...]:
        """Return the wrapped controller."""
        return (self.inner,)

    def prepare(self, command: Command) -> None:
        """Pre-solve with the wrapped controller."""
        self.inner.prepare(command)

    def set_lane(self, y: float) -> None:
        """Move the wrapped controller's reference lane (m)."""
        self.inner.set_lane(y)

    def stats(self) -> dict[str, int]:
        """Return the wrapped controller's counters."""
        return self.inner.stats()

    def solve(self, state, budget: float = math.inf) -> Command:
        """Sleep ``stall`` s, then solve (the command is late by construction)."""
        t0 = time.perf_counter()
        time.sleep(self.stall)
        c = self.inner.solve(state, budget)
        return replace(c, solve_time=time.perf_counter() - t0)
