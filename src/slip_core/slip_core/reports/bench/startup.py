"""Section startup: the controller node's time to ready and its import closure (optionally against another tree)."""

from __future__ import annotations

import time

import numpy as np

from ...artifacts.files import default_models_dir
from .options import BenchOptions
from .timing import summary

#: Controllers timed by the startup section: closed form, surrogate, exact map, law.
STARTUP_CONTROLLERS = ("dlqr", "nlqr-p2", "nlqr-nn", "nlqr-exact", "deadbeat")


#: Modules the controller node must not load for these controllers (the import-closure test checks them).
OFFLINE_MODULES = ("sklearn", "tqdm", "matplotlib", "scipy.stats", "slip_core.learning", "slip_core.reports",
                   "slip_core.training", "slip_core.datasets")


def _node_env(tree: str | None) -> dict:
    """Return the environment that runs the controller node from a source tree (None: the installed one)."""
    import os

    env = dict(os.environ)
    if tree:
        src = [os.path.join(tree, "src", p) for p in ("slip_core", "slip_controller_node")]
        env["PYTHONPATH"] = os.pathsep.join(src + [env.get("PYTHONPATH", "")])
    return env


def _time_to_ready(name: str, models: str, env: dict, timeout: float = 60.0) -> float:
    """Return s from spawning the controller node to its 'ready' log line (RuntimeError if it never comes)."""
    import select
    import subprocess
    import sys

    from ...io.launcher import ros_args

    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, "-m", "slip_controller_node.node",
                          *ros_args({"controller": name, "models_dir": models})],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)
    try:
        while time.perf_counter() - t0 < timeout:
            ready, _, _ = select.select([p.stdout], [], [], 0.5)
            if ready:
                line = p.stdout.readline()
                if "slip_controller ready" in line:
                    return time.perf_counter() - t0
                if not line and p.poll() is not None:
                    break
        raise RuntimeError(f"controller {name} did not become ready (exit {p.poll()})")
    finally:
        p.kill()
        p.wait()


def _import_closure(name: str, models: str, env: dict) -> dict:
    """Return the controller node's module count once the controller is built, and the offline modules among them."""
    import json
    import subprocess
    import sys

    code = ("import json, sys\n"
            "from slip_controller_node import node\n"
            "from slip_core.control.factory import make_controller\n"
            "from slip_core.physics.params import PAPER_2D\n"
            f"make_controller({name!r}, {models!r}, PAPER_2D)\n"
            f"off = {OFFLINE_MODULES!r}\n"
            "bad = sorted({o for o in off for m in sys.modules if m == o or m.startswith(o + '.')})\n"
            "print(json.dumps({'modules': len(sys.modules), 'offline_modules_loaded': bad}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    if r.returncode:
        raise RuntimeError(f"import closure of {name}: {r.stderr.strip().splitlines()[-1:]}")
    return json.loads(r.stdout)


def bench_startup(runs: int = 5, baseline: str | None = None) -> dict:
    """Return the controller node's time from process start to 'ready' (median of runs) and its import closure.

    With ``--startup-baseline TREE`` (a checkout of another commit) the baseline tree is timed in
    the same invocation, runs alternating, and the ratio after/before is given per controller.
    """
    models = default_models_dir()
    trees = {"after": None} | ({"before": baseline} if baseline else {})
    out: dict = {"runs": runs}
    for name in STARTUP_CONTROLLERS:
        times: dict[str, list[float]] = {k: [] for k in trees}
        for _ in range(runs):
            for k, tree in trees.items():  # A B A B: a drifting machine affects both alike
                times[k].append(_time_to_ready(name, models, _node_env(tree)))
        row: dict = {}
        for k, tree in trees.items():
            row[f"{k}_ready_s"] = summary(np.array(times[k]), 1.0, "s")
            row[f"{k}_imports"] = _import_closure(name, models, _node_env(tree))
        if baseline:
            ratios = np.array(times["after"]) / np.array(times["before"])
            row["ratio_after_over_before_median"] = float(np.median(ratios))
        out[name] = row
    return out


def run(*, options: BenchOptions) -> dict:
    """Return the section's results for the options' runs and baseline tree."""
    return bench_startup(options.startup_runs, options.startup_baseline)
