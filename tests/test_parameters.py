"""Parameters that mean what they say: validated at start-up and on every change (all or nothing), applied at a
step boundary."""

import json
import subprocess
import sys

import pytest
from ros_tools import start_stack, wait_progress

from conftest import HELPERS
from slip_core.io.bags import read_bag
from slip_core.runtime.parameters import CONTROLLER_PARAMETERS, SIM_PARAMETERS, ParameterChanges
from slip_core.runtime.sim_loop import LoopConfig, SimLoop
from slip_core.runtime.simulation import SimConfig, Simulator
from slip_core.runtime.switching import ControllerSwitch


# ---------------------------------------------------------------------------------------- without ROS
def test_a_set_with_one_bad_value_applies_nothing():
    ch = ParameterChanges(SIM_PARAMETERS)
    why = ch.propose_all([("real_time_factor", 2.0), ("fallback", "nominal"), ("min_budget", -1.0)])
    assert why == "min_budget=-1.0: expected a value in [0, 1]"
    assert not ch.pending() and ch.take() == {}  # the two good values before it were not queued either
    assert ch.propose_all([("real_time_factor", 2.0), ("fallback", "nominal")]) == ""
    assert ch.take() == {"real_time_factor": 2.0, "fallback": "nominal"}


def test_a_start_up_only_parameter_takes_its_own_value_back_and_refuses_another():
    running = {"model": "2d", "steps": 20}
    ch = ParameterChanges(SIM_PARAMETERS, current=running.__getitem__)
    assert ch.propose_all([("model", "2d"), ("steps", 20)]) == "" and not ch.pending()  # a dump loaded back
    assert ch.propose("model", "3d") == "model is read-only while the node runs (set it at start-up)"


@pytest.mark.parametrize("table,node,overrides,why", [
    (CONTROLLER_PARAMETERS, "slip_controller", {"model": "foo"}, "model='foo': expected one of 2d, 3d"),
    (CONTROLLER_PARAMETERS, "slip_controller", {"controller": "deadbeat", "model": "3d"}, ""),
    (CONTROLLER_PARAMETERS, "slip_controller", {"controller": "nlqr-p2-3d"},
     "controller='nlqr-p2-3d': expected one of dlqr, nlqr-p2"),
    (SIM_PARAMETERS, "slip_sim", {"real_time_factor": -1.0}, "real_time_factor=-1.0: expected a value in [0.01, 100]"),
    (SIM_PARAMETERS, "slip_sim", {"steps": "abc"}, "steps='abc': expected an integer"),
    (SIM_PARAMETERS, "slip_sim", {"steps": 5, "real_time_factor": 2}, ""),
])
def test_start_up_values_are_checked_against_the_table(table, node, overrides, why):
    from slip_core.runtime.parameters import StartupRefused, startup_values

    if not why:
        values = startup_values(table, overrides, node)
        assert all(values[k] == v for k, v in overrides.items())
        assert all(type(values[p.name]) is type(p.default) for p in table)  # 2 is read as 2.0 for a number
        return
    with pytest.raises(StartupRefused) as e:
        startup_values(table, overrides, node)
    assert str(e.value).startswith(why) and "\n" not in str(e.value)


def test_changes_are_refused_with_a_reason_or_held_for_the_step_boundary():
    ch = ParameterChanges(CONTROLLER_PARAMETERS, extra={"controller": lambda v: "" if v != "nlqr-p2-3d" else "3d"})
    assert ch.propose("controller", "bogus").startswith("controller='bogus': expected one of dlqr,")
    assert ch.propose("controller", "nlqr-p2-3d") == "3d"  # the node's model-specific check
    assert ch.propose("models_dir", "/tmp") == "models_dir is read-only while the node runs (set it at start-up)"
    assert ch.propose("transport_margin", 2.0) == "transport_margin=2.0: expected a value in [0, 0.5]"
    assert ch.propose("use_sim_time", False) == ""  # not the table's: rclpy's own rules apply, nothing queued
    assert not ch.pending()
    assert ch.propose("transport_margin", 0.01) == "" and ch.pending()
    assert ch.take() == {"transport_margin": 0.01} and not ch.pending() and ch.take() == {}


def test_the_simulator_applies_run_time_changes_between_steps():
    loop = SimLoop(Simulator(SimConfig()), LoopConfig())
    sim = ParameterChanges(SIM_PARAMETERS)
    assert sim.propose("on_fall", "explode") == "on_fall='explode': expected one of stop, reset"
    assert sim.propose("model", "3d").endswith("read-only while the node runs (set it at start-up)")
    for k, v in {"real_time_factor": 2.0, "fallback": "nominal", "perturb_std_vx": 0.3}.items():
        assert sim.propose(k, v) == ""
    loop.reconfigure(sim.take())
    assert loop.cfg.real_time_factor == 2.0 and loop.sim.cfg.fallback == "nominal"
    assert loop.sim.cfg.perturb_std[1] == 0.3
    p = loop.publish_apex(0.0)
    assert p.deadline == pytest.approx(p.apex.budget / 2.0)  # the new real-time factor sets this step's deadline
    assert loop.on_deadline(p.deadline).outcome.controller == "fallback:nominal"


def test_a_switch_is_built_off_the_hot_path_and_taken_once_at_a_boundary():
    import threading

    from slip_core.control.lqr import OneStepLQR
    from slip_core.control.regulator import paper_regulator
    from slip_core.physics.params import PAPER_2D

    gate = threading.Event()

    def build(name):
        if name == "broken":
            raise ValueError("no such model")
        gate.wait(10)
        return OneStepLQR(paper_regulator(PAPER_2D))

    sw = ControllerSwitch(build)
    sw.request("dlqr")
    assert sw.take() is None and sw.requested == "dlqr"  # still building: the current controller answers
    gate.set()
    for _ in range(200):
        got = sw.take()
        if got is not None:
            break
        threading.Event().wait(0.01)
    assert got.name == "dlqr" and got.controller is not None and got.error == ""
    assert sw.take() is None and sw.requested is None  # exactly once
    sw.request("broken", background=False)
    bad = sw.take()
    assert bad.controller is None and "no such model" in bad.error


# ---------------------------------------------------------------------------------------- real processes
def _set(node, **values):
    r = subprocess.run([sys.executable, f"{HELPERS}/set_params.py", node] + [f"{k}={v}" for k, v in values.items()],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return [json.loads(line) for line in r.stdout.splitlines()]


@pytest.mark.ros
def test_switching_the_controller_three_times_in_a_real_time_run_misses_no_step(tmp_path):
    launch, p = start_stack(tmp_path, steps=60)
    try:
        wait_progress(p["progress"], 8)
        # refusals come with the reason and change nothing
        assert _set("/slip_controller", controller="bogus")[0]["reason"].startswith("controller='bogus': expected")
        assert "read-only" in _set("/slip_controller", models_dir="/tmp")[0]["reason"]
        assert "expected one of stop, reset" in _set("/slip_sim", on_fall="explode")[0]["reason"]
        switched = {}
        for at, name in ((10, "nlqr-exact"), (25, "nlqr-gp"), (40, "deadbeat")):
            switched[name] = wait_progress(p["progress"], at)
            assert _set("/slip_controller", controller=name) == [{"name": "controller", "successful": True,
                                                                  "reason": ""}]
        launch.procs[-1].popen.wait(300)  # the simulator
    finally:
        launch.stop()
    sim = json.load(open(p["sim"]))
    outs = sorted(read_bag(p["bag"]).messages["/slip/step_outcome"], key=lambda o: o.step)
    assert [o.step for o in outs] == list(range(60))
    used = [o.controller for o in outs]
    # every switch took effect a few steps after the request (build + warm-up off the hot path), in order
    order = [c for c in dict.fromkeys(used) if not c.startswith("fallback:")]
    assert order == ["nlqr-p2", "nlqr-exact", "nlqr-gp", "deadbeat"], order
    missed = {o.step for o in outs if o.deadline_missed}
    for name, at in switched.items():
        first = used.index(name)
        assert at <= first <= at + 8, (name, at, first)
        assert not missed & {first, first + 1}, (name, missed)  # the swap step and the next miss nothing
    # a client process joining the graph (each ros2 param set starts one) can delay an apex's delivery on
    # this 2-core VM, at most once in the run (seen: the apex before a swap, "no time left when the apex
    # arrived"); the swaps themselves miss nothing (above)
    assert sim["deadline_misses"] <= 1 and sim["falls"] == 0, sim
