"""Where the 3D two-step deadbeat law exists: a map over initial in-line and lateral perturbations."""

from __future__ import annotations

import numpy as np

from ..control.deadbeat3d import Deadbeat3D
from ..sweeps.engine import parallel_map


def _domain_row(args) -> np.ndarray:
    synergy, criteria, x_pert, ys = args
    db = Deadbeat3D()
    out = np.full(len(ys), np.nan)
    for j, y in enumerate(ys):
        x0 = db.x_star.copy()
        x0[0] += x_pert
        x0[2] += y
        s = db.solve(x0, synergy, criteria)
        if s.ok and s.apex_error[-1] <= 1e-6:
            out[j] = s.apex_error[0]  # distance from one-step correction
    return out


def domain_map(synergy: str, criteria: str, x_range, y_range, n: int, progress: bool = True,
               workers: int | None = None) -> dict:
    """Return {x, y (m), distance (n, n)}: NaN where no law exists, else the 2-norm after the first step."""
    xs = np.linspace(x_range[0], x_range[1], n)
    ys = np.linspace(y_range[0], y_range[1], n)
    jobs = [(synergy, criteria, float(x), ys) for x in xs]
    rows = parallel_map(_domain_row, jobs, desc=f"domain {synergy}", unit="row", progress=progress, workers=workers)
    return {"x": xs, "y": ys, "distance": np.stack(rows), "synergy": synergy}
