"""Section controller: every controller's solve time, with scikit-learn and solve_ivp baselines in the same run."""

from __future__ import annotations

import numpy as np

from ...artifacts.files import default_models_dir
from ...physics.params import PAPER_2D
from .options import BenchOptions
from .timing import summary, timings


def _scipy_exact_baseline():
    """Return an exact-map NLQR using solve_ivp steps and scipy's bounded scalar minimiser (the baseline)."""
    from scipy.optimize import minimize_scalar

    from ...control.regulator import paper_regulator
    from ...physics.reference import reference_step

    reg = paper_regulator(PAPER_2D)
    lo, hi = reg.bounds[0]
    p = PAPER_2D

    def cost(state, th):
        f, nxt = reference_step((0.0, state[0], 0.0, 0.0, state[1]), (th, 0.0, p.stiffness, p.stiffness), p,
                                rtol=1e-12, atol=1e-12)
        if f != 0:
            return 1e6
        return float(reg.cost(nxt[[1, 4]][None, :], np.array([[th]]))[0])

    def solve(state):
        return minimize_scalar(lambda th: cost(state, th), bounds=(lo, hi), method="bounded",
                               options={"xatol": 1e-5}).x

    return solve


def bench_controller(repeat: int = 300, exact_repeat: int = 60, baseline_repeat: int = 5) -> dict:
    """Return solve-time percentiles (ms) per controller, with same-run baselines and ratios."""

    from ...control.factory import CONTROLLER_NAMES, make_controller
    from ..evaluation import initial_conditions

    models = default_models_dir()
    ics = initial_conditions()
    rng = np.random.default_rng(0)
    out: dict = {}
    built = {}
    # every controller, and the exact search as the controller node runs it (solver_threads:=2)
    rows = [(n, n, 1) for n in CONTROLLER_NAMES] + [("nlqr-exact/2-threads", "nlqr-exact", 2)]
    for label, name, threads in rows:
        ctl = built[label] = make_controller(name, models, PAPER_2D, threads=threads)
        n = exact_repeat if name.startswith("nlqr-exact") or name == "nlqr-gp-kd" else repeat
        states = [np.array(ics[i]) for i in rng.integers(0, len(ics), n)]
        it = iter(states * 2)
        ctl.solve(states[0])
        t = timings(lambda ctl=ctl, it=it: ctl.solve(next(it), 0.14), n - 3)
        out[label] = summary(t, 1e3, "ms")
    law = built["deadbeat"].law
    out["deadbeat_law_read"] = summary(timings(lambda: law([2.5, 1.075]), 2000), 1e3, "ms")
    from ...learning.baselines import sklearn_p2_nlqr

    p2_base = sklearn_p2_nlqr()
    ex_base = _scipy_exact_baseline()
    out["baseline_p2_sklearn_grid_brent"] = summary(timings(lambda: p2_base(np.array([2.5, 1.075])), 200), 1e3, "ms")
    out["baseline_exact_solve_ivp_brent"] = summary(
        timings(lambda: ex_base(np.array([2.5, 1.075])), baseline_repeat, warmup=1), 1e3, "ms")
    out["ratio_p2_baseline_over_ours_p50"] = out["baseline_p2_sklearn_grid_brent"]["p50"] / out["nlqr-p2"]["p50"]
    out["ratio_exact_baseline_over_ours_p50"] = (out["baseline_exact_solve_ivp_brent"]["p50"]
                                                / out["nlqr-exact"]["p50"])
    out["nlqr-exact_search_ab"] = exact_search_ab(models)
    out["nlqr-exact_rows_ab"] = exact_rows_ab(models)
    out["nlqr-nn_search_ab"] = network_search_ab(models)
    out["targets_p99_ms"] = {"nlqr-p2": 0.3, "nlqr-gp": 3.0, "nlqr-nn": 3.0, "nlqr-exact": 20.0,
                             "deadbeat_law_read": 0.1}
    return out


def rotated(keys: list[str], i: int) -> list[str]:
    """Return the keys rotated by i places: alternating the variants of an A/B so that each goes first as often."""
    k = i % len(keys)
    return keys[k:] + keys[:k]


def next_apex(x: np.ndarray, command) -> np.ndarray | None:
    """Return the apex (vx m/s, z m) the exact map reaches from x under the command; None after a fallback or a fall
    (a rollout of the controller's own answers ends there)."""
    from ...physics.maps import step_batch

    if command.fallback:
        return None
    res = step_batch(x[None, :], np.array([command.control()]), PAPER_2D)
    return res.apex_2d[0] if res.codes[0] == 0 else None


def exact_search_ab(models: str, steps: int = 5) -> dict:
    """Return nlqr-exact's solve times (ms) along its own rollouts from the paper's conditions, as the node sees
    apexes: the local-first search refined by parabolic stencils (the default) against the same refined by Brent
    (session 21's default) and by zoom stages, and against the global grid alone, alternated state by state; with
    the cost each gives up against the default (positive: the default is better)."""
    import dataclasses
    import math

    from ...control.factory import make_controller
    from ...control.nlqr import EXACT_GLOBAL_SEARCH, EXACT_SEARCH
    from ..evaluation import initial_conditions

    searches = {"local_first": EXACT_SEARCH, "local_first_brent": dataclasses.replace(EXACT_SEARCH, refine="brent"),
                "local_first_zoom": dataclasses.replace(EXACT_SEARCH, refine="zoom"), "global": EXACT_GLOBAL_SEARCH}
    ctls = {}
    for label, search in searches.items():
        ctls[label] = make_controller("nlqr-exact", models, PAPER_2D)
        ctls[label].search = search
        ctls[label].solve(np.array([2.5, 1.075]))
    times: dict[str, list[float]] = {k: [] for k in ctls}
    gaps: dict[str, list[float]] = {k: [] for k in ctls if k != "local_first"}
    for n, ic in enumerate(initial_conditions()):
        for c in ctls.values():
            c.reset()
        x = np.array(ic, dtype=float)
        for _ in range(steps):
            order = rotated(list(ctls), n)
            answers = {k: ctls[k].solve(x, math.inf) for k in order}
            for k, a in answers.items():
                times[k].append(a.solve_time)
            a = answers["local_first"]
            for k in gaps:
                gaps[k].append(answers[k].predicted_cost - a.predicted_cost)
            x = next_apex(x, a)
            if x is None:
                break
    out = {k: summary(np.array(v), 1e3, "ms") for k, v in times.items()}
    for k in gaps:
        out[f"ratio_{k}_over_local_first_p50"] = out[k]["p50"] / out["local_first"]["p50"]
        out[f"ratio_{k}_over_local_first_p99"] = out[k]["p99"] / out["local_first"]["p99"]
        gap = np.array(gaps[k])
        out[f"cost_{k}_minus_local_first"] = {"max": float(gap.max()), "min": float(gap.min()),
                                              "default_worse_by_over_1e-9": int(np.sum(gap < -1e-9))}
    out["searches"] = ctls["local_first"].stats()
    return out


#: Bytes a cooled solve of network_search_ab touches first (float64 ones, added to): the L2 of this kind of machine
#: (1 MB per core) many times over, and half its L3, as the other processes do between two apexes.
COOLING_BYTES = 16 * 2**20


def network_search_ab(models: str, steps: int = 5) -> dict:
    """Return nlqr-nn's solve times (ms) along its own rollouts from the paper's conditions: the zoom search in one
    compiled call (the default) against the same zoom search through numpy, alternated state by state, back to back
    ("hot") and after touching COOLING_BYTES ("cooled": the caches as an apex finds them); with the cost each
    numpy answer differs from the compiled one by (the activations' float32 rounding only)."""
    import math

    from ...control.factory import make_controller
    from ...control.nlqr import SURROGATE_SEARCH
    from ..evaluation import initial_conditions

    ctls = {"compiled": make_controller("nlqr-nn", models, PAPER_2D), "numpy": make_controller("nlqr-nn", models,
                                                                                             PAPER_2D)}
    ctls["numpy"].search = SURROGATE_SEARCH
    for c in ctls.values():
        c.solve(np.array([2.5, 1.075]))
    junk = np.zeros(COOLING_BYTES // 8)
    times: dict[str, list[float]] = {f"{k}_{h}": [] for h in ("hot", "cooled") for k in ctls}
    gaps = []
    for n, ic in enumerate(initial_conditions()):
        x = np.array(ic, dtype=float)
        for _ in range(steps):
            answers = {}
            for k in rotated(list(ctls), n):
                ctls[k].reset()
                answers[k] = ctls[k].solve(x, math.inf)
                times[f"{k}_hot"].append(answers[k].solve_time)
                junk += 1.0
                ctls[k].reset()
                times[f"{k}_cooled"].append(ctls[k].solve(x, math.inf).solve_time)
            a = answers["compiled"]
            gaps.append(abs(answers["numpy"].predicted_cost - a.predicted_cost))
            x = next_apex(x, a)
            if x is None:
                break
    out = {k: summary(np.array(v), 1e3, "ms") for k, v in times.items()}
    for h in ("hot", "cooled"):
        for q in ("p50", "p99"):
            out[f"ratio_numpy_over_compiled_{h}_{q}"] = out[f"numpy_{h}"][q] / out[f"compiled_{h}"][q]
    out["cost_difference_max"] = float(max(gaps))
    return out


#: The exact search's row splits compared by exact_rows_ab: (threads, smallest batch split over them).
ROW_SPLITS = {"1 thread": (1, 0), "2 threads, batches of 32+ split": (2, 32),
              "2 threads, batches of 16+ split": (2, 16)}


def exact_rows_ab(models: str, steps: int = 300) -> dict:
    """Return nlqr-exact's solve times (ms) along the ros bench's trajectory (the gait from (2.5, 1.075),
    pushed every 5th apex), per row split of its candidates (ROW_SPLITS), alternated apex by apex."""
    import math

    from ...control.factory import make_controller
    from ...control.nlqr import exact_predictor
    from ...physics.maps import RowThreads, step_batch

    ctls = {}
    for label, (threads, min_rows) in ROW_SPLITS.items():
        ctl = ctls[label] = make_controller("nlqr-exact", models, PAPER_2D)
        if threads > 1:
            ctl._predict = exact_predictor(ctl.reg, RowThreads(threads, min_rows=min_rows))
        ctl.solve(np.array([2.5, 1.075]))
        ctl.reset()
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {k: [] for k in ctls}
    x = np.array([2.5, 1.075])
    for i in range(steps):
        if i % 5 == 4:  # the ros bench's pushes: perturb_every 5, std 0.05 m/s and 5 mm
            x = x + rng.normal(0.0, (0.05, 0.005))
        order = rotated(list(ctls), i)
        answers = {k: ctls[k].solve(x, math.inf) for k in order}
        for k, a in answers.items():
            times[k].append(a.solve_time)
        a = answers["1 thread"]
        res = step_batch(x[None, :], np.array([a.control()]), PAPER_2D)
        x = res.apex_2d[0] if res.codes[0] == 0 else np.array([2.5, 1.075])
    out = {k: summary(np.array(v), 1e3, "ms") for k, v in times.items()}
    base = out["2 threads, batches of 32+ split"]
    for k in ctls:
        out[k]["p50_over_32_split"] = out[k]["p50"] / base["p50"]
        out[k]["p99_over_32_split"] = out[k]["p99"] / base["p99"]
    out["searches"] = ctls["1 thread"].stats()
    return out


def run(*, options: BenchOptions) -> dict:
    """Return the section's results (the options do not concern it)."""
    return bench_controller()
