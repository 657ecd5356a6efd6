"""Section soak: memory, CPU per step and bag bytes per step at the start and the end of a long recorded run."""

from __future__ import annotations

import math

from ...artifacts.files import default_models_dir
from .options import BenchOptions


def _dir_bytes(path: str) -> int:
    """Return the total size (bytes) of the files under path (0 if it does not exist)."""
    import os

    total = 0
    for d, _, files in os.walk(path):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(d, f))
            except OSError:
                pass
    return total


def bench_soak(steps: int = 10_000) -> dict:
    """Return per node RSS at start and end and CPU per step in the first and last thousand steps of a
    long lockstep run (recorded), and the bag's bytes per step: a long run must cost what a short one does."""
    import os
    import tempfile

    from ...io.launcher import process_usage, run_demo

    tmp = tempfile.mkdtemp(prefix="slip-bench-soak-")
    bags = os.path.join(tmp, "bags")
    samples: list[tuple[int, dict]] = []  # (steps done, {node: (rss MiB, cpu s)}, bag bytes)

    def monitor(n: int, launch) -> None:
        if n <= 0:
            return
        usage = {p.name: process_usage(p.popen.pid) for p in launch.procs if p.popen.poll() is None}
        samples.append((n, usage, _dir_bytes(bags)))

    opts = {"run_id": "bench-soak", "controller": "nlqr-p2", "model": "2d", "steps": steps, "initial_vx": 2.5,
            "initial_z": 1.075, "models_dir": default_models_dir(), "record": True, "lockstep": True,
            "bags_dir": bags, "run_dir": os.path.join(tmp, "run"), "timeout": 7200.0,
            "sim_params": {"perturb_every": 5, "perturb_std_vx": 0.05, "perturb_std_z": 0.005}}
    s = run_demo(opts, progress=True, monitor=monitor)

    def at(target: int) -> tuple[int, dict, int]:
        return min(samples, key=lambda x: abs(x[0] - target))

    k = max(1, steps // 10)
    windows = {"first": (at(k // 10), at(k // 10 + k)), "last": (at(steps - k - k // 10), at(steps - k // 10))}
    out: dict = {"steps": s["steps"], "deadline_misses": s["deadline_misses"], "falls": s["falls"],
                 "window_steps": k, "nodes": {}}
    for node in ("sim", "controller", "recorder"):
        row: dict = {}
        first_rss = next((u[node][0] for _, u, _ in samples if node in u), math.nan)
        last_rss = next((u[node][0] for _, u, _ in reversed(samples) if node in u), math.nan)
        row["rss_start_mib"], row["rss_end_mib"] = round(first_rss, 1), round(last_rss, 1)
        for w, (a, b) in windows.items():
            if node in a[1] and node in b[1] and b[0] > a[0]:
                row[f"cpu_ms_per_step_{w}"] = round(1e3 * (b[1][node][1] - a[1][node][1]) / (b[0] - a[0]), 4)
        out["nodes"][node] = row
    for w, (a, b) in windows.items():
        if b[0] > a[0]:
            out[f"bag_bytes_per_step_{w}"] = round((b[2] - a[2]) / (b[0] - a[0]), 1)
    out["samples"] = len(samples)
    return out


def run(*, options: BenchOptions) -> dict:
    """Return the section's results for the options' soak steps."""
    return bench_soak(options.soak_steps)
