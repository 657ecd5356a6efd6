"""The controller as a managed (lifecycle) node, and the simulator's ~/reset and ~/perturb services."""

import json
import subprocess
import sys

import pytest
from ros_tools import wait_progress

from conftest import HELPERS, MODELS
from slip_core.io.bags import read_bag
from slip_core.io.launcher import Launch, drive_lifecycle, find_executable, wait_for_file
from slip_core.runtime.topics import DEMO_TOPIC_REGEX

pytestmark = pytest.mark.ros


def _lifecycle(*args):
    return subprocess.run([find_executable("slip_bringup", "slip_lifecycle"), *args], capture_output=True, text=True,
                          timeout=180)


def _call(service_type, name, request_yaml):
    r = subprocess.run([sys.executable, f"{HELPERS}/call_service.py", service_type, name, request_yaml],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_a_controller_that_dies_before_its_services_ends_the_lifecycle_wait_with_its_own_reason(tmp_path):
    """A controller that exits at start-up (here a value its table refuses, which `slip demo --check` would have
    caught first) has no lifecycle services to answer: the launcher says so with its exit status and its one-line
    reason instead of asking a dead node until the timeout (issue 25: `slip demo` then failed after 90 s with
    only "timed out")."""
    launch = Launch(str(tmp_path / "run"), namespace="/dead_on_start")
    launch.start("controller", "slip_controller_node", "slip_controller",
                 {"controller": "nlqr-p2", "models_dir": MODELS, "autostart": False, "keep_warm": "often"})
    try:
        with pytest.raises(RuntimeError) as e:
            drive_lifecycle(launch, "controller", "/dead_on_start/slip_controller", ("configure", "activate"), 120)
    finally:
        launch.stop()
    msg = str(e.value)
    assert msg.startswith("controller did not become active: controller exited with status 1: "), msg
    assert "refusing to start" in msg and "keep_warm" in msg, msg


def test_configure_activate_deactivate_and_the_simulators_fallback_takes_over(tmp_path):
    run = tmp_path / "run"
    launch = Launch(str(run))
    bag, ready, progress = str(tmp_path / "bag"), str(run / "ready"), str(run / "progress")
    launch.start("recorder", "slip_bringup", "slip_recorder", {"bag_dir": bag, "ready_path": ready,
                                                               "topic_regex": DEMO_TOPIC_REGEX})
    launch.start("controller", "slip_controller_node", "slip_controller",
                 {"controller": "nlqr-p2", "models_dir": MODELS, "autostart": False,
                  "summary_path": str(run / "ctl.json")})
    try:
        r = _lifecycle("/slip_controller", "configure")
        assert r.returncode == 0 and r.stdout.strip() == "/slip_controller: inactive", r.stderr
        wait_for_file(ready, launch, 120.0)  # configured: its command publisher exists
        r = _lifecycle("/slip_controller", "activate")
        assert r.returncode == 0 and r.stdout.strip() == "/slip_controller: active"
        sim = launch.start("sim", "slip_sim_node", "slip_sim",
                           {"steps": 24, "progress_path": progress, "expected_subscribers": 2,
                            "wait_for_controller": 60.0, "summary_path": str(run / "sim.json")})
        off = wait_progress(progress, 6)
        assert _lifecycle("/slip_controller", "deactivate").returncode == 0
        # count from when the transition is done: slip_lifecycle's own start can take several steps on a busy
        # machine, and counting from the request then left a single inactive step (it failed once so)
        on = wait_progress(progress, wait_progress(progress, 0) + 3)
        assert _lifecycle("/slip_controller", "activate").returncode == 0
        back = wait_progress(progress, on + 1)
        sim.popen.wait(300)
    finally:
        launch.stop()
    outs = sorted(read_bag(bag).messages["/slip/step_outcome"], key=lambda o: o.step)
    assert [o.step for o in outs] == list(range(24))
    # the steps the simulator's fallback answered: one contiguous block, from after the deactivate request
    # (slip_lifecycle takes a process start, ~1 s) to the re-activation
    inactive = [o.step for o in outs if o.controller == "fallback:lqr"]
    assert len(inactive) >= 2 and inactive == list(range(inactive[0], inactive[-1] + 1)), inactive
    assert off <= inactive[0] and inactive[-1] <= back + 1
    assert all(o.deadline_missed for o in outs if o.step in inactive)
    assert all(o.controller == "nlqr-p2" for o in outs if o.step not in inactive)
    assert sum(not o.success for o in outs) == 0  # the simulator's LQR fallback kept it up meanwhile
    ctl = json.load(open(run / "ctl.json"))
    assert int(ctl["inactive_apexes"]) >= len(inactive)


def test_configure_fails_with_the_reason_on_a_models_directory_that_does_not_verify(tmp_path):
    launch = Launch(str(tmp_path / "run"))
    launch.start("controller", "slip_controller_node", "slip_controller",
                 {"controller": "nlqr-p2", "models_dir": str(tmp_path), "autostart": False})
    try:
        r = _lifecycle("/slip_controller", "configure")
        assert r.returncode == 1 and "transition configure failed" in r.stderr
        assert launch.procs[0].popen.poll() is None  # unconfigured, alive, ready to be configured again
    finally:
        launch.stop()
    assert "refusing to configure: no manifest.json in" in launch.tail("controller", 40)


def test_a_transition_request_that_is_never_answered_is_sent_again_and_the_node_gets_there(tmp_path):
    # a real node over DDS that holds its first change_state request unanswered, as a request lost at first
    # contact looks to the client: slip_lifecycle must ask its state, find it still unconfigured, and send again
    count = tmp_path / "requests"
    node = subprocess.Popen([sys.executable, f"{HELPERS}/deaf_lifecycle.py", "/deaf", str(count)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        r = _lifecycle("/deaf", "configure", "activate")
    finally:
        node.send_signal(2)
        node.wait(30)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith("/deaf: active"), r.stdout
    resent = [ln for ln in r.stderr.splitlines() if "sending it again" in ln]
    assert len(resent) == 1 and "configure not answered in 3 s and still unconfigured" in resent[0], r.stderr
    assert count.read_text() == "3"  # configure twice (the first held), activate once


def test_ctrl_c_while_slip_lifecycle_waits_for_a_node_exits_130_without_a_traceback():
    import signal
    import time

    exe = find_executable("slip_bringup", "slip_lifecycle")
    p = subprocess.Popen([exe, "/nobody", "configure", "--timeout", "120"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    time.sleep(8.0)  # well past its imports: it is waiting for /nobody's services
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130 and "Traceback" not in err, err


def test_reset_and_perturb_services(tmp_path):
    # the run has no step limit: a fixed-length run could end while a slow machine starts a service client
    # (it failed once so: "no service /slip_sim/reset" after the last step). It is stopped with SIGINT,
    # which writes the summary as a finished run does.
    run = tmp_path / "run"
    launch = Launch(str(run))
    progress = str(run / "progress")
    launch.start("controller", "slip_controller_node", "slip_controller", {"controller": "nlqr-p2",
                                                                          "models_dir": MODELS})
    sim = launch.start("sim", "slip_sim_node", "slip_sim", {"steps": 0, "progress_path": progress,
                                                            "real_time_factor": 3.0, "wait_for_controller": 60.0,
                                                            "summary_path": str(run / "sim.json")})
    try:
        wait_progress(progress, 5)
        bad = _call("slip_msgs/srv/Perturb", "/slip_sim/perturb", "{delta: [1.0, 2.0, 3.0]}")
        assert not bad["accepted"] and "perturbation must be 2" in bad["message"]
        ok = _call("slip_msgs/srv/Perturb", "/slip_sim/perturb", "{delta: [0.3, 0.0]}")
        assert ok["accepted"]
        wait_progress(progress, wait_progress(progress, 0) + 10)  # the perturbed steps have been taken
        reset = _call("std_srvs/srv/Trigger", "/slip_sim/reset", "{}")
        assert reset["success"] and "reset to" in reset["message"]
        after = wait_progress(progress, wait_progress(progress, 0) + 10)  # ten steps from the reset state
        assert sim.popen.poll() is None
    finally:
        launch.stop()
    s = json.load(open(run / "sim.json"))
    assert s["resets"] == 1 and s["falls"] == 0 and s["perturbations"] == 1 and s["steps"] >= after
