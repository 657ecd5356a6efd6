"""Benchmarks behind ``slip bench``: percentiles of repeated timings, baselines in the same run."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable

import numpy as np

from ..artifacts.files import default_models_dir
from ..physics.params import PAPER_2D, PAPER_THETA0


def timings(fn: Callable[[], object], repeat: int, warmup: int = 3) -> np.ndarray:
    """Return wall-clock durations (s) of ``repeat`` calls of fn after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeat)
    clock = time.perf_counter
    for i in range(repeat):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out


def summary(t: np.ndarray, scale: float = 1e6, unit: str = "us") -> dict:
    """Return {p50, p90, p99, max, mean, n, unit} of durations t scaled to the unit."""
    s = np.asarray(t) * scale
    return {"p50": float(np.percentile(s, 50)), "p90": float(np.percentile(s, 90)),
            "p99": float(np.percentile(s, 99)), "max": float(s.max()), "mean": float(s.mean()),
            "n": int(s.size), "unit": unit}


def bench_step(repeat: int = 2000, baseline_repeat: int = 30) -> dict:
    """Return timings of one exact 2D step, the 1080-point dataset and the scipy baseline."""
    from ..learning.datasets import paper_grid
    from ..physics.maps import step, step_batch
    from ..physics.reference import reference_step

    p = PAPER_2D
    x = (2.04, 1.038)
    u = PAPER_THETA0
    ours = timings(lambda: step(x, u, p), repeat)
    s, c = paper_grid()
    step_batch(s, c, p)  # compile / warm
    grid = timings(lambda: step_batch(s, c, p), 20, warmup=1)
    ctrl = (u, 0.0, p.stiffness, p.stiffness)
    base = timings(lambda: reference_step((0.0, x[0], 0.0, 0.0, x[1]), ctrl, p, rtol=1e-12, atol=1e-12),
                   baseline_repeat, warmup=1)
    # accuracy at equal footing: both against a 1e-13 reference on a sample of the grid
    rng = np.random.default_rng(0)
    res = step_batch(s, c, p)
    ok = np.flatnonzero(res.codes == 0)
    errs_ours, errs_base = [], []
    for i in rng.choice(ok, size=min(20, ok.size), replace=False):
        st = (0.0, s[i, 0], 0.0, 0.0, s[i, 1])
        cc = (c[i, 0], 0.0, p.stiffness, p.stiffness)
        _, ref = reference_step(st, cc, p, rtol=1e-13, atol=1e-13)
        _, b12 = reference_step(st, cc, p, rtol=1e-12, atol=1e-12)
        scale = np.abs(ref[[1, 4]])
        errs_ours.append(np.max(np.abs(res.apex[i, [1, 4]] - ref[[1, 4]]) / scale))
        errs_base.append(np.max(np.abs(b12[[1, 4]] - ref[[1, 4]]) / scale))
    so, sb = summary(ours), summary(base)
    return {
        "step_2d": so,
        "dataset_1080": summary(grid, 1.0, "s"),
        "baseline_solve_ivp_dop853_rtol1e-12": sb,
        "speedup_p50": sb["p50"] / so["p50"],
        "max_rel_error_ours": float(max(errs_ours)),
        "max_rel_error_baseline": float(max(errs_base)),
        "targets": {"step_2d_p50_us": 100.0, "dataset_1080_s": 2.0, "speedup": 20.0},
    }


SECTIONS: dict[str, Callable[[], dict]] = {"step": bench_step}


def format_section(name: str, res: dict) -> str:
    """Return a human-readable table of one bench section."""
    lines = [f"== {name}"]
    for k, v in res.items():
        if isinstance(v, dict) and "p50" in v:
            u = v["unit"]
            lines.append(f"  {k:44s} p50 {v['p50']:10.3f} {u}  p90 {v['p90']:10.3f}  p99 {v['p99']:10.3f}  "
                         f"max {v['max']:10.3f}  (n={v['n']})")
        elif isinstance(v, dict) and any(isinstance(x, dict) for x in v.values()):
            lines.extend("  " + ln for ln in format_section(k, v).splitlines())
        elif isinstance(v, float):
            lines.append(f"  {k:44s} {v:.4g}" if math.isfinite(v) else f"  {k:44s} {v}")
        else:
            lines.append(f"  {k:44s} {v}")
    return "\n".join(lines)


def bench_surrogate(repeat: int = 2000) -> dict:
    """Return per-point prediction time (us) in a batch of 64 and single-point call time per model."""

    from ..artifacts.surrogate import load_model

    models = default_models_dir()
    out: dict = {}
    rng = np.random.default_rng(0)
    u = rng.uniform(0.1, 1.0, (64, 1))
    for name, target in (("p2", 5.0), ("gp", 50.0), ("nn", 50.0)):
        m = load_model(name, models, PAPER_2D)
        batch = timings(lambda m=m: m.predict_controls([2.5, 1.075], u), repeat)
        single = timings(lambda m=m: m.predict_controls([2.5, 1.075], u[:1]), repeat)
        out[f"{name}_per_point_batch64"] = summary(batch / 64)
        out[f"{name}_single_call"] = summary(single)
        out[f"{name}_target_per_point_us"] = target
    return out


def _scipy_exact_baseline():
    """Return an exact-map NLQR using solve_ivp steps and scipy's bounded scalar minimiser (the baseline)."""
    from scipy.optimize import minimize_scalar

    from ..control.regulator import paper_regulator
    from ..physics.reference import reference_step

    reg = paper_regulator(PAPER_2D)
    lo, hi = reg.bounds[0]
    p = PAPER_2D

    def cost(state, th):
        f, nxt = reference_step((0.0, state[0], 0.0, 0.0, state[1]), (th, 0.0, p.stiffness, p.stiffness), p,
                                rtol=1e-12, atol=1e-12)
        if f != 0:
            return 1e6
        return float(reg.cost(nxt[[1, 4]][None, :], np.array([[th]]))[0])

    def solve(state):
        return minimize_scalar(lambda th: cost(state, th), bounds=(lo, hi), method="bounded",
                               options={"xatol": 1e-5}).x

    return solve


def bench_controller(repeat: int = 300, exact_repeat: int = 60, baseline_repeat: int = 5) -> dict:
    """Return solve-time percentiles (ms) per controller, with same-run baselines and ratios."""

    from ..control.factory import CONTROLLER_NAMES, make_controller
    from .evaluation import initial_conditions

    models = default_models_dir()
    ics = initial_conditions()
    rng = np.random.default_rng(0)
    out: dict = {}
    built = {}
    # every controller, and the exact search as the controller node runs it (solver_threads:=2)
    rows = [(n, n, 1) for n in CONTROLLER_NAMES] + [("nlqr-exact/2-threads", "nlqr-exact", 2)]
    for label, name, threads in rows:
        ctl = built[label] = make_controller(name, models, PAPER_2D, threads=threads)
        n = exact_repeat if name.startswith("nlqr-exact") or name == "nlqr-gp-kd" else repeat
        states = [np.array(ics[i]) for i in rng.integers(0, len(ics), n)]
        it = iter(states * 2)
        ctl.solve(states[0])
        t = timings(lambda ctl=ctl, it=it: ctl.solve(next(it), 0.14), n - 3)
        out[label] = summary(t, 1e3, "ms")
    law = built["deadbeat"].law
    out["deadbeat_law_read"] = summary(timings(lambda: law([2.5, 1.075]), 2000), 1e3, "ms")
    from ..learning.baselines import sklearn_p2_nlqr

    p2_base = sklearn_p2_nlqr()
    ex_base = _scipy_exact_baseline()
    out["baseline_p2_sklearn_grid_brent"] = summary(timings(lambda: p2_base(np.array([2.5, 1.075])), 200), 1e3, "ms")
    out["baseline_exact_solve_ivp_brent"] = summary(
        timings(lambda: ex_base(np.array([2.5, 1.075])), baseline_repeat, warmup=1), 1e3, "ms")
    out["ratio_p2_baseline_over_ours_p50"] = out["baseline_p2_sklearn_grid_brent"]["p50"] / out["nlqr-p2"]["p50"]
    out["ratio_exact_baseline_over_ours_p50"] = (out["baseline_exact_solve_ivp_brent"]["p50"]
                                                / out["nlqr-exact"]["p50"])
    out["targets_p99_ms"] = {"nlqr-p2": 0.3, "nlqr-gp": 3.0, "nlqr-nn": 3.0, "nlqr-exact": 20.0,
                             "deadbeat_law_read": 0.1}
    return out


def _fixed_work(data: np.ndarray) -> float:
    """A fixed amount of work touching memory (sort 20,000 numbers) and the interpreter (5,000 additions)."""
    acc = 0
    for i in range(5000):
        acc += i
    return float(np.sort(data)[0]) + acc


def after_idle(fn: Callable[[], object], n: int, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Return the durations (s) of fn() back to back and after ``gap`` s of sleep each, n of each."""
    fn()
    hot = timings(fn, n)
    cold = np.empty(n)
    for i in range(n):
        time.sleep(gap)
        t = time.perf_counter()
        fn()
        cold[i] = time.perf_counter() - t
    return hot, cold


def _udp_echo(sock) -> None:
    while True:
        data, addr = sock.recvfrom(64)
        sock.sendto(data, addr)
        if data == b"q":
            return


def bench_machine(seconds: float = 20.0, tasks: int = 100, gap: float = 0.3) -> dict:
    """Return this machine's real-time floor without ROS: scheduler freezes seen by a busy loop
    (count per minute above 5/20/50/100 ms), a fixed piece of work back to back and after a gait-like
    idle gap (and the slowdown), and a raw UDP loopback round trip after the same gap (all ms)."""
    import multiprocessing
    import socket

    from ..sweeps.progress import progress as tqdm

    gaps = []
    t0 = last = time.perf_counter()
    while last - t0 < seconds:
        t = time.perf_counter()
        if t - last > 0.002:
            gaps.append(t - last)
        last = t
    g = np.array(gaps) * 1e3
    per_min = 60.0 / seconds
    out: dict = {"busy_loop_seconds": seconds,
                 "freezes_per_minute": {f">{b}ms": float((g > b).sum() * per_min) for b in (5, 20, 50, 100)},
                 "freeze_max_ms": float(g.max()) if g.size else 0.0,
                 "frozen_share": float(g.sum() / (seconds * 1e3))}
    # the same work back to back and after the gait's idle gap: caches and the CPU go cold while it sleeps
    data = np.random.default_rng(0).random(20_000)
    hot, cold = after_idle(lambda: _fixed_work(data), tasks, gap)
    out["fixed_work_back_to_back"] = summary(hot, 1e3, "ms")
    out[f"fixed_work_after_idle_{gap}s"] = summary(cold, 1e3, "ms")
    out["after_idle_slowdown_p50"] = float(np.median(cold) / np.median(hot))
    srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    srv.bind(("127.0.0.1", 0))
    echo = multiprocessing.get_context("fork").Process(target=_udp_echo, args=(srv,), daemon=True)
    echo.start()
    cli = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cli.settimeout(5.0)
    rtt = np.empty(tasks)
    try:
        for i in tqdm(range(tasks), desc="UDP round trip after idle", unit="ping"):
            time.sleep(gap)
            t = time.perf_counter()
            cli.sendto(b"x", srv.getsockname())
            cli.recvfrom(64)
            rtt[i] = time.perf_counter() - t
        cli.sendto(b"q", srv.getsockname())
    finally:
        echo.join(2.0)
        if echo.is_alive():
            echo.terminate()
        srv.close()
        cli.close()
    out[f"udp_round_trip_after_idle_{gap}s"] = summary(rtt, 1e3, "ms")
    return out


SECTIONS["machine"] = bench_machine


def _cpu_seconds(pid: int) -> float:
    """Return user + system CPU time (s) used so far by process pid (Linux /proc)."""
    import os

    with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _recording_ab(models: str, tmp: str, steps: int = 500, pairs: int = 3) -> dict:
    """Return latency percentiles (ms) with the recorder on and off, from alternating lockstep runs
    (no idle gaps, so the comparison is not drowned by the machine's wake-up tail)."""
    import json
    import os

    from ..io.launcher import run_demo

    lat: dict[bool, list[float]] = {True: [], False: []}
    for i in range(pairs):
        for rec in (True, False):
            run_dir = os.path.join(tmp, f"ab_{i}_{int(rec)}")
            run_demo({"run_id": f"bench-ab-{i}-{int(rec)}", "controller": "nlqr-p2", "model": "2d", "steps": steps,
                      "initial_vx": 2.5, "initial_z": 1.075, "models_dir": models, "record": rec, "lockstep": True,
                      "bags_dir": os.path.join(tmp, "bags"), "run_dir": run_dir, "timeout": 600.0,
                      "sim_params": {"perturb_every": 5, "perturb_std_vx": 0.05, "perturb_std_z": 0.005}},
                     progress=True)
            with open(os.path.join(run_dir, "sim_summary.json"), encoding="utf-8") as fh:
                lat[rec].extend(json.load(fh)["latency_ms_last"][-steps:])
    out = {}
    for rec in (True, False):
        v = np.array(lat[rec])
        out["record" if rec else "no-record"] = {f"p{q}": float(np.percentile(v, q)) for q in (50, 90, 99)} | {
            "n": int(v.size)}
    out["delta_ms"] = {q: out["record"][q] - out["no-record"][q] for q in ("p50", "p90", "p99")}
    return out


def bench_ros(args=None) -> dict:
    """Return real-time end-to-end latency over ROS 2 for nlqr-p2 and nlqr-exact, the transport floor,
    recording on vs off, and SingleThreaded vs Events executor (separate processes, real DDS)."""
    import json
    import os
    import subprocess
    import tempfile

    from ..io.launcher import find_executable, ros_args, run_demo

    steps = getattr(args, "ros_steps", None) or 1000
    rtf = getattr(args, "ros_real_time_factor", None) or 1.0
    models = default_models_dir()
    tmp = tempfile.mkdtemp(prefix="slip-bench-ros-")
    out: dict = {"steps_per_run": steps, "real_time_factor": rtf}
    out["machine_floor"] = bench_machine()  # the same floor without ROS, in the same run
    # transport floor: ping-pong between two processes, back to back and with the idle gaps of a gait,
    # with the pong spun by the SingleThreadedExecutor and by rclpy's EventsExecutor
    for ex, busy, configs in (("single", False, (("transport_round_trip", 1000, 0.0),
                                                 ("transport_round_trip_after_idle_0.3s", 100, 0.3))),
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
    wanted = getattr(args, "ros_runs", None)
    runs = ROS_RUNS if not wanted else tuple(r for r in ROS_RUNS if r[0] in wanted.split(",")
                                             or r[1] in wanted.split(","))
    for key, ctl, model, ctl_params, rec in runs:
        opts = {"run_id": f"bench-{key.replace('/', '-')}", "controller": ctl, "model": model, "steps": steps,
                "initial_vx": 2.5 if model == "2d" else 8.2215, "initial_z": 1.075 if model == "2d" else 0.886,
                "models_dir": models, "record": rec, "bags_dir": os.path.join(tmp, "bags"),
                "run_dir": os.path.join(tmp, key.replace("/", "_")), "real_time_factor": rtf, "timeout": 7200.0,
                "controller_params": dict(ctl_params),
                "sim_params": {"spin": ctl_params.get("spin", "busy_poll"), "perturb_every": 5,
                               "perturb_std_vx": 0.05, "perturb_std_z": 0.005, **SIM_OVERRIDES.get(key, {})}}
        freezes_file = os.path.join(tmp, f"freezes_{key.replace('/', '_')}.json")
        probe = subprocess.Popen([sys.executable, "-m", "slip_core.reports.freeze_probe", freezes_file])
        try:
            s = run_demo(opts, progress=True)
        finally:
            probe.terminate()
            probe.wait(timeout=30)
        row = {k: s[k] for k in ("steps", "falls", "deadline_misses", "machine_stall_misses", "fallbacks",
                                 "latency_p50_ms", "latency_p99_ms", "latency_max_ms", "timer_lateness_p99_ms",
                                 "timer_lateness_max_ms", "transport_margin_ms")}
        row["stages_ms"] = s.get("stages", {})
        row["in_node_solve_p50_ms"] = s.get("stages", {}).get("solve", {}).get("p50")
        row["during_the_run"] = _misses_against_freezes(s.get("bag"), freezes_file)
        out[key] = row
    # the same solves outside ROS, in this invocation: the in-node solve against the bench's (back to back),
    # and against the same solve after the gait's idle gap (what the machine alone does to it)
    bench_solve = bench_controller(repeat=300)
    idle = {name: _solve_after_idle(name, models) for name in sorted({r[1] for r in runs if r[2] == "2d"})}
    out["solve_after_idle_0.3s"] = idle
    rtt_idle = out.get("transport_round_trip_after_idle_0.3s", {}).get("p99")
    for key, ctl, model, ctl_params, _ in runs:
        row = out[key]
        threads = int(ctl_params.get("solver_threads", 2))
        bench_key = "nlqr-exact/2-threads" if ctl == "nlqr-exact" and threads == 2 else ctl
        b = bench_solve.get(bench_key, {}).get("p50") if model == "2d" else None
        if b and row.get("in_node_solve_p50_ms"):
            row["in_node_over_bench_solve_p50"] = row["in_node_solve_p50_ms"] / b
            row["in_node_over_solve_after_idle_p50"] = row["in_node_solve_p50_ms"] / idle[ctl]["after_idle"]["p50"]
        if rtt_idle and row.get("latency_p99_ms"):
            row["latency_p99_over_idle_round_trip_p99"] = row["latency_p99_ms"] / rtt_idle
    if "nlqr-p2/busy_poll/record" in out and "nlqr-p2/busy_poll/no-record" in out:
        out["recording_latency_p99_delta_ms"] = (out["nlqr-p2/busy_poll/record"]["latency_p99_ms"]
                                                 - out["nlqr-p2/busy_poll/no-record"]["latency_p99_ms"])
    out["targets"] = {"latency_p99_ms": {"nlqr-p2": 2.0, "nlqr-nn": 2.0, "deadbeat": 2.0, "nlqr-exact": 15.0},
                      "in_node_over_bench_solve_p50": 1.5, "nlqr-p2 latency_p99_over_idle_round_trip_p99": 3.0,
                      "controller_misses": 0}
    return out


def _solve_after_idle(name: str, models: str, n: int = 40, gap: float = 0.3) -> dict:
    """Return a controller's solve times (ms) back to back and after ``gap`` s of sleep, on the paper's conditions."""
    from ..control.factory import make_controller
    from .evaluation import initial_conditions

    ctl = make_controller(name, models, PAPER_2D)
    ics = initial_conditions()
    states = iter([np.array(ics[i % len(ics)]) for i in range(3 * n + 10)])
    hot, cold = after_idle(lambda: ctl.solve(next(states), 0.14), n, gap)
    return {"back_to_back": summary(hot, 1e3, "ms"), "after_idle": summary(cold, 1e3, "ms"),
            "slowdown_p50": float(np.median(cold) / np.median(hot))}


def _misses_against_freezes(bag: str | None, freezes_file: str) -> dict:
    """Return the freeze probe's view of a run and whose each deadline miss was (the machine's or the stack's)."""
    from ..io.bags import read_bag
    from ..runtime.latency import time_to_seconds
    from ..runtime.topics import APEX_STATE, STEP_OUTCOME, absolute
    from .freeze_probe import FREEZE_THRESHOLD, attribute_misses, read_freezes

    try:
        freezes = read_freezes(freezes_file)
    except (OSError, ValueError, KeyError) as e:  # the probe died: say so, keep the run's figures
        return {"probe": f"no probe output ({type(e).__name__}: {e})"}
    out = {"probe_freezes": len(freezes), "probe_freeze_max_ms": max(((f.end - f.start) * 1e3 for f in freezes),
                                                                     default=0.0),
           "freeze_threshold_ms": FREEZE_THRESHOLD * 1e3}
    if bag:
        msgs = read_bag(bag).messages
        apexes = {int(a.step): a for a in msgs.get(absolute(APEX_STATE), [])}
        missed = [int(o.step) for o in msgs.get(absolute(STEP_OUTCOME), []) if o.deadline_missed]
        # a missed step's outcome carries no stamps: its window is the apex's, physical time to deadline
        windows = [(time_to_seconds(apexes[k].apex_time), time_to_seconds(apexes[k].deadline)) for k in missed
                   if k in apexes]
        out["misses"] = attribute_misses(windows, freezes)
        out["missed_steps"] = missed
    return out


#: The real-time runs of the ros section: key, controller, model, controller parameters, record.
#: The first five are the A/Bs against the defaults: the spin (busy poll vs blocking), the answer path (inline
#: vs worker), keep-warm (the default) against a cold solver and a single warm-up solve, and recording; the
#: simulator's command window (at the earliest recent answer, the default, vs at the apex) and the exact search
#: on two threads (the default) vs one, with nlqr-exact.
ROS_RUNS = (
    ("nlqr-p2/busy_poll/record", "nlqr-p2", "2d", {"spin": "busy_poll"}, True),
    ("nlqr-p2/blocking/record", "nlqr-p2", "2d", {"spin": "blocking"}, True),
    ("nlqr-p2/worker/record", "nlqr-p2", "2d", {"spin": "busy_poll", "answer": "worker"}, True),
    ("nlqr-p2/warm-up-once/record", "nlqr-p2", "2d", {"spin": "busy_poll", "keep_warm": False, "warm_up": True},
     True),
    ("nlqr-p2/cold/record", "nlqr-p2", "2d", {"spin": "busy_poll", "keep_warm": False}, True),
    ("nlqr-p2/busy_poll/no-record", "nlqr-p2", "2d", {"spin": "busy_poll"}, False),
    ("nlqr-nn/busy_poll/record", "nlqr-nn", "2d", {"spin": "busy_poll"}, True),
    ("deadbeat/busy_poll/record", "deadbeat", "2d", {"spin": "busy_poll"}, True),
    ("nlqr-exact/busy_poll/record", "nlqr-exact", "2d", {"spin": "busy_poll"}, True),
    ("nlqr-exact/window-at-apex/record", "nlqr-exact", "2d", {"spin": "busy_poll"}, True),
    ("nlqr-exact/one-thread/record", "nlqr-exact", "2d", {"spin": "busy_poll", "solver_threads": 1}, True),
    ("deadbeat-3d/busy_poll/record", "deadbeat", "3d", {"spin": "busy_poll"}, True))


#: Simulator parameters of the runs that A/B a simulator setting against its default.
SIM_OVERRIDES = {"nlqr-exact/window-at-apex/record": {"command_window": "apex"}}


def _floor_verdict(out: dict) -> dict:
    """Return whether the machine was quiet in this invocation, from the floor it measured."""
    m = out.get("machine_floor", {})
    freeze = m.get("freeze_max_ms", 0.0)
    quiet = freeze < 5.0
    return {"quiet": quiet, "freeze_max_ms": freeze,
            "verdict": "quiet: the targets apply as stated" if quiet else
            f"freezing (busy loop saw a {freeze:.0f} ms freeze): judge the latencies as ratios to the floor"}


def bench_recording() -> dict:
    """Return the recorder's effect on end-to-end latency (ms), from alternating lockstep runs."""
    import tempfile

    models = default_models_dir()
    return _recording_ab(models, tempfile.mkdtemp(prefix="slip-bench-rec-"))


SECTIONS.update({"surrogate": bench_surrogate, "controller": bench_controller, "ros": bench_ros,
                 "recording": bench_recording})


def bench_deadbeat3d(repeat: int = 300) -> dict:
    """Return timings (ms) of the 3D law read, the run-time controller and the full Newton solve."""

    from ..artifacts.laws import LAW_BOX
    from ..control.deadbeat3d import Deadbeat3D, DeadbeatController3D

    models = default_models_dir()
    ctl = DeadbeatController3D.from_dir(models)
    db = Deadbeat3D()
    rng = np.random.default_rng(0)
    states = []
    for _ in range(repeat + 10):
        x = db.x_star.copy()
        x[[1, 2, 3, 4]] += rng.uniform(LAW_BOX[:, 0] * 0.6, LAW_BOX[:, 1] * 0.6)
        states.append(x)
    it1, it2, it3 = iter(states), iter(states), iter(states[:40])
    out = {"law_read": summary(timings(lambda: ctl.law(next(it1)), repeat), 1e3, "ms")}

    def run_ctl():
        ctl.reset()
        ctl.solve(next(it2), 0.03)

    out["controller_law_plus_newton_polish"] = summary(timings(run_ctl, repeat), 1e3, "ms")
    ok_t, fail_t = [], []
    for x in states[:60]:
        t0 = time.perf_counter()
        s = db.solve(x, "E1s", "trajectory", budget=0.050)
        (ok_t if s.ok else fail_t).append(time.perf_counter() - t0)
    out["full_newton_continuation_E1s_solved"] = summary(np.array(ok_t), 1e3, "ms")
    out["full_newton_continuation_solved_share"] = len(ok_t) / 60
    if fail_t:
        out["full_newton_continuation_failed_max_ms"] = 1e3 * max(fail_t)
    del it3
    out["targets_p99_ms"] = {"law_read": 0.2, "full_newton_continuation": 50.0}
    return out


SECTIONS["deadbeat3d"] = bench_deadbeat3d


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

    from ..io.launcher import ros_args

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
            "try:\n    from slip_core.control.factory import make_controller\n"
            "    from slip_core.physics.params import PAPER_2D\n"
            "except ImportError:\n    from slip_core.controllers import make_controller\n"
            "    from slip_core.params import PAPER_2D\n"
            f"make_controller({name!r}, {models!r}, PAPER_2D)\n"
            f"off = {OFFLINE_MODULES!r}\n"
            "bad = sorted({o for o in off for m in sys.modules if m == o or m.startswith(o + '.')})\n"
            "print(json.dumps({'modules': len(sys.modules), 'offline_modules_loaded': bad}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    if r.returncode:
        raise RuntimeError(f"import closure of {name}: {r.stderr.strip().splitlines()[-1:]}")
    return json.loads(r.stdout)


def bench_startup(args=None) -> dict:
    """Return the controller node's time from process start to 'ready' (median of runs) and its import closure.

    With ``--startup-baseline TREE`` (a checkout of another commit) the baseline tree is timed in
    the same invocation, runs alternating, and the ratio after/before is given per controller.
    """
    models = default_models_dir()
    runs = getattr(args, "startup_runs", None) or 5
    baseline = getattr(args, "startup_baseline", None)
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


SECTIONS["startup"] = bench_startup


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


def bench_soak(args=None) -> dict:
    """Return per node RSS at start and end and CPU per step in the first and last thousand steps of a
    long lockstep run (recorded), and the bag's bytes per step: a long run must cost what a short one does."""
    import os
    import tempfile

    from ..io.launcher import process_usage, run_demo

    steps = getattr(args, "soak_steps", None) or 10_000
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


SECTIONS["soak"] = bench_soak
#: The sections that start ROS 2 processes (minutes): run only when asked for by name.
ROS_SECTIONS = ("ros", "recording", "startup", "soak")


def bench_sweep(args=None) -> dict:
    """Return the sweep engine's throughput: states/s with 1 and 2 workers, its overhead against a direct
    step_batch loop in one process, the time for 10^3..10^5 states, and the exact-NLQR basin's cost per state."""
    import os

    from ..learning.datasets import simulate
    from ..physics.maps import step_batch
    from ..sweeps.basin import Axis, BasinSpec, basin_chunk
    from ..sweeps.engine import Engine

    p = PAPER_2D
    rng = np.random.default_rng(0)
    n_max = 100_000
    states = np.column_stack([rng.uniform(0.5, 5.0, n_max), rng.uniform(0.95, 1.15, n_max)])
    thetas = rng.uniform(np.radians(5), np.radians(60), (n_max, 1))
    chunk = 4096  # simulate()'s default: one task per 4096 states
    out: dict = {"load_average_before": list(os.getloadavg()), "chunk": chunk}

    def direct(n: int) -> float:
        t0 = time.perf_counter()
        for a in range(0, n, chunk):
            step_batch(states[a:a + chunk], thetas[a:a + chunk], p, parallel=False)
        return time.perf_counter() - t0

    def on(engine: Engine, n: int) -> float:
        t0 = time.perf_counter()
        simulate(states[:n], thetas[:n], ("touchdown_angle",), p, "bench", progress=False, chunk=chunk,
                 engine=engine)
        return time.perf_counter() - t0

    direct(chunk)  # compile
    n = n_max
    t_direct = min(direct(n) for _ in range(3))
    rates = {}
    for w in (1, 2):
        with Engine(workers=w) as e:
            on(e, 2 * chunk * w)  # the workers import slip_core and load the kernels
            t = min(on(e, n) for _ in range(3))
            rates[w] = n / t
            out[f"states_per_s_{w}_worker{'s' if w > 1 else ''}"] = round(n / t)
            if w == 1:
                out["engine_overhead_vs_direct_pct"] = round(100.0 * (t - t_direct) / t_direct, 1)
            if w == 2:
                out["seconds_for_states"] = {str(k): round(min(on(e, k) for _ in range(3)), 3)
                                             for k in (1_000, 10_000, 100_000)}
                # the exact-NLQR basin: seconds per state (10 steps) on these workers
                spec = BasinSpec(("nlqr-exact",), Axis(0.5, 5.0, 16), Axis(0.95, 1.15, 8), steps=10, chunk=16)
                from ..artifacts.bundle import ModelBundle

                bundle = ModelBundle.from_dir(default_models_dir())
                e.run(basin_chunk, [("nlqr-exact", 0)], context=(bundle, spec), progress=False)  # warm
                t0 = time.perf_counter()
                e.run(basin_chunk, [("nlqr-exact", i) for i in range(8)], context=(bundle, spec), progress=False)
                per_state = (time.perf_counter() - t0) * 2 / spec.n_states  # core-seconds per state
                out["nlqr_exact_basin_core_s_per_state"] = round(per_state, 4)
                out["estimate_200x200_exact_basin_minutes"] = {str(c): round(40_000 * per_state / c / 60, 1)
                                                                for c in (1, 2, 8, 32, 128)}
    out["direct_step_batch_states_per_s"] = round(n / t_direct)
    out["scaling_2_over_1"] = round(rates[2] / rates[1], 3)
    s = out["seconds_for_states"]
    out["us_per_state_at"] = {k: round(1e6 * v / int(k), 2) for k, v in s.items()}
    ns, ts = np.array([int(k) for k in s], float), np.array(list(s.values()))
    slope, intercept = np.polyfit(ns, ts, 1)  # time = fixed cost + per-state cost x states
    out["linear_fit"] = {"fixed_s": round(float(intercept), 4), "us_per_state": round(1e6 * float(slope), 3),
                         "max_residual_pct": round(float(np.max(np.abs(ts - (intercept + slope * ns)) / ts)) * 100, 1)}
    out["targets"] = {"scaling_2_over_1": ">= 1.8", "engine_overhead_vs_direct_pct": "<= 10",
                      "seconds_for_states": "linear in the states"}
    return out


SECTIONS["sweep"] = bench_sweep
