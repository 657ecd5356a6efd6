"""Section recording: the recorder's effect on end-to-end latency, from alternating lockstep runs, and the cost of
its periodic flush (metadata.yaml with libyaml against the pure-Python emitter, in this process)."""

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


def flush_ab(models: str, tmp: str, repeat: int = 20) -> dict:
    """Return the time (ms) of one metadata.yaml write of a bag carrying the models manifest, by the dumper the
    writer uses (libyaml where available) against PyYAML's pure-Python one, alternated in this process."""
    import os
    import time

    import yaml

    from ...io import bags
    from ...io.bags import BagWriter

    with open(os.path.join(models, "manifest.json"), encoding="utf-8") as fh:
        meta = {"slip_run": {"run_id": "bench-flush"}, "slip_models": {"manifest": fh.read()}}
    w = BagWriter(os.path.join(tmp, "flush-ab"), meta)
    w.add_topic("/slip/apex_state", "slip_msgs/msg/ApexState", definition="float64 vx\n")

    def pure_python() -> None:  # the writer before: both dumps by the pure-Python emitter, at every flush
        info = w.info() | {"custom_data": {k: yaml.safe_dump(v) for k, v in w.custom.items()}}
        with open(os.path.join(w.dir, "metadata.yaml.tmp"), "w", encoding="utf-8") as fh:
            yaml.safe_dump({"rosbag2_bagfile_information": info}, fh, default_flow_style=False)

    times: dict[str, list[float]] = {"writer": [], "pure_python": []}
    for _ in range(repeat):
        for name, fn in (("writer", w._write_metadata_yaml), ("pure_python", pure_python)):
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    w.close()
    out = {k: {f"p{q}": 1e3 * float(np.percentile(v, q)) for q in (50, 99)} for k, v in times.items()}
    out["dumper"] = bags.YAML_DUMPER.__name__
    out["pure_python_over_writer_p50"] = out["pure_python"]["p50"] / out["writer"]["p50"]
    return out


def bench_recording() -> dict:
    """Return the recorder's effect on end-to-end latency (ms), from alternating lockstep runs, and its flush's cost."""
    import tempfile

    models = default_models_dir()
    tmp = tempfile.mkdtemp(prefix="slip-bench-rec-")
    return {"metadata_flush_ms": flush_ab(models, tmp), **_recording_ab(models, tmp)}


def run(*, options: BenchOptions) -> dict:
    """Return the section's results (the options do not concern it)."""
    return bench_recording()
