"""The 3D law's branches on seeded random pushes: which apexes each controller corrects in two steps.

A push is an apex of the sprinter drawn uniformly from BRANCH_BOX around the reference (vx, y, vy, z;
the in-line position does not matter under path criteria), from a seed. Each controller answers the
pushed apex, the exact map takes that step, the controller answers the apex it lands on, and the map
takes the second step. The push is corrected in two steps when the apex after them is the reference's
to CORRECTED_TOL (2-norm over vx, y, vy, z). The controllers, all the run-time ``DeadbeatController3D``
without its NLQR (the count is of deadbeat corrections only):

- ``local``: the law, then Newton warm-started from the law at the nearest point of its box (the
  node's real-time path);
- ``local, full continuation``: the same, with the continuation from the reference where the law's
  box ends (the most the local branch can do, offline: 40-60 ms where it fails);
- ``all branches``: ``local``, then each other branch from its stored solution nearest the apex
  (the ``deadbeat-branches`` controller).

Budgets are unlimited (``math.inf``) so the counts do not depend on the machine's speed: every path is
capped by its Newton iterations instead. ``slip bench --only deadbeat3d`` times each path.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..artifacts.laws import BRANCH_BOX
from ..control.deadbeat3d import CRITERIA, Deadbeat3D, DeadbeatController3D

#: The default push set: its size and seed (the branch table is sampled from seed 0, so these are other apexes).
PUSHES, PUSH_SEED = 200, 1
#: A push is corrected when the apex after two steps is within this of the reference (path components).
#: The solves converge to a residual below NEWTON_TOL (1e-10) and the plan replays the same map.
CORRECTED_TOL = 1e-8
#: The controllers compared: name -> (keyword arguments of DeadbeatController3D.from_dir).
VARIANTS = {
    "local": {"continuation_min_budget": math.inf},
    "local, full continuation": {},
    "all branches": {"branches": True, "continuation_min_budget": math.inf},
}


def draw_pushes(db: Deadbeat3D, n: int = PUSHES, seed: int = PUSH_SEED) -> np.ndarray:
    """Return n pushed apexes (n, 5): the reference apex plus a uniform draw from BRANCH_BOX on (vx, y, vy, z)."""
    rng = np.random.default_rng(seed)
    x = np.tile(db.x_star, (n, 1))
    x[:, 1:] += rng.uniform(BRANCH_BOX[:, 0], BRANCH_BOX[:, 1], size=(n, 4))
    return x


def closed_loop(ctl: DeadbeatController3D, db: Deadbeat3D, x0: np.ndarray, steps: int,
                budget: float = math.inf) -> tuple[list[np.ndarray], list[str], list[float]]:
    """Return (the apexes after each controlled step on the exact map, stopping at a failed step; the path
    that answered each solve; each solve's time in s) of ``steps`` steps from apex x0, from a reset controller."""
    ctl.reset()
    x, apexes, paths, times = np.asarray(x0, dtype=float), [], [], []
    for _ in range(steps):
        t = time.perf_counter()
        c = ctl.solve(x, budget)
        times.append(time.perf_counter() - t)
        paths.append(ctl.last_path)
        apex, ok = db.rollout(x, np.asarray(c.control(), dtype=float).reshape(1, 1, 4))
        if not ok[0]:
            break
        x = apex[0, 0]
        apexes.append(x)
    return apexes, paths, times


def two_steps(ctl: DeadbeatController3D, db: Deadbeat3D, x0: np.ndarray,
              budget: float = math.inf) -> tuple[float, list[str], list[float]]:
    """Return (2-norm apex error after two controlled steps on the exact map (inf if a step fails), the path
    that answered each step, each solve's time in s)."""
    apexes, paths, times = closed_loop(ctl, db, x0, 2, budget)
    if len(apexes) < 2:
        return math.inf, paths, times
    rows = list(CRITERIA["path"])
    return float(np.linalg.norm((apexes[-1] - db.reference(2))[rows])), paths, times


def branch_pushes(models_dir: str, n: int = PUSHES, seed: int = PUSH_SEED, budget: float = math.inf,
                  variants: dict[str, dict] | None = None) -> dict:
    """Return, per controller, how many of n seeded pushes it corrects in two steps, and by which path."""
    db = Deadbeat3D()
    pushes = draw_pushes(db, n, seed)
    out: dict = {"pushes": n, "seed": seed, "box": BRANCH_BOX.tolist(), "box_inputs": ["vx", "y", "vy", "z"],
                 "corrected_tol": CORRECTED_TOL, "budget_s": budget, "controllers": {},
                 "deltas": (pushes[:, 1:] - db.x_star[1:]).tolist()}
    corrected_by: dict[str, np.ndarray] = {}
    for name, kw in (variants or VARIANTS).items():
        ctl = DeadbeatController3D.from_dir(models_dir, **kw)
        ok = np.zeros(n, dtype=bool)
        first: dict[str, int] = {}
        times: dict[str, list[float]] = {}
        for i, x0 in enumerate(pushes):
            err, paths, ts = two_steps(ctl, db, x0, budget)
            ok[i] = err <= CORRECTED_TOL
            first[paths[0]] = first.get(paths[0], 0) + 1
            times.setdefault(paths[0], []).append(ts[0])
        corrected_by[name] = ok
        out["controllers"][name] = {
            "corrected": int(ok.sum()), "share": float(ok.mean()),
            "first_step_answered_by": dict(sorted(first.items())),
            "first_solve_ms_p50_by_path": {p: 1e3 * float(np.median(t)) for p, t in sorted(times.items())},
            "corrected_mask": ok.astype(int).tolist(),
        }
    if "local" in corrected_by and "all branches" in corrected_by:
        gained = corrected_by["all branches"] & ~corrected_by["local"]
        lost = corrected_by["local"] & ~corrected_by["all branches"]
        out["only_with_all_branches"] = int(gained.sum())
        out["lost_with_all_branches"] = int(lost.sum())
        out["gained_pushes"] = (pushes[gained][:, 1:] - db.x_star[1:]).tolist()
    return out
