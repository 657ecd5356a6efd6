"""Newton's method with continuation (Carver, Cowan, Guckenheimer, sec. II E).

Walk from a solved reference (x_ref, u_ref) along the segment to the target x; after a failed
Newton solve halve the increment, after a fast one (converged within 3 updates) grow it by 30 %.
Each Newton step is the least-squares (minimum-norm) solution, so square and under-determined
systems are both handled.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .budget import StepCost

#: Residual 2-norm at which a Newton solve has converged.
NEWTON_TOL = 1e-10


def newton_continuation(
    residual_jac: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray | None, np.ndarray | None]],
    x_ref: np.ndarray,
    u_ref: np.ndarray,
    x_target: np.ndarray,
    tol: float = NEWTON_TOL,
    max_iter: int = 8,
    min_increment: float = 1e-3,
    budget: float = math.inf,
    cost: StepCost | None = None,
) -> tuple[np.ndarray | None, int, int, float, str]:
    """Return (u, newton iterations, continuation steps, residual, reason) solving r(x_target, u) = 0.

    ``residual_jac(x, u)`` returns (r, dr/du) or (None, None) where the map fails.  Continuation
    runs along x_ref -> x_target; the Newton step is the least-squares (minimum-norm) solution.
    No ``residual_jac`` call starts that would likely end past ``budget`` (s): as long as the longest
    recent one in ``cost`` (the caller's, kept across solves; else this solve's own) took.
    """
    cost = cost if cost is not None else StepCost()
    t0 = cost.clock()
    lam, inc = 0.0, 1.0
    u = np.asarray(u_ref, dtype=float).copy()
    iters = steps = 0
    res = math.nan
    while lam < 1.0:
        target = min(1.0, lam + inc)
        x = x_ref + target * (x_target - x_ref)
        v = u.copy()
        ok = False
        used = 0
        for _ in range(max_iter):
            if not cost.fits(t0, budget):
                return None, iters, steps, res, "budget exhausted"
            r, jac = cost.run(residual_jac, x, v)
            iters += 1
            used += 1
            if r is None:
                break
            res = float(np.linalg.norm(r))
            if res < tol:
                ok = True
                break
            dv = np.linalg.lstsq(jac, -r, rcond=None)[0]
            v = v + dv
        steps += 1
        if ok:
            lam, u = target, v
            if used <= 4:  # converged within 3 Newton updates: grow the increment
                inc *= 1.3
        else:
            inc *= 0.5
            if inc < min_increment:
                return None, iters, steps, res, f"continuation stalled at {lam:.3f} of the way"
    return u, iters, steps, res, ""
