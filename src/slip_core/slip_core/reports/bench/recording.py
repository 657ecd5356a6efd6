"""Section recording: the recorder's effect on end-to-end latency, from alternating lockstep runs."""

from __future__ import annotations

import numpy as np

from ...artifacts.files import default_models_dir
from .options import BenchOptions


def _recording_ab(models: str, tmp: str, steps: int = 500, pairs: int = 3) -> dict:
    """Return latency percentiles (ms) with the recorder on and off, from alternating lockstep runs
    (no idle gaps, so the comparison is not drowned by the machine's wake-up tail)."""
    import json
    import os

    from ...io.launcher import run_demo

    lat: dict[bool, list[float]] = {True: [], False: []}
    for i in range(pairs):
        for rec in (True, False):
            run_dir = os.path.join(tmp, f"ab_{i}_{int(rec)}")
            run_demo({"run_id": f"bench-ab-{i}-{int(rec)}", "controller": "nlqr-p2", "model": "2d", "steps": steps,
                      "initial_vx": 2.5, "initial_z": 1.075, "models_dir": models, "record": rec, "lockstep": True,
                      "bags_dir": os.path.join(tmp, "bags"), "run_dir": run_dir, "timeout": 600.0,
                      "sim_params": {"perturb_every": 5, "perturb_std_vx": 0.05, "perturb_std_z": 0.005}},
                     progress=True)
            with open(os.path.join(run_dir, "sim_summary.json"), encoding="utf-8") as fh:
                lat[rec].extend(json.load(fh)["latency_ms_last"][-steps:])
    out = {}
    for rec in (True, False):
        v = np.array(lat[rec])
        out["record" if rec else "no-record"] = {f"p{q}": float(np.percentile(v, q)) for q in (50, 90, 99)} | {
            "n": int(v.size)}
    out["delta_ms"] = {q: out["record"][q] - out["no-record"][q] for q in ("p50", "p90", "p99")}
    return out


def bench_recording() -> dict:
    """Return the recorder's effect on end-to-end latency (ms), from alternating lockstep runs."""
    import tempfile

    models = default_models_dir()
    return _recording_ab(models, tempfile.mkdtemp(prefix="slip-bench-rec-"))


def run(*, options: BenchOptions) -> dict:
    """Return the section's results (the options do not concern it)."""
    return bench_recording()
