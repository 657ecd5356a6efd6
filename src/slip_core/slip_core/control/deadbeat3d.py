"""3D two-step deadbeat control (Carver, Cowan, Guckenheimer 2009) on the spatial SLIP.

Return maps r_N(x, u_1..u_N) chain N exact steps of :mod:`slip_core.physics.maps`; controls per step are
u = (theta, phi, k_c, k_d).  The target function is f = (h(r_N) - h(x*_{j+N}), e(u)) with
correction criteria h (trajectory: all of (x, vx, y, vy, z); path: drop x; compass: drop x
and y) and linear synergies e, which fix some controls at their reference values:

- E1 (eq. 20): k_c,1 = k_c,2 = k_d,2 = k*   (energy corrected on the first step)
- E2 (eq. 21): k_c,1 = k_d,1 = k_c,2 = k*   (energy corrected on the second step)
- G  (eq. 22): theta_2 = theta*, k_c,2 = k_d,2 = k*   (greedy: one step when possible)

so the free controls form a square Newton system, solved with the paper's continuation along
the segment from the reference (``slip_core.numerics.newton.newton_continuation``: halve the
increment after a failure, grow it 30 % after a fast convergence).  Path correction has one
target fewer, so one more synergy: theta_2 = theta* for E1/E2 and k_c,1 = k* for G (our choice;
the paper does not list them; with these choices E1 and G coincide under path criteria).  Compass
correction is one step with the synergy k_c = k*.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..artifacts.laws import DeadbeatLaw3D, load_law_3d
from ..numerics.differences import FD_STEP, fd_points, fd_residual_jac
from ..numerics.newton import newton_continuation
from ..physics.gaits import ReferenceGait3D, fit_sprinter_gait
from ..physics.maps import step_batch
from .command import Command, Controller

CRITERIA = {"trajectory": (0, 1, 2, 3, 4), "path": (1, 2, 3, 4), "compass": (1, 3, 4)}
STATE_NAMES = ("x", "vx", "y", "vy", "z")
#: (synergy, criteria) -> (steps N, fixed control indices into the N x 4 schedule, flattened)
SYNERGIES = {
    ("E1", "trajectory"): (2, (2, 6, 7)),
    ("E2", "trajectory"): (2, (2, 3, 6)),
    ("G", "trajectory"): (2, (4, 6, 7)),
    ("E1", "path"): (2, (2, 6, 7, 4)),
    ("E2", "path"): (2, (2, 3, 6, 4)),
    ("G", "path"): (2, (4, 6, 7, 2)),
    # E1s (ours): E1 with k_c,1 + k_d,1 = 2 k* instead of k_c,1 = k* (index 2 follows index 3)
    ("E1s", "trajectory"): (2, (2, 6, 7)),
    ("E1s", "path"): (2, (2, 6, 7, 4)),
    ("E1", "compass"): (1, (2,)),
    ("E2", "compass"): (1, (2,)),
    ("G", "compass"): (1, (2,)),
}
#: Coupled synergies: (dependent, free) control pairs with u_dep + u_free = 2 u*_dep.
COUPLED = {"E1s": ((2, 3),)}


@dataclass
class Schedule:
    """A solved N-step deadbeat schedule and the apexes it produces on the exact map."""

    controls: np.ndarray | None  # (N, 4): theta, phi, k_c, k_d
    apexes: np.ndarray | None  # (N, 5) apex after each step
    apex_error: list[float]  # 2-norm to the reference apex after each step, over the criteria's components
    iterations: int
    continuation_steps: int
    residual: float
    solve_time: float
    reason: str = ""

    @property
    def ok(self) -> bool:
        """Return True when a correcting schedule was found."""
        return self.controls is not None

    def to_dict(self) -> dict:
        """Return a JSON-able dict with message-style names."""
        rows = []
        if self.controls is not None:
            for k, c in enumerate(self.controls):
                rows.append({"step": k + 1, "touchdown_angle": c[0], "azimuth": c[1], "stiffness_compression": c[2],
                             "stiffness_decompression": c[3],
                             "apex": dict(zip(STATE_NAMES, self.apexes[k].tolist())),
                             "apex_error": self.apex_error[k]})
        return {"ok": self.ok, "steps": rows, "apex_error": self.apex_error, "newton_iterations": self.iterations,
                "continuation_steps": self.continuation_steps, "residual": self.residual,
                "solve_time_ms": self.solve_time * 1e3, "reason": self.reason}


class Deadbeat3D:
    """N-step deadbeat solver around the neutral reference gait."""

    def __init__(self, gait: ReferenceGait3D | None = None, lane_y: float = 0.0) -> None:
        self.gait = gait or fit_sprinter_gait()
        self.params = self.gait.params
        self.u_star = np.array(self.gait.control())
        self.x_star = self.gait.state()
        self.x_star[2] = lane_y
        self.step_length = self.gait.step_length
        self.scale = np.array([1.0, 1.0, self.gait.stiffness, self.gait.stiffness])  # rad, rad, k*, k*

    def reference(self, k: int) -> np.ndarray:
        """Return the reference apex after k steps (x advances by the step length each step)."""
        x = self.x_star.copy()
        x[0] += k * self.step_length
        return x

    def rollout(self, x0: np.ndarray, schedules: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (apexes (M, N, 5), ok (M,)) of M control schedules (M, N, 4) from apex x0."""
        m, n, _ = schedules.shape
        states = np.tile(np.asarray(x0, dtype=float), (m, 1))
        out = np.full((m, n, 5), np.nan)
        ok = np.ones(m, dtype=bool)
        for k in range(n):
            res = step_batch(states, schedules[:, k, :], self.params, parallel=False)
            ok &= res.codes == 0
            states = np.where(ok[:, None], res.apex, states)
            out[:, k, :] = res.apex
        return out, ok

    def solve(self, x0, synergy: str = "E1", criteria: str = "trajectory", step_index: int = 0,
              budget: float = math.inf, guess: np.ndarray | None = None, max_polish: int = 8,
              start: tuple[np.ndarray, np.ndarray] | None = None) -> Schedule:
        """Return the schedule correcting apex x0 (at reference step step_index) onto the reference.

        With ``guess`` (first-step controls, e.g. from the tabulated law) Newton starts there at x0
        and runs at most max_polish iterations instead of the continuation from the reference.
        With ``start`` = (apex, its N x 4 schedule), already solved, the continuation runs from that
        apex instead of the reference (the paper's mesh exploration, one neighbour to the next).
        """
        t0 = time.perf_counter()
        key = (synergy, criteria)
        if key not in SYNERGIES:
            raise ValueError(f"unknown synergy/criteria {synergy}/{criteria}; synergies E1, E2, G; "
                             f"criteria {', '.join(CRITERIA)}")
        n, fixed = SYNERGIES[key]
        rows = list(CRITERIA[criteria])
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (5,) or not np.all(np.isfinite(x0)):
            return Schedule(None, None, [], 0, 0, math.nan, 0.0, "apex state must be 5 finite numbers")
        free = [i for i in range(4 * n) if i not in fixed]
        base = np.tile(self.u_star, n)  # reference schedule, flattened
        scale = np.tile(self.scale, n)
        ref_x = self.reference(step_index)
        target = self.reference(step_index + n)[rows]

        couples = COUPLED.get(synergy, ())

        def to_schedule(v: np.ndarray) -> np.ndarray:
            u = base.copy()
            u[free] = v * scale[free]
            for dep, ind in couples:
                u[dep] = 2.0 * base[dep] - u[ind]
            return u.reshape(n, 4)

        def residual_jac(x, v):
            sch = np.stack([to_schedule(row) for row in fd_points(v, FD_STEP)])
            if np.any(np.abs(sch[:, :, 0]) >= math.pi / 2 - 1e-3) or np.any(sch[:, :, 2:] <= 0):
                return None, None
            apex, ok = self.rollout(x, sch)
            if not np.all(ok):
                return None, None
            return fd_residual_jac(apex[:, -1, rows], target, FD_STEP)

        v0 = base[free] / scale[free]
        if guess is not None:  # warm start (e.g. the tabulated law): Newton at x0 directly, no continuation
            g = base.copy()
            g[: guess.size] = guess
            for dep, ind in couples:
                g[dep] = 2.0 * base[dep] - g[ind]
            v = g[free] / scale[free]
            it, res, why = 0, math.nan, "warm-started Newton did not converge"
            for _ in range(max_polish):
                if time.perf_counter() - t0 > budget:
                    v = None
                    why = "budget exhausted while polishing"
                    break
                r, jac = residual_jac(x0, v)
                it += 1
                if r is None:
                    v = None
                    break
                res = float(np.linalg.norm(r))
                if res < 1e-10:
                    break
                v = v + np.linalg.lstsq(jac, -r, rcond=None)[0]
            else:
                v = None
            st = 0
            if v is not None and res >= 1e-10:
                v = None
        else:
            # continuation to the perturbed apex: from the reference apex of the same step, or a solved neighbour
            if start is not None:
                ref_x = np.asarray(start[0], dtype=float)
                v0 = np.asarray(start[1], dtype=float).ravel()[free] / scale[free]
            v, it, st, res, why = newton_continuation(residual_jac, ref_x, v0, x0, tol=1e-10, max_iter=8,
                                                      budget=budget)
        dt = time.perf_counter() - t0
        if v is None:
            return Schedule(None, None, [], it, st, res, dt, why or "no correcting control")
        sch = to_schedule(v)
        apex, _ = self.rollout(x0, sch[None])
        apex = apex[0]
        # the 2-norm over the components the criteria correct (all five for trajectory correction)
        err = [float(np.linalg.norm((apex[k] - self.reference(step_index + k + 1))[rows])) for k in range(n)]
        return Schedule(sch, apex, err, it, st, res, time.perf_counter() - t0)

    # ------------------------------------------------------------------ analysis
    def control_jacobian(self, n_steps: int) -> np.ndarray:
        """Return d r_N / d(u_1..u_N) at the reference (5 x 4N), controls scaled (rad, k/k*)."""
        base = np.tile(self.u_star, n_steps)
        scale = np.tile(self.scale, n_steps)
        cols = []
        for j in range(4 * n_steps):
            up, dn = base.copy(), base.copy()
            h = FD_STEP * 10 * scale[j]
            up[j] += h
            dn[j] -= h
            a, _ = self.rollout(self.x_star, np.stack([up.reshape(n_steps, 4), dn.reshape(n_steps, 4)]))
            cols.append((a[0, -1] - a[1, -1]) / (2 * h) * scale[j])
        return np.column_stack(cols)


def rank_analysis(db: Deadbeat3D | None = None, tol: float = 1e-6) -> dict:
    """Return the rank argument of Carver et al. (their Appendix B) at the reference gait."""
    db = db or Deadbeat3D()
    j1 = db.control_jacobian(1)
    j2 = db.control_jacobian(2)
    sag_rows, med_rows = [0, 1, 4], [2, 3]
    sag_cols = [0, 2, 3]
    med_cols = [1]

    def rank(m):
        s = np.linalg.svd(m, compute_uv=False)
        return int(np.sum(s > tol * max(1.0, s[0]))), s.tolist()

    r1, s1 = rank(j1)
    r1_path, _ = rank(j1[[1, 2, 3, 4]])
    r2, s2 = rank(j2)
    r2_med, _ = rank(j2[np.ix_(med_rows, [1, 5])])
    return {
        "rank_dr1_du": r1, "singular_values_dr1_du": s1, "one_step_trajectory_possible": r1 == 5,
        "rank_dr1_du_path": r1_path, "one_step_path_possible": r1_path == 4,
        "block_sagittal_rows_mediolateral_cols_max": float(np.abs(j1[np.ix_(sag_rows, med_cols)]).max()),
        "block_mediolateral_rows_sagittal_cols_max": float(np.abs(j1[np.ix_(med_rows, sag_cols)]).max()),
        "rank_J_mm_one_step": rank(j1[np.ix_(med_rows, med_cols)])[0],
        "rank_dr2_du": r2, "singular_values_dr2_du": s2, "two_step_trajectory_possible": r2 == 5,
        "rank_J_mm_two_step": r2_med,
        "jacobian_r1": j1.tolist(),
    }


def apply_first_step_policy(db: Deadbeat3D, x0: np.ndarray, n_iter: int, synergy: str, criteria: str = "trajectory"):
    """Return the apexes (n_iter+1, 5) of iterating the first-step policy from x0 (None on failure)."""
    xs = [np.asarray(x0, dtype=float)]
    for k in range(n_iter):
        s = db.solve(xs[-1], synergy, criteria, step_index=k)
        if not s.ok:
            return None
        a, ok = db.rollout(xs[-1], s.controls[:1][None])
        if not ok[0]:
            return None
        xs.append(a[0, 0])
    return np.array(xs)


@dataclass(frozen=True)
class Plan:
    """What the last exact schedule predicts: the next apex, the control there, and the apex after it."""

    apex: np.ndarray
    control: np.ndarray
    then: np.ndarray


class DeadbeatController3D:
    """3D stack controller: the fitted law polished by Newton; outside its box a bounded Newton, then NLQR.

    Every branch fits the budget it is given: an apex the last exact schedule predicted takes that
    schedule's next control (no solve); an apex in the law's box takes the law, polished by at most 8
    Newton iterations; any other apex is warm-started from the law at the nearest point of its box
    (the full continuation from the reference only when the budget allows it: it takes 40-60 ms
    where it fails), and where that fails too, the NLQR on the 3D surrogate gets the rest.
    """

    name = "deadbeat"
    bounded = False  # the Newton polish and the online solve can take tens of ms: worker and watchdog

    def __init__(self, law: DeadbeatLaw3D, db: Deadbeat3D, synergy: str = "E1s",
                 nlqr: Controller | None = None) -> None:
        self.law, self.db, self.synergy = law, db, synergy
        self.nlqr = nlqr  # outside the law: NLQR on a 3D surrogate
        self.lane_y = 0.0
        self.polish = True  # refine the law's answer by Newton (exact deadbeat) when the budget allows
        self._plan: Plan | None = None
        self.polish_min_budget = 0.010  # s
        #: an apex this close (2-norm over vx, y, vy, z) to the plan's is the one it predicted: its control is exact
        self.plan_match = 1e-9
        #: budget (s) from which an apex outside the box gets the full continuation from the reference
        self.continuation_min_budget = 0.100
        #: share of the budget for the warm-started Newton outside the box (the NLQR gets the rest)
        self.outside_share = 0.2

    @classmethod
    def from_dir(cls, models_dir: str, nlqr: Controller | None = None) -> DeadbeatController3D:
        """Return the controller with its law from models_dir and the given NLQR for apexes with no law."""
        return cls(load_law_3d(models_dir), Deadbeat3D(), nlqr=nlqr)

    def reset(self) -> None:
        """Forget the previous schedule (the warm start)."""
        self._plan = None

    def set_lane(self, y: float) -> None:
        """Change the reference lane y* (m); the law is invariant to a lateral shift."""
        self.lane_y = float(y)
        self.db = Deadbeat3D(self.db.gait, lane_y=self.lane_y)
        self._plan = None
        if self.nlqr is not None:
            self.nlqr.set_lane(self.lane_y)

    def _solved(self, sch: Schedule) -> np.ndarray:
        """Keep the plan of an exact schedule; return its first control."""
        self._plan = Plan(sch.apexes[0], sch.controls[1], sch.apexes[1])
        return sch.controls[0]

    def solve(self, state, budget: float = math.inf):
        """Return the Command for the apex (x, vx, y, vy, z)."""
        t0 = time.perf_counter()
        s = np.asarray(state, dtype=float).ravel().copy()
        valid = s.size == 5 and bool(np.all(np.isfinite(s)))
        plan, self._plan = self._plan, None
        u, fallback, reason = None, False, ""
        if plan is not None and valid:
            gap = float(np.linalg.norm((s - plan.apex)[1:]))
            if gap < self.plan_match:  # the schedule's next step is exact here; then the gait's control holds it
                u = plan.control
                self._plan = Plan(plan.then, self.db.u_star.copy(), plan.then)
            elif gap >= 1e-3:
                plan = None
        table = self.law.schedule(s, self.lane_y) if u is None else None
        if u is None and table is not None:
            u = table[0]
            guesses = [np.concatenate([plan.control, self.db.u_star])] if plan is not None else []
            guesses.append(table.ravel())
            if self.polish and budget > self.polish_min_budget:
                s[0] = self.db.x_star[0]  # path criteria: the in-line position does not matter
                for g in guesses:
                    sch = self.db.solve(s, self.synergy, "path", guess=g, budget=0.5 * budget)
                    if sch.ok:
                        u = self._solved(sch)
                        break
        if u is None:
            fallback, reason = True, "state outside the law's box: online Newton solve"
            sch = None
            if valid:
                x0 = s.copy()
                x0[0] = self.db.x_star[0]  # path criteria: the in-line position does not matter
                if budget >= self.continuation_min_budget:
                    sch = self.db.solve(x0, self.synergy, "path", budget=0.5 * budget)
                else:
                    guess = self.law.schedule(x0, self.lane_y, clamp=True).ravel()
                    sch = self.db.solve(x0, self.synergy, "path", guess=guess, budget=self.outside_share * budget)
            if sch is not None and sch.ok:
                u = self._solved(sch)
            elif self.nlqr is not None:
                c = self.nlqr.solve(state, max(0.0, budget - (time.perf_counter() - t0)))
                u = np.array(c.control())
                reason = "no deadbeat law for this apex: NLQR on the 3D surrogate" + (
                    f" ({c.reason})" if c.reason else "")
            else:
                u = self.db.u_star.copy()
                reason = "no deadbeat law for this apex: reference control"
        dt = time.perf_counter() - t0
        return Command(float(u[0]), float(u[1]), float(u[2]), float(u[3]), self.name, self.db.x_star.copy(), 0.0,
                       dt, fallback, reason)
