"""Section ros: real-time runs over ROS 2 against the transport floor measured in the same invocation."""

from __future__ import annotations

import math
import time
from functools import partial
from typing import NamedTuple

import numpy as np

from ...artifacts.files import default_models_dir
from ...physics.params import PAPER_2D
from ...runtime.apex_clock import STOLEN
from ..freeze_probe import FREEZE_THRESHOLD
from .controller import bench_controller
from .machine import STEAL_NOISY, bench_machine, steal_share
from .options import BenchOptions
from .timing import after_idle, summary


def _cpu_seconds(pid: int) -> float:
    """Return user + system CPU time (s) used so far by process pid (Linux /proc)."""
    import os

    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class RosRun(NamedTuple):
    """One real-time run of the ros section: its key, the controller and model, node parameters, recorded or not."""

    key: str
    controller: str
    model: str
    controller_params: dict
    record: bool = True
    sim_params: dict = {}  # the simulator's, where a run A/Bs a simulator setting against its default
    recorder_params: dict = {}  # the recorder's, where a run A/Bs a recorder setting against its default
    node_sessions: str = "shared"  # the launcher's (io.launcher.Launch.sessions): "own" is a session per node


#: SCHED_FIFO priority of both nodes in the fifo run (ros2_control's controller manager uses 50; the recorder
#: stays on the normal scheduler, niced: it comes last).
RT_PRIORITY = 50
#: SCHED_FIFO priority of the freeze probe beside each run: above both nodes (and the recorder), so a freeze
#: it sees is the kernel's or the hypervisor's, not a node's.
PROBE_PRIORITY = 99
#: Round trips in the idle-gap transport floor (0.3 s apart: two minutes). Its p99 is the targets' yardstick; of 100
#: it was the second-worst sample and moved 3.4-6.8 ms between invocations (session 22), of 400 it is the fifth.
IDLE_RTT_SAMPLES = 400
#: Both nodes' parameters with the priority boost, without it, and in a same-run A/B (the even steps boosted, the
#: odd ones its control).
BOOST, NO_BOOST = {"boost_priority": RT_PRIORITY}, {"boost_priority": 0}
BOOST_EVEN = {**BOOST, "boost_steps": "even"}
#: The simulator's parameters of a run on the MuJoCo plant.
ENGINE = {"plant.engine": "mujoco"}
#: The real-time runs of the ros section.
#: The first rows are nlqr-p2's A/Bs against the defaults: the spin (busy poll vs blocking), the answer path (inline vs
#: worker), keep-warm (the default) against a cold solver and a single warm-up solve, recording, the recorder's graph
#: polling every 50 ms (default since session 24: backed off to 1 s), a session per node (default since session 24: one
#: shared session, one scheduling group), the recorder woken by each message against one that takes them in batches
#: mid-way between apexes (default since session 25; both rows explicit); the real-time scheduling of both nodes, each
#: setting alone (SCHED_FIFO, mlockall, one CPU per node), and the two main threads on a CPU each (DDS's threads free;
#: the default since session 27, 'auto', here explicit) against neither pinned; the simulator's wait for the command
#: hot from the earliest recent answer (default: never hot, blocking), its clock wait from 10 ms before an apex
#: (default: 2 ms), alone and with both nodes under SCHED_FIFO, the recorder on the normal scheduler at nice 10
#: (default: SCHED_IDLE), and both (session 17's defaults). Then nlqr-nn expecting the apex one period after the last
#: instead of when the simulator announces it; the 2D deadbeat with the recorder at nice 10; nlqr-exact's command
#: window (never hot, the default, vs at the apex and at the earliest answer) and its search on two threads (the
#: default) vs one, and answered in the apex callback (inline, the default since session 22) against a worker and
#: watchdog; the 3D deadbeat answering in the apex callback (inline) against its worker and watchdog (the default for a
#: controller whose solve is not ``bounded``), its two main threads on a CPU each (the default on 2 CPUs, explicit) and
#: neither pinned, and both its nodes under SCHED_FIFO. The ``boost`` and ``no-boost`` pairs (nlqr-p2, the 3D deadbeat,
#: nlqr-exact) run both nodes with the apex's critical sections at SCHED_FIFO (``boost_priority``) and without;
#: ``boost-even`` boosts the even steps only, a same-run A/B against the odd ones (``boosted_against_control``). The
#: last two step the MuJoCo plant in the simulator (its cost per hop; with $SLIP_MODELS at models fitted to the
#: engine's bags, nlqr-p2-kd is the learned one).
ROS_RUNS = (
    RosRun("nlqr-p2/busy_poll/record", "nlqr-p2", "2d", {"spin": "busy_poll"}),
    RosRun("nlqr-p2/blocking/record", "nlqr-p2", "2d", {"spin": "blocking"}),
    RosRun("nlqr-p2/worker/record", "nlqr-p2", "2d", {"spin": "busy_poll", "answer": "worker"}),
    RosRun("nlqr-p2/warm-up-once/record", "nlqr-p2", "2d", {"spin": "busy_poll", "keep_warm": False, "warm_up": True}),
    RosRun("nlqr-p2/cold/record", "nlqr-p2", "2d", {"spin": "busy_poll", "keep_warm": False}),
    RosRun("nlqr-p2/busy_poll/no-record", "nlqr-p2", "2d", {"spin": "busy_poll"}, record=False),
    RosRun("nlqr-p2/recorder-poll-50ms/record", "nlqr-p2", "2d", {"spin": "busy_poll"},
           recorder_params={"discovery_max_period": 0.05}),
    RosRun("nlqr-p2/own-sessions/record", "nlqr-p2", "2d", {"spin": "busy_poll"}, node_sessions="own"),
    RosRun("nlqr-p2/recorder-each-message/record", "nlqr-p2", "2d", {"spin": "busy_poll"},
           recorder_params={"drain_period": 0.0}),
    RosRun("nlqr-p2/recorder-batches/record", "nlqr-p2", "2d", {"spin": "busy_poll"},
           recorder_params={"drain_period": 0.25}),
    RosRun("nlqr-p2/fifo/record", "nlqr-p2", "2d", {"spin": "busy_poll", "sched_priority": RT_PRIORITY},
           sim_params={"sched_priority": RT_PRIORITY}),
    RosRun("nlqr-p2/mlock/record", "nlqr-p2", "2d", {"spin": "busy_poll", "lock_memory": True},
           sim_params={"lock_memory": True}),
    RosRun("nlqr-p2/affinity/record", "nlqr-p2", "2d", {"spin": "busy_poll", "cpu_affinity": "1"},
           sim_params={"cpu_affinity": "0"}),
    RosRun("nlqr-p2/main-threads-apart/record", "nlqr-p2", "2d", {"spin": "busy_poll", "main_thread_cpu": "1"},
           sim_params={"main_thread_cpu": "0"}),
    RosRun("nlqr-p2/main-threads-free/record", "nlqr-p2", "2d", {"spin": "busy_poll", "main_thread_cpu": "any"},
           sim_params={"main_thread_cpu": "any"}),
    RosRun("nlqr-p2/sim-window-earliest/record", "nlqr-p2", "2d", {"spin": "busy_poll"},
           sim_params={"command_window": "earliest"}),
    RosRun("nlqr-p2/recorder-nice/record", "nlqr-p2", "2d", {"spin": "busy_poll"},
           recorder_params={"sched_idle": False}),
    RosRun("nlqr-p2/apex-lead-10ms/record", "nlqr-p2", "2d", {"spin": "busy_poll"}, sim_params={"apex_lead": 0.010}),
    RosRun("nlqr-p2/fifo-apex-lead-10ms/record", "nlqr-p2", "2d", {"spin": "busy_poll", "sched_priority": RT_PRIORITY},
           sim_params={"sched_priority": RT_PRIORITY, "apex_lead": 0.010}),
    RosRun("nlqr-p2/both-undone/record", "nlqr-p2", "2d", {"spin": "busy_poll"},
           sim_params={"command_window": "earliest"}, recorder_params={"sched_idle": False}),
    RosRun("nlqr-p2/boost/record", "nlqr-p2", "2d", {"spin": "busy_poll", **BOOST}, sim_params=BOOST),
    RosRun("nlqr-p2/no-boost/record", "nlqr-p2", "2d", {"spin": "busy_poll", **NO_BOOST}, sim_params=NO_BOOST),
    RosRun("nlqr-p2/boost-even/record", "nlqr-p2", "2d", {"spin": "busy_poll", **BOOST_EVEN}, sim_params=BOOST_EVEN),
    RosRun("nlqr-nn/busy_poll/record", "nlqr-nn", "2d", {"spin": "busy_poll"}),
    RosRun("nlqr-nn/period-estimate/record", "nlqr-nn", "2d", {"spin": "busy_poll", "announced_apex": False}),
    RosRun("deadbeat/busy_poll/record", "deadbeat", "2d", {"spin": "busy_poll"}),
    RosRun("deadbeat/recorder-nice/record", "deadbeat", "2d", {"spin": "busy_poll"},
           recorder_params={"sched_idle": False}),
    RosRun("nlqr-exact/busy_poll/record", "nlqr-exact", "2d", {"spin": "busy_poll"}),
    RosRun("nlqr-exact/window-at-apex/record", "nlqr-exact", "2d", {"spin": "busy_poll"},
           sim_params={"command_window": "apex"}),
    RosRun("nlqr-exact/window-earliest/record", "nlqr-exact", "2d", {"spin": "busy_poll"},
           sim_params={"command_window": "earliest"}),
    RosRun("nlqr-exact/one-thread/record", "nlqr-exact", "2d", {"spin": "busy_poll", "solver_threads": 1}),
    RosRun("nlqr-exact/boost/record", "nlqr-exact", "2d", {"spin": "busy_poll", **BOOST}, sim_params=BOOST),
    RosRun("nlqr-exact/no-boost/record", "nlqr-exact", "2d", {"spin": "busy_poll", **NO_BOOST}, sim_params=NO_BOOST),
    RosRun("nlqr-exact/boost-even/record", "nlqr-exact", "2d", {"spin": "busy_poll", **BOOST_EVEN},
           sim_params=BOOST_EVEN),
    RosRun("nlqr-exact/worker/record", "nlqr-exact", "2d", {"spin": "busy_poll", "answer": "worker"}),
    RosRun("deadbeat-3d/busy_poll/record", "deadbeat", "3d", {"spin": "busy_poll"}),
    RosRun("deadbeat-3d/inline/record", "deadbeat", "3d", {"spin": "busy_poll", "answer": "inline"}),
    RosRun("deadbeat-3d/main-threads-apart/record", "deadbeat", "3d", {"spin": "busy_poll", "main_thread_cpu": "1"},
           sim_params={"main_thread_cpu": "0"}),
    RosRun("deadbeat-3d/main-threads-free/record", "deadbeat", "3d", {"spin": "busy_poll", "main_thread_cpu": "any"},
           sim_params={"main_thread_cpu": "any"}),
    RosRun("deadbeat-3d/no-boost/record", "deadbeat", "3d", {"spin": "busy_poll", **NO_BOOST}, sim_params=NO_BOOST),
    RosRun("deadbeat-3d/boost/record", "deadbeat", "3d", {"spin": "busy_poll", **BOOST}, sim_params=BOOST),
    RosRun("deadbeat-3d/boost-even/record", "deadbeat", "3d", {"spin": "busy_poll", **BOOST_EVEN},
           sim_params=BOOST_EVEN),
    RosRun("deadbeat-3d/fifo/record", "deadbeat", "3d", {"spin": "busy_poll", "sched_priority": RT_PRIORITY},
           sim_params={"sched_priority": RT_PRIORITY}),
    RosRun("nlqr-p2/engine/record", "nlqr-p2", "2d", {"spin": "busy_poll"}, sim_params=ENGINE),
    RosRun("nlqr-p2-kd/engine/record", "nlqr-p2-kd", "2d", {"spin": "busy_poll"}, sim_params=ENGINE),
)


def runs_in_order(wanted: tuple[str, ...] = ()) -> tuple[RosRun, ...]:
    """Return the runs named (a run's key, or a controller for all of its runs not named yet) in the order named;
    all of them with none named. A key named again runs again, as ``key@2`` (A, B, B, A: a crossover inside one
    invocation cancels a drifting floor)."""
    if not wanted:
        return ROS_RUNS
    runs: list[RosRun] = []
    times: dict[str, int] = {}
    for w in wanted:
        for r in ROS_RUNS:
            if w == r.key or (w == r.controller and r.key not in times):
                times[r.key] = times.get(r.key, 0) + 1
                runs.append(r._replace(key=repeat_key(r.key, times[r.key])))
    return tuple(runs)


def repeat_key(key: str, n: int) -> str:
    """Return the key of a run's n-th run in one invocation: the key itself for the first, ``key@n`` after."""
    return key if n == 1 else f"{key}@{n}"


def run_key(key: str) -> str:
    """Return the run a result's key names (``key@2``, a repeat, names ``key``)."""
    return key.partition("@")[0]


def bench_ros(steps: int = 1000, rtf: float = 1.0, wanted: tuple[str, ...] = (), sched_trace: bool = False) -> dict:
    """Return real-time end-to-end latency over ROS 2 for nlqr-p2 and nlqr-exact, the transport floor,
    recording on vs off, and SingleThreaded vs Events executor (separate processes, real DDS)."""
    import json
    import os
    import subprocess
    import tempfile

    import psutil

    from ...io.launcher import find_executable, process_usage, ros_args, run_demo
    from ..freeze_probe import FreezeProbe, misses_against_freezes
    from ..sched_trace import thread_roles

    models = default_models_dir()
    tmp = tempfile.mkdtemp(prefix="slip-bench-ros-")
    out: dict = {"steps_per_run": steps, "real_time_factor": rtf}
    out["machine_floor"] = bench_machine()  # the same floor without ROS, in the same run
    # transport floor: ping-pong between two processes, back to back and with the idle gaps of a gait,
    # with the pong spun by the SingleThreadedExecutor and by rclpy's EventsExecutor
    for ex, busy, configs in (("single", False, (("transport_round_trip", 1000, 0.0),
                                                 ("transport_round_trip_after_idle_0.3s", IDLE_RTT_SAMPLES, 0.3))),
                              ("single", True, (("transport_round_trip_after_idle_0.3s_busy_poll", 100, 0.3),)),
                              ("events", False, (("transport_round_trip_events_executor", 200, 0.0),))):
        pong = subprocess.Popen([find_executable("slip_bringup", "slip_ping"),
                                 *ros_args({"mode": "pong", "executor": ex, "busy": busy})],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            for key, count, period in configs:
                rtt_file = os.path.join(tmp, f"rtt_{ex}_{busy}_{count}.json")
                cpu0, t0 = _cpu_seconds(pong.pid), time.monotonic()
                subprocess.run([find_executable("slip_bringup", "slip_ping"),
                                *ros_args({"mode": "ping", "count": count, "out": rtt_file, "period": period,
                                           "busy": busy})],
                               check=True, timeout=600, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                pong_cpu = (_cpu_seconds(pong.pid) - cpu0) / (time.monotonic() - t0)
                with open(rtt_file) as fh:
                    raw = json.load(fh)
                answered = np.array([v for v in raw if v is not None])
                out[key] = summary(answered, 1e3, "ms") if answered.size else {}
                out[key + "_delivery"] = {"sent": len(raw), "answered": int(answered.size),
                                          "pong_cpu_share": round(pong_cpu, 3)}
        finally:
            pong.kill()  # the EventsExecutor pong does not react to SIGTERM
            pong.wait()
    out["machine"] = _floor_verdict(out)
    runs = runs_in_order(wanted)
    for r in runs:
        key, model, ctl_params, sim_params = r.key, r.model, r.controller_params, r.sim_params
        opts = {"run_id": f"bench-{key.replace('/', '-')}", "controller": r.controller, "model": model, "steps": steps,
                "initial_vx": 2.5 if model == "2d" else 8.2215, "initial_z": 1.075 if model == "2d" else 0.886,
                "models_dir": models, "record": r.record, "bags_dir": os.path.join(tmp, "bags"),
                "run_dir": os.path.join(tmp, key.replace("/", "_")), "real_time_factor": rtf, "timeout": 7200.0,
                "controller_params": dict(ctl_params), "recorder_params": dict(r.recorder_params),
                "node_sessions": r.node_sessions,
                "sim_params": {"spin": ctl_params.get("spin", "busy_poll"), "perturb_every": 5,
                               "perturb_std_vx": 0.05, "perturb_std_z": 0.005, **sim_params}}
        freezes_file = os.path.join(tmp, f"freezes_{key.replace('/', '_')}.json")
        usage: list[tuple[int, float]] = []  # (steps done, the simulator's CPU seconds)
        rec_usage: list[tuple[float, float]] = []  # (wall s, the recorder's CPU seconds)

        roles: dict[int, str] = {}  # thread id -> node:thread, for the scheduler trace

        def monitor(n: int, launch, usage=usage, rec_usage=rec_usage, roles=roles) -> None:
            live = {p.name: p for p in launch.procs if p.popen.poll() is None}
            if sched_trace and n in (1, 2):  # every thread exists once the simulator has stepped
                roles.update(thread_roles({name: p.popen.pid for name, p in live.items()}))
            if n > 0 and "sim" in live:
                usage.append((n, process_usage(live["sim"].popen.pid)[1]))
            if n > 0 and "recorder" in live:
                rec_usage.append((time.monotonic(), process_usage(live["recorder"].popen.pid)[1]))

        cpu0 = psutil.cpu_times()
        tracer = _tracer(sched_trace, os.path.join(tmp, f"sched_{key.replace('/', '_')}.txt"))
        with FreezeProbe(freezes_file, priority=PROBE_PRIORITY), tracer as trace:
            s = run_demo(opts, progress=True, monitor=monitor)
        steal = steal_share(cpu0, psutil.cpu_times())
        row = {k: s[k] for k in ("steps", "falls", "deadline_misses", "machine_stall_misses", "fallbacks",
                                 "latency_p50_ms", "latency_p99_ms", "latency_max_ms", "timer_lateness_p99_ms",
                                 "timer_lateness_max_ms", "transport_margin_ms")}
        row["stages_ms"] = s.get("stages", {})
        row["sim_callbacks_ms"] = s.get("sim_callbacks_ms", {})  # 'deadline' holds the step: the plant's cost per hop
        row["late_apex_causes"] = s.get("late_apex_causes", {})
        row["late_apexes"] = late_apex_shares(row["late_apex_causes"], s.get("steps") or 0)
        row["controller_callbacks_ms"] = s.get("controller_callbacks_ms", {})
        row["controller_late_apex_causes"] = s.get("controller_late_apex_causes", {})
        # each callback's wall time less its thread's CPU time: what the machine (steal), another thread or the GIL
        # took from it; the rest of a callback's time is the stack's own. Of it, the time queued behind another
        # thread of this machine (preempted); the remainder is steal, interrupts or the GIL
        row["sim_callbacks_off_cpu_ms"] = s.get("sim_callbacks_off_cpu_ms", {})
        row["controller_callbacks_off_cpu_ms"] = s.get("controller_callbacks_off_cpu_ms", {})
        row["sim_callbacks_preempted_ms"] = s.get("sim_callbacks_preempted_ms", {})
        row["controller_callbacks_preempted_ms"] = s.get("controller_callbacks_preempted_ms", {})
        # how well the controller expected each apex: caught inside its poll window, and the polling it cost
        row["controller_poll_window"] = {"apexes_caught": s.get("controller_apexes_in_poll_window"),
                                         "poll_ms_per_apex": s.get("controller_poll_ms_per_apex"),
                                         "announced_apexes": s.get("announced_apexes")}
        row["deferred_ticks"] = {"sim": s.get("sim_deferred_ticks", {}),
                                 "controller": s.get("controller_deferred_ticks", {})}
        if len(usage) >= 2 and usage[-1][0] > usage[0][0]:  # the simulator's CPU per step (busy-poll included)
            row["sim_cpu_ms_per_step"] = round(1e3 * (usage[-1][1] - usage[0][1]) / (usage[-1][0] - usage[0][0]), 3)
        if len(rec_usage) >= 2 and rec_usage[-1][0] > rec_usage[0][0]:  # the recorder's share of a core
            row["recorder_cpu_share"] = round((rec_usage[-1][1] - rec_usage[0][1])
                                              / (rec_usage[-1][0] - rec_usage[0][0]), 3)
        row["steal_share"] = round(steal, 4)  # the hypervisor's share of all CPU time during the run
        row["in_node_solve_p50_ms"] = s.get("stages", {}).get("solve", {}).get("p50")
        row["during_the_run"] = misses_against_freezes(s.get("bag"), freezes_file)
        if sched_trace:
            row["sched_trace"] = _trace_shares(trace, s.get("bag"), roles)
        if sim_params.get("boost_steps") == "even":  # a same-run A/B: the boosted even steps against the odd ones
            row["boosted_against_control"] = stages_by_parity(s.get("bag"))
        out[key] = row
    # the same solves outside ROS, in this invocation: the in-node solve against the bench's (back to back),
    # and against the same solve after the gait's idle gap (what the machine alone does to it)
    try:  # every controller of the models dir; a dir of a few models (e.g. fitted to bags) has not all of them
        bench_solve = out["bench_solve"] = bench_controller(repeat=300)  # kept: the ratios' baseline
    except ValueError as e:
        bench_solve, out["bench_solve"] = {}, f"not measured: {e}"
    idle = {name: _solve_after_idle(name, models) for name in sorted({r.controller for r in runs if r.model == "2d"})}
    out["solve_after_idle_0.3s"] = idle
    rtt_idle = out.get("transport_round_trip_after_idle_0.3s", {}).get("p99")
    for r in runs:
        row = out[r.key]
        threads = int(r.controller_params.get("solver_threads", 2))
        bench_key = "nlqr-exact/2-threads" if r.controller == "nlqr-exact" and threads == 2 else r.controller
        b = bench_solve.get(bench_key, {}).get("p50") if r.model == "2d" else None
        if b and row.get("in_node_solve_p50_ms"):
            row["in_node_over_bench_solve_p50"] = row["in_node_solve_p50_ms"] / b
            after_idle = idle[r.controller]["after_idle"]["p50"]
            row["in_node_over_solve_after_idle_p50"] = row["in_node_solve_p50_ms"] / after_idle
        if rtt_idle and row.get("latency_p99_ms"):
            row["latency_p99_over_idle_round_trip_p99"] = row["latency_p99_ms"] / rtt_idle
    if "nlqr-p2/busy_poll/record" in out and "nlqr-p2/busy_poll/no-record" in out:
        out["recording_latency_p99_delta_ms"] = (out["nlqr-p2/busy_poll/record"]["latency_p99_ms"]
                                                 - out["nlqr-p2/busy_poll/no-record"]["latency_p99_ms"])
    out["targets"] = judge_targets(out)
    return out


#: Issue 25's targets over real-time runs: the apex-to-command tail as multiples of the idle-gap round trip
#: of the same invocation (the fast 2D controllers), the stages in ms, nlqr-exact's p99 in ms.
FAST_2D = ("nlqr-p2", "nlqr-nn", "deadbeat")
TARGETS = {"latency_p99_over_idle_round_trip_p99": 2.0, "latency_max_over_idle_round_trip_p99": 4.0,
           "sim_timer_p99_ms": 1.0, "in_controller_p99_ms": 1.5, "in_controller_p99_ms_3d": 5.0,
           "nlqr_exact_latency_p99_ms": 15.0, "stack_misses": 0}


#: The stages a same-run A/B compares, even steps against odd ones.
PAIRED_STAGES = ("apex_to_command", "sim_timer", "in_controller", "dds_in", "dds_out", "solve")


def stages_by_parity(bag: str | None) -> dict | str:
    """Return {'even': {stage: ms summary}, 'odd': ...} of a recorded run's steps (StepOutcome stamps), or why not.

    For a run whose nodes boost only the even steps (``boost_steps:=even``): both halves ran on the same machine in
    the same minutes, interleaved step by step, so the machine's noise (steal above all) falls on both alike.
    """
    from ...io.bags import read_bag
    from ...runtime.latency import STAMPS, Stamps, time_to_seconds
    from ...runtime.topics import STEP_OUTCOME, absolute

    if not bag:
        return "not compared: the run was not recorded"
    outcomes = read_bag(bag).messages.get(absolute(STEP_OUTCOME), [])
    per: dict[str, dict[str, list[float]]] = {"even": {}, "odd": {}}
    for o in outcomes:
        st = Stamps(**{k: time_to_seconds(getattr(o, k)) for k in STAMPS}).stages()
        half = per["odd" if int(o.step) % 2 else "even"]
        for k in PAIRED_STAGES:
            if math.isfinite(st[k]):
                half.setdefault(k, []).append(st[k])
    return {half: {k: summary(np.array(v), 1e3, "ms") for k, v in stages.items()} for half, stages in per.items()}


def late_apex_shares(causes: dict, steps: int) -> dict:
    """Return the simulator's late apexes (later than the cause log's threshold): how many, how many of them the
    machine took from the spinning thread (STOLEN), and the rest's share of the steps: the stack's and the guest
    OS's. With that share at most 1 %, 99 % of the apexes were on time (within the threshold) except those whose
    lateness was mostly the hypervisor's."""
    late = sum(int(v.get("n", 0)) for v in causes.values())
    stolen = int(causes.get(STOLEN, {}).get("n", 0))
    return {"late": late, "stolen": stolen, "not_stolen_share_of_steps": (late - stolen) / steps if steps else None}


def judge_targets(out: dict) -> dict:
    """Return, per run of this invocation, each target that applies to it: the value, the limit and met or not."""
    rtt = out.get("transport_round_trip_after_idle_0.3s", {}).get("p99")
    verdicts: dict = {"limits": TARGETS, "floor": out.get("machine", {}).get("verdict", "not measured"),
                      "idle_round_trip_p99_ms": rtt}
    runs = {r.key: r for r in ROS_RUNS}
    for key, row in out.items():
        r = runs.get(run_key(key))  # a run and its repeats alike
        if r is None or not isinstance(row, dict) or r.sim_params.get("plant.engine"):
            continue
        stages = row.get("stages_ms", {})
        checks: dict = {}
        check = partial(_check, checks)
        if r.model == "2d" and r.controller in FAST_2D and rtt:
            check("latency_p99_over_idle_round_trip_p99", row.get("latency_p99_ms", 0.0) / rtt,
                  TARGETS["latency_p99_over_idle_round_trip_p99"])
            check("latency_max_over_idle_round_trip_p99", row.get("latency_max_ms", 0.0) / rtt,
                  TARGETS["latency_max_over_idle_round_trip_p99"])
        check("sim_timer_p99_ms", stages.get("sim_timer", {}).get("p99"), TARGETS["sim_timer_p99_ms"])
        in_controller = stages.get("in_controller", {}).get("p99")
        if r.model == "3d":
            check("in_controller_p99_ms", in_controller, TARGETS["in_controller_p99_ms_3d"])
        elif r.controller in FAST_2D:
            check("in_controller_p99_ms", in_controller, TARGETS["in_controller_p99_ms"])
        if r.controller == "nlqr-exact":
            check("latency_p99_ms", row.get("latency_p99_ms"), TARGETS["nlqr_exact_latency_p99_ms"])
        stack = row.get("during_the_run", {}).get("misses", {}).get("stack")
        check("stack_misses", stack, TARGETS["stack_misses"])
        checks["floor_during_run"] = _run_floor(row)
        verdicts[key] = checks
    return verdicts


def _run_floor(row: dict) -> str:
    """Return whether the machine stayed quiet during one run, from the steal share the run itself recorded (the
    floor before the runs can be quiet while the runs are not)."""
    steal = row.get("steal_share")
    if steal is None:
        return "not measured"
    return "quiet" if steal <= STEAL_NOISY else (f"noisy (the hypervisor stole {100 * steal:.1f} % of CPU time): "
                                                 "judge this run's latencies as ratios to the floor")


def _check(checks: dict, name: str, value, limit: float) -> None:
    """Put a target's value, limit and verdict into checks (nothing when the run did not measure it)."""
    if value is not None:
        checks[name] = {"value": round(float(value), 3), "limit": limit, "met": bool(value <= limit)}


def _solve_after_idle(name: str, models: str, n: int = 40, gap: float = 0.3) -> dict:
    """Return a controller's solve times (ms) back to back and after ``gap`` s of sleep, on the paper's conditions."""
    from ...control.factory import make_controller
    from ..evaluation import initial_conditions

    ctl = make_controller(name, models, PAPER_2D)
    ics = initial_conditions()
    states = iter([np.array(ics[i % len(ics)]) for i in range(3 * n + 10)])
    hot, cold = after_idle(lambda: ctl.solve(next(states), 0.14), n, gap)
    return {"back_to_back": summary(hot, 1e3, "ms"), "after_idle": summary(cold, 1e3, "ms"),
            "slowdown_p50": float(np.median(cold) / np.median(hot))}


def _floor_verdict(out: dict) -> dict:
    """Return whether the machine was quiet in this invocation, from the floor it measured."""
    m = out.get("machine_floor", {})
    freeze, steal = m.get("freeze_max_ms", 0.0), m.get("steal_share", 0.0)
    frozen = freeze >= FREEZE_THRESHOLD * 1e3
    quiet = not frozen and steal <= STEAL_NOISY
    noise = ([f"busy loop saw a {freeze:.0f} ms freeze"] if frozen else []) + (
        [f"the hypervisor stole {100 * steal:.1f} % of CPU time"] if steal > STEAL_NOISY else [])
    return {"quiet": quiet, "freeze_max_ms": freeze, "steal_share": steal,
            "verdict": "quiet: the targets apply as stated" if quiet else
            f"noisy ({'; '.join(noise)}): judge the latencies as ratios to the floor"}


#: The stages whose windows the scheduler trace looks into: the controller's own share, and the apex's way in.
TRACED_STAGES = {"sim_timer": ("apex_time", "apex_published"),
                 "in_controller": ("apex_received", "command_published"),
                 "dds_in": ("apex_published", "apex_received")}
#: The share of each stage's windows the trace calls slow: the slowest this fraction.
SLOWEST = 0.05


def _tracer(on: bool, path: str):
    """Return a SchedTrace to path when on, else a context that does nothing (yielding None)."""
    from contextlib import nullcontext

    from ..sched_trace import SchedTrace

    return SchedTrace(path) if on else nullcontext()


def _trace_shares(trace, bag: str | None, roles: dict[int, str]) -> dict | str:
    """Return, per traced stage, what ran on the cores in its slowest windows against the rest (or why not)."""
    from ...io.bags import read_bag
    from ...runtime.latency import time_to_seconds
    from ...runtime.topics import STEP_OUTCOME, absolute
    from ..sched_trace import comm_names, parse_switches, stage_shares

    if trace is None or not bag:
        return "not traced: no trace or no bag"
    with open(trace.out_path, encoding="ascii", errors="replace") as fh:
        runs = parse_switches(fh)
    outcomes = read_bag(bag).messages.get(absolute(STEP_OUTCOME), [])
    out: dict = {}
    for stage, (a, b) in TRACED_STAGES.items():
        windows = [(time_to_seconds(getattr(o, a)), time_to_seconds(getattr(o, b))) for o in outcomes]
        lengths = sorted(w[1] - w[0] for w in windows if np.isfinite(w[1] - w[0]))
        if not lengths:
            continue
        slow = lengths[min(len(lengths) - 1, int((1 - SLOWEST) * len(lengths)))]
        out[stage] = stage_shares(windows, runs, roles, trace.offset, slow, comm_names(runs))
    return out


def run(*, options: BenchOptions) -> dict:
    """Return the section's results for the options' steps, real-time factor and runs."""
    return bench_ros(options.ros_steps, options.ros_real_time_factor, options.ros_runs, options.ros_sched_trace)
