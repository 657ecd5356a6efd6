"""Section deadbeat3d: the 3D law read, the run-time controller, the full Newton continuation, each path of
the controller with the law's other branches over the seeded pushes of ``slip deadbeat-pushes``, and the
controller outside the law's box against its previous settings, with their cost to the gait."""

from __future__ import annotations

import math
import time

import numpy as np

from ...artifacts.files import default_models_dir
from .options import BenchOptions
from .timing import summary, timings

#: The 3D controller's real-time budget in the node: the sprinter's 20 ms apex-to-touchdown less the margin (s).
BUDGET_3D = 0.014


def bench_deadbeat3d(repeat: int = 300) -> dict:
    """Return timings (ms) of the 3D law read, the run-time controller and the full Newton solve."""

    from ...artifacts.laws import LAW_BOX
    from ...control.deadbeat3d import Deadbeat3D, DeadbeatController3D

    models = default_models_dir()
    ctl = DeadbeatController3D.from_dir(models)
    db = Deadbeat3D()
    rng = np.random.default_rng(0)
    states = []
    for _ in range(repeat + 10):
        x = db.x_star.copy()
        x[[1, 2, 3, 4]] += rng.uniform(LAW_BOX[:, 0] * 0.6, LAW_BOX[:, 1] * 0.6)
        states.append(x)
    it1, it2 = iter(states), iter(states)
    out = {"law_read": summary(timings(lambda: ctl.law(next(it1)), repeat), 1e3, "ms")}

    def run_ctl():
        ctl.reset()
        ctl.solve(next(it2), 0.03)

    out["controller_law_plus_newton_polish"] = summary(timings(run_ctl, repeat), 1e3, "ms")
    ok_t, fail_t = [], []
    for x in states[:60]:
        t0 = time.perf_counter()
        s = db.solve(x, "E1s", "trajectory", budget=0.050)
        (ok_t if s.ok else fail_t).append(time.perf_counter() - t0)
    out["full_newton_continuation_E1s_solved"] = summary(np.array(ok_t), 1e3, "ms")
    out["full_newton_continuation_solved_share"] = len(ok_t) / 60
    if fail_t:
        out["full_newton_continuation_failed_max_ms"] = 1e3 * max(fail_t)
    out["targets_p99_ms"] = {"law_read": 0.2, "full_newton_continuation": 50.0}
    out["law_polish_chord_ab"] = chord_ab(ctl.law, states[:120])
    out["branch_paths"] = bench_branch_paths(models)
    out["outside_the_box_ab"] = outside_the_box_ab(models)
    return out


#: Pushes of the ros bench's size (sigma of vx in m/s, of z in m) for the outside-the-box A/B, and its seed.
ROS_PUSH_SIGMA, ROS_PUSH_SEED = (0.05, 0.005), 7
#: Q of the gait cost: the 3D NLQR's weights on (vx, y, vy, z).
GAIT_COST_WEIGHTS = np.array([1.0, 100.0, 1.0, 100.0])


def outside_the_box_ab(models: str, pushes: int = 200, steps: int = 8, budget: float = BUDGET_3D) -> dict:
    """Return the 3D deadbeat's solve times (ms) per path and its cost to the gait, for the default (the NLQR's
    5^4 grid then Gauss-Newton, no warm Newton under 14 ms) against session 14's zoom (5^4 then 3 x 5^4), the 8^4
    zoom and the warm Newton, alternated push by push.

    Each push (the ros bench's size) is followed for ``steps`` closed-loop steps on the exact map, every solve
    with ``budget`` s; the gait cost is the sum over them of the Q-weighted squared apex error (vx, y, vy, z)."""
    from ...control.deadbeat3d import Deadbeat3D
    from ...control.factory import make_controller
    from ...control.nlqr import FALLBACK_ZOOM_4U, SURROGATE_SEARCH_4U
    from ...physics.params import SPRINTER_3D
    from ..branch_pushes import closed_loop

    db = Deadbeat3D()
    rng = np.random.default_rng(ROS_PUSH_SEED)
    x0s = np.tile(db.x_star, (pushes, 1))
    x0s[:, 1] += rng.normal(0.0, ROS_PUSH_SIGMA[0], pushes)
    x0s[:, 4] += rng.normal(0.0, ROS_PUSH_SIGMA[1], pushes)
    variants = {"default": make_controller("deadbeat", models, SPRINTER_3D, model="3d")}
    variants["NLQR zoom 5^4 x 4"] = make_controller("deadbeat", models, SPRINTER_3D, model="3d")
    variants["NLQR zoom 5^4 x 4"].nlqr.search = FALLBACK_ZOOM_4U
    variants["NLQR 8^4 first"] = make_controller("deadbeat", models, SPRINTER_3D, model="3d")
    variants["NLQR 8^4 first"].nlqr.search = SURROGATE_SEARCH_4U
    variants["NLQR 8^4 first, warm Newton"] = make_controller("deadbeat", models, SPRINTER_3D, model="3d")
    variants["NLQR 8^4 first, warm Newton"].nlqr.search = SURROGATE_SEARCH_4U
    variants["NLQR 8^4 first, warm Newton"].outside_min_budget = 0.0
    rows = [1, 2, 3, 4]
    times = {k: {} for k in variants}
    costs = {k: [] for k in variants}
    for ctl in variants.values():  # load the compiled kernels of every path first
        for x in x0s[:3]:
            ctl.reset()
            ctl.solve(x, budget)
    for x0 in x0s:
        for name, ctl in variants.items():
            apexes, paths, ts = closed_loop(ctl, db, x0, steps, budget)
            for p, t in zip(paths, ts):
                times[name].setdefault(p, []).append(t)
            e = (np.array(apexes) - db.x_star)[:, rows] if apexes else np.zeros((0, 4))
            costs[name].append(float(np.sum((e * e) @ GAIT_COST_WEIGHTS)) if len(apexes) == steps else math.inf)
    out: dict = {"pushes": pushes, "steps": steps, "budget_ms": 1e3 * budget}
    for name in variants:
        c = np.array(costs[name])
        out[name] = {**{f"solve_{p}": summary(np.array(t), 1e3, "ms") for p, t in sorted(times[name].items())},
                     "falls": int(np.sum(~np.isfinite(c))),
                     "gait_cost_p90": float(np.percentile(c, 90)), "gait_cost_max": float(c.max())}
    return out


def chord_ab(law, states: list[np.ndarray]) -> dict:
    """Return the law's Newton polish timed (ms) with the Jacobian held while it works and Broyden-updated after
    each step (the default), held without the update, held while each step halves the residual (session 10's
    rate) and plain Newton (a Jacobian every iteration), alternated state by state in this process, and the ratios."""
    from ...control.deadbeat3d import Deadbeat3D

    solvers = {"chord + secant": Deadbeat3D(), "chord": Deadbeat3D(secant_updates=False),
               "chord, rate 1/2": Deadbeat3D(chord_rate=0.5, secant_updates=False),
               "newton": Deadbeat3D(chord_iterations=0)}
    times: dict[str, list[float]] = {k: [] for k in solvers}
    solved = dict.fromkeys(solvers, 0)
    for x in states:
        guess = law.schedule(x).ravel()
        for name, db in solvers.items():
            t0 = time.perf_counter()
            solved[name] += db.solve(x, "E1s", "path", guess=guess).ok
            times[name].append(time.perf_counter() - t0)
    out = {k: {**summary(np.array(t), 1e3, "ms"), "solved": solved[k]} for k, t in times.items()}
    out["newton_over_chord_p50"] = out["newton"]["p50"] / out["chord"]["p50"]
    out["chord_over_chord_secant_p50"] = out["chord"]["p50"] / out["chord + secant"]["p50"]
    out["chord_over_chord_secant_p90"] = out["chord"]["p90"] / out["chord + secant"]["p90"]
    out["rate_half_over_chord_p90"] = out["chord, rate 1/2"]["p90"] / out["chord"]["p90"]
    return out


def bench_branch_paths(models: str, budget: float = BUDGET_3D) -> dict:
    """Return solve times (ms) of each path of the controllers with and without the other branches, in real time.

    Over the seeded pushes of ``slip deadbeat-pushes``, both steps of each push are solved with the node's
    budget; a solve is filed under the path that answered it (plan, law, online, branch-k, reference), and
    each controller's count of pushes corrected in two steps under that budget is given beside it.
    """
    from ...control.deadbeat3d import Deadbeat3D, DeadbeatController3D
    from ..branch_pushes import CORRECTED_TOL, VARIANTS, draw_pushes, two_steps

    db = Deadbeat3D()
    pushes = draw_pushes(db)
    out: dict = {"budget_ms": 1e3 * budget, "pushes": len(pushes)}
    for name in ("local", "all branches"):
        ctl = DeadbeatController3D.from_dir(models, **VARIANTS[name])
        by_path: dict[str, list[float]] = {}
        corrected = 0
        for x0 in pushes:
            err, paths, ts = two_steps(ctl, db, x0, budget)
            corrected += err <= CORRECTED_TOL
            for p, t in zip(paths, ts):
                by_path.setdefault(p, []).append(t)
        out[name] = {"corrected_in_real_time": corrected,
                     **{f"solve_{p}": summary(np.array(t), 1e3, "ms") for p, t in sorted(by_path.items())}}
    return out


def run(*, options: BenchOptions) -> dict:
    """Return the section's results (the options do not concern it)."""
    return bench_deadbeat3d()
