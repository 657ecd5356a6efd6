"""Helpers for tests that run the real node processes (the same launcher `slip demo` uses)."""

import json
import os
import signal
import time

from conftest import MODELS, ROOT
from slip_core.io.launcher import Launch, read_json, run_demo, wait_for_file
from slip_core.runtime.progress_file import read_progress
from slip_core.runtime.topics import DEMO_TOPIC_REGEX


def demo(tmp_path, steps=10, controller="nlqr-p2", record=False, **kw):
    """Run simulator + controller (+ recorder) and return the demo summary."""
    opts = {"run_id": kw.pop("run_id", f"test-{controller}-{time.monotonic_ns()}"), "controller": controller,
            "model": kw.pop("model", "2d"), "steps": steps, "initial_vx": kw.pop("initial_vx", 2.5),
            "initial_z": kw.pop("initial_z", 1.075), "models_dir": MODELS, "record": record,
            "bags_dir": str(tmp_path / "bags"), "run_dir": str(tmp_path / "run"), **kw}
    return run_demo(opts, progress=False)


def wait_progress(path, n, timeout=120.0):
    """Wait until the simulator's progress file reaches n steps; return the count."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        k = read_progress(path)
        if k >= n:
            return k
        time.sleep(0.05)
    raise TimeoutError(f"progress {path} did not reach {n}")


def start_stack(tmp_path, steps, sim_params=None, ctl_params=None, record=True):
    """Start recorder, controller and simulator as separate processes; return (launch, paths)."""
    run = tmp_path / "run"
    launch = Launch(str(run))
    paths = {"bag": str(tmp_path / "bag"), "progress": str(run / "progress"), "sim": str(run / "sim.json")}
    ready = str(run / "recorder_ready")
    if record:
        launch.start("recorder", "slip_bringup", "slip_recorder", {"bag_dir": paths["bag"], "run_id": "t",
                                                                   "ready_path": ready,
                                                                   "topic_regex": DEMO_TOPIC_REGEX})
    launch.start("controller", "slip_controller_node", "slip_controller",
                 {"controller": "nlqr-p2", "models_dir": MODELS, **(ctl_params or {})})
    if record:
        wait_for_file(ready, launch, 120.0)
    launch.start("sim", "slip_sim_node", "slip_sim",
                 {"steps": steps, "run_id": "t", "summary_path": paths["sim"], "progress_path": paths["progress"],
                  "wait_for_controller": 60.0, "expected_subscribers": 2 if record else 1, **(sim_params or {})})
    return launch, paths


def kill_at(launch, progress, name, step):
    """SIGKILL the named process once the run reaches step; return the step count just after the kill."""
    wait_progress(progress, step)
    proc = next(x for x in launch.procs if x.name == name)
    os.killpg(proc.popen.pid, signal.SIGKILL)
    proc.popen.wait()
    return wait_progress(progress, step)


__all__ = ["kill_at", "demo", "wait_progress", "start_stack", "read_json", "json", "os", "ROOT"]
