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

from ..artifacts.laws import BranchTable3D, DeadbeatLaw3D, load_branch_table_3d, load_law_3d
from ..numerics.budget import StepCost
from ..numerics.differences import FD_STEP, fd_forward_points, fd_forward_residual_jac, fd_points, fd_residual_jac
from ..numerics.newton import NEWTON_TOL, newton_continuation
from ..physics.gaits import ReferenceGait3D, fit_sprinter_gait
from ..physics.maps import rollout
from .command import Command, Controller

CRITERIA = {"trajectory": (0, 1, 2, 3, 4), "path": (1, 2, 3, 4), "compass": (1, 3, 4)}
STATE_NAMES = ("x", "vx", "y", "vy", "z")
CONTROLS_PER_STEP = 4  # theta, phi, k_c, k_d


def control_index(step: int, control: int) -> int:
    """Return the index of control (0 theta, 1 phi, 2 k_c, 3 k_d) of step (1-based) in a flattened schedule."""
    return CONTROLS_PER_STEP * (step - 1) + control


THETA_1, PHI_1, KC_1, KD_1 = (control_index(1, c) for c in range(4))
THETA_2, PHI_2, KC_2, KD_2 = (control_index(2, c) for c in range(4))
#: (synergy, criteria) -> (steps N, the controls held at their reference values, as flattened schedule indices)
SYNERGIES = {
    ("E1", "trajectory"): (2, (KC_1, KC_2, KD_2)),
    ("E2", "trajectory"): (2, (KC_1, KD_1, KC_2)),
    ("G", "trajectory"): (2, (THETA_2, KC_2, KD_2)),
    ("E1", "path"): (2, (KC_1, KC_2, KD_2, THETA_2)),
    ("E2", "path"): (2, (KC_1, KD_1, KC_2, THETA_2)),
    ("G", "path"): (2, (THETA_2, KC_2, KD_2, KC_1)),
    # E1s (ours): E1 with k_c,1 + k_d,1 = 2 k* instead of k_c,1 = k* (k_c,1 follows k_d,1)
    ("E1s", "trajectory"): (2, (KC_1, KC_2, KD_2)),
    ("E1s", "path"): (2, (KC_1, KC_2, KD_2, THETA_2)),
    ("E1", "compass"): (1, (KC_1,)),
    ("E2", "compass"): (1, (KC_1,)),
    ("G", "compass"): (1, (KC_1,)),
}
#: Coupled synergies: (dependent, free) control pairs with u_dep + u_free = 2 u*_dep.
COUPLED = {"E1s": ((KC_1, KD_1),)}


@dataclass(kw_only=True)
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

    @classmethod
    def failed(cls, reason: str, *, iterations: int = 0, continuation_steps: int = 0, residual: float = math.nan,
               solve_time: float = 0.0) -> Schedule:
        """Return the schedule of a solve that found no correcting control, with the reason."""
        return cls(controls=None, apexes=None, apex_error=[], iterations=iterations,
                   continuation_steps=continuation_steps, residual=residual, solve_time=solve_time, reason=reason)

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


@dataclass(frozen=True)
class DeadbeatProblem:
    """One N-step deadbeat problem: the free controls (scaled), the targets, and the map from one to the other."""

    db: Deadbeat3D
    steps: int
    free: list[int]  # flattened schedule indices Newton solves for
    base: np.ndarray  # the reference schedule, flattened (N * 4)
    scale: np.ndarray  # per flattened index: rad, rad, k*, k*
    rows: list[int]  # the apex components the criteria correct
    target: np.ndarray  # the reference apex after N steps, on those components
    couples: tuple[tuple[int, int], ...]

    def to_schedule(self, v: np.ndarray) -> np.ndarray:
        """Return the (N, 4) schedule of the scaled free controls v (held and coupled controls filled in)."""
        u = self.base.copy()
        u[self.free] = v * self.scale[self.free]
        for dep, ind in self.couples:
            u[dep] = 2.0 * self.base[dep] - u[ind]
        return u.reshape(self.steps, CONTROLS_PER_STEP)

    def free_of(self, schedule: np.ndarray) -> np.ndarray:
        """Return the scaled free controls of a (partial) flattened schedule (the rest from the reference)."""
        u = self.base.copy()
        flat = np.asarray(schedule, dtype=float).ravel()
        u[: flat.size] = flat
        for dep, ind in self.couples:
            u[dep] = 2.0 * self.base[dep] - u[ind]
        return u[self.free] / self.scale[self.free]

    def residual(self, x: np.ndarray, v: np.ndarray) -> np.ndarray | None:
        """Return the residual of the N-step map from apex x at the scaled free controls v (None where it fails)."""
        sch = self.to_schedule(v)[None]
        if np.any(np.abs(sch[:, :, 0]) >= math.pi / 2 - self.db.angle_margin) or np.any(sch[:, :, 2:] <= 0):
            return None
        apex, ok = self.db.rollout(x, sch)
        return apex[0, -1, self.rows] - self.target if ok[0] else None

    def residual_jac(self, x: np.ndarray, v: np.ndarray, forward: bool = False):
        """Return (residual, Jacobian) in v of the N-step map from apex x, or (None, None) where it fails.

        Central differences (2n + 1 schedules) by default; ``forward`` takes n + 1 (truncation error O(FD_STEP),
        ~1e-6 relative, instead of O(FD_STEP^2): enough for the chord method's Jacobian, which only has to contract)."""
        points, jac_of = (fd_forward_points, fd_forward_residual_jac) if forward else (fd_points, fd_residual_jac)
        sch = np.stack([self.to_schedule(row) for row in points(v, FD_STEP)])
        if np.any(np.abs(sch[:, :, 0]) >= math.pi / 2 - self.db.angle_margin) or np.any(sch[:, :, 2:] <= 0):
            return None, None
        apex, ok = self.db.rollout(x, sch)
        if not np.all(ok):
            return None, None
        return jac_of(apex[:, -1, self.rows], self.target, FD_STEP)


#: A held Jacobian's step must cut the residual to this share of the last one, else a fresh Jacobian is
#: computed. A Jacobian costs ~3.4 schedule rollouts (9 rows in one batch against 1), and Newton then
#: converges quadratically; a chord step that only halves the residual is slower than that. Rollouts
#: counted over the same 300 law polishes (at 0.53 / 1.80 ms each), 1/4 against 1/2: uniform over 0.6 of
#: the law's box, p99 7.1 against 8.2 ms and max 8.2 against 11.8; pushes of the ros bench's size (std
#: 0.05 m/s, 10 mm, 3 mm), p90 7.8 against 11.8 ms; the same p50 and the same solves (docs/reproduction.md).
CHORD_RATE = 0.25
#: A step from a fresh Jacobian that leaves more than this share of the residual has stalled: Newton near a root
#: converges quadratically. Where no two-step law exists (the law's box is a fit, and its edge at z* - 3 mm is
#: the edge of the solutions), the polish stalls at residuals of ~5e-4: after ``STALLS`` such steps it stops
#: instead of spending all ``polish_iterations`` Jacobians on it. Over the 1000 apexes of a ros bench run this
#: cut those 8 polishes from 8 Jacobians (~6 ms) to 3 or 4, and no polish that converged before stopped.
STALL_RATE, STALLS = 0.5, 2


class Deadbeat3D:
    """N-step deadbeat solver around the neutral reference gait.

    ``tol`` is the residual 2-norm of a converged Newton solve (state units); ``newton_iterations`` caps
    Newton at each continuation step and ``polish_iterations`` the warm-started Newton; no touchdown
    angle comes closer than ``angle_margin`` (rad) to horizontal. A warm-started solve holds its Jacobian
    for as long as each residual is at most ``chord_rate`` of the one before (at most ``chord_iterations``
    such steps, see :meth:`polish`), updated by Broyden's secant after each one with ``secant_updates``; it
    gives up after ``stalls`` steps from a fresh Jacobian that each left more than ``stall_rate`` of the residual.
    Its Jacobians are forward differences with ``forward_differences`` (n + 1 rollouts of the schedule, not 2n + 1).
    Under a budget, no Jacobian or residual is started that would likely end past it: ``jacobian_cost`` and
    ``residual_cost`` remember how long the last ones took.
    """

    def __init__(self, gait: ReferenceGait3D | None = None, lane_y: float = 0.0, *, tol: float = NEWTON_TOL,
                 newton_iterations: int = 8, polish_iterations: int = 8, angle_margin: float = 1e-3,
                 chord_iterations: int = 12, chord_rate: float = CHORD_RATE, secant_updates: bool = True,
                 stall_rate: float = STALL_RATE, stalls: int = STALLS, forward_differences: bool = True) -> None:
        self.gait = gait or fit_sprinter_gait()
        self.params = self.gait.params
        self.u_star = np.array(self.gait.control())
        self.x_star = self.gait.state()
        self.x_star[2] = lane_y
        self.step_length = self.gait.step_length
        self.scale = np.array([1.0, 1.0, self.gait.stiffness, self.gait.stiffness])  # rad, rad, k*, k*
        self.tol, self.newton_iterations, self.polish_iterations = tol, newton_iterations, polish_iterations
        self.angle_margin = angle_margin
        self.chord_iterations, self.chord_rate, self.secant_updates = chord_iterations, chord_rate, secant_updates
        self.stall_rate, self.stalls, self.forward_differences = stall_rate, stalls, forward_differences
        self.jacobian_cost, self.residual_cost = StepCost(), StepCost()  # kept across solves (s)

    def reference(self, k: int) -> np.ndarray:
        """Return the reference apex after k steps (x advances by the step length each step)."""
        x = self.x_star.copy()
        x[0] += k * self.step_length
        return x

    def rollout(self, x0: np.ndarray, schedules: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (apexes (M, N, 5), ok (M,)) of M control schedules (M, N, 4) from apex x0 (NaN after a failure)."""
        return rollout(x0, schedules, self.params)

    def problem(self, synergy: str, criteria: str, step_index: int = 0) -> DeadbeatProblem:
        """Return the deadbeat problem of the synergy and criteria from reference step step_index."""
        key = (synergy, criteria)
        if key not in SYNERGIES:
            raise ValueError(f"unknown synergy/criteria {synergy}/{criteria}; synergies E1, E2, G; "
                             f"criteria {', '.join(CRITERIA)}")
        n, fixed = SYNERGIES[key]
        rows = list(CRITERIA[criteria])
        return DeadbeatProblem(db=self, steps=n, free=[i for i in range(CONTROLS_PER_STEP * n) if i not in fixed],
                               base=np.tile(self.u_star, n), scale=np.tile(self.scale, n), rows=rows,
                               target=self.reference(step_index + n)[rows], couples=COUPLED.get(synergy, ()))

    def solve(self, x0, synergy: str = "E1", criteria: str = "trajectory", step_index: int = 0,
              budget: float = math.inf, guess: np.ndarray | None = None,
              start: tuple[np.ndarray, np.ndarray] | None = None, jacobian: np.ndarray | None = None) -> Schedule:
        """Return the schedule correcting apex x0 (at reference step step_index) onto the reference.

        With ``guess`` (first-step controls, e.g. from the tabulated law) Newton starts there at x0
        and runs at most ``polish_iterations`` instead of the continuation from the reference; ``jacobian``
        (of the residual in the scaled free controls, at a nearby solution) saves it the first Jacobian.
        With ``start`` = (apex, its N x 4 schedule), already solved, the continuation runs from that
        apex instead of the reference (the paper's mesh exploration, one neighbour to the next).
        """
        t0 = time.perf_counter()
        pb = self.problem(synergy, criteria, step_index)
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (5,) or not np.all(np.isfinite(x0)):
            return Schedule.failed("apex state must be 5 finite numbers")
        if guess is not None:
            v, it, res, why = self.polish(pb, x0, pb.free_of(guess), budget, t0, jacobian)
            st = 0
        else:
            ref_x, v0 = self.reference(step_index), pb.base[pb.free] / pb.scale[pb.free]
            if start is not None:  # from a solved neighbour instead of the reference
                ref_x, v0 = np.asarray(start[0], dtype=float), pb.free_of(start[1])
            v, it, st, res, why = newton_continuation(pb.residual_jac, ref_x, v0, x0, tol=self.tol,
                                                      max_iter=self.newton_iterations, budget=budget,
                                                      cost=self.jacobian_cost)
        if v is None:
            return Schedule.failed(why or "no correcting control", iterations=it, continuation_steps=st, residual=res,
                                   solve_time=time.perf_counter() - t0)
        return self.verified(pb, x0, pb.to_schedule(v), step_index, iterations=it, continuation_steps=st,
                             residual=res, t0=t0)

    def polish(self, pb: DeadbeatProblem, x0: np.ndarray, v: np.ndarray, budget: float, t0: float,
               jacobian: np.ndarray | None = None) -> tuple[np.ndarray | None, int, float, str]:
        """Return (v, iterations, residual, reason) of the warm-started solve at x0 from v (v None unless it converges
        in time).

        Newton with the Jacobian held while it works (Shamanskii's chord method): a step whose residual is at
        most ``chord_rate`` of the last one keeps the Jacobian, and costs one rollout instead of 2n + 1 (with
        ``secant_updates``, the held Jacobian then takes Broyden's rank-one update through that step); after a
        slower one the Jacobian is computed afresh (where the step made the residual worse, at the point
        before it). ``jacobian`` (at a nearby solution) replaces the first one. At most ``polish_iterations``
        Jacobians and ``chord_iterations`` chord steps; none that would likely end ``budget`` s after ``t0``; and
        at most ``stalls`` - 1 Newton steps from a fresh Jacobian that left more than ``stall_rate`` of the residual.
        """
        it, res, jacs, chords, stalls = 0, math.nan, 0, 0, 0
        given = None if jacobian is None else np.asarray(jacobian, dtype=float)
        while True:  # a Jacobian at v (the given one first), then steps with it held while they contract
            if not (self.jacobian_cost if given is None else self.residual_cost).fits(t0, budget):
                return None, it, res, "budget exhausted while polishing"
            it += 1
            if given is None:
                if jacs >= self.polish_iterations:
                    return None, it, res, "warm-started Newton did not converge"
                r, jac = self.jacobian_cost.run(pb.residual_jac, x0, v, self.forward_differences)
                jacs, fresh = jacs + 1, True  # the next step is Newton's: its Jacobian is at the point it leaves
            else:
                r, jac, given = self.residual_cost.run(pb.residual, x0, v), given, None
                chords, fresh = chords + 1, False
            if r is None:
                return None, it, res, "warm-started Newton left the map's domain"
            res = float(np.linalg.norm(r))
            while True:
                if res < self.tol:
                    return v, it, res, ""
                before, v = v, v + np.linalg.lstsq(jac, -r, rcond=None)[0]
                if chords >= self.chord_iterations:
                    break  # no chord step left: a Jacobian at v
                if not self.residual_cost.fits(t0, budget):
                    return None, it, res, "budget exhausted while polishing"
                it += 1
                r_before, r = r, self.residual_cost.run(pb.residual, x0, v)
                chords += 1
                if r is None and fresh:
                    return None, it, res, "warm-started Newton left the map's domain"
                n = math.inf if r is None else float(np.linalg.norm(r))
                if fresh and n > self.stall_rate * res:
                    stalls += 1
                    if stalls >= self.stalls:
                        return None, it, res, "warm-started Newton stalled (no two-step law near this apex?)"
                if n > self.chord_rate * res:  # the held Jacobian stopped working: one at v, or at the point
                    if n > res and not fresh:  # before v where the held Jacobian's step left the map or made it worse
                        v = before
                    break
                if self.secant_updates:  # Broyden: the held Jacobian made to fit the step just taken (no rollout)
                    step = v - before
                    jac = jac + np.outer((r - r_before) - jac @ step, step) / float(step @ step)
                res, fresh = n, False

    def verified(self, pb: DeadbeatProblem, x0: np.ndarray, sch: np.ndarray, step_index: int, *, iterations: int,
                 continuation_steps: int, residual: float, t0: float) -> Schedule:
        """Return the schedule with its apexes on the exact map and the 2-norm error after each step."""
        apex = self.rollout(x0, sch[None])[0][0]
        # the 2-norm over the components the criteria correct (all five for trajectory correction)
        err = [float(np.linalg.norm((apex[k] - self.reference(step_index + k + 1))[pb.rows]))
               for k in range(pb.steps)]
        return Schedule(controls=sch, apexes=apex, apex_error=err, iterations=iterations,
                        continuation_steps=continuation_steps, residual=residual,
                        solve_time=time.perf_counter() - t0)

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


#: The budget split of the controller with the other branches (``deadbeat-branches``), measured over the pushes
#: of ``slip deadbeat-pushes`` under the node's 14 ms (``slip bench --only deadbeat3d``): outside the law's box the
#: local warm start gets 10 % (it converged for none of them in real time at 20 %; since session 14 it runs only
#: from ``outside_min_budget``, so under 14 ms it is skipped), each other branch up to 70 %.
BRANCHES_TUNING = {"outside_share": 0.1, "branch_share": 0.7}


@dataclass(frozen=True)
class Plan:
    """What the last exact schedule predicts: the next apex, the control there, and the apex after it."""

    apex: np.ndarray
    control: np.ndarray
    then: np.ndarray


class DeadbeatController3D(Controller):
    """3D stack controller: the fitted law polished by Newton; outside its box a bounded Newton, then NLQR.

    Every path fits the budget it is given: an apex the last exact schedule predicted takes that
    schedule's next control (no solve); an apex in the law's box takes the law, polished by a bounded
    warm-started Newton; any other apex is warm-started from the law at the nearest point of its box
    (the full continuation from the reference only when the budget allows it). With a ``branches``
    table, where that local solve fails, each other branch of the law is tried next: Newton warm-started
    from that branch's stored solution nearest the apex. Where all of these fail, the NLQR on the 3D
    surrogate gets the rest.

    Tuning, with units: ``polish_min_budget`` (s) is the least budget for polishing the law's answer;
    ``polish_share`` and ``continuation_share`` the shares of the budget a polish or a continuation may
    take; ``outside_share`` the share of a warm-started Newton outside the box (the NLQR gets the rest), tried
    only from a budget of ``outside_min_budget`` (s; under the node's 14 ms it converged for none of the pushes
    measured, docs/reproduction.md, so there the NLQR gets the whole budget);
    ``continuation_min_budget`` (s) the budget from which an apex outside the box gets the continuation
    from the reference. An apex within ``plan_match`` (2-norm over vx, y, vy, z; m, m/s) of the plan's
    is the one it predicted, so its control is exact; one within ``plan_guess_radius`` starts Newton
    from the plan, and a farther one forgets the plan. ``branch_share`` is the share of the budget each
    other branch's warm-started Newton may take, and ``branch_radius`` the farthest stored solution
    (in units of the table's box spans) worth starting from.
    """

    name = "deadbeat"
    bounded = False  # the Newton polish and the online solve can take tens of ms: worker and watchdog
    lane_changes = True
    state_fields = ("_plan", "answers", "last_path")

    def __init__(self, law: DeadbeatLaw3D, db: Deadbeat3D, synergy: str = "E1s", nlqr: Controller | None = None, *,
                 polish: bool = True, polish_min_budget: float = 0.010, polish_share: float = 0.5,
                 continuation_min_budget: float = 0.100, continuation_share: float = 0.5, outside_share: float = 0.2,
                 outside_min_budget: float = 0.030,
                 plan_match: float = 1e-9, plan_guess_radius: float = 1e-3, branches: BranchTable3D | None = None,
                 branch_share: float = 0.3, branch_radius: float = 0.25) -> None:
        self.law, self.db, self.synergy = law, db, synergy
        self.branches, self.branch_share, self.branch_radius = branches, branch_share, branch_radius
        if branches is not None:
            self.name = "deadbeat-branches"
            pb = db.problem(synergy, "path")
            if branches.jacobians.shape[1:] != (len(pb.rows), len(pb.free)):
                raise ValueError(f"branch table: Jacobians of shape {branches.jacobians.shape[1:]}, not the "
                                 f"{synergy} path law's {(len(pb.rows), len(pb.free))}")
        self.answers: dict[str, int] = {}  # how many apexes each path answered: plan, law, online, branch-k, nlqr
        self.last_path = ""  # the path that answered the last solve
        self.nlqr = nlqr  # outside the law: NLQR on a 3D surrogate
        self.lane_y = 0.0
        self.polish = polish  # refine the law's answer by Newton (exact deadbeat) when the budget allows
        self.polish_min_budget, self.polish_share = polish_min_budget, polish_share
        self.continuation_min_budget, self.continuation_share = continuation_min_budget, continuation_share
        self.outside_share, self.outside_min_budget = outside_share, outside_min_budget
        self.plan_match, self.plan_guess_radius = plan_match, plan_guess_radius
        self._plan: Plan | None = None

    @classmethod
    def from_dir(cls, models_dir: str, nlqr: Controller | None = None, branches: bool = False,
                 **tuning: float) -> DeadbeatController3D:
        """Return the controller with its law (and, with ``branches``, the other branches' table and BRANCHES_TUNING)
        from models_dir."""
        table = load_branch_table_3d(models_dir) if branches else None
        return cls(load_law_3d(models_dir), Deadbeat3D(), nlqr=nlqr, branches=table,
                   **({**BRANCHES_TUNING, **tuning} if branches else tuning))

    def children(self) -> tuple[Controller, ...]:
        """Return the NLQR that answers where no deadbeat law does."""
        return () if self.nlqr is None else (self.nlqr,)

    def reset(self) -> None:
        """Forget the previous schedule (the warm start)."""
        self._plan = None
        super().reset()

    def set_lane(self, y: float) -> None:
        """Change the reference lane y* (m); the law is invariant to a lateral shift."""
        self.lane_y = float(y)
        self.db = Deadbeat3D(self.db.gait, lane_y=self.lane_y)
        self._plan = None
        if self.nlqr is not None:
            self.nlqr.set_lane(self.lane_y)

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the Command for the apex (x, vx, y, vy, z): the plan's, the law's, an online solve's, another
        branch's (with a branch table) or the NLQR's."""
        t0 = time.perf_counter()
        s = np.asarray(state, dtype=float).ravel().copy()
        valid = s.size == 5 and bool(np.all(np.isfinite(s)))
        plan, self._plan = self._plan, None
        u, plan = self._from_plan(s, plan) if valid and plan is not None else (None, None)
        fallback, reason, path = False, "", "plan"
        if u is None:
            u, path = self._from_law(s, plan, t0, budget), "law"
        if u is None:
            fallback, reason, path = True, "state outside the law's box: online Newton solve", "online"
            u = self._online(s, budget) if valid else None
        if u is None and valid and self.branches is not None:
            u, k = self._from_branches(s, t0, budget)
            if u is not None:
                reason, path = f"no local two-step law for this apex: branch {k}'s stored solution, polished", \
                    f"branch-{k}"
        if u is None:
            u, reason = self._without_law(state, budget - (time.perf_counter() - t0))
            path = "nlqr" if self.nlqr is not None else "reference"
        self.answers[path] = self.answers.get(path, 0) + 1
        self.last_path = path
        return Command.from_control(u, controller=self.name, predicted_state=self.db.x_star.copy(), predicted_cost=0.0,
                                    solve_time=time.perf_counter() - t0, fallback=fallback, reason=reason)

    def _keep(self, sch: Schedule) -> np.ndarray:
        """Keep the plan of an exact schedule; return its first control."""
        self._plan = Plan(sch.apexes[0], sch.controls[1], sch.apexes[1])
        return sch.controls[0]

    def _from_plan(self, s: np.ndarray, plan: Plan) -> tuple[np.ndarray | None, Plan | None]:
        """Return (the plan's control if s is the apex it predicted, the plan if it is still a useful guess)."""
        gap = float(np.linalg.norm((s - plan.apex)[1:]))
        if gap < self.plan_match:  # the schedule's next step is exact here; then the gait's control holds it
            self._plan = Plan(plan.then, self.db.u_star.copy(), plan.then)
            return plan.control, plan
        return None, (plan if gap < self.plan_guess_radius else None)

    def _from_law(self, s: np.ndarray, plan: Plan | None, t0: float, budget: float) -> np.ndarray | None:
        """Return the law's control in its box, polished to exact deadbeat when the budget allows (None outside).

        Each guess's polish gets ``polish_share`` of the budget, and never more than is left of it (s from t0)."""
        table = self.law.schedule(s, self.lane_y)
        if table is None:
            return None
        u = table[0]
        if self.polish and budget > self.polish_min_budget:
            guesses = [np.concatenate([plan.control, self.db.u_star])] if plan is not None else []
            guesses.append(table.ravel())
            x = s.copy()
            x[0] = self.db.x_star[0]  # path criteria: the in-line position does not matter
            for g in guesses:
                left = budget - (time.perf_counter() - t0)
                sch = self.db.solve(x, self.synergy, "path", guess=g, budget=min(self.polish_share * budget, left))
                if sch.ok:
                    return self._keep(sch)
        return u

    def _online(self, s: np.ndarray, budget: float) -> np.ndarray | None:
        """Return an online deadbeat solve's first control outside the box (None when it finds none in time)."""
        x0 = s.copy()
        x0[0] = self.db.x_star[0]  # path criteria: the in-line position does not matter
        if budget >= self.continuation_min_budget:
            sch = self.db.solve(x0, self.synergy, "path", budget=self.continuation_share * budget)
        elif budget >= self.outside_min_budget:
            guess = self.law.schedule(x0, self.lane_y, clamp=True).ravel()
            sch = self.db.solve(x0, self.synergy, "path", guess=guess, budget=self.outside_share * budget)
        else:
            return None  # too little time for Newton from the box's edge to converge: the NLQR gets all of it
        return self._keep(sch) if sch.ok else None

    def _from_branches(self, s: np.ndarray, t0: float, budget: float) -> tuple[np.ndarray | None, int]:
        """Return (first control, branch) of the first other branch whose nearest stored solution polishes
        to exact deadbeat at apex s in time, else (None, -1)."""
        x0 = s.copy()
        x0[0] = self.db.x_star[0]  # path criteria: the in-line position does not matter
        near = [(n[2], k, n) for k in self.branches.branches
                if (n := self.branches.nearest(x0, k, self.lane_y, self.branch_radius)) is not None]
        for _, k, (guess, jac, _) in sorted(near, key=lambda t: t[:2]):  # the branch stored nearest first
            left = budget - (time.perf_counter() - t0)
            if left <= 0:
                break
            sch = self.db.solve(x0, self.synergy, "path", guess=guess.ravel(), jacobian=jac,
                                budget=min(left, self.branch_share * budget))
            if sch.ok:
                return self._keep(sch), k
        return None, -1

    def stats(self) -> dict[str, int]:
        """Return how many apexes each path answered (answered_by_plan, _law, _online, _branch-k, _nlqr)."""
        counts = self.answers.copy()  # one C call under the GIL: the worker thread may be adding a path
        return {f"answered_by_{p}": n for p, n in sorted(counts.items())}

    def _without_law(self, state, budget: float) -> tuple[np.ndarray, str]:
        """Return (control, reason) where no deadbeat control exists: the NLQR's, else the reference gait's."""
        if self.nlqr is None:
            return self.db.u_star.copy(), "no deadbeat law for this apex: reference control"
        c = self.nlqr.solve(state, max(0.0, budget))
        return np.array(c.control()), "no deadbeat law for this apex: NLQR on the 3D surrogate" + (
            f" ({c.reason})" if c.reason else "")
