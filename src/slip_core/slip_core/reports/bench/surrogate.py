"""Section surrogate: each surrogate's prediction time per point (batch of 64) and per single call."""

from __future__ import annotations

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


def run(*, options: BenchOptions) -> dict:
    """Return the section's results (the options do not concern it)."""
    return bench_surrogate()
