"""One-step nonlinear quadratic regulator (Bhounsule et al., eq. 5) on a model of the step map.

The model is a surrogate (``surrogate_predictor``) or the exact map (``exact_predictor``).  The
solver evaluates a batch of candidate controls in one model call, then zooms: each stage re-grids
the neighbourhood of the best candidate (one cell either side) with the same number of points, so
the resolution shrinks geometrically while the time stays fixed and predictable; the previous
step's answer is added as a candidate (warm start).  A narrow feasible window of the exact map
(0.6 deg at (1.0, 0.95)) is found because the first grid is finer than it.  On the exact map the search
is local first (``LocalFirstSearch``): along a trajectory the answer moves little from apex to apex, so a
small grid around the warm start, checked against a coarse scan of the whole box, answers most apexes,
and the whole grid runs only where that check fails. On a smooth surrogate with four controls (the 3D
deadbeat's NLQR) one coarse grid is followed by projected Gauss-Newton steps on the cost's residuals
(``GaussNewtonSearch``): the best grid cell's local minimum, as good as the zoom stages' answer in fewer model
calls. On the NN surrogate's one control the zoom search's stages run in one compiled call on the network's own
weights (``NetworkSearch``): the same grids and answers, without a numpy call per stage.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
from numba import njit

from ..artifacts.surrogate import NetworkLayers
from ..numerics.budget import StepCost
from ..physics.maps import CONTROL_NAMES, RowThreads, step_batch
from ..physics.params import RegulatorWeights
from .command import Command, Controller, as_fallback
from .reference import ConstantControl
from .regulator import Regulator, valid_state


class SearchResult(NamedTuple):
    """What a search returns: the best control, its predicted state and cost, the stages run of those planned."""

    u: np.ndarray | None
    x: np.ndarray | None
    cost: float
    stages: int
    planned: int
    local: bool = False  # a LocalFirstSearch answered from its certified local stage


@dataclass(frozen=True)
class ZoomSearch:
    """Batched grid search with zoom refinement over a box of controls.

    ``points[k]`` candidates per control dimension at stage k (an int for every dimension, or a
    tuple with one count per dimension); after each stage the box shrinks to one cell either side
    of the best candidate.  The first grid sets robustness (it must be finer than the narrowest
    feasible window), the later ones only resolution.
    """

    points: tuple[int | tuple[int, ...], ...] = (128, 32, 32)

    def run(self, evaluate, reg: Regulator, t0: float, budget: float, warm: np.ndarray | None,
            bounds: np.ndarray | None = None) -> SearchResult:
        """Return the SearchResult minimising reg.cost over evaluate's predictions in the box (default reg.bounds)."""
        box = reg.bounds if bounds is None else bounds
        lo, hi = box[:, 0].copy(), box[:, 1].copy()
        if warm is not None and not (np.all(warm >= lo) and np.all(warm <= hi)):
            warm = None
        nu = lo.size
        best_u, best_x, best_j = None, None, math.inf
        done = 0
        for stage, pts in enumerate(self.points):
            n = np.broadcast_to(np.asarray(pts, dtype=int), (nu,))
            grid = _grid(lo, hi, n)
            if stage == 0 and warm is not None:
                grid = np.vstack([grid, warm[None, :]])
            x_next, j = _costs(evaluate, reg, grid)
            k = int(np.argmin(j))
            if j[k] < best_j:
                best_u, best_x, best_j = grid[k].copy(), x_next[k].copy(), float(j[k])
            done += 1
            if best_u is None or not math.isfinite(best_j):
                break  # nothing feasible: zooming cannot help
            elapsed = time.perf_counter() - t0
            if elapsed * (stage + 2) / (stage + 1) > budget:
                break  # one more stage would likely overrun the budget: keep the best so far
            cell = (hi - lo) / (n - 1)
            lo = np.maximum(box[:, 0], best_u - cell)
            hi = np.minimum(box[:, 1], best_u + cell)
        return SearchResult(best_u, best_x, best_j, done, len(self.points))

    def first_spacing(self, box: np.ndarray) -> np.ndarray:
        """Return the first stage's grid spacing per control over the box (the controls' units)."""
        n = np.broadcast_to(np.asarray(self.points[0], dtype=int), (box.shape[0],))
        return (box[:, 1] - box[:, 0]) / np.maximum(n - 1, 1)


def _grid(lo: np.ndarray, hi: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Return the candidates (rows) of a grid with n[i] points over [lo[i], hi[i]] per control (its units)."""
    if lo.size == 1:
        return np.linspace(lo[0], hi[0], n[0])[:, None]
    axes = [np.linspace(lo[i], hi[i], n[i]) for i in range(lo.size)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, lo.size)


def _costs(evaluate, reg: Regulator, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (predicted next states, NLQR cost; inf where the model says the step fails) of the candidates."""
    x_next, feasible = evaluate(grid)
    j = reg.cost(x_next, grid)
    j[~feasible] = math.inf
    return x_next, j


class _BudgetSpent(Exception):
    """Another evaluation would overrun the solve's budget."""


def _brent(evaluate, reg: Regulator, bracket: np.ndarray, xatol: float, start: SearchResult, t0: float,
           budget: float) -> tuple[SearchResult, bool]:
    """Return (the best of ``start`` and bounded Brent's minimum of the cost of one control over ``bracket``,
    to ``xatol`` in the control's units; False if the budget (s from t0) cut it short).

    Brent takes one candidate at a time where a zoom stage takes a grid: 6-8 evaluations to the zoom's
    resolution instead of its 3 x 16 (docs/bench: ``nlqr-exact_search_ab``). It stops before an evaluation
    that would likely overrun the budget (as long as the longest recent one took), keeping the best so far.
    """
    from scipy.optimize import minimize_scalar

    best, evaluation = [start], StepCost()

    def cost(u: float) -> float:
        if not evaluation.fits(t0, budget):
            raise _BudgetSpent
        grid = np.array([[u]])
        x_next, j = evaluation.run(_costs, evaluate, reg, grid)
        if j[0] < best[0].cost:
            best[0] = SearchResult(grid[0], x_next[0].copy(), float(j[0]), 0, 0)
        return float(min(j[0], BRENT_FAILED_COST))

    try:
        minimize_scalar(cost, bounds=(float(bracket[0]), float(bracket[1])), method="bounded",
                        options={"xatol": float(xatol), "maxiter": BRENT_MAX_EVALUATIONS})
    except _BudgetSpent:
        return best[0], False
    return best[0], True


#: Bounded Brent's stand-in for a failed step's cost (it needs a number; the answer keeps inf out).
BRENT_FAILED_COST = 1e6
#: At most this many evaluations in a Brent refinement (it takes 6-8; 30 at ~0.27 ms is 8 ms at worst).
BRENT_MAX_EVALUATIONS = 30


def parabola_vertex(u: np.ndarray, j: np.ndarray) -> float | None:
    """Return the minimiser (the control's units) of the parabola through three points (u ascending), or None
    where it is not convex or not finite."""
    (a, b, c), (ja, jb, jc) = (float(v) for v in u), (float(v) for v in j)
    p, q = (b - a) * (jb - jc), (b - c) * (jb - ja)
    curvature = ((jc - jb) / (c - b) - (jb - ja) / (b - a)) / (c - a)
    if not (math.isfinite(curvature) and curvature > 0.0):
        return None
    return b - 0.5 * ((b - a) * p - (b - c) * q) / (p - q)


#: The first parabolic stencil's half-width, as a fraction of the grid spacing its vertex came from: the grid's
#: vertex is within ~7 final resolutions (1/60 of a cell) of the minimiser on the exact map (session 22), so a
#: stencil 1/32 of a cell wide brackets it.
PARABOLA_FIRST_WIDTH = 1.0 / 32.0
#: Safety factor on a stencil's predicted vertex error (the last vertex move scaled by the spacing ratio squared).
PARABOLA_SAFETY = 4.0
#: At most this many stencils in a parabolic refinement (it takes 2 on the exact map; then Brent takes over).
PARABOLA_MAX_STENCILS = 6


def _parabolic(evaluate, reg: Regulator, around: np.ndarray, j_around: np.ndarray, bracket: np.ndarray,
               xatol: float, start: SearchResult, t0: float, budget: float) -> tuple[SearchResult, str]:
    """Return (the best of ``start`` and the minimum bracketed to ``xatol`` by parabolic stencils, how it ended:
    "done", "budget" or "no bracket", where Brent must take over) for one control, from the grid's best point
    and its neighbours ``around`` (ascending) with costs ``j_around``, inside ``bracket`` (the controls' units).

    Each stencil is one model call of three rows (v - d, v, v + d) about the last vertex v. Its middle costing
    least brackets the minimiser within d (for a cost unimodal there); that is the answer once d <= xatol.
    Otherwise the next vertex comes from the stencil, and the next d from how far the last vertex moved, scaled
    by the ratio of the spacings squared (a parabola's vertex error shrinks as its spacing squared). A stencil
    whose middle is not least walks to its lower side at twice the width; one that would leave ``bracket`` or
    meets an infeasible row ends it ("no bracket"). On the exact map two stencils (six rows, two calls) reach
    the resolution that Brent reaches in 6-8 one-row calls.
    """
    best, evaluation = start, StepCost()
    v = parabola_vertex(around, j_around)
    if v is None:
        return best, "no bracket"
    spacing = float(around[2] - around[1])
    d = spacing * PARABOLA_FIRST_WIDTH
    for _ in range(PARABOLA_MAX_STENCILS):
        stencil = np.array([v - d, v, v + d])
        if stencil[0] < bracket[0] or stencil[2] > bracket[1]:
            return best, "no bracket"
        if not evaluation.fits(t0, budget):
            return best, "budget"
        x_next, j = evaluation.run(_costs, evaluate, reg, stencil[:, None])
        m = int(np.argmin(j))
        if j[m] < best.cost:
            best = SearchResult(stencil[m:m + 1].copy(), x_next[m].copy(), float(j[m]), 0, 0)
        if not np.all(np.isfinite(j)):
            return best, "no bracket"
        if m != 1:
            v, d = float(stencil[m]), 2.0 * d
            continue
        if d <= xatol:
            return best, "done"
        vn = parabola_vertex(stencil, j)
        if vn is None:
            return best, "no bracket"
        d_next = max(xatol, PARABOLA_SAFETY * abs(vn - v) * (d / spacing) ** 2)
        v, spacing, d = vn, d, min(d, d_next)
    return best, "no bracket"


#: How a LocalFirstSearch refines a certified answer on one control.
REFINEMENTS = ("parabola", "brent", "zoom")


@dataclass(frozen=True)
class LocalFirstSearch:
    """A warm-started local stage first; the global zoom search only where the local answer is not certified.

    The local stage grids ``cells`` of the global first stage's cells either side of the warm start, at
    that spacing (so it is as fine as the global grid there), then zooms with the global's later stages.
    Its answer is *certified* when (1) it lies inside the local box, not on an edge the admissible box
    continues beyond, and (2) no point of a coarse scan of the whole box (``scan`` points per control)
    outside the local box costs less (a scan point inside it is one more local candidate: it says
    nothing of another minimum).  Otherwise the global search runs, warm-started from the better.  The
    certificate is a test, not a proof: a better minimum narrower than the scan's spacing and outside the
    local box is missed (docs/reproduction.md measures how often the answer differs from the global one).
    """

    global_search: ZoomSearch
    cells: int = 8
    scan: int | tuple[int, ...] = 16
    #: One control: refine the certified answer by parabolic stencils, Brent where they find no bracket
    #: ("parabola"), by bounded Brent alone ("brent"), or by the global search's zoom stages ("zoom").
    refine: Literal["parabola", "brent", "zoom"] = "parabola"

    def __post_init__(self) -> None:
        if self.refine not in REFINEMENTS:
            raise ValueError(f"refine={self.refine!r}: expected one of {', '.join(REFINEMENTS)}")

    def resolution(self, cell: np.ndarray) -> np.ndarray:
        """Return the spacing the global search's later stages reach from a first-stage cell (controls' units)."""
        out = np.asarray(cell, dtype=float).copy()
        for pts in self.global_search.points[1:]:
            out = out * 2.0 / (np.broadcast_to(np.asarray(pts, dtype=int), out.shape) - 1)
        return out

    @property
    def points(self) -> tuple[int | tuple[int, ...], ...]:
        """Return the global search's stages (what a budget-cut message counts)."""
        return self.global_search.points

    def run(self, evaluate, reg: Regulator, t0: float, budget: float, warm: np.ndarray | None,
            bounds: np.ndarray | None = None) -> SearchResult:
        """Return the certified local SearchResult (``local`` True), else the global search's."""
        box = reg.bounds if bounds is None else bounds
        if warm is None or not (np.all(warm >= box[:, 0]) and np.all(warm <= box[:, 1])):
            return self.global_search.run(evaluate, reg, t0, budget, warm, box)
        h = self.global_search.first_spacing(box)
        lo = np.maximum(box[:, 0], warm - self.cells * h)
        hi = np.minimum(box[:, 1], warm + self.cells * h)
        local_box = np.column_stack([lo, hi])
        n_local = np.maximum(2, np.round((hi - lo) / np.where(h > 0, h, 1.0)).astype(int) + 1)
        local = _grid(lo, hi, n_local)
        scan = _grid(box[:, 0], box[:, 1], np.broadcast_to(np.asarray(self.scan, dtype=int), (lo.size,)))
        grid = np.vstack([local, scan])
        x_next, j = _costs(evaluate, reg, grid)  # one batch: fewer calls, rows over threads
        # the scan's points inside the local box are local candidates; only those outside it compete
        near = np.concatenate([np.ones(len(local), bool), np.all((scan >= lo) & (scan <= hi), axis=1)])
        k, c = int(np.argmin(np.where(near, j, math.inf))), int(np.argmin(np.where(near, math.inf, j)))
        if not math.isfinite(j[k]):
            return self.global_search.run(evaluate, reg, t0, budget, warm, box)
        first = SearchResult(grid[k].copy(), x_next[k].copy(), float(j[k]), 1, 1)
        if j[c] < first.cost or not self._inside(first.u, local_box, box, h):
            better = grid[c].copy() if j[c] < first.cost else first.u
            return self.global_search.run(evaluate, reg, t0, budget, better, box)
        # certified: refine within one cell either side, as finely as the global search's later stages would
        cell = (hi - lo) / (np.asarray(n_local) - 1)
        zoom_box = np.column_stack([np.maximum(box[:, 0], first.u - cell), np.minimum(box[:, 1], first.u + cell)])
        if self.refine != "zoom" and lo.size == 1:  # two stages: the local grid, then parabolas or Brent
            fine, done = self._refine_1d(evaluate, reg, local, j, k, zoom_box[0], self.resolution(cell)[0], first,
                                         t0, budget)
            return SearchResult(fine.u, fine.x, fine.cost, 2 if done else 1, 2, True)
        rest = ZoomSearch(points=self.global_search.points[1:])
        fine = rest.run(evaluate, reg, t0, budget, first.u, zoom_box) if rest.points else first
        best = fine if fine.cost <= first.cost else first
        return SearchResult(best.u, best.x, best.cost, 1 + fine.stages if rest.points else 1, len(self.points), True)

    def _refine_1d(self, evaluate, reg: Regulator, local: np.ndarray, j: np.ndarray, k: int, bracket: np.ndarray,
                   xatol: float, first: SearchResult, t0: float, budget: float) -> tuple[SearchResult, bool]:
        """Return (the certified answer refined to ``xatol`` in bracket, False if the budget cut it short): parabolic
        stencils from the local grid's best row k and its neighbours, Brent where they find no bracket."""
        if self.refine == "parabola" and 0 < k < len(local) - 1:
            fine, how = _parabolic(evaluate, reg, local[k - 1:k + 2, 0], j[k - 1:k + 2], bracket, xatol, first,
                                   t0, budget)
            if how != "no bracket":
                return fine, how == "done"
            first = fine
        return _brent(evaluate, reg, bracket, xatol, first, t0, budget)

    @staticmethod
    def _inside(u: np.ndarray, local_box: np.ndarray, box: np.ndarray, h: np.ndarray) -> bool:
        """Return True if u is not an edge point of the local box where the admissible box goes on past it."""
        open_lo = local_box[:, 0] > box[:, 0]
        open_hi = local_box[:, 1] < box[:, 1]
        clear_lo = ~open_lo | (u > local_box[:, 0] + 0.5 * h)
        clear_hi = ~open_hi | (u < local_box[:, 1] - 0.5 * h)
        return bool(np.all(clear_lo) and np.all(clear_hi))


@dataclass(frozen=True)
class GaussNewtonSearch:
    """A coarse grid first, then projected Gauss-Newton on the cost's weighted residuals from its best candidate.

    The NLQR cost is a weighted sum of squares (:meth:`Regulator.residuals`), so where the model is smooth (a
    surrogate) Gauss-Newton converges to the local minimum the grid's best cell lies in, where zoom stages only
    approach it by the grid's resolution. Each iteration costs two model calls of a few rows: forward differences
    in ``fd_step`` of each control's span (well above the float32 activations' 1e-6), then the step and three
    halvings of it, of which the cheapest is kept. Controls at a bound that the gradient pushes outward are held
    there. It stops after ``iterations``, when no step lowers the cost, or when a step moves less than ``tol``
    (of the span). Why not ``scipy.optimize.least_squares``: to convergence there the same problem took 8 ms (20
    evaluations of one row, 0.4 ms each with its Python overhead) against 1.5 ms here with 4 steps (session 15).
    """

    first: ZoomSearch = ZoomSearch(points=(5,))
    iterations: int = 3
    fd_step: float = 1e-3
    tol: float = 1e-7

    @property
    def points(self) -> tuple[int | tuple[int, ...], ...]:
        """Return the first grid's stages (what a budget-cut message counts)."""
        return self.first.points

    def run(self, evaluate, reg: Regulator, t0: float, budget: float, warm: np.ndarray | None,
            bounds: np.ndarray | None = None) -> SearchResult:
        """Return the first grid's SearchResult refined by Gauss-Newton while the budget (s from t0) allows."""
        box = reg.bounds if bounds is None else bounds
        best = self.first.run(evaluate, reg, t0, budget, warm, box)
        if best.u is None or not math.isfinite(best.cost):
            return best
        lo, span = box[:, 0], np.maximum(box[:, 1] - box[:, 0], 1e-300)  # a degenerate control stays put
        w = (best.u - lo) / span  # the controls in units of their span: the box is [0, 1]^n
        iteration = StepCost()
        for _ in range(self.iterations):
            if not iteration.fits(t0, budget):
                break
            step = iteration.run(self._step, evaluate, reg, lo, span, w, best)
            if step is None:
                break  # no step lowers the cost: a local minimum, to the model's resolution
            w_next, best = step
            moved, w = float(np.max(np.abs(w_next - w))), w_next
            if moved < self.tol:
                break
        return best

    def _step(self, evaluate, reg: Regulator, lo: np.ndarray, span: np.ndarray, w: np.ndarray,
              best: SearchResult) -> tuple[np.ndarray, SearchResult] | None:
        """Return (w, SearchResult) after one projected Gauss-Newton step from w, or None where none lowers the cost."""
        h = np.where(w + self.fd_step <= 1.0, self.fd_step, -self.fd_step)  # forward, inward at the upper bound
        pts = lo + np.vstack([w, w + np.diag(h)]) * span
        x, ok = evaluate(pts)
        if not np.all(ok):
            return None
        r = reg.residuals(x, pts)
        jac = ((r[1:] - r[0]) / h[:, None]).T  # d residuals / d w
        grad = jac.T @ r[0]
        free = ~(((w <= 0.0) & (grad > 0)) | ((w >= 1.0) & (grad < 0)))  # held: at a bound, pushed outward
        if not free.any():
            return None
        step = np.zeros_like(w)
        step[free] = np.linalg.lstsq(jac[:, free], -r[0], rcond=None)[0]
        cand = np.clip(w[None, :] + GN_STEP_LENGTHS[:, None] * step[None, :], 0.0, 1.0)
        u = lo + cand * span
        x_next, j = _costs(evaluate, reg, u)
        k = int(np.argmin(j))
        if not j[k] < best.cost:
            return None
        return cand[k], SearchResult(u[k].copy(), x_next[k].copy(), float(j[k]), best.stages, best.planned)


#: The Gauss-Newton step and its halvings, tried in one model call.
GN_STEP_LENGTHS = np.array([1.0, 0.5, 0.25, 0.125])


def _dot(a: list[float], b: list[float]) -> float:
    """Return the dot product of two short lists of floats."""
    return sum(x * y for x, y in zip(a, b))


def real_cubic_roots(a: float, b: float, c: float, d: float) -> list[float]:
    """Return the real roots of a t^3 + b t^2 + c t + d (a quadratic or a line where the leading terms vanish;
    none for a constant), each polished by two Newton steps on the polynomial."""
    big = max(abs(a), abs(b), abs(c), abs(d))
    if big == 0.0:
        return []
    tiny = 1e-14 * big
    if abs(a) > tiny:
        bb, cc, dd = b / a, c / a, d / a
        p, q = cc - bb * bb / 3.0, 2.0 * bb**3 / 27.0 - bb * cc / 3.0 + dd  # t = y - bb / 3: y^3 + p y + q
        disc = 0.25 * q * q + p**3 / 27.0
        if disc > 0.0:
            s = math.sqrt(disc)
            ys = [math.copysign(abs(-0.5 * q + s) ** (1 / 3), -0.5 * q + s)
                  + math.copysign(abs(-0.5 * q - s) ** (1 / 3), -0.5 * q - s)]
        elif p == 0.0:
            ys = [0.0]
        else:
            m = 2.0 * math.sqrt(-p / 3.0)
            phi = math.acos(max(-1.0, min(1.0, 3.0 * q / (p * m))))
            ys = [m * math.cos((phi - 2.0 * math.pi * k) / 3.0) for k in range(3)]
        roots = [y - bb / 3.0 for y in ys]
    elif abs(b) > tiny:
        disc = c * c - 4.0 * b * d
        if disc < 0.0:
            return []
        s = math.sqrt(disc)
        roots = [(-c - s) / (2.0 * b), (-c + s) / (2.0 * b)]
    elif abs(c) > tiny:
        roots = [-d / c]
    else:
        return []
    out = []
    for t in roots:
        for _ in range(2):
            f, df = ((a * t + b) * t + c) * t + d, (3.0 * a * t + 2.0 * b) * t + c
            if df == 0.0:
                break
            t -= f / df
        out.append(t)
    return out


@dataclass(frozen=True)
class QuarticSearch:
    """The exact minimum for a model quadratic in its one control (the p2 surrogate); ``otherwise`` where it is not.

    With each predicted next state quadratic in the control, each weighted residual of the cost is too
    (:meth:`Regulator.residuals`), so the cost is a quartic: its minimum over the box lies at a bound or at a real
    root of its cubic derivative. One model call of four rows (the box's ends and middle, which fix each
    residual's quadratic, and a check point that must agree with it to ``check_rtol``), then one call on those
    candidates, whose model costs pick the answer: 9 rows at most, against the zoom grid's 192. A model that fails
    the check (not quadratic in the control, or a failed row) gets the ``otherwise`` search instead.
    """

    otherwise: ZoomSearch
    check_at: float = 0.4  # the check point, in units of the box's half-width from its middle
    check_rtol: float = 1e-9  # of the residuals' largest magnitude (an exact quadratic agrees to ~1e-15)

    @property
    def points(self) -> tuple[int | tuple[int, ...], ...]:
        """Return the fallback search's stages (what a budget-cut message counts)."""
        return self.otherwise.points

    def run(self, evaluate, reg: Regulator, t0: float, budget: float, warm: np.ndarray | None,
            bounds: np.ndarray | None = None) -> SearchResult:
        """Return the SearchResult at the cost's exact minimum over the box (default reg.bounds), or the
        ``otherwise`` search's where the model is not quadratic in the control."""
        box = reg.bounds if bounds is None else bounds
        exact = self._exact(evaluate, reg, box) if box.shape[0] == 1 else None
        return exact if exact is not None else self.otherwise.run(evaluate, reg, t0, budget, warm, box)

    def _exact(self, evaluate, reg: Regulator, box: np.ndarray) -> SearchResult | None:
        """Return the SearchResult at the quartic's minimum over the one-control box, None where the model fails
        the check (or a row fails)."""
        lo, hi = float(box[0, 0]), float(box[0, 1])
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        probe = np.array([[lo], [mid], [hi], [mid + half * self.check_at]])
        x, ok = evaluate(probe)
        if half <= 0.0 or not ok.all():
            return None
        r = reg.residuals(x, probe)
        if not np.isfinite(r).all():
            return None
        # each residual is c0 + c1 t + c2 t^2 in t = (u - mid) / half: fixed by t = -1, 0, 1, checked at check_at
        # (plain floats from here on: a handful of numbers, where numpy's per-call cost would be most of the solve)
        rm, r0, rp, rc = (row.tolist() for row in r)
        c0, c1 = r0, [0.5 * (b - a) for a, b in zip(rm, rp)]
        c2 = [0.5 * (b + a) - m for a, b, m in zip(rm, rp, r0)]
        tc = self.check_at
        scale = max(max(abs(v) for v in row) for row in (rm, r0, rp, rc)) or 1.0
        if max(abs(a + b * tc + c * tc * tc - d) for a, b, c, d in zip(c0, c1, c2, rc)) > self.check_rtol * scale:
            return None
        # dJ/dt / 2 = sum_i residual_i residual_i': a cubic in t, whose real roots inside (-1, 1) are the candidates
        cubic = (2.0 * _dot(c2, c2), 3.0 * _dot(c1, c2), _dot(c1, c1) + 2.0 * _dot(c0, c2), _dot(c0, c1))
        inside = [v for v in real_cubic_roots(*cubic) if -1.0 < v < 1.0]
        grid = np.array([[lo], [hi]] + [[min(hi, max(lo, mid + half * v))] for v in inside])
        x_next, j = _costs(evaluate, reg, grid)
        k = int(np.argmin(j))
        return SearchResult(grid[k].copy(), x_next[k].copy(), float(j[k]), 1, 1) if math.isfinite(j[k]) else None


class AtState:
    """A model's predictions at one apex state: ``evaluate(controls (N, n_u)) -> (x_next, feasible)``, with the
    state kept (``state``) for a search that evaluates the model itself (:class:`NetworkSearch`)."""

    __slots__ = ("predict", "state")

    def __init__(self, predict, state: np.ndarray) -> None:
        self.predict, self.state = predict, state

    def __call__(self, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (the predicted next states (N, n_x), True where the step succeeds (N,)) of the candidates."""
        return self.predict(self.state, controls)


@njit(cache=True, nogil=True)
def _network_costs(base, w_u, u_mean, u_scale, w2, b2, y_mean, y_scale, x0, q, r, u0, u, x_out, j_out):
    """Fill x_out (N, n_out) with a one-hidden-layer tanh network's outputs for the candidate controls u (N,), and
    j_out (N,) with their NLQR costs (inf where an output is not finite), as ``Surrogate.predict_controls`` and
    ``Regulator.cost`` compute them: pre-activations summed in float64 (``base``: the state's part) and rounded to
    float32, tanh in float32, the outputs summed in float64."""
    n_out, h = w2.shape
    for i in range(u.shape[0]):
        zu = (u[i] - u_mean) / u_scale
        ok = True
        for o in range(n_out):
            acc = b2[o]
            for k in range(h):
                m = o * h + k
                acc += math.tanh(np.float32(base[m] + zu * w_u[m])) * w2[o, k]
            x_out[i, o] = acc * y_scale[o] + y_mean[o]
            ok = ok and math.isfinite(x_out[i, o])
        j = 0.0
        for o in range(n_out):
            d = x_out[i, o] - x0[o]
            j += d * d * q[o]
        du = u[i] - u0
        j += du * du * r
        j_out[i] = j if ok and math.isfinite(j) else math.inf


@njit(cache=True, nogil=True)
def _network_zoom(state, w1, b1, w2, b2, x_mean, x_scale, y_mean, y_scale, x0, q, r, u0, box_lo, box_hi,
                  points, warm):
    """Return (u, x_next, cost, stages) of ZoomSearch.run on one control of a tanh network: the same grids (``points``
    per stage, ``warm`` added to the first unless NaN), the same zoom to one cell either side of the best."""
    ns, n_out = state.shape[0], w2.shape[0]
    base = b1.copy()
    for k in range(ns):
        zk = (state[k] - x_mean[k]) / x_scale[k]
        for m in range(base.shape[0]):
            base[m] += zk * w1[k, m]
    w_u = w1[ns]
    lo, hi = box_lo, box_hi
    best_u, best_j, best_x = math.nan, math.inf, np.full(n_out, math.nan)
    stages = 0
    for s in range(points.shape[0]):
        n = points[s]
        rows = n + 1 if (s == 0 and not math.isnan(warm)) else n
        grid = np.empty(rows)
        step = (hi - lo) / (n - 1)
        for i in range(n):  # as numpy's linspace: i * step + lo, the last point hi exactly
            grid[i] = i * step + lo
        grid[n - 1] = hi
        if rows > n:
            grid[n] = warm
        x = np.empty((rows, n_out))
        j = np.empty(rows)
        _network_costs(base, w_u, x_mean[ns], x_scale[ns], w2, b2, y_mean, y_scale, x0, q, r, u0, grid, x, j)
        k = 0
        for i in range(1, rows):  # the first of equal minima, as numpy's argmin
            if j[i] < j[k]:
                k = i
        if j[k] < best_j:
            best_u, best_j = grid[k], j[k]
            best_x[:] = x[k]
        stages += 1
        if not math.isfinite(best_j):
            break  # nothing feasible: zooming cannot help
        lo, hi = max(box_lo, best_u - step), min(box_hi, best_u + step)  # one cell either side
    return best_u, best_x, best_j, stages


@dataclass(frozen=True)
class NetworkSearch:
    """The zoom search on one control of a one-hidden-layer tanh network (the NN surrogate), in one compiled call.

    The same grids, warm start and zoom as ``zoom``, so the same answer up to the activations' float32 rounding
    (numba's tanhf against numpy's SIMD tanh: within ``Surrogate.nn_error_bound`` of the outputs). What it saves
    is the ~40 numpy calls of three zoom stages, each of which costs microseconds hot and far more on caches the
    rest of the machine has cooled between two apexes. The call is not cut by the budget between stages, as the
    zoom search's stages are: all of them take about as long as one stage's numpy calls. Several controls, or a
    caller without the state (a plain ``evaluate``), get ``zoom`` itself.
    """

    zoom: ZoomSearch
    layers: NetworkLayers
    stages: np.ndarray = field(init=False, repr=False, compare=False)  # points per stage, as the kernel takes them

    def __post_init__(self) -> None:
        object.__setattr__(self, "stages", np.array([int(np.asarray(p).ravel()[0]) for p in self.zoom.points],
                                                    dtype=np.int64))

    @property
    def points(self) -> tuple[int | tuple[int, ...], ...]:
        """Return the zoom search's stages (what a budget-cut message counts)."""
        return self.zoom.points

    def run(self, evaluate, reg: Regulator, t0: float, budget: float, warm: np.ndarray | None,
            bounds: np.ndarray | None = None) -> SearchResult:
        """Return the zoom search's SearchResult over the box (default reg.bounds), computed in one compiled call."""
        box = reg.bounds if bounds is None else bounds
        state = getattr(evaluate, "state", None)
        if box.shape[0] != 1 or state is None:
            return self.zoom.run(evaluate, reg, t0, budget, warm, box)
        lo, hi = float(box[0, 0]), float(box[0, 1])
        w = float(warm[0]) if warm is not None and lo <= warm[0] <= hi else math.nan
        n = self.layers
        u, x, j, stages = _network_zoom(np.asarray(state, dtype=float), n.w1, n.b1, n.w2, n.b2, n.x_mean, n.x_scale,
                                        n.y_mean, n.y_scale, reg.x0, reg.state_weights, float(reg.control_weights[0]),
                                        float(reg.u0[0]), lo, hi, self.stages, w)
        if not math.isfinite(j):
            return SearchResult(None, None, math.inf, stages, len(self.points))
        return SearchResult(np.array([u]), x, float(j), stages, len(self.points))


class NLQR(Controller):
    """One-step NLQR on a model of the step map, with a declared fallback for states it cannot answer."""

    state_fields = ("_warm", "searches")

    def __init__(self, reg: Regulator, name: str, predict, domain_check,
                 search: ZoomSearch | LocalFirstSearch | GaussNewtonSearch | QuarticSearch, *,
                 fallback: Controller, state_size: int = 2, bounded: bool = True, model=None) -> None:
        self.reg, self.name, self.search = reg, name, search
        self.model = model  # the surrogate it solves on (None: the exact map)
        #: True when one solve costs a small time well inside any budget (a surrogate: one batched call per stage;
        #: the exact map on one control, budget-checked between its calls); False where the runtime must guard
        #: the tail with a worker and a watchdog (the exact map on two controls).
        self.bounded = bounded
        self.state_size = state_size
        self._predict = predict  # (state, controls (N, n_u)) -> (x_next (N, n_x), feasible (N,))
        self._in_domain = domain_check
        self.fallback = fallback
        self._warm: np.ndarray | None = None
        self.searches = {True: 0, False: 0}  # solves answered locally (True) and globally (False)

    def reset(self) -> None:
        """Forget the warm start (and the fallback's)."""
        self._warm = None
        self.fallback.reset()

    def solve(self, state, budget: float = math.inf) -> Command:
        """Return the NLQR command for the apex state, or the declared fallback's (with the reason)."""
        t0 = time.perf_counter()
        s = valid_state(state, self.state_size)
        if s is None:
            return as_fallback(self.fallback, state, self.name, "non-finite or invalid state", t0, budget)
        if not self._in_domain(s):
            return as_fallback(self.fallback, s, self.name, "state outside the model's training domain", t0, budget)
        box = self.reg.bounds_for(s[-1])
        if box is None:
            return as_fallback(self.fallback, s, self.name, "no touchdown angle reaches the ground from this apex",
                               t0, budget)
        found = self.search.run(AtState(self._predict, s), self.reg, t0, budget, self._warm, box)
        if found.u is None or not math.isfinite(found.cost):
            return as_fallback(self.fallback, s, self.name, "no feasible control found", t0, budget)
        self._warm = found.u
        self.searches[found.local] += 1
        cut = found.stages < found.planned
        reason = f"budget: best of {found.stages} of {found.planned} search stages" if cut else ""
        return self.reg.command(self.name, found.u, found.x, found.cost, t0, reason=reason)

    def stats(self) -> dict[str, int]:
        """Return how many solves a local-first search certified locally and how many went global (else none)."""
        if not isinstance(self.search, LocalFirstSearch):
            return {}
        return {"local_certified": self.searches[True], "global_searches": self.searches[False]}


def surrogate_predictor(model):
    """Return predict(state, controls) -> (x_next, feasible) for a 2D surrogate (feasible where finite)."""

    def predict(state, controls):
        x = model.predict_controls(state, controls)
        return x, np.all(np.isfinite(x), axis=1)

    return predict


def exact_predictor(reg: Regulator, threads: RowThreads | None = None):
    """Return predict(state, controls) -> (x_next, success) on the exact map (any controls).

    ``threads`` splits each batch over a :class:`~slip_core.physics.maps.RowThreads` (the same answers,
    sooner on several cores: docs/bench has the times); otherwise it runs serially.
    """
    params = reg.params

    def predict(state, controls):
        n = controls.shape[0]
        states = np.broadcast_to(state, (n, 2))
        res = step_batch(states, reg.full(controls), params, parallel=False, threads=threads)
        return res.apex_2d, res.codes == 0

    return predict


def surrogate_predictor_3d(model, lane: list[float]):
    """Return predict(apex (x, vx, y, vy, z), controls) -> ((vx, y - lane, vy, z) next, feasible) for a 3D surrogate."""

    def predict(state, controls):
        out = model.predict_controls(state[[1, 3, 4]], controls)  # (dx, vx, dy, vy, z)
        nxt = np.column_stack([out[:, 1], state[2] + out[:, 2] - lane[0], out[:, 3], out[:, 4]])
        return nxt, np.all(np.isfinite(nxt), axis=1)

    return predict


#: Surrogate NLQR: 128 candidates (0.43 deg apart), then 2 x 32: resolution ~0.002 deg.
SURROGATE_SEARCH = ZoomSearch(points=(128, 32, 32))
#: The p2 surrogate's NLQR on one control: the quartic cost's exact minimum (the zoom search if the check fails).
P2_SEARCH = QuarticSearch(SURROGATE_SEARCH)
#: Two controls (theta, k_d): 16 x 16, then 4 x (8 x 8): ~0.03 deg and ~7 N/m.
SURROGATE_SEARCH_2U = ZoomSearch(points=(16, 8, 8, 8, 8))
#: Exact NLQR's global search: 160 candidates first (0.35 deg apart, finer than the narrowest feasible
#: window, 0.6 deg at (1.0, 0.95)), then 3 x 16: resolution ~1e-3 deg.
EXACT_GLOBAL_SEARCH = ZoomSearch(points=(160, 16, 16, 16))
#: Exact NLQR: 17 candidates around the warm start at the global grid's spacing, certified against a
#: 16-point scan of the whole box, then 3 x 16; the global search where the certificate fails.
EXACT_SEARCH = LocalFirstSearch(EXACT_GLOBAL_SEARCH, cells=8, scan=16)
#: Exact NLQR on (theta, k_d): 160 angles (finer than the 0.6 deg window) x 9 stiffnesses, then 3 x (16 x 8).
#: Global only: local-first converged one condition fewer in slip eval (20.0 against 21.1 %) and saved 16 %.
EXACT_SEARCH_2U = ZoomSearch(points=((160, 9), (16, 8), (16, 8), (16, 8)))
#: 3D NLQR weights on (vx, y, vy, z): the paper's 1 and 100 per unit of speed and of length.
Q_3D = (1.0, 100.0, 1.0, 100.0)
#: Four controls: 8^4 candidates, then 3 x 5^4.
SURROGATE_SEARCH_4U = ZoomSearch(points=(8, 5, 5, 5))
#: Session 14's search of the 3D deadbeat's NLQR: 5^4 candidates, then 3 x 5^4. Over 150 pushes (vx 0.1 m/s,
#: vy 0.15 m/s, y 2 cm, z 5 mm) and 10 steps each it left the gait's cost, falls and final error as 8^4 did, in
#: 3.8 instead of 7.8 ms (docs/reproduction.md, session 14). Kept as the baseline of ``outside_the_box_ab``.
FALLBACK_ZOOM_4U = ZoomSearch(points=(5, 5, 5, 5))
#: The 3D deadbeat's NLQR, for the apexes no two-step law corrects: 5^4 candidates, then 3 Gauss-Newton steps.
#: Over 150 pushes (the ros bench's vx and z, vy 0.05 m/s) and 8 steps each: 1.28 against the zoom's 1.88 ms p50,
#: the same gait cost (p50 7.2e-4 against 7.4e-4, p90 4.8e-3 both) and no fall; 2 steps cost 1.08 ms and 12 %
#: more at p50, 4 steps 1.50 ms and 9 % less (docs/reproduction.md, session 15).
FALLBACK_SEARCH_4U = GaussNewtonSearch(ZoomSearch(points=(5,)), iterations=3)


class SprinterNLQR(NLQR):
    """One-step NLQR of the 3D sprinter on a 3D surrogate (controls theta, phi, k_c, k_d), regulating to a lane."""

    lane_changes = True

    def __init__(self, model, name: str, gait, search: ZoomSearch | GaussNewtonSearch = SURROGATE_SEARCH_4U) -> None:
        dom = model.domain
        bounds = np.array([dom[3], dom[4], dom[5], dom[6]])  # the controls' training box
        reg = Regulator(gait.params, np.array([gait.apex_speed, 0.0, 0.0, gait.apex_height]), CONTROL_NAMES,
                        np.array(gait.control()), bounds, RegulatorWeights(state=Q_3D, control=(0.1,)))
        self.lane = [0.0]  # lateral position (m) the step regulates y to
        super().__init__(reg, name, surrogate_predictor_3d(model, self.lane),
                         lambda s: model.in_domain(s[[1, 3, 4]], margin=0.05), search,
                         fallback=ConstantControl(gait.control(), reg.x0), state_size=5, model=model)

    def set_lane(self, y: float) -> None:
        """Regulate the lateral position to y (m) from the next step on."""
        self.lane[0] = float(y)
