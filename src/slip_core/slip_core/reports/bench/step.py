"""Section step: one exact 2D step, the 1080-point dataset, scipy's solve_ivp as the baseline, and one engine hop."""

from __future__ import annotations

import numpy as np

from ...physics.params import PAPER_2D, PAPER_THETA0
from .options import BenchOptions
from .timing import summary, timings


def bench_step(repeat: int = 2000, baseline_repeat: int = 30) -> dict:
    """Return timings of one exact 2D step, the 1080-point dataset, the scipy baseline and one MuJoCo hop."""
    from ...learning.datasets import paper_grid
    from ...physics.maps import step, step_batch
    from ...physics.reference import reference_step

    p = PAPER_2D
    x = (2.04, 1.038)
    u = PAPER_THETA0
    ours = timings(lambda: step(x, u, p), repeat)
    s, c = paper_grid()
    step_batch(s, c, p)  # compile / warm
    grid = timings(lambda: step_batch(s, c, p), 20, warmup=1)
    ctrl = (u, 0.0, p.stiffness, p.stiffness)
    base = timings(lambda: reference_step((0.0, x[0], 0.0, 0.0, x[1]), ctrl, p, rtol=1e-12, atol=1e-12),
                   baseline_repeat, warmup=1)
    # accuracy at equal footing: both against a 1e-13 reference on a sample of the grid
    rng = np.random.default_rng(0)
    res = step_batch(s, c, p)
    ok = np.flatnonzero(res.codes == 0)
    errs_ours, errs_base = [], []
    for i in rng.choice(ok, size=min(20, ok.size), replace=False):
        st = (0.0, s[i, 0], 0.0, 0.0, s[i, 1])
        cc = (c[i, 0], 0.0, p.stiffness, p.stiffness)
        _, ref = reference_step(st, cc, p, rtol=1e-13, atol=1e-13)
        _, b12 = reference_step(st, cc, p, rtol=1e-12, atol=1e-12)
        scale = np.abs(ref[[1, 4]])
        errs_ours.append(np.max(np.abs(res.apex[i, [1, 4]] - ref[[1, 4]]) / scale))
        errs_base.append(np.max(np.abs(b12[[1, 4]] - ref[[1, 4]]) / scale))
    so, sb = summary(ours), summary(base)
    from ...physics.engine import MujocoHopper

    hopper = MujocoHopper(p)  # the default engine hopper (5 % foot, mu 0.8, 2 ms contact, dt 0.1 ms)
    s5 = (0.0, 2.5, 0.0, 0.0, 1.1)
    engine = timings(lambda: hopper.step(s5, (np.radians(25.0), 0.0, p.stiffness, p.stiffness)), 20, warmup=1)
    return {
        "engine_hop_2d": summary(engine, 1e3, "ms"),
        "step_2d": so,
        "dataset_1080": summary(grid, 1.0, "s"),
        "baseline_solve_ivp_dop853_rtol1e-12": sb,
        "speedup_p50": sb["p50"] / so["p50"],
        "max_rel_error_ours": float(max(errs_ours)),
        "max_rel_error_baseline": float(max(errs_base)),
        "targets": {"step_2d_p50_us": 100.0, "dataset_1080_s": 2.0, "speedup": 20.0},
    }


def run(*, options: BenchOptions) -> dict:
    """Return the section's results (the options do not concern it)."""
    return bench_step()
