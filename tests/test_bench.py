"""`slip bench` as a package: one registry of sections, typed options, and a section run end to end from the CLI."""

import json
import subprocess
import sys
from argparse import Namespace

import pytest

from slip_core.cli.main import build_parser
from slip_core.reports.bench import SECTIONS, BenchOptions


def _slip(*args):
    return subprocess.run([sys.executable, "-m", "slip_core", *args], capture_output=True, text=True, timeout=600)


def test_every_registered_section_is_named_in_the_help_and_runs_with_typed_options():
    bench = build_parser()._subparsers._group_actions[0].choices["bench"]
    only = next(a for a in bench._actions if a.dest == "only").help
    assert all(name in only for name in SECTIONS)
    assert {n for n, s in SECTIONS.items() if s.starts_ros} == {"ros", "recording", "startup", "soak"}
    args = bench.parse_args(["--ros-steps", "300", "--ros-runs", "nlqr-p2,deadbeat", "--startup-runs", "2"])
    opts = BenchOptions.from_args(Namespace(**vars(args)))
    assert opts == BenchOptions(ros_steps=300, ros_runs=("nlqr-p2", "deadbeat"), startup_runs=2)


def test_an_unknown_section_is_one_line_naming_the_known_ones():
    r = _slip("bench", "--only", "nope")
    assert r.returncode != 0 and "unknown bench section(s) ['nope']; known:" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_the_surrogate_section_gives_ordered_percentiles_per_model():
    r = _slip("bench", "--only", "surrogate", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)["surrogate"]
    for name in ("p2", "gp", "nn"):
        for kind in ("per_point_batch64", "single_call"):
            t = res[f"{name}_{kind}"]
            assert 0 < t["p50"] <= t["p90"] <= t["p99"] <= t["max"] and t["unit"] == "us"
    ab = res["nn_activations_ab"]  # float32 against float64 activations: the outputs within the stated bound
    assert all(0 <= d <= b for d, b in zip(ab["max_output_difference"], ab["nn_error_bound"], strict=True))
    assert ab["float32_activations"]["n"] == ab["float64_activations"]["n"] > 0


def test_the_floor_is_noisy_when_the_hypervisor_steals_or_the_busy_loop_freezes():
    from collections import namedtuple

    from slip_core.reports.bench.machine import STEAL_NOISY, steal_share
    from slip_core.reports.bench.ros import _floor_verdict

    cpu = namedtuple("scputimes", "user system idle steal")  # psutil.cpu_times()'s fields, a few of them
    assert steal_share(cpu(10, 2, 80, 8), cpu(16, 3, 86, 13)) == 5 / 18  # stolen s over all CPU s between them
    assert steal_share(cpu(1, 1, 1, 1), cpu(1, 1, 1, 1)) == 0.0  # no time passed
    quiet = _floor_verdict({"machine_floor": {"freeze_max_ms": 4.1, "steal_share": STEAL_NOISY / 2}})
    assert quiet["quiet"] and quiet["verdict"].startswith("quiet")
    stolen = _floor_verdict({"machine_floor": {"freeze_max_ms": 4.1, "steal_share": 0.07}})
    assert not stolen["quiet"] and "stole 7.0 % of CPU time" in stolen["verdict"] and "freeze" not in stolen["verdict"]
    both = _floor_verdict({"machine_floor": {"freeze_max_ms": 12.0, "steal_share": 0.07}})
    assert "12 ms freeze" in both["verdict"] and "stole" in both["verdict"]


def test_each_run_is_judged_against_its_own_steal_share_as_well_as_the_floor():
    from slip_core.reports.bench.machine import STEAL_NOISY
    from slip_core.reports.bench.ros import judge_targets

    out = {"machine": {"verdict": "quiet: the targets apply as stated"},
           "transport_round_trip_after_idle_0.3s": {"p99": 3.5},
           "nlqr-nn/busy_poll/record": {"latency_p99_ms": 6.0, "latency_max_ms": 12.0, "steal_share": STEAL_NOISY / 4,
                                        "stages_ms": {"sim_timer": {"p99": 0.8}}},
           "deadbeat/busy_poll/record": {"latency_p99_ms": 9.0, "latency_max_ms": 12.0, "steal_share": 0.076,
                                         "stages_ms": {"sim_timer": {"p99": 3.0}}},
           "nlqr-nn/busy_poll/record@2": {"latency_p99_ms": 8.0, "latency_max_ms": 12.0,  # a repeat, judged alike
                                          "stages_ms": {"sim_timer": {"p99": 0.9}}}}
    v = judge_targets(out)
    nn, db, again = v["nlqr-nn/busy_poll/record"], v["deadbeat/busy_poll/record"], v["nlqr-nn/busy_poll/record@2"]
    assert nn["floor_during_run"] == "quiet" and nn["latency_p99_over_idle_round_trip_p99"]["met"]
    assert nn["sim_timer_p99_ms"]["met"] and not db["sim_timer_p99_ms"]["met"]
    assert not again["latency_p99_over_idle_round_trip_p99"]["met"] and again["sim_timer_p99_ms"]["met"]
    assert db["floor_during_run"].startswith("noisy (the hypervisor stole 7.6 % of CPU time)")



def test_the_late_apexes_the_machine_stole_are_counted_apart_from_the_stacks():
    from slip_core.reports.bench.ros import late_apex_shares
    from slip_core.runtime.apex_clock import NO_CALLBACK, PREEMPTED, STOLEN

    causes = {STOLEN: {"n": 24, "max": 5.1}, PREEMPTED: {"n": 6, "max": 2.0}, NO_CALLBACK: {"n": 2, "max": 1.0}}
    assert late_apex_shares(causes, 1000) == {"late": 32, "stolen": 24, "not_stolen_share_of_steps": 0.008}
    assert late_apex_shares({}, 1000) == {"late": 0, "stolen": 0, "not_stolen_share_of_steps": 0.0}
    assert late_apex_shares({}, 0)["not_stolen_share_of_steps"] is None  # no steps: no share


# ------------------------------------------------------------------------------------ scheduler trace
def _switch(cpu: int, ts: float, prev: tuple[str, int], state: str, nxt: tuple[str, int]) -> str:
    """One sched_switch line as tracefs prints it."""
    return (f"{prev[0]:>16}-{prev[1]:<6} [{cpu:03d}] d..2. {ts:.6f}: sched_switch: prev_comm={prev[0]} "
            f"prev_pid={prev[1]} prev_prio=120 prev_state={state} ==> next_comm={nxt[0]} next_pid={nxt[1]} "
            "next_prio=120")


#: Four context switches on core 0 and two on core 1 (comm names with spaces and dashes, as threads have).
CTL, SIM, REC = ("slip_controller", 11), ("slip sim-x", 22), ("rec-33", 33)
TRACE = ["# tracer: nop",
         _switch(0, 100.0, ("swapper/0", 0), "R", CTL), _switch(0, 100.001, CTL, "R", SIM),
         _switch(0, 100.0015, SIM, "S", CTL), _switch(1, 100.0002, ("swapper/1", 0), "R", REC),
         _switch(1, 100.0007, REC, "S", ("swapper/1", 0)), _switch(0, 100.003, CTL, "S", ("swapper/0", 0))]


def test_a_span_after_a_lost_switch_is_attributed_to_no_thread():
    from slip_core.reports.sched_trace import LOST, parse_switches, stage_shares

    # core 1: REC in, then SIM switched out, so the switch from REC to SIM was lost (as this VM's tracer did once
    # under load): who ran between 100.0002 and 100.0007 is unknown
    trace = [_switch(1, 100.0, ("swapper/1", 0), "R", REC), _switch(1, 100.0002, REC, "R", CTL),
             _switch(1, 100.0007, SIM, "S", ("swapper/1", 0))]
    runs = parse_switches(trace)
    assert [(r.tid, r.start, r.end) for r in runs[1]][1:] == [(33, 100.0, 100.0002), (LOST, 100.0002, 100.0007),
                                                             (0, 100.0007, 100.0007)]
    out = stage_shares([(100.0, 100.001)], runs, {}, offset=0.0, slow=1.0)
    assert out["rest"]["unattributed (a lost switch)"] == pytest.approx(0.5, abs=1e-3)


def test_the_scheduler_trace_says_what_ran_on_each_core_in_a_stage_window():
    from slip_core.reports.sched_trace import IDLE, comm_names, core_shares, parse_switches, stage_shares

    runs = parse_switches(TRACE)
    assert [(r.tid, r.start, r.end) for r in runs[0]][1:] == [(11, 100.0, 100.001), (22, 100.001, 100.0015),
                                                             (11, 100.0015, 100.003), (0, 100.003, 100.003)]
    assert runs[1][-1] == (100.0007, 100.003, 0, "swapper/1")  # the last run lasts to the trace's last event
    assert comm_names(runs)[22] == "slip sim-x"
    #: timestamps near 100 s are spaced 1.4e-14 s apart in float64: sums of a few differences are exact to 1e-12 s
    exact = {"abs": 1e-12, "rel": 0}
    shares = core_shares(runs, 100.0005, 100.002)
    assert shares[(0, 11)] == pytest.approx(0.001, **exact) and shares[(0, 22)] == pytest.approx(0.0005, **exact)
    assert shares[(1, 33)] == pytest.approx(0.0002, **exact) and shares[(1, 0)] == pytest.approx(0.0013, **exact)
    # windows on the node clock (offset 1000 s from the trace's): one slow (2.5 ms), one not (0.2 ms)
    out = stage_shares([(1100.0005, 1100.003), (1100.0026, 1100.0028), (float("nan"), 1.0)], runs,
                       {11: "controller:main", 22: "sim:main"}, offset=1000.0, slow=0.001, names=comm_names(runs))
    assert out["windows"] == {"slow": 1, "rest": 1}
    # stage_shares rounds to 1 us (3 decimals of ms): the values below are exact at that rounding
    ms = {"abs": 1e-9, "rel": 0}
    assert out["slow"]["window"] == pytest.approx(2.5, **ms) and out["slow"]["sim:main"] == pytest.approx(0.5, **ms)
    assert out["slow"]["controller:main"] == pytest.approx(2.0, **ms)
    assert out["slow"]["rec-33[33]"] == pytest.approx(0.2, **ms) and out["slow"][IDLE] == pytest.approx(2.3, **ms)
    assert out["rest"] == {"window": pytest.approx(0.2, **ms), "controller:main": pytest.approx(0.2, **ms),
                           IDLE: pytest.approx(0.2, **ms)}


def test_thread_roles_name_every_thread_of_a_node_by_its_process(tmp_path):
    import os
    import threading

    from slip_core.reports.sched_trace import thread_roles

    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        roles = thread_roles({"me": os.getpid(), "gone": 2 ** 22 + 7})
    finally:
        stop.set()
        t.join()
    assert roles[os.getpid()] == "me:main" and roles[t.native_id].startswith("me:")  # named as the OS names it
    assert roles[t.native_id] != "me:main"
    assert all(r.startswith("me:") for r in roles.values())  # the ended process adds nothing


def test_a_real_scheduler_trace_sees_this_thread_run_or_is_refused_in_one_line(tmp_path):
    """On a machine that allows it (root, tracefs), a 20 ms busy loop on a named thread shows up in the trace
    as about that long; elsewhere the trace and `slip bench --ros-sched-trace` refuse in one line."""
    import os
    import threading
    import time

    from slip_core.reports.sched_trace import (
        LOST,
        TRACEFS,
        SchedTrace,
        TraceRefused,
        core_shares,
        parse_switches,
        tracefs_refusal,
    )

    if tracefs_refusal() and os.geteuid() == 0 and os.path.isdir(TRACEFS):
        subprocess.run(["mount", "-t", "tracefs", "nodev", TRACEFS], capture_output=True)
    if why := tracefs_refusal():
        assert "\n" not in why and "not writable" in why
        with pytest.raises(TraceRefused, match="cannot trace the scheduler"):
            SchedTrace(str(tmp_path / "t.txt")).__enter__()
        r = _slip("bench", "--only", "ros", "--ros-sched-trace")
        assert r.returncode != 0 and len(r.stderr.strip().splitlines()) == 1 and "cannot trace" in r.stderr
        return
    spans = {}

    def busy():  # spins until it has had 20 ms of CPU (other threads or a VM may take the core meanwhile)
        t0, c0 = time.time(), time.thread_time()
        while time.thread_time() - c0 < 0.020 and time.time() - t0 < 5.0:
            pass
        c1 = time.thread_time()
        spans["busy"] = (t0, time.time(), c1 - c0, threading.get_native_id())

    event = os.path.join(TRACEFS, "events/sched/sched_switch/enable")
    with open(event) as fh:
        before = fh.read().strip()
    with SchedTrace(str(tmp_path / "t.txt"), buffer_kb=4096) as trace:
        time.sleep(0.01)
        th = threading.Thread(target=busy)
        th.start()
        th.join()
        time.sleep(0.01)
    t0, t1, cpu, tid = spans["busy"]
    with open(trace.out_path) as fh:
        runs = parse_switches(fh)
    shares = core_shares(runs, t0 - trace.offset, t1 - trace.offset)
    ran = sum(s for (_, t), s in shares.items() if t == tid)
    lost = sum(s for (_, t), s in shares.items() if t == LOST)  # spans after a switch the tracer lost
    # The trace has the thread on a core for at least the CPU time its own clock counted (more where the VM stole
    # some: the guest sees no switch then), less any span it cannot attribute, and never longer than it took; the
    # clocks agree to well under 1 ms.
    assert cpu > 0.019 or t1 - t0 >= 5.0, (cpu, t1 - t0)
    assert cpu - 0.001 <= ran + lost and ran <= (t1 - t0) + 0.001, (ran, lost, cpu, t1 - t0)
    with open(event) as fh:
        assert fh.read().strip() == before  # the event is put back as it was


def test_a_same_run_ab_splits_a_bags_steps_into_the_boosted_even_and_the_odd_ones(tmp_path):
    """The bench's boost-even runs compare the even steps (boosted) with the odd ones from the bag's own stamps."""
    from rclpy.serialization import serialize_message

    from slip_core.io.bags import BagWriter
    from slip_core.reports.bench.ros import stages_by_parity
    from slip_core.runtime.latency import set_time
    from slip_core.runtime.topics import STEP_OUTCOME, absolute
    from slip_msgs.msg import StepOutcome

    topic = absolute(STEP_OUTCOME)
    w = BagWriter(str(tmp_path / "ab"))
    w.add_topic(topic, "slip_msgs/msg/StepOutcome")
    for k in range(10):
        o, t0 = StepOutcome(step=k), 1000.0 + k
        sim_timer = 0.0001 if k % 2 == 0 else 0.002  # the odd steps' apexes leave 2 ms late
        stamps = [t0, t0 + sim_timer]
        for dt in (0.001, 0.0001, 0.0005, 0.0001, 0.001, 0.01):  # dds_in, queue, solve, publish, dds_out, apply
            stamps.append(stamps[-1] + dt)
        for name, t in zip(("apex_time", "apex_published", "apex_received", "solve_started", "solve_done",
                            "command_published", "command_received", "applied"), stamps, strict=True):
            set_time(getattr(o, name), t)
        w.write(topic, serialize_message(o), log_time=int(t0 * 1e9))
    w.close()
    r = stages_by_parity(w.dir)
    assert r["even"]["sim_timer"]["n"] == r["odd"]["sim_timer"]["n"] == 5
    # set_time rounds to whole ns, so each stamp is within 0.5 ns: a stage within 1 ns = 1e-6 ms
    assert r["even"]["sim_timer"]["max"] == pytest.approx(0.1, abs=1e-6)
    assert r["odd"]["sim_timer"]["p50"] == pytest.approx(2.0, abs=1e-6)
    assert r["odd"]["apex_to_command"]["p50"] - r["even"]["apex_to_command"]["p50"] == pytest.approx(1.9, abs=2e-6)
    assert r["even"]["in_controller"]["p50"] == pytest.approx(0.7, abs=1e-6)  # queue + solve + publish
    assert stages_by_parity(None) == "not compared: the run was not recorded"


def test_the_sched_idle_burst_floor_puts_the_process_back_as_it_was():
    """The floor pins itself to one core beside a bursty SCHED_IDLE child: after it, the affinity is restored,
    the child is gone, and each case reports a loss that is a share of the bursts' time."""
    import multiprocessing
    import os

    from slip_core.reports.bench.machine import IDLE_BURST_CASES, idle_burst_delay

    before = os.sched_getaffinity(0)
    for case in IDLE_BURST_CASES:
        r = idle_burst_delay(case, seconds=0.5)
        assert set(r) == {"lost_ms_per_burst", "lost_share_of_burst", "longest_gap_ms"}
        assert r["lost_ms_per_burst"] >= 0 and r["longest_gap_ms"] >= 0
        assert os.sched_getaffinity(0) == before
        assert not multiprocessing.active_children()


def test_the_ros_runs_go_in_the_order_named_and_a_key_named_again_runs_again():
    from slip_core.reports.bench.ros import ROS_RUNS, runs_in_order

    keys = [r.key for r in runs_in_order(("nlqr-p2/own-sessions/record", "nlqr-p2/busy_poll/record",
                                          "nlqr-p2/own-sessions/record"))]
    assert keys == ["nlqr-p2/own-sessions/record", "nlqr-p2/busy_poll/record",  # B before A, and B again:
                    "nlqr-p2/own-sessions/record@2"]  # its results apart from the first's
    every_exact = [r.key for r in ROS_RUNS if r.controller == "nlqr-exact"]  # a controller names all its runs
    assert len(every_exact) > 2
    keys = [r.key for r in runs_in_order((every_exact[-1], "nlqr-exact"))]
    assert keys == [every_exact[-1], *every_exact[:-1]]
    assert runs_in_order(()) == ROS_RUNS
