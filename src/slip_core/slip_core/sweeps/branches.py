"""Every two-step deadbeat solution at one apex: a seeded multi-start of the Newton solve (Carver et al.'s branches).

Continuation from the reference schedule only ever follows the branch it starts on. To find the
others, the search scans a scrambled Sobol design (scipy.stats.qmc) over the admissible schedule box
with cheap rollouts, keeps the feasible schedules with the smallest residual, and polishes each of
those by Levenberg-Marquardt on the exact map. Converged schedules are verified (residual 2-norm
<= ``tol``) and merged when their controls (rad, rad, k/k*, k/k*) differ by less than ``distinct``.

Scanning and polishing run on the sweep engine in chunks; every result is keyed by its start's index
in the design and sorted before anything is merged, so the answer depends on the seed, not on the
order in which workers finish.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass

import numpy as np

from ..control.deadbeat3d import CONTROLS_PER_STEP, SYNERGIES, Deadbeat3D, DeadbeatProblem
from ..physics.gaits import ReferenceGait3D
from .engine import Engine

#: The admissible schedule box per control of a step: touchdown angle and azimuth (rad), stiffnesses (k / k*).
SCHEDULE_BOX = ((0.02, 1.5), (-1.2, 1.2), (0.2, 8.0), (0.2, 8.0))


@dataclass(frozen=True, kw_only=True)
class BranchSearch:
    """A multi-start: the law (synergy, criteria), the design's size and seed, how many starts are polished."""

    synergy: str = "E1"
    criteria: str = "trajectory"
    samples_log2: int = 17  # the Sobol design has 2**samples_log2 schedules, each one rollout
    starts: int = 512  # the lowest-residual feasible schedules polished by Levenberg-Marquardt
    seed: int = 0
    tol: float = 1e-10  # residual 2-norm of a verified solution (state units)
    distinct: float = 1e-6  # two solutions whose scaled controls differ by less than this are one
    iterations: int = 200  # Levenberg-Marquardt iterations per start
    chunk: int = 8192  # design points per scan task (polish tasks take chunk // 512 starts)

    def __post_init__(self) -> None:
        if (self.synergy, self.criteria) not in SYNERGIES or SYNERGIES[(self.synergy, self.criteria)][0] != 2:
            raise ValueError(f"no two-step synergy {self.synergy!r} under {self.criteria!r} criteria")
        if not 4 <= self.samples_log2 <= 24 or not 1 <= self.starts <= 2 ** self.samples_log2:
            raise ValueError("samples_log2 must be in 4..24 and starts in 1..2**samples_log2")

    @property
    def samples(self) -> int:
        """Return the number of design points."""
        return 2 ** self.samples_log2


def _problem(db: Deadbeat3D, spec: BranchSearch) -> DeadbeatProblem:
    return db.problem(spec.synergy, spec.criteria, 0)


def box_of(pb: DeadbeatProblem) -> tuple[np.ndarray, np.ndarray]:
    """Return (lower, upper) bounds of the free controls, in Newton's scaled units (rad, k/k*)."""
    box = np.array(SCHEDULE_BOX * pb.steps)
    return box[pb.free, 0], box[pb.free, 1]


def design(spec: BranchSearch, pb: DeadbeatProblem, a: int, b: int) -> np.ndarray:
    """Return design points a..b-1 (scaled free controls) of the seeded, scrambled Sobol sequence."""
    from scipy.stats import qmc

    s = qmc.Sobol(d=len(pb.free), scramble=True, seed=spec.seed)
    if a:
        s.fast_forward(a)
    lo, hi = box_of(pb)
    with warnings.catch_warnings():  # a slice of the 2**n design: its balance is the whole design's, not the slice's
        warnings.filterwarnings("ignore", message="The balance properties of Sobol", category=UserWarning)
        return lo + s.random(b - a) * (hi - lo)


def scan_chunk(context: tuple, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (design indices, residual 2-norm or inf where the map fails) of design points a..b-1, in a worker."""
    spec, gait, x0 = context
    db = Deadbeat3D(gait)
    pb = _problem(db, spec)
    v = design(spec, pb, a, b)
    apex, ok = db.rollout(x0, np.stack([pb.to_schedule(row) for row in v]))
    res = np.linalg.norm(apex[:, -1, pb.rows] - pb.target, axis=1)
    return np.arange(a, b), np.where(ok & np.isfinite(res), res, np.inf)


def levenberg_marquardt(pb: DeadbeatProblem, x0: np.ndarray, v: np.ndarray, iterations: int,
                        tol: float) -> tuple[np.ndarray, float, int]:
    """Return (v, residual 2-norm, iterations) of Levenberg-Marquardt on the exact map from v.

    A step that fails on the map or does not lower the residual raises the damping; after 15 refusals
    in a row the start has stalled.
    """
    r, jac = pb.residual_jac(x0, v)
    if r is None:
        return v, math.inf, 0
    n, mu, it = float(r @ r), 1e-2, 0
    while it < iterations and n > tol * tol:
        it += 1
        a, g = jac.T @ jac, jac.T @ r
        for _ in range(15):
            dv = np.linalg.solve(a + mu * np.diag(np.diag(a) + 1e-12), -g)
            r2, j2 = pb.residual_jac(x0, v + dv)
            if r2 is not None and float(r2 @ r2) < n:
                v, r, jac, n, mu = v + dv, r2, j2, float(r2 @ r2), max(mu / 3.0, 1e-14)
                break
            mu *= 4.0
        else:
            break
    return v, math.sqrt(n), it


def polish_chunk(context: tuple, indices: list[int]) -> list[tuple[int, float, list[float], int]]:
    """Return (design index, residual, scaled free controls, iterations) per start, in a worker."""
    spec, gait, x0 = context
    db = Deadbeat3D(gait)
    pb = _problem(db, spec)
    out = []
    for i in indices:
        v0 = design(spec, pb, i, i + 1)[0]
        v, res, it = levenberg_marquardt(pb, x0, v0, spec.iterations, spec.tol)
        out.append((int(i), float(res), v.tolist(), it))
    return out


def find_branches(spec: BranchSearch, gait: ReferenceGait3D | None = None, x0: np.ndarray | None = None,
                  engine: Engine | None = None, progress: bool = True) -> dict:
    """Return every distinct two-step solution at apex x0 (default: the reference), with the search's evidence.

    Each branch: its schedule (2 x (theta rad, phi rad, k_c N/m, k_d N/m)), the 2-norm distance to the
    reference after the first step, the residual after the second, and how many starts reached it. The
    evidence: starts, the share of the box where both steps succeed, and the best residuals of the starts
    that did not converge.
    """
    db = Deadbeat3D(gait)
    x0 = db.x_star.copy() if x0 is None else np.asarray(x0, dtype=float)
    pb = _problem(db, spec)
    context = (spec, db.gait, x0)
    engine = engine or Engine()
    t0 = time.perf_counter()
    bounds = [(a, min(spec.samples, a + spec.chunk)) for a in range(0, spec.samples, spec.chunk)]
    with engine.session():
        scanned: list = [None] * len(bounds)
        engine.run(scan_chunk, bounds, context=context, sizes=[b - a for a, b in bounds],
                   desc=f"{spec.synergy} branches: scan", unit="schedule", progress=progress,
                   on_done=scanned.__setitem__)
        idx = np.concatenate([s[0] for s in scanned])
        res = np.concatenate([s[1] for s in scanned])
        feasible = np.isfinite(res)
        order = np.lexsort((idx, res))  # by residual, ties by index: the same starts whatever finished first
        chosen = [int(idx[k]) for k in order[: min(spec.starts, int(feasible.sum()))]]
        per = max(1, spec.chunk // 512)
        tasks = [(chosen[a:a + per],) for a in range(0, len(chosen), per)]
        polished: list = [None] * len(tasks)
        engine.run(polish_chunk, tasks, context=context, sizes=[len(t[0]) for t in tasks],
                   desc=f"{spec.synergy} branches: polish", unit="start", progress=progress,
                   on_done=polished.__setitem__)
    rows = sorted((r for chunk in polished for r in chunk), key=lambda r: r[0])
    return summarise(spec, db, pb, x0, rows, feasible, time.perf_counter() - t0)


def summarise(spec: BranchSearch, db: Deadbeat3D, pb: DeadbeatProblem, x0: np.ndarray, rows: list,
              feasible: np.ndarray, seconds: float) -> dict:
    """Return the branches (merged, verified, ordered by first-step distance) and the search's evidence."""
    branches: list[dict] = []
    failed = []
    for i, res, v, it in rows:
        if not res <= spec.tol:
            failed.append(res)
            continue
        sch = pb.to_schedule(np.asarray(v))
        scaled = (sch / db.scale).ravel()
        for b in branches:
            if np.max(np.abs(scaled - b["_scaled"])) < spec.distinct:
                b["starts"] += 1
                break
        else:
            s = db.verified(pb, x0, sch, 0, iterations=it, continuation_steps=0, residual=res, t0=time.perf_counter())
            branches.append({"_scaled": scaled, "schedule": sch.tolist(), "first_start": i, "starts": 1,
                             "distance_after_first_step": s.apex_error[0], "residual": s.apex_error[1]})
    local = np.tile(db.u_star / db.scale, pb.steps)
    for b in branches:
        b["local"] = bool(np.max(np.abs(b.pop("_scaled") - local)) < 1e-4)  # the reference schedule's branch
    branches.sort(key=lambda b: (not b["local"], b["distance_after_first_step"]))
    for k, b in enumerate(branches):
        b["branch"] = k
    lo, hi = box_of(pb)
    return {"search": {**asdict(spec), "samples": spec.samples, "free_controls": len(pb.free),
                       "box_scaled": [list(map(float, r)) for r in zip(lo, hi)], "apex": x0.tolist()},
            "branches": branches, "distinct_solutions": len(branches),
            "evidence": {"design_points": int(feasible.size), "feasible_share": float(feasible.mean()),
                         "polished": len(rows), "converged": len(rows) - len(failed),
                         "best_unconverged_residuals": sorted(float(r) for r in failed if math.isfinite(r))[:8]},
            "seconds": seconds, "controls_per_step": CONTROLS_PER_STEP}
