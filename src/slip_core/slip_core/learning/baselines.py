"""Baselines for the benches: the paper's controllers written the textbook way, on scikit-learn."""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize_scalar
from sklearn.linear_model import LinearRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import PolynomialFeatures, StandardScaler

from ..control.regulator import paper_regulator
from ..physics.params import PAPER_2D, SlipParams
from .datasets import paper_dataset
from .training import split


def sklearn_p2_nlqr(params: SlipParams = PAPER_2D):
    """Return solve(state) -> theta (rad): a grid + Brent P2 NLQR on scikit-learn's pipeline predict.

    The textbook way to write the paper's P2 controller, kept as the bench's baseline for ours.
    """
    ds = paper_dataset(params, progress=False)
    ok = ds.success
    x = np.hstack([ds.states[ok], ds.controls[ok]])
    y = ds.next_states[ok]
    tr, _ = split(len(x), 0)
    pipe = make_pipeline(StandardScaler(), PolynomialFeatures(2), LinearRegression()).fit(x[tr], y[tr])
    reg = paper_regulator(params)
    lo, hi = reg.bounds[0]

    def solve(state):
        grid = np.linspace(lo, hi, 12)
        xs = np.column_stack([np.tile(state, (grid.size, 1)), grid])
        j = reg.cost(pipe.predict(xs), grid[:, None])
        k = int(np.argmin(j))
        a, b = grid[max(0, k - 1)], grid[min(grid.size - 1, k + 1)]
        f = lambda th: float(reg.cost(pipe.predict(np.array([[state[0], state[1], th]])), np.array([[th]]))[0])  # noqa: E731
        return minimize_scalar(f, bounds=(a, b), method="bounded", options={"xatol": 1e-6}).x

    return solve
