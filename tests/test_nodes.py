"""The simulator and controller as real processes over DDS."""

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from ros_tools import demo, kill_at, read_json, start_stack, wait_progress

from conftest import HELPERS, MODELS, WS
from slip_core.io.bags import read_bag
from slip_core.io.launcher import Launch

pytestmark = pytest.mark.ros


def test_paper_initial_condition_20_steps_real_time(tmp_path):
    s = demo(tmp_path, steps=20, controller="nlqr-p2")
    assert s["steps"] == 20 and s["falls"] == 0 and s["rejected"] == 0
    # no miss is the controller's; this VM freezes for > 100 ms a few times a minute (docs/reproduction.md),
    # and a miss during which the simulator's own deadline timer fired >= 20 ms late is the machine's
    assert s["deadline_misses"] == s["machine_stall_misses"] <= 1
    assert s["controller_fallbacks"] == 0 and s["sim_fallbacks"] == s["deadline_misses"]
    vx, z = s["final_state"][1], s["final_state"][4]
    assert abs(vx - 2.5) < 0.1 and abs(z - 1.075) < 0.01  # stabilised (theta-only: its own energy level)


def test_stalled_controller_gives_misses_and_the_simulator_keeps_going(tmp_path):
    t0 = time.monotonic()
    s = demo(tmp_path, steps=6, lockstep=True, record=True, controller_params={"test_stall": 0.3})
    assert s["steps"] == 6 and s["deadline_misses"] == 6 and s["sim_fallbacks"] == 6
    assert time.monotonic() - t0 < 60  # never waits for the controller beyond the deadline
    outs = read_bag(s["bag"]).messages["/slip/step_outcome"]
    assert [o.step for o in outs] == list(range(6))
    assert all(o.deadline_missed and o.fallback_applied for o in outs)
    assert s["machine_stall_misses"] <= 1  # the controller's misses are not put down to the machine


def _freeze_inside_a_deadline_wait(progress, proc, step, seconds=0.5):
    """SIGSTOP proc for seconds, ~20 ms after the progress file reaches step (inside that step's deadline wait)."""
    end = time.monotonic() + 120.0
    while time.monotonic() < end:  # a tight poll: the step's ~110 ms deadline wait starts a few ms after the write
        try:
            with open(progress) as fh:
                if int(fh.read().strip() or 0) >= step:
                    break
        except (OSError, ValueError):
            pass
        time.sleep(0.002)
    time.sleep(0.02)
    os.killpg(proc.popen.pid, signal.SIGSTOP)
    time.sleep(seconds)
    os.killpg(proc.popen.pid, signal.SIGCONT)


def test_a_frozen_simulator_names_its_misses_machine_stalls(tmp_path):
    # every step misses (the controller sleeps 0.3 s per apex); freezing the simulator for 0.5 s while it waits
    # for a deadline makes that deadline's timer fire >= 0.38 s late, which is what a VM freeze looks like from
    # inside. A freeze between a deadline and the next apex is no stall (lockstep: the apex is simply later), so
    # the test aims at the deadline wait, twice: it once landed in the gap (CI: 0 stalls with one freeze)
    launch, p = start_stack(tmp_path, steps=12, record=False, sim_params={"lockstep": True},
                            ctl_params={"test_stall": 0.3})
    try:
        sim = next(x for x in launch.procs if x.name == "sim")
        for step in (3, 7):
            _freeze_inside_a_deadline_wait(p["progress"], sim, step)
        sim.popen.wait(120)
    finally:
        launch.stop()
    s = read_json(p["sim"])
    assert s["steps"] == 12 and s["deadline_misses"] == 12
    # each freeze is one stall; this VM's own freezes (a timer >= 20 ms late) may add one or two
    assert 1 <= s["machine_stall_misses"] <= 4 and s["deadline_lateness_max_ms"] >= 380


def test_slow_solve_is_answered_by_the_controllers_fallback_in_time(tmp_path):
    # the watchdog answers at the deadline minus the transport margin: 80 ms covers this VM's usual freezes
    s = demo(tmp_path, steps=5, lockstep=True, controller_params={"test_solve_delay": 0.5, "transport_margin": 0.08})
    assert s["deadline_misses"] == 0  # the watchdog answered before the deadline
    assert s["controller_fallbacks"] == 5


def test_killing_and_restarting_the_controller_loses_no_step(tmp_path):
    # start on the fixed point, so that the simulator's fallback (hold the last command) keeps it up
    launch, p = start_stack(tmp_path, steps=30, sim_params={"initial_vx": 2.040249, "initial_z": 1.038})
    try:
        killed_at = kill_at(launch, p["progress"], "controller", 5)
        wait_progress(p["progress"], killed_at + 4)
        launch.start("controller2", "slip_controller_node", "slip_controller",
                     {"controller": "nlqr-p2", "models_dir": MODELS})
        restarted_at = wait_progress(p["progress"], killed_at + 4)
        sim = next(x for x in launch.procs if x.name == "sim")
        sim.popen.wait(180)
    finally:
        launch.stop()
    outs = sorted(read_bag(p["bag"]).messages["/slip/step_outcome"], key=lambda o: o.step)
    assert [o.step for o in outs] == list(range(30))  # every step has its record, none lost or repeated
    missed = {o.step for o in outs if o.deadline_missed}
    # while the controller was dead every step missed and got the simulator's fallback
    assert set(range(killed_at + 1, restarted_at)) <= missed
    # before the kill at most one isolated late delivery (this VM's idle-wakeup tail, docs/reproduction.md)
    assert len({k for k in missed if k < killed_at}) <= 1
    # once the new controller is discovered it answers again; holding one command open-loop on an
    # unstable gait (eigenvalue 3.03) may fall during the outage, but the end is controlled
    tail = outs[-6:]
    assert all(o.success for o in tail) and sum(o.deadline_missed for o in tail) <= 1
    assert sum(o.controller == "nlqr-p2" for o in tail) >= 5


def test_controller_killed_at_step_10_the_simulators_lqr_fallback_keeps_the_hopper_up(tmp_path):
    # issue 16: 100 real steps from the reset state (2.5, 1.075); the controller dies at step 10 and never
    # comes back. The simulator's default fallback is the one-step LQR of slip_core for the current apex.
    launch, p = start_stack(tmp_path, steps=100, sim_params={"real_time_factor": 4.0})
    try:
        killed_at = kill_at(launch, p["progress"], "controller", 10)
        sim = next(x for x in launch.procs if x.name == "sim")
        sim.popen.wait(300)
    finally:
        launch.stop()
    outs = sorted(read_bag(p["bag"]).messages["/slip/step_outcome"], key=lambda o: o.step)
    assert [o.step for o in outs] == list(range(100))
    after = [o for o in outs if o.step > killed_at]
    assert len(after) >= 80 and all(o.fallback_applied and o.controller == "fallback:lqr" for o in after)
    assert sum(not o.success for o in outs) == 0  # no fall, with or without the controller
    final = after[-1]
    assert abs(final.next_vx - 2.5) < 0.3 and abs(final.next_z - 1.075) < 0.05  # held near its gait


def test_nan_and_wrong_step_commands_are_rejected_and_counted(tmp_path):
    launch = Launch(str(tmp_path / "run"))
    summary = tmp_path / "sim.json"
    bad = subprocess.Popen([sys.executable, os.path.join(HELPERS, "bad_controller.py")])
    try:
        launch.start("sim", "slip_sim_node", "slip_sim", {"steps": 6, "lockstep": True, "initial_vx": 2.040249,
                                                          "initial_z": 1.038, "summary_path": str(summary),
                                                          "wait_for_controller": 60.0})
        launch.procs[0].popen.wait(120)
    finally:
        bad.terminate()
        bad.wait()
        launch.stop()
    s = read_json(str(summary))
    assert s["steps"] == 6 and s["rejected"] == 6 and s["deadline_misses"] == 6 and s["falls"] == 0


def test_controller_refuses_to_start_on_a_tampered_model(tmp_path):
    d = tmp_path / "models"
    shutil.copytree(MODELS, d)
    raw = bytearray((d / "p2.npz").read_bytes())
    raw[100] ^= 0x55
    (d / "p2.npz").write_bytes(bytes(raw))
    exe = os.path.join(WS, "install", "slip_controller_node", "lib", "slip_controller_node", "slip_controller")
    r = subprocess.run([exe, "--ros-args", "-p", "controller:=nlqr-p2", "-p", f"models_dir:={d}"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    said = [ln for ln in (r.stdout + r.stderr).splitlines() if "p2.npz" in ln]
    assert len(said) == 1 and "refusing to configure: model file p2.npz" in said[0], r.stdout + r.stderr  # once
    assert "Traceback" not in r.stderr


def test_controller_refuses_a_bad_start_up_value_once_naming_it():
    exe = os.path.join(WS, "install", "slip_controller_node", "lib", "slip_controller_node", "slip_controller")
    r = subprocess.run([exe, "--ros-args", "-p", "model:=foo"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    said = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert len(said) == 1 and "refusing to start: model='foo': expected one of 2d, 3d" in said[0], said


def test_demo_cli_json(tmp_path):
    env = {**os.environ, "SLIP_ROOT": str(tmp_path)}
    r = subprocess.run([sys.executable, "-m", "slip_core", "demo", "--steps", "5", "--lockstep", "--json",
                        "--models-dir", MODELS], capture_output=True, text=True, timeout=180, env=env)
    assert r.returncode == 0, r.stderr
    import json

    s = json.loads(r.stdout)
    for k in ("steps", "falls", "deadline_misses", "fallbacks", "solve_p99_ms", "latency_p50_ms", "latency_p99_ms",
              "latency_max_ms", "bag"):
        assert k in s
    assert s["steps"] == 5 and os.path.isdir(s["bag"])


def test_the_controller_runs_under_sched_fifo_on_its_cpu_or_refuses_an_affinity_the_machine_lacks(tmp_path):
    """As root (here and in CI) the OS allows SCHED_FIFO and mlockall; a CPU the machine lacks is refused."""
    import signal
    import time

    exe = os.path.join(WS, "install", "slip_controller_node", "lib", "slip_controller_node", "slip_controller")
    r = subprocess.run([exe, "--ros-args", "-p", f"cpu_affinity:={os.cpu_count()}"], capture_output=True, text=True,
                       timeout=120)
    said = [ln for ln in (r.stdout + r.stderr).splitlines() if "refusing" in ln]
    assert r.returncode == 1 and len(said) == 1 and f"cpu_affinity='{os.cpu_count()}': this machine has" in said[0]
    if os.geteuid() != 0:
        pytest.skip("SCHED_FIFO needs CAP_SYS_NICE: checked where the tests run as root (CI)")
    log = open(tmp_path / "ctl.log", "w")
    p = subprocess.Popen([exe, "--ros-args", "-p", "sched_priority:=10", "-p", "lock_memory:=true",
                          "-p", "cpu_affinity:=0", "-p", f"models_dir:={MODELS}"], stdout=log, stderr=subprocess.STDOUT,
                         start_new_session=True)
    try:
        end = time.monotonic() + 120
        while "real-time: CPUs [0], memory locked, SCHED_FIFO 10" not in (tmp_path / "ctl.log").read_text():
            assert p.poll() is None and time.monotonic() < end, (tmp_path / "ctl.log").read_text()
            time.sleep(0.2)
        tids = os.listdir(f"/proc/{p.pid}/task")
        assert all(os.sched_getscheduler(int(t)) == os.SCHED_FIFO for t in tids)
        assert all(os.sched_getaffinity(int(t)) == {0} for t in tids)
        assert "VmLck:" in open(f"/proc/{p.pid}/status").read()
        locked = next(int(ln.split()[1]) for ln in open(f"/proc/{p.pid}/status") if ln.startswith("VmLck:"))
        assert locked > 0
    finally:
        os.killpg(p.pid, signal.SIGINT)
        p.wait(30)
        log.close()


@pytest.mark.parametrize("package, exe_name, main_thread_cpu", [
    ("slip_controller_node", "slip_controller", "1"), ("slip_sim_node", "slip_sim", "1"),
    ("slip_controller_node", "slip_controller", None), ("slip_sim_node", "slip_sim", None)])
def test_main_thread_cpu_pins_the_main_thread_alone(tmp_path, package, exe_name, main_thread_cpu):
    """The thread that runs the callbacks is on the CPU asked for (by default, 'auto': the simulator's on the
    lowest CPU, the controller's on the highest); every other thread (DDS's) keeps them all."""
    import signal
    import time

    every = os.sched_getaffinity(0)
    if len(every) < 2:
        pytest.skip("one CPU: a pin to it changes nothing")
    cpu = int(main_thread_cpu) if main_thread_cpu else (min(every) if exe_name == "slip_sim" else max(every))
    exe = os.path.join(WS, "install", package, "lib", package, exe_name)
    log = open(tmp_path / "node.log", "w")
    args = ["-p", f"models_dir:={MODELS}"] if exe_name == "slip_controller" else ["-p", "steps:=100000"]
    if main_thread_cpu:
        args += ["-p", f"main_thread_cpu:={main_thread_cpu}"]
    p = subprocess.Popen([exe, "--ros-args", *args], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        end = time.monotonic() + 120
        while f"real-time: main thread on CPU {cpu}" not in (tmp_path / "node.log").read_text():
            assert p.poll() is None and time.monotonic() < end, (tmp_path / "node.log").read_text()
            time.sleep(0.2)
        others = [int(t) for t in os.listdir(f"/proc/{p.pid}/task") if int(t) != p.pid]
        assert os.sched_getaffinity(p.pid) == {cpu}  # the main thread's id is the process's
        assert others and all(os.sched_getaffinity(t) == every for t in others)
    finally:
        os.killpg(p.pid, signal.SIGINT)
        p.wait(30)
        log.close()
