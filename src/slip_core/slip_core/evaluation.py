"""Offline evaluation of the controllers on the paper's 90 initial conditions (Bhounsule et al. sec. 5).

Each initial condition runs 5 steps on the exact map with the controller in the loop;
stabilised = no failure in 5 steps; converged = every component within 1 % of the
regulator's fixed point after step 5.  Initial conditions are spread over the cores.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from .datasets import PAPER_VX, PAPER_Z
from .failures import Failure
from .maps import step
from .params import PAPER_2D, SlipParams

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


def _init_worker(names, models_dir, params_dict, enforce_touchdown):
    from .controllers import make_controller

    params = SlipParams.from_dict(params_dict)
    _WORKER["params"] = params
    _WORKER["ctl"] = {n: make_controller(n, models_dir, params, enforce_touchdown=enforce_touchdown) for n in names}


def _run_ic(args):
    name, x0 = args
    return rollout(_WORKER["ctl"][name], x0, _WORKER["params"])


def initial_conditions() -> list[tuple[float, float]]:
    """Return the paper's 90 initial conditions (vx 0.5..5 by 0.5, z 0.95..1.15 by 0.025)."""
    return [(float(vx), float(z)) for vx in PAPER_VX for z in PAPER_Z]


def evaluate(names: list[str], models_dir: str, params: SlipParams = PAPER_2D, progress: bool = True,
             workers: int | None = None, enforce_touchdown: bool = True) -> dict[str, list[Rollout]]:
    """Return {controller: rollouts over the 90 initial conditions}, run in parallel."""
    from tqdm import tqdm

    from .controllers import make_controller

    for n in names:  # fail fast, in this process, on an unknown name or a bad model file
        make_controller(n, models_dir, params)
    ics = initial_conditions()
    jobs = [(n, x0) for n in names for x0 in ics]
    workers = workers or min(2, os.cpu_count() or 1)
    out: dict[str, list[Rollout]] = {n: [] for n in names}
    init = (names, models_dir, params.to_dict(), enforce_touchdown)
    with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=init) as ex:
        for r in tqdm(ex.map(_run_ic, jobs, chunksize=5), total=len(jobs), desc="evaluating", unit="run",
                      disable=not progress):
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
            "paper_stabilized_pct": PAPER_STABILISED.get(name),
            "n": len(rs),
        }
    return out


def plot_results(results: dict[str, list[Rollout]], x_star: np.ndarray, out_dir: str, params: SlipParams) -> list[str]:
    """Write Fig. 5 (stabilised region per controller) and Fig. 6 (rollout from (2.5, 1.075)); return paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    names = list(results)
    paths = []
    ncol = min(3, len(names))
    nrow = math.ceil(len(names) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.4 * nrow), squeeze=False)
    for ax, name in zip(axes.flat, names):
        rs = results[name]
        vx = np.array([r.initial[0] for r in rs])
        z = np.array([r.initial[1] for r in rs])
        ok = np.array([r.stabilized for r in rs])
        conv = np.array([r.converged(x_star) for r in rs])
        ax.scatter(vx[ok], z[ok], s=60, c="0.6", marker="s", label="stabilised")
        ax.scatter(vx[conv], z[conv], s=14, c="tab:green", marker="o", label="converged (1 %)")
        ax.scatter(vx[~ok], z[~ok], s=20, c="tab:red", marker="x", label="fell")
        ax.plot(*x_star, "k+", ms=12, mew=2)
        ax.set_title(f"{name}: {100 * ok.mean():.1f} % stabilised")
        ax.set_xlabel("apex speed vx (m/s)")
        ax.set_ylabel("apex height z (m)")
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    p = os.path.join(out_dir, "fig5_stabilised_region.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5))
    for name in names:
        r = next((r for r in results[name] if np.allclose(r.initial, (2.5, 1.075))), None)
        if r is None:
            continue
        k = np.arange(len(r.states))
        st = np.array(r.states)
        axes[0, 0].plot(k, st[:, 0], "o-", label=name)
        axes[0, 1].plot(k, st[:, 1], "o-", label=name)
        kk = np.arange(1, len(r.commands) + 1)
        axes[0, 2].plot(kk, np.degrees([c[0] for c in r.commands]), "o-", label=name)
        axes[1, 0].semilogy(kk, np.maximum(np.array(r.costs, dtype=float), 1e-12), "o-", label=name)
        axes[1, 1].semilogy(kk, np.array(r.solve_times) * 1e3, "o-", label=name)
        axes[1, 2].plot(kk, np.array(r.deadlines) * 1e3, "o-", label=name)
    titles = ["apex speed vx (m/s)", "apex height z (m)", "touchdown angle (deg)", "predicted one-step cost",
              "solve time (ms)", "apex-to-touchdown time = deadline (ms)"]
    for ax, t in zip(axes.flat, titles):
        ax.set_title(t)
        ax.set_xlabel("step")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("From (vx, z) = (2.5, 1.075): paper Fig. 6")
    fig.tight_layout()
    p = os.path.join(out_dir, "fig6_rollout_2.5_1.075.png")
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths
