"""Section sweep: the sweep engine's throughput, its overhead and scaling, and the exact-NLQR basin's cost."""

from __future__ import annotations

import time

import numpy as np

from ...artifacts.files import default_models_dir
from ...physics.params import PAPER_2D
from .options import BenchOptions


def bench_sweep() -> dict:
    """Return the sweep engine's throughput: states/s with 1 and 2 workers, its overhead against a direct
    step_batch loop in one process, the time for 10^3..10^5 states, and the exact-NLQR basin's cost per state."""
    import os

    from ...learning.datasets import simulate
    from ...physics.maps import step_batch
    from ...sweeps.basin import Axis, BasinSpec, basin_chunk
    from ...sweeps.engine import Engine

    p = PAPER_2D
    rng = np.random.default_rng(0)
    n_max = 100_000
    states = np.column_stack([rng.uniform(0.5, 5.0, n_max), rng.uniform(0.95, 1.15, n_max)])
    thetas = rng.uniform(np.radians(5), np.radians(60), (n_max, 1))
    chunk = 4096  # simulate()'s default: one task per 4096 states
    out: dict = {"load_average_before": list(os.getloadavg()), "chunk": chunk}

    def direct(n: int) -> float:
        t0 = time.perf_counter()
        for a in range(0, n, chunk):
            step_batch(states[a:a + chunk], thetas[a:a + chunk], p, parallel=False)
        return time.perf_counter() - t0

    def on(engine: Engine, n: int) -> float:
        t0 = time.perf_counter()
        simulate(states[:n], thetas[:n], ("touchdown_angle",), p, "bench", progress=False, chunk=chunk,
                 engine=engine)
        return time.perf_counter() - t0

    direct(chunk)  # compile
    n = n_max
    t_direct = min(direct(n) for _ in range(3))
    rates = {}
    for w in (1, 2):
        with Engine(workers=w) as e:
            on(e, 2 * chunk * w)  # the workers import slip_core and load the kernels
            t = min(on(e, n) for _ in range(3))
            rates[w] = n / t
            out[f"states_per_s_{w}_worker{'s' if w > 1 else ''}"] = round(n / t)
            if w == 1:
                out["engine_overhead_vs_direct_pct"] = round(100.0 * (t - t_direct) / t_direct, 1)
            if w == 2:
                out["seconds_for_states"] = {str(k): round(min(on(e, k) for _ in range(3)), 3)
                                             for k in (1_000, 10_000, 100_000)}
                # the exact-NLQR basin: seconds per state (10 steps) on these workers
                spec = BasinSpec(("nlqr-exact",), Axis(0.5, 5.0, 16), Axis(0.95, 1.15, 8), steps=10, chunk=16)
                from ...artifacts.bundle import ModelBundle

                bundle = ModelBundle.from_dir(default_models_dir())
                e.run(basin_chunk, [("nlqr-exact", 0)], context=(bundle, spec), progress=False)  # warm
                t0 = time.perf_counter()
                e.run(basin_chunk, [("nlqr-exact", i) for i in range(8)], context=(bundle, spec), progress=False)
                per_state = (time.perf_counter() - t0) * 2 / spec.n_states  # core-seconds per state
                out["nlqr_exact_basin_core_s_per_state"] = round(per_state, 4)
                out["estimate_200x200_exact_basin_minutes"] = {str(c): round(40_000 * per_state / c / 60, 1)
                                                                for c in (1, 2, 8, 32, 128)}
    out["direct_step_batch_states_per_s"] = round(n / t_direct)
    out["scaling_2_over_1"] = round(rates[2] / rates[1], 3)
    s = out["seconds_for_states"]
    out["us_per_state_at"] = {k: round(1e6 * v / int(k), 2) for k, v in s.items()}
    ns, ts = np.array([int(k) for k in s], float), np.array(list(s.values()))
    slope, intercept = np.polyfit(ns, ts, 1)  # time = fixed cost + per-state cost x states
    out["linear_fit"] = {"fixed_s": round(float(intercept), 4), "us_per_state": round(1e6 * float(slope), 3),
                         "max_residual_pct": round(float(np.max(np.abs(ts - (intercept + slope * ns)) / ts)) * 100, 1)}
    out["targets"] = {"scaling_2_over_1": ">= 1.8", "engine_overhead_vs_direct_pct": "<= 10",
                      "seconds_for_states": "linear in the states"}
    return out


def run(*, options: BenchOptions) -> dict:
    """Return the section's results (the options do not concern it)."""
    return bench_sweep()
