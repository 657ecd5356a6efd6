"""Section deadbeat3d: the 3D law read, the run-time controller and the full Newton continuation."""

from __future__ import annotations

import time

import numpy as np

from ...artifacts.files import default_models_dir
from .options import BenchOptions
from .timing import summary, timings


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
    return out


def run(*, options: BenchOptions) -> dict:
    """Return the section's results (the options do not concern it)."""
    return bench_deadbeat3d()
