"""The learning loop: run on the plant, record, fit surrogates to the bags, run again with them.

Round r runs the stack in lockstep on the plant with the current models (round 1: the paper-fitted
ones in ``models/``) and exploration dither, records a bag, fits the surrogates to every bag so far
(:func:`slip_core.io.step_records.read_steps`, the usual trainer and checked files), and evaluates
the controller on the new models, on the plant, over the 90 initial conditions.  The curve is the
stabilised and converged shares against the number of recorded steps, next to the same controller
on the paper's models and to the oracle that knows the plant.  The target is the nominal x*
throughout: the task is to hop there, whatever the hopper really is.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass

from ..artifacts.files import write_json_atomic
from ..control.regulator import paper_regulator
from ..io.launcher import run_demo
from ..io.step_records import BAG_DESIGN, BAG_DESIGN_KD, read_steps
from ..learning.training import DEFAULT_SPECS, ModelSpec, train
from ..physics.params import PAPER_2D
from ..physics.plant import Plant
from ..sweeps.engine import Engine
from .evaluation import evaluate, summarise


@dataclass(frozen=True)
class LearnConfig:
    """One learning loop: the plant, the controller and the models it fits, rounds, steps, exploration."""

    plant: Plant
    controller: str = "nlqr-p2-kd"
    models: tuple[str, ...] = ("p2-kd",)
    rounds: int = 4
    steps_per_round: int = 500
    explore_sigma: float = 0.02
    explore_sigma_k: float = 0.05
    perturb_every: int = 3  # random apex pushes while recording: the data must cover more than the gait
    perturb_std: tuple[float, float] = (0.4, 0.03)  # vx (m/s), z (m)
    oracle: str = "nlqr-exact-kd@plant"
    seed: int = 0
    initial_vx: tuple[float, ...] = (2.5,)  # round r starts at initial_vx[(r - 1) % len]: coverage across speeds

    def __post_init__(self) -> None:
        if not 1 <= self.rounds <= 100 or not 10 <= self.steps_per_round <= 100_000:
            raise ValueError("--rounds must be in 1..100 and --steps-per-round in 10..100000")
        if not self.initial_vx or any(not 0.3 <= v <= 6.0 for v in self.initial_vx):
            raise ValueError("--initial-vx: speeds in 0.3..6 m/s")
        fitted = {s.name for s in DEFAULT_SPECS if s.design != "sobol-3d"}
        if not self.models or set(self.models) - fitted:
            raise ValueError(f"--models: the 2D surrogates {sorted(fitted)}")
        if not self.controller.startswith("nlqr-") or self.controller[len("nlqr-"):] not in self.models:
            raise ValueError(f"--controller {self.controller!r} must be the NLQR of one of the fitted models "
                             f"({', '.join('nlqr-' + m for m in self.models)})")


def run_learning(cfg: LearnConfig, models_dir: str, out: str, engine: Engine | None = None,
                 progress: bool = True) -> dict:
    """Run the loop into ``out`` (bags/, round-N/models, curve.json); return the learning curve."""
    engine = engine or Engine()
    sim_params = cfg.plant.sim_parameters()
    sim_params.update(perturb_every=cfg.perturb_every, perturb_std_vx=cfg.perturb_std[0],
                      perturb_std_z=cfg.perturb_std[1])
    specs = {s.name: ModelSpec(s.name, s.kind, BAG_DESIGN_KD if s.design == "sobol-kd" else BAG_DESIGN)
             for s in DEFAULT_SPECS}
    x_star = paper_regulator(PAPER_2D).x0
    bags: list[str] = []
    current = models_dir
    curve: dict = {"plant": cfg.plant.options(), "controller": cfg.controller, "target": x_star.tolist(),
                   "models_fitted": list(cfg.models), "steps_per_round": cfg.steps_per_round,
                   "exploration": {"explore_sigma": cfg.explore_sigma, "explore_sigma_k": cfg.explore_sigma_k},
                   "initial_vx": list(cfg.initial_vx),
                   "pushes": {"every": cfg.perturb_every, "std_vx": cfg.perturb_std[0], "std_z": cfg.perturb_std[1]},
                   "budget": "iteration limits only (no wall clock)", "rounds": []}
    with engine.session():
        # solves bounded by their iteration limits only: the curve must not depend on the machine's load
        base = summarise(evaluate([cfg.controller, cfg.oracle], models_dir, progress=False, engine=engine,
                                  plant=cfg.plant, budget=math.inf), x_star)
        curve["paper_models"] = _shares(base[cfg.controller])
        curve["oracle"] = {"name": cfg.oracle, **_shares(base[cfg.oracle])}
        recorded = 0
        for r in range(1, cfg.rounds + 1):
            t0 = time.perf_counter()
            run_id = f"learn-r{r}-{time.strftime('%H%M%S')}"
            vx0 = cfg.initial_vx[(r - 1) % len(cfg.initial_vx)]
            s = run_demo({"run_id": run_id, "controller": cfg.controller, "model": "2d", "steps": cfg.steps_per_round,
                          "initial_vx": vx0, "initial_z": 1.075, "models_dir": current, "record": True,
                          "lockstep": True, "bags_dir": os.path.join(out, "bags"),
                          "run_dir": os.path.join(out, "runs", run_id), "sim_params": dict(sim_params),
                          "controller_params": {"explore_sigma": cfg.explore_sigma,
                                                "explore_sigma_k": cfg.explore_sigma_k,
                                                "explore_seed": cfg.seed + r}},
                         progress=progress)
            bags.append(s["bag"])
            steps = read_steps(bags)
            recorded = int(steps.codes.size)
            current = os.path.join(out, f"round-{r}", "models")
            train(tuple(specs[m] for m in cfg.models), current, PAPER_2D, seed=cfg.seed, progress=False,
                  engine=engine, datasets={BAG_DESIGN: steps.dataset(False), BAG_DESIGN_KD: steps.dataset(True)},
                  provenance={"bags": list(steps.run_ids), "plant": steps.plant.options(),
                              "bag_steps": recorded})
            ev = summarise(evaluate([f"{cfg.controller}@bags"], models_dir, progress=False, engine=engine,
                                    plant=cfg.plant, bag_models_dir=current, budget=math.inf), x_star)
            row = {"round": r, "recorded_steps": recorded, "falls_while_recording": s["falls"],
                   "models": current, **_shares(ev[f"{cfg.controller}@bags"]),
                   "seconds": round(time.perf_counter() - t0, 1)}
            curve["rounds"].append(row)
            write_json_atomic(os.path.join(out, "curve.json"), json.loads(json.dumps(curve)))
    return curve


def _shares(s: dict) -> dict:
    """Return the stabilised and converged shares (%) and the fallback share of an evaluation row."""
    return {k: round(float(s[k]), 2) for k in ("stabilized_pct", "converged_pct", "fallback_pct")}


def plot_learning_curve(curve: dict, path: str) -> str:
    """Write the learning curve PNG (shares against recorded steps, with the paper-model and oracle lines)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["recorded_steps"] for r in curve["rounds"]]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4), dpi=110, sharex=True)
    for a, key, title in ((ax[0], "stabilized_pct", "stabilised (5 steps, 90 conditions)"),
                          (ax[1], "converged_pct", "converged to x* (within 1 %)")):
        a.plot(n, [r[key] for r in curve["rounds"]], "o-", label=f"{curve['controller']} on the bag-fitted model")
        a.axhline(curve["paper_models"][key], color="grey", ls="--", label="on the paper-fitted model")
        a.axhline(curve["oracle"][key], color="green", ls=":", label=f"oracle {curve['oracle']['name']}")
        a.set_title(title)
        a.set_xlabel("recorded steps")
        a.set_ylabel("%")
        a.set_ylim(-2, 102)
    ax[0].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"learning from the robot's bags, plant {curve['plant'] or 'nominal'}", fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
