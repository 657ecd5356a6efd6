"""Section surrogate: each surrogate's prediction time per point (batch of 64) and per single call."""

from __future__ import annotations

import time

import numpy as np

from ...artifacts.files import default_models_dir
from ...physics.params import PAPER_2D
from .options import BenchOptions
from .timing import summary, timings


def bench_surrogate(repeat: int = 2000) -> dict:
    """Return per-point prediction time (us) in a batch of 64 and single-point call time per model."""

    from ...artifacts.surrogate import load_model

    models = default_models_dir()
    out: dict = {}
    rng = np.random.default_rng(0)
    u = rng.uniform(0.1, 1.0, (64, 1))
    for name, target in (("p2", 5.0), ("gp", 50.0), ("nn", 50.0)):
        m = load_model(name, models, PAPER_2D)
        batch = timings(lambda m=m: m.predict_controls([2.5, 1.075], u), repeat)
        single = timings(lambda m=m: m.predict_controls([2.5, 1.075], u[:1]), repeat)
        out[f"{name}_per_point_batch64"] = summary(batch / 64)
        out[f"{name}_single_call"] = summary(single)
        out[f"{name}_target_per_point_us"] = target
    return out


def nn_activations_ab(repeat: int = 300) -> dict:
    """Return one 3D NLQR stage's prediction (nn-3d, 5^4 candidates; ms) with the float32 activations (the default)
    against float64 ones, alternated in one process, and the largest output difference against its bound."""
    from ...artifacts.surrogate import _nn_output, _standardise, load_model
    from ...physics.params import SPRINTER_3D

    m = load_model("nn-3d", default_models_dir(), SPRINTER_3D)
    a, (w1, b1) = m.arrays, m._nn_packed
    rng = np.random.default_rng(0)
    dom = m.domain
    u = rng.uniform(dom[3:, 0], dom[3:, 1], (5**4, 4))
    state = dom[:3].mean(axis=1)

    def float64_activations() -> np.ndarray:  # the same network with every intermediate in float64
        hidden = _standardise(state, u, a["x_mean"], a["x_scale"]) @ w1 + b1
        return _nn_output(np.tanh(hidden), a["w2"], a["b2"], a["y_mean"], a["y_scale"])

    def float32_activations() -> np.ndarray:
        return m.predict_controls(state, u)

    times: dict[str, list[float]] = {"float64_activations": [], "float32_activations": []}
    calls = {"float64_activations": float64_activations, "float32_activations": float32_activations}
    for fn in calls.values():
        fn()  # compiled and cached before any timing
    for _ in range(repeat):  # alternated, so both see the same machine
        for name, fn in calls.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    diff = np.abs(float32_activations() - float64_activations()).max(axis=0)
    t64, t32 = (np.array(times[k]) for k in calls)
    p50_64, p50_32 = float(np.median(t64)), float(np.median(t32))
    return {"float64_activations": summary(t64, 1e3, "ms"), "float32_activations": summary(t32, 1e3, "ms"),
            "float64_over_float32_p50": p50_64 / p50_32,
            "max_output_difference": diff.tolist(), "nn_error_bound": m.nn_error_bound().tolist()}


def run(*, options: BenchOptions) -> dict:
    """Return the section's results (the options do not concern it)."""
    return {**bench_surrogate(), "nn_activations_ab": nn_activations_ab()}
