"""Parameters that mean what they say: validated at start-up and on every change (all or nothing), applied at a
step boundary."""

import json
import math
import subprocess
import sys

import pytest
from ros_tools import start_stack, wait_progress

from conftest import HELPERS
from slip_core.io.bags import read_bag
from slip_core.runtime.parameters import CONTROLLER_PARAMETERS, SIM_PARAMETERS, startup_values
from slip_core.runtime.settings import ControllerSettings, LiveSettings, SimSettings
from slip_core.runtime.sim_loop import LoopConfig, SimLoop
from slip_core.runtime.simulation import ModelDefaults, SimConfig
from slip_core.runtime.solve_runner import Tuning
from slip_core.runtime.switching import ControllerSwitch


# ---------------------------------------------------------------------------------------- without ROS
def _sim_live(**values):
    return LiveSettings(SimSettings.from_values(values))


def test_a_set_with_one_bad_value_applies_nothing():
    live = _sim_live()
    why = live.propose_all([("real_time_factor", 2.0), ("fallback", "nominal"), ("min_budget", -1.0)])
    assert why == "min_budget=-1.0: expected a value in [0, 1]"
    assert not live.pending() and live.swap() == {}  # the two good values before it were not queued either
    assert live.propose_all([("real_time_factor", 2.0), ("fallback", "nominal")]) == ""
    assert live.current.real_time_factor == 1.0  # nothing changes before the step boundary
    assert live.swap() == {"real_time_factor": 2.0, "fallback": "nominal"}
    assert live.current.real_time_factor == 2.0 and live.current.fallback == "nominal"


def test_a_start_up_only_parameter_takes_its_own_value_back_and_refuses_another():
    live = _sim_live(model="2d", steps=20)
    assert live.propose_all([("model", "2d"), ("steps", 20)]) == "" and not live.pending()  # a dump loaded back
    assert live.propose("model", "3d") == "model is read-only while the node runs (set it at start-up)"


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
    live = LiveSettings(ControllerSettings.from_values({"controller": "nlqr-p2", "model": "2d"}))
    assert live.propose("controller", "bogus").startswith("controller='bogus': expected one of dlqr,")
    # the whole proposed snapshot is checked: a 3D controller does not fit the running 2D model
    assert live.propose("controller", "nlqr-p2-3d") == ("controller='nlqr-p2-3d': expected one of "
                                                        "dlqr, nlqr-p2, nlqr-gp, nlqr-nn, nlqr-exact, deadbeat, "
                                                        "nlqr-p2-kd, nlqr-gp-kd, nlqr-nn-kd, dlqr-dare, "
                                                        "nlqr-exact-kd (model 2d)")
    assert live.propose("models_dir", "/tmp") == "models_dir is read-only while the node runs (set it at start-up)"
    assert live.propose("transport_margin", 2.0) == "transport_margin=2.0: expected a value in [0, 0.5]"
    assert live.propose("use_sim_time", False) == ""  # not the table's: rclpy's own rules apply, nothing queued
    assert not live.pending()
    assert live.propose("transport_margin", 0.01) == "" and live.pending()
    assert live.swap() == {"transport_margin": 0.01} and not live.pending() and live.swap() == {}
    assert Tuning.from_settings(live.current).transport_margin == 0.01


def _other_value(p):
    """Return an admissible value of p that is not its default."""
    if p.choices:
        return next(c for c in p.choices if c != p.default)
    if isinstance(p.default, bool):
        return not p.default
    v = p.default + (1 if p.integer else 0.5 * (p.hi - p.default)) if p.default < p.hi else p.lo
    return type(p.default)(v)


@pytest.mark.parametrize("p", [p for p in SIM_PARAMETERS if p.dynamic], ids=lambda p: p.name)
def test_every_dynamic_simulator_parameter_reaches_the_loop_it_changes(p):
    # the loop reads the whole snapshot again: a parameter made dynamic in the table cannot be dropped
    base = SimSettings()
    changed = base.with_values({p.name: _other_value(p)})
    assert not p.check(changed.value(p.name))
    d = ModelDefaults.of("2d")
    assert (LoopConfig.from_settings(changed), SimConfig.from_settings(changed, d)) != \
        (LoopConfig.from_settings(base), SimConfig.from_settings(base, d))


@pytest.mark.parametrize("p", [p for p in CONTROLLER_PARAMETERS if p.dynamic and p.name != "controller"],
                         ids=lambda p: p.name)
def test_every_dynamic_controller_parameter_reaches_the_tuning_it_changes(p):
    # the controller itself is swapped by ControllerSwitch (below); every other dynamic entry is tuning
    base = ControllerSettings()
    changed = base.with_values({p.name: _other_value(p)})
    assert not p.check(changed.value(p.name))
    assert Tuning.from_settings(changed) != Tuning.from_settings(base)


def test_the_simulator_applies_run_time_changes_between_steps():
    live = _sim_live()
    loop = SimLoop.from_settings(live.current)
    assert live.propose("on_fall", "explode") == "on_fall='explode': expected one of stop, reset"
    assert live.propose("model", "3d").endswith("read-only while the node runs (set it at start-up)")
    assert live.propose_all([("real_time_factor", 2.0), ("fallback", "nominal"), ("perturb_std_vx", 0.3)]) == ""
    live.swap()
    loop.reconfigure(live.current)
    assert loop.cfg.real_time_factor == 2.0 and loop.sim.cfg.fallback == "nominal"
    assert loop.sim.cfg.perturb_std[1] == 0.3
    p = loop.publish_apex(0.0)
    assert p.deadline == pytest.approx(p.apex.budget / 2.0)  # the new real-time factor sets this step's deadline
    assert loop.on_deadline(p.deadline).outcome.controller == "fallback:nominal"


def test_the_gait_defaults_fill_in_what_the_settings_leave_to_the_model():
    two = SimConfig.from_settings(SimSettings())
    assert two.initial_state == (0.0, 2.5, 0.0, 0.0, 1.075) and two.earliest_angle == pytest.approx(math.radians(5))
    assert two.bounds.touchdown_angle[0] == two.earliest_angle
    three = SimConfig.from_settings(SimSettings(model="3d"))
    d = ModelDefaults.of("3d")
    assert three.initial_state[1] == d.apex_speed and three.initial_state[4] == d.apex_height
    assert three.nominal_control == d.nominal_control and three.earliest_angle == pytest.approx(math.radians(25))
    own = SimConfig.from_settings(SimSettings(initial_vx=3.0, initial_z=1.1, min_touchdown_angle=0.2))
    assert own.initial_state[1] == 3.0 and own.initial_state[4] == 1.1 and own.bounds.touchdown_angle[0] == 0.2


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
    # Half speed (every deadline doubled), as the namespaced-launches test: on a loaded 2-core VM nlqr-exact's
    # solves reached 35-57 ms in a CI run (2026-12-18), one answer overran its budget, and two param-set clients'
    # graph joins each delayed an apex (3 misses). This test is about the swaps, not about nlqr-exact's speed.
    launch, p = start_stack(tmp_path, steps=42, sim_params={"real_time_factor": 0.5})
    try:
        wait_progress(p["progress"], 8)
        # refusals come with the reason and change nothing
        assert _set("/slip_controller", controller="bogus")[0]["reason"].startswith("controller='bogus': expected")
        assert "read-only" in _set("/slip_controller", models_dir="/tmp")[0]["reason"]
        assert "expected one of stop, reset" in _set("/slip_sim", on_fall="explode")[0]["reason"]
        switched = {}
        for at, name in ((10, "nlqr-exact"), (21, "nlqr-gp"), (32, "deadbeat")):
            switched[name] = wait_progress(p["progress"], at)
            assert _set("/slip_controller", controller=name) == [{"name": "controller", "successful": True,
                                                                  "reason": ""}]
        launch.procs[-1].popen.wait(300)  # the simulator
    finally:
        launch.stop()
    sim = json.load(open(p["sim"]))
    outs = sorted(read_bag(p["bag"]).messages["/slip/step_outcome"], key=lambda o: o.step)
    assert [o.step for o in outs] == list(range(42))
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


def test_slip_demo_takes_a_number_for_a_text_parameter_as_ros2_run_does():
    """`--controller-param cpu_affinity=1` reads 1 as a number; the node (and so the check) takes its text."""
    ok = subprocess.run([sys.executable, "-m", "slip_core", "demo", "--check", "--controller-param", "cpu_affinity=1",
                         "--sim-param", "cpu_affinity=0", "--json"], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["controller_params"] == {"cpu_affinity": 1}
    bad = subprocess.run([sys.executable, "-m", "slip_core", "demo", "--check", "--controller-param",
                          "cpu_affinity=x9"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "cpu_affinity" in bad.stderr, bad.stderr


def test_a_start_up_value_takes_its_entrys_type_as_the_node_declares_it():
    """ROS reads `diagnostics_period:=60` as an integer and `cpu_affinity:=1` as a number: the node declares each
    with its entry's type (a real number, a text), so it starts, and a later `ros2 param set ... 2.5` is the same
    type (an integer declared as one would refuse it)."""
    v = startup_values(CONTROLLER_PARAMETERS, {"diagnostics_period": 60, "cpu_affinity": 1}, "slip_controller")
    assert type(v["diagnostics_period"]) is float and v["diagnostics_period"] == 60.0
    assert v["cpu_affinity"] == "1"
    assert type(startup_values(SIM_PARAMETERS, {"steps": 7}, "slip_sim")["steps"]) is int


@pytest.mark.parametrize("value, ok", [("1", True), ("any", True), ("auto", True), ("x1", False), ("-1", False)])
def test_main_thread_cpu_takes_auto_any_or_a_cpu_and_names_anything_else_in_one_line(value, ok):
    r = subprocess.run([sys.executable, "-m", "slip_core", "demo", "--check", "--sim-param",
                        f"main_thread_cpu={value}"], capture_output=True, text=True, timeout=120)
    if ok:
        assert r.returncode == 0, r.stderr
    else:
        assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
        assert f"main_thread_cpu {value!r}: expected 'auto', 'any' or a CPU number" in r.stderr, r.stderr
