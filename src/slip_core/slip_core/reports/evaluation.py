"""Offline evaluation of the controllers on the paper's 90 initial conditions (Bhounsule et al. sec. 5).

Each initial condition runs 5 steps on the exact map with the controller in the loop;
stabilised = no failure in 5 steps; converged = every component within 1 % of the
regulator's fixed point after step 5.  Initial conditions are spread over the cores.
"""

from __future__ import annotations

import math

import numpy as np

from ..artifacts.bundle import ModelBundle
from ..control.factory import make_controller
from ..control.oracle import make_oracle
from ..control.rollout import DEFAULT_BUDGET, Rollout, rollout
from ..physics.params import PAPER_2D, PAPER_VX, PAPER_Z, SlipParams
from ..physics.plant import Plant
from ..sweeps.engine import Engine, parallel_map

PAPER_STABILISED = {"dlqr": 48.89, "nlqr-p2": 91.11, "nlqr-gp": 82.22, "nlqr-nn": 93.0, "nlqr-exact": 96.67}


_WORKER: dict = {}


def _init_worker(names, bundle: ModelBundle, params_dict, enforce_touchdown, presolve=False, plant_dict=None,
                 bag_bundle: ModelBundle | None = None, budget: float = DEFAULT_BUDGET):
    params = SlipParams.from_dict(params_dict)
    plant = Plant.from_dict(plant_dict or {})
    _WORKER["plant"], _WORKER["params"], _WORKER["budget"] = plant, params, budget
    dirs = {"": bundle.unpack(), "bags": bag_bundle.unpack() if bag_bundle is not None else None}
    _WORKER["ctl"] = {n: build_labelled(n, dirs, params, plant, enforce_touchdown, presolve) for n in names}


def build_labelled(label: str, dirs: dict, params: SlipParams, plant: Plant, enforce_touchdown: bool = True,
                   presolve: bool = False):
    """Return the controller a label names: NAME (models/), NAME@bags (the bag-fitted models), NAME@plant (oracle).

    NAME@bags falls back to NAME on models/ where the bags' data do not reach (their training domain is
    what the robot visited), and that one to its own declared fallback.
    """
    name, _, where = label.partition("@")
    if where == "plant":
        return make_oracle(label, params, plant, enforce_touchdown)
    if where not in ("", "bags") or dirs.get(where) is None:
        raise ValueError(f"controller {label!r}: expected NAME, NAME@bags (with --bag-models) or NAME@plant")
    ctl = make_controller(name, dirs[where], params, enforce_touchdown=enforce_touchdown, presolve=presolve)
    if where == "bags" and ctl.fallback is not None:
        ctl.fallback = make_controller(name, dirs[""], params, enforce_touchdown=enforce_touchdown)
    return ctl


def _run_ic(args):
    label, x0 = args
    r = rollout(_WORKER["ctl"][label], x0, _WORKER["params"], plant=_WORKER["plant"], budget=_WORKER["budget"])
    r.controller = label
    return r


def initial_conditions() -> list[tuple[float, float]]:
    """Return the paper's 90 initial conditions (vx 0.5..5 by 0.5, z 0.95..1.15 by 0.025)."""
    return [(float(vx), float(z)) for vx in PAPER_VX for z in PAPER_Z]


def evaluate(names: list[str], models_dir: str, params: SlipParams = PAPER_2D, progress: bool = True,
             workers: int | None = None, enforce_touchdown: bool = True,
             presolve: bool = False, engine: Engine | None = None,
             plant: Plant | None = None, bag_models_dir: str | None = None,
             budget: float = DEFAULT_BUDGET) -> dict[str, list[Rollout]]:
    """Return {controller: rollouts over the 90 initial conditions}, run on the engine's workers.

    ``budget`` (s) is each solve's wall-clock limit: the paper's apex-to-touchdown time by default, so a
    slow solver is cut short as on the robot; ``math.inf`` leaves only the solvers' iteration limits
    (the same answer on any machine load).

    With ``plant`` the hopper is the true one (slip_core.physics.plant), not the model.  Names may be
    NAME@bags (the same controller on the models in ``bag_models_dir``) or NAME@plant (an oracle).
    """
    plant = plant or Plant()
    dirs = {"": models_dir, "bags": bag_models_dir}
    for n in names:  # fail fast, in this process, on an unknown name or a bad model file
        build_labelled(n, dirs, params, plant)
    ics = initial_conditions()
    jobs = [(n, x0) for n in names for x0 in ics]
    out: dict[str, list[Rollout]] = {n: [] for n in names}
    init = (names, ModelBundle.from_dir(models_dir), params.to_dict(), enforce_touchdown, presolve,
            plant.to_dict(), ModelBundle.from_dir(bag_models_dir) if bag_models_dir else None, budget)
    for r in parallel_map(_run_ic, jobs, desc="evaluating", unit="run", progress=progress, workers=workers,
                          engine=engine, initializer=_init_worker, initargs=init, chunksize=5):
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
