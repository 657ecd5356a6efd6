"""The stack driven as a ROS 2 user drives it: `ros2 launch`, `ros2 lifecycle`, `ros2 param`, `ros2 service`,
`ros2 topic`, `ros2 interface`, `ros2 node` and `ros2 run`, all the real tools, against real processes.

The tools are not wheels; CI adds them (SLIP_ROS2_TOOLS=../shared/ros2-tools). Without them every test here
skips and names the missing tool.
"""

import json
import re
import subprocess
import time

import pytest
from ros2_cli import RunningLaunch, require_ros2_tools, retry, ros2, stop_daemon

from conftest import MODELS
from slip_core.io.bags import bag_info, read_bag
from slip_core.reports.freeze_probe import FreezeProbe, misses_against_freezes

pytestmark = [pytest.mark.ros, pytest.mark.slow]


@pytest.fixture(scope="module", autouse=True)
def tools():
    require_ros2_tools()
    yield
    stop_daemon()


def _gait_rate() -> float:
    """Return the apex rate (Hz) of the reference gait in real time: the rate the stack settles to."""
    from slip_core.control.regulator import paper_regulator
    from slip_core.physics.maps import step
    from slip_core.physics.params import PAPER_2D

    reg = paper_regulator(PAPER_2D)
    k = PAPER_2D.stiffness
    r = step([0.0, reg.x0[0], 0.0, 0.0, reg.x0[1]], (float(reg.u0[0]), 0.0, k, k), PAPER_2D)
    return 1.0 / r.t_apex


def _stamp(t) -> float:
    return t.sec + t.nanosec * 1e-9


def _node_info(node: str, daemon: bool = True) -> str:
    """Return `ros2 node info NODE` once the node's endpoints are discovered ('' before); ``daemon=False`` asks the
    graph directly (`--no-daemon`) instead of the ros2 daemon's cache."""
    r = ros2("node", "info", node, *(() if daemon else ("--no-daemon", "--spin-time", "2")))
    return r.stdout if r.returncode == 0 and "Publishers:" in r.stdout else ""


def _outcomes(bag):
    return sorted(read_bag(bag).messages.get("/slip/step_outcome", []), key=lambda o: o.step)


# -------------------------------------------------------------------------------- launch, twice
def test_a_launch_twice_in_a_row_exits_0_each_time_with_its_bag(tmp_path):
    for i in range(2):
        run = RunningLaunch(tmp_path, steps="20", bags_dir=str(tmp_path / "bags"), run_id=f"twice{i}",
                            markers="false", real_time_factor="2.0", models_dir=MODELS)
        try:
            rc = run.wait(180)
        finally:
            run.stop()
        out = run.output()
        assert rc == 0, out[-3000:]
        assert "[ERROR]" not in out, out[-3000:]
        bag = str(tmp_path / "bags" / f"twice{i}")
        assert [o.step for o in _outcomes(bag)] == list(range(20))
        r = subprocess.run(["slip", "bag", "info", bag, "--json"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["topics"]["/slip/step_outcome"]["count"] == 20


def test_a_controller_not_configured_in_time_ends_the_launch_with_exit_1_and_one_line(tmp_path):
    # 0.1 s is shorter than any controller takes to start (a Python process, rclpy, the model): the launch must
    # name the node and end the run, where launch_ros alone would wait for the answer forever
    run = RunningLaunch(tmp_path, steps="5", record="false", markers="false", configure_timeout="0.1",
                        models_dir=MODELS)
    try:
        rc = run.wait(120)
    finally:
        run.stop()
    out = run.output()
    said = [ln for ln in out.splitlines() if "was not made active within" in ln]
    assert rc == 1, out[-3000:]
    assert len(said) == 1 and "the controller /slip_controller was not made active within 0.1 s" in said[0], out[-3000:]
    assert "slip_sim" not in out, out[-3000:]  # the simulator never started


# -------------------------------------------------------------------------------- one live run
@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A launch that runs until Ctrl-C; the tests below talk to it in order, the last one interrupts it."""
    tmp = tmp_path_factory.mktemp("live")
    run = RunningLaunch(tmp, steps="0", bags_dir=str(tmp / "bags"), run_id="live", models_dir=MODELS)
    run.bag = str(tmp / "bags" / "live")
    run.tmp = tmp
    try:
        run.wait_for(r"\[slip_sim\]: slip_sim ready", 180)
        retry(lambda: ros2("topic", "echo", "--once", "/slip/step_outcome", timeout=60).returncode == 0, 120)
    except BaseException:
        run.stop()  # a launch that never came up must not outlive the tests (its nodes stay in the domain)
        raise
    yield run
    run.stop()


#: topic -> (its type, a field its echo shows). The type is given, as a user may: echo then subscribes at once,
#: without asking the ros2 daemon, whose graph has lagged a live publisher by a whole test on a busy machine.
ECHO = {"/slip/apex_state": ("slip_msgs/msg/ApexState", "time_to_touchdown:"),
        "/slip/touchdown_command": ("slip_msgs/msg/TouchdownCommand", "touchdown_angle:"),
        "/slip/step_outcome": ("slip_msgs/msg/StepOutcome", "deadline_missed:"),
        "/slip/markers": ("visualization_msgs/msg/MarkerArray", "markers:"),
        "/diagnostics": ("diagnostic_msgs/msg/DiagnosticArray", "status:")}


def test_every_topic_echoes_and_the_apex_comes_at_the_gaits_rate(live):
    for topic, (kind, field) in ECHO.items():
        r = ros2("topic", "echo", "--once", topic, kind, timeout=60)
        assert r.returncode == 0 and field in r.stdout, (topic, r.stdout[-500:], r.stderr[-500:])
    # /rosout carries a line only when a node logs one: a run-time change makes the simulator log it
    echo = subprocess.Popen(["nice", "-n", "19", "ros2", "topic", "echo", "--once", "/rosout", "rcl_interfaces/msg/Log"
                             ], text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        for i in range(20):  # the echo's subscription may match after a log line: say it again, with a new
            # value each time (setting the value a parameter already has changes nothing, and logs nothing)
            ros2("param", "set", "/slip_sim", "perturb_std_vx", f"{0.1 + 0.001 * (i + 1):.3f}")
            try:
                out = echo.communicate(timeout=5)[0]
                break
            except subprocess.TimeoutExpired:
                continue
        else:
            raise AssertionError("ros2 topic echo --once /rosout saw no log line")
    finally:
        if echo.poll() is None:
            echo.kill()
    assert "msg: " in out and "name: slip_" in out, out[-800:]
    hz = subprocess.Popen(["nice", "-n", "19", "ros2", "topic", "hz", "/slip/apex_state", "--window", "5"],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, stdin=subprocess.DEVNULL)
    time.sleep(7.0)
    hz.send_signal(2)
    out = hz.communicate(timeout=30)[0]
    rates = [float(x) for x in re.findall(r"average rate: ([0-9.]+)", out)]
    assert rates, out
    assert rates[-1] == pytest.approx(_gait_rate(), rel=0.1)  # the settled gait: 1.5 Hz at real time


def test_interfaces_and_nodes_show_what_the_stack_declares(live):
    for t, fields in {"slip_msgs/msg/ApexState": ("deadline", "time_to_touchdown", "apex_time"),
                      "slip_msgs/msg/TouchdownCommand": ("touchdown_angle", "stiffness_decompression", "fallback"),
                      "slip_msgs/msg/StepOutcome": ("deadline_missed", "command_latency", "next_vx"),
                      "slip_msgs/srv/Perturb": ("delta", "accepted", "message")}.items():
        r = ros2("interface", "show", t)
        assert r.returncode == 0 and all(f in r.stdout for f in fields), (t, r.stdout, r.stderr)
    expect = {"/slip_sim": ("/slip/apex_state: slip_msgs/msg/ApexState", "/slip/touchdown_command",
                            "/slip_sim/reset: std_srvs/srv/Trigger", "/slip_sim/perturb: slip_msgs/srv/Perturb"),
              "/slip_controller": ("/slip/touchdown_command: slip_msgs/msg/TouchdownCommand", "/slip/apex_state",
                                   "/slip_controller/change_state: lifecycle_msgs/srv/ChangeState"),
              "/slip_recorder": ("Subscribers:", "/slip/step_outcome")}
    for node, lines in expect.items():
        # the daemon's graph fills in endpoint by endpoint (CI once saw the controller's publishers before its
        # subscribers): wait for every expected line, not for the first answer. CI also saw the daemon's cache keep
        # a partial view of the controller for a whole minute, so after 20 s the graph is also asked directly
        start, tries = time.monotonic(), 0
        info = _node_info(node)
        while not all(x in info for x in lines) and time.monotonic() < start + 60:
            time.sleep(0.5)
            tries += 1
            info = _node_info(node, daemon=time.monotonic() < start + 20 or tries % 2 == 0)
        assert all(x in info for x in lines), (node, info)


def test_services_reset_and_perturb_answer_and_refuse_a_malformed_request(live):
    r = ros2("service", "call", "/slip_sim/reset", "std_srvs/srv/Trigger")
    assert r.returncode == 0 and "success=True" in r.stdout, r.stdout
    r = ros2("service", "call", "/slip_sim/perturb", "slip_msgs/srv/Perturb", "{delta: [0.3, 0.0]}")
    assert r.returncode == 0 and "accepted=True" in r.stdout, r.stdout
    r = ros2("service", "call", "/slip_sim/perturb", "slip_msgs/srv/Perturb", "{delta: [1.0]}")
    assert "accepted=False" in r.stdout and "perturbation must be 2 (dvx, dz) or 5" in r.stdout, r.stdout


def test_param_set_refuses_with_the_reason_and_switches_at_an_apex(live):
    refusals = {("/slip_controller", "controller", "bogus"): "controller='bogus': expected one of dlqr, nlqr-p2",
                ("/slip_controller", "models_dir", "/tmp"): "models_dir is read-only while the node runs",
                ("/slip_sim", "real_time_factor", "-1.0"): "real_time_factor",
                ("/slip_sim", "steps", "1.5"): "Wrong parameter type"}
    for (node, name, value), why in refusals.items():
        r = ros2("param", "set", node, name, value)
        assert "Setting parameter failed" in r.stdout + r.stderr and why in r.stdout + r.stderr, (name, r.stdout)
    assert "Double value is: 1.0" in ros2("param", "get", "/slip_sim", "real_time_factor").stdout
    for name in ("nlqr-exact", "nlqr-p2"):
        r = ros2("param", "set", "/slip_controller", "controller", name)
        assert "Set parameter successful" in r.stdout, r.stdout + r.stderr
        retry(lambda n=name: f"controller: {n}\n" in ros2("topic", "echo", "--once", "/slip/touchdown_command",
                                                          ECHO["/slip/touchdown_command"][0], timeout=60).stdout, 60)


def test_an_atomic_set_with_one_bad_value_applies_nothing(live):
    req = ("{parameters: [{name: real_time_factor, value: {type: 3, double_value: 1.5}}, "
           "{name: fallback, value: {type: 4, string_value: explode}}]}")
    r = ros2("service", "call", "/slip_sim/set_parameters_atomically", "rcl_interfaces/srv/SetParametersAtomically",
             req)
    assert "successful=False" in r.stdout and "fallback='explode': expected one of" in r.stdout, r.stdout
    assert "Double value is: 1.0" in ros2("param", "get", "/slip_sim", "real_time_factor").stdout


def test_param_load_applies_each_good_value_and_refuses_the_bad_one_with_its_reason(live):
    # `ros2 param load` sets parameter by parameter (SetParameters, not SetParametersAtomically): ROS's rule
    f = live.tmp / "one_bad.yaml"
    f.write_text("/**:\n  ros__parameters:\n    perturb_std_vx: 0.15\n    fallback: explode\n")
    r = ros2("param", "load", "/slip_sim", str(f))
    assert "Set parameter perturb_std_vx successful" in r.stdout, r.stdout + r.stderr
    assert "Set parameter fallback failed: fallback='explode': expected one of" in r.stderr, r.stderr
    assert "String value is: lqr" in ros2("param", "get", "/slip_sim", "fallback").stdout
    assert "Double value is: 0.15" in ros2("param", "get", "/slip_sim", "perturb_std_vx").stdout


@pytest.mark.parametrize("node", ["/slip_sim", "/slip_controller"])
def test_param_dump_then_load_round_trips(live, node):
    first = ros2("param", "dump", node, check=True).stdout
    # ros2cli 0.36.1's load parses the file a second time without the node's name, so a file keyed by the
    # node's name sets every value but then fails; the wildcard key is what it loads cleanly
    f = live.tmp / f"dump{node.replace('/', '_')}.yaml"
    f.write_text(re.sub(r"^/\S+:$", "/**:", first, count=1, flags=re.M))
    r = ros2("param", "load", node, str(f))
    failed = re.findall(r"Set parameter (\S+) failed", r.stdout + r.stderr)
    # the one refusal is rclpy's own read-only start_type_description_service, as for every rclpy node
    assert r.returncode == 0 and failed == ["start_type_description_service"], r.stdout + r.stderr
    assert len(re.findall(r"Set parameter \S+ successful", r.stdout)) >= 20
    assert ros2("param", "dump", node, check=True).stdout == first


def _lifecycle_get(node: str) -> str:
    """Return `ros2 lifecycle get NODE`'s output, asked again when it hangs.

    ros2lifecycle waits for a service answer without a limit (ros2cli #853); CI saw one `get` hang for 60 s,
    the request lost at first contact as our launch's once was. A user would press Ctrl-C and ask again.
    """
    for _ in range(3):
        try:
            return ros2("lifecycle", "get", node, timeout=20).stdout
        except subprocess.TimeoutExpired:
            continue
    raise AssertionError(f"ros2 lifecycle get {node} hung three times")


def _lifecycle_set(node: str, transition: str, state: str) -> None:
    """`ros2 lifecycle set NODE TRANSITION`, asked again when it hangs and the node is not in ``state`` yet."""
    for _ in range(3):
        try:
            r = ros2("lifecycle", "set", node, transition, timeout=20)
            assert "Transitioning successful" in r.stdout, r.stdout + r.stderr
            return
        except subprocess.TimeoutExpired:
            if state in _lifecycle_get(node):  # it arrived; only the answer was lost
                return
    raise AssertionError(f"ros2 lifecycle set {node} {transition} hung three times")


def test_lifecycle_deactivate_and_activate_twice_keep_the_launch_running(live):
    assert "active [3]" in _lifecycle_get("/slip_controller")
    for _ in range(2):
        for transition, state in (("deactivate", "inactive [2]"), ("activate", "active [3]")):
            _lifecycle_set("/slip_controller", transition, state)
            assert state in _lifecycle_get("/slip_controller")
            time.sleep(1.5)  # a few steps in each state (the verbs themselves take ~2 s each)
    assert live.proc.poll() is None, live.output()[-3000:]
    out = live.output()
    assert "executed more than once" not in out
    assert len(re.findall(r"\[INFO\] \[slip_sim-\d+\]: process started", out)) == 1, out[-3000:]


def test_ctrl_c_exits_0_and_the_bag_holds_every_step_with_fallbacks_exactly_when_inactive(live):
    live.interrupt()
    rc = live.wait(120)
    out = live.output()
    assert rc == 0, out[-3000:]
    assert "[ERROR]" not in out, out[-3000:]
    c = read_bag(live.bag)
    assert not [p for p in c.problems if "damaged" in p]
    outs = sorted(c.messages["/slip/step_outcome"], key=lambda o: o.step)
    assert [o.step for o in outs] == list(range(len(outs))) and len(outs) > 20
    # the inactive windows, from the controller's own log lines in /rosout
    logs = [(_stamp(m.stamp), m.msg) for m in c.messages["/rosout"] if m.name == "slip_controller"]
    off = [t for t, m in logs if m.startswith("slip_controller inactive")]
    on = [t for t, m in logs if m.startswith("slip_controller ready: active")][1:]  # the first is the start
    assert len(off) == len(on) == 2
    windows = list(zip(off, on, strict=True))
    apex = {a.step: _stamp(a.header.stamp) for a in c.messages["/slip/apex_state"]}
    guard = 0.05  # an apex this close to a transition may fall either side of it
    inside = [o.step for o in outs if any(a + guard < apex[o.step] < b - guard for a, b in windows)]
    clear = [o.step for o in outs if all(abs(apex[o.step] - t) > guard for t in off + on)]
    answered = {c.step for c in c.messages["/slip/touchdown_command"]}
    assert len(inside) >= 4
    # inactive: the controller sends nothing and the simulator's fallback takes every such step
    assert all(outs[k].fallback_applied and k not in answered for k in inside)
    # active: the controller answers every apex (in time or, when DDS delivered the apex late, with its
    # declared fallback or a late answer: a step the simulator then counts as a miss, not a lifecycle one)
    assert [k for k in clear if k not in inside and k not in answered] == []


# -------------------------------------------------------------------------------- namespaces
NS_STEPS = 12  # each stack's steps, at half speed


def test_two_namespaced_launches_in_one_domain_are_two_independent_runs(tmp_path):
    # Two whole stacks (six nodes, two launches) on what may be a 2-core machine is twice the load the stack's
    # real-time figures are for: on this VM their apex->command ran up to 73 ms of the 116 ms deadline at real time.
    # This test is about independence, so it runs the gait at half speed (a 232 ms deadline), and a miss is allowed
    # only where the freeze probe beside them saw the machine stop inside that step's window (the stack's own rule).
    with FreezeProbe(tmp_path / "freezes.json") as probe:
        runs = {ns: RunningLaunch(tmp_path, steps=str(NS_STEPS), namespace=ns, bags_dir=str(tmp_path / "bags"),
                                  run_id=ns, markers="false", models_dir=MODELS, real_time_factor="0.5")
                for ns in ("hopper1", "hopper2")}
        try:
            codes = {ns: r.wait(240) for ns, r in runs.items()}
        finally:
            for r in runs.values():
                r.stop()
    for ns, run in runs.items():
        assert codes[ns] == 0 and "[ERROR]" not in run.output(), run.output()[-3000:]
        bag = str(tmp_path / "bags" / ns)
        info = bag_info(bag)
        assert info["topics"] and all(t.startswith(f"/{ns}/") for t in info["topics"]), info["topics"]
        c = read_bag(bag)
        assert c.namespace == f"/{ns}"
        outs = sorted(c.messages["/slip/step_outcome"], key=lambda o: o.step)
        assert [o.step for o in outs] == list(range(NS_STEPS))
        assert {m.run_id for m in c.messages["/slip/apex_state"] + outs} == {ns}  # no message crossed
        seen = misses_against_freezes(bag, probe.path)
        why = [line for line in run.output().splitlines() if re.search("missed|no time left|slow answer", line)]
        assert seen.get("misses", {}).get("stack") == 0, (seen, why)
        r = subprocess.run(["slip", "bag", "analyze", bag, "--json"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        d = json.loads(r.stdout)
        assert d["steps"] == NS_STEPS and d["deadline_misses"] == seen["misses"]["misses"]


# -------------------------------------------------------------------------------- ros2 run, bad values
@pytest.mark.parametrize("package,exe,arg,why", [
    ("slip_controller_node", "slip_controller", "model:=foo", "model='foo': expected one of 2d, 3d"),
    ("slip_controller_node", "slip_controller", "answer:=sometimes",
     "answer='sometimes': expected one of auto, inline, worker"),
    ("slip_sim_node", "slip_sim", "real_time_factor:=-1.0", "real_time_factor=-1.0: expected a value in [0.01, 100]"),
    ("slip_sim_node", "slip_sim", "steps:=1.5", "steps=1.5: expected an integer"),
    ("slip_sim_node", "slip_sim", "initial_vx:=fast", "initial_vx='fast': expected a finite number"),
])
def test_ros2_run_with_a_bad_value_says_which_and_what_it_accepts_in_one_line(package, exe, arg, why):
    r = ros2("run", package, exe, "--ros-args", "-p", arg, timeout=120)
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert r.returncode != 0
    refusals = [ln for ln in lines if "refusing" in ln]
    assert len(refusals) == 1 and why in refusals[0], lines
    assert not any("Traceback" in ln for ln in lines), lines
