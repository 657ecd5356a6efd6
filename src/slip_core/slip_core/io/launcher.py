"""Local launcher: start the installed node executables as separate processes (no ROS import).

``ros2 launch slip_bringup demo.launch.py`` does the same on a full ROS 2 install; this is the
launcher for machines without launch/ros2cli (ROS 2 from PyPI).  Executables are found where
``ros2 run`` looks: ``<prefix>/lib/<package>/<executable>`` for each prefix in AMENT_PREFIX_PATH.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from ..runtime.progress_file import read_progress
from ..runtime.topics import normalize_namespace, recording_regex


def find_executable(package: str, executable: str) -> str:
    """Return the path of an installed node executable (FileNotFoundError with a hint if absent)."""
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if not prefix:
            continue
        path = os.path.join(prefix, "lib", package, executable)
        if os.access(path, os.X_OK):
            return path
    raise FileNotFoundError(f"{package}/{executable} not found on AMENT_PREFIX_PATH; "
                            "run ros2_ws/bootstrap and `source ros2_ws/env.sh`")


def ros_args(params: dict, namespace: str = "") -> list[str]:
    """Return ['--ros-args', ('-r', '__ns:=/ns',) '-p', 'k:=v', ...] for a parameter dict and a namespace."""
    out = ["--ros-args"]
    ns = normalize_namespace(namespace)
    if ns:
        out += ["-r", f"__ns:={ns}"]
    for k, v in params.items():
        if isinstance(v, bool):
            v = "true" if v else "false"
        elif isinstance(v, str):
            v = "'" + v.replace("'", "''") + "'"  # a YAML single-quoted string: stays a string
        out += ["-p", f"{k}:={v}"]
    return out


@dataclass
class Proc:
    """A started node process and its log file."""

    name: str
    popen: subprocess.Popen
    log: str


#: How a launch places its nodes in sessions (``Launch.sessions``).
NODE_SESSIONS = ("shared", "own")


@dataclass
class Launch:
    """A set of node processes started together and stopped together."""

    run_dir: str
    procs: list[Proc] = field(default_factory=list)
    namespace: str = ""  # every node of the launch runs in it ('' = the root)
    #: "shared": each node in its own process group inside the launcher's session, as ``ros2 launch`` starts
    #: them. With the kernel's autogroup on (``/proc/sys/kernel/sched_autogroup_enabled``), a session is one
    #: scheduling group: the recorder's SCHED_IDLE then ranks it below the nodes. "own": a session per node
    #: (the default until session 24), where each node's group competes as an equal and SCHED_IDLE inside it
    #: does not reach past it.
    sessions: str = "shared"

    def __post_init__(self) -> None:
        if self.sessions not in NODE_SESSIONS:
            raise ValueError(f"node sessions: expected one of {', '.join(NODE_SESSIONS)}, got {self.sessions!r}")

    def start(self, name: str, package: str, executable: str, params: dict, env: dict | None = None) -> Proc:
        """Start one node executable with parameters; its output goes to <run_dir>/<name>.log."""
        os.makedirs(self.run_dir, exist_ok=True)
        log = os.path.join(self.run_dir, f"{name}.log")
        fh = open(log, "w", encoding="utf-8")  # noqa: SIM115 - closed with the process
        p = subprocess.Popen([find_executable(package, executable), *ros_args(params, self.namespace)], stdout=fh,
                             stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env or os.environ.copy(),
                             **({"start_new_session": True} if self.sessions == "own" else {"process_group": 0}))
        proc = Proc(name, p, log)
        self.procs.append(proc)
        return proc

    def stop(self, timeout: float = 10.0) -> None:
        """Send SIGINT to every process still running, then SIGKILL after timeout."""
        for p in self.procs:
            if p.popen.poll() is None:
                p.popen.send_signal(signal.SIGINT)
        end = time.monotonic() + timeout
        for p in self.procs:
            try:
                p.popen.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.popen.kill()
                p.popen.wait()

    def tail(self, name: str, lines: int = 8) -> str:
        """Return the last lines of a process's log."""
        p = next(p for p in self.procs if p.name == name)
        with open(p.log, encoding="utf-8", errors="replace") as fh:
            return "".join(fh.readlines()[-lines:])


def exited(launch: Launch) -> str:
    """Return '<name> exited with status N: <its last log line>' for the first process of launch that has ended,
    else ''."""
    for p in launch.procs:
        if p.popen.poll() is not None:
            last = (launch.tail(p.name).strip().splitlines() or ["(no output)"])[-1]
            return f"{p.name} exited with status {p.popen.returncode}: {last}"
    return ""


def wait_for_file(path: str, launch: Launch, timeout: float) -> None:
    """Wait until path exists (a node's readiness marker); raise if a process died or time ran out."""
    end = time.monotonic() + timeout
    while not os.path.exists(path):
        if gone := exited(launch):
            raise RuntimeError(gone)
        if time.monotonic() > end:
            raise RuntimeError(f"timed out waiting for {os.path.basename(path)}")
        time.sleep(0.05)


def read_json(path: str) -> dict:
    """Return the JSON document at path, or {} if it is missing or unreadable."""
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, json.JSONDecodeError):
        return {}


def drive_lifecycle(launch: Launch, name: str, node: str, transitions: tuple[str, ...], timeout: float) -> None:
    """Drive a managed node through transitions (slip_lifecycle); RuntimeError naming the node's reason if one fails.

    A process of the launch that ends meanwhile (a node that died before its lifecycle services came up) ends
    the wait at once with its status and last log line, rather than after ``timeout`` s of asking a dead node.
    """
    life = subprocess.Popen([find_executable("slip_bringup", "slip_lifecycle"), node, *transitions],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    end = time.monotonic() + timeout
    while life.poll() is None:
        gone = exited(launch)
        if gone or time.monotonic() > end:
            life.kill()
            life.communicate()
            raise RuntimeError(f"{name} did not become active: {gone or f'no answer in {timeout:g} s'}")
        time.sleep(0.05)
    _, err = life.communicate()
    if life.returncode != 0:
        time.sleep(0.2)  # let the node's log reach its file
        why = [ln for ln in launch.tail(name, 40).splitlines() if "refusing" in ln or "ERROR" in ln]
        raise RuntimeError(f"{name} did not become active ({(err.strip() or 'lifecycle failed')}): "
                           f"{why[-1].strip() if why else launch.tail(name, 1).strip()}")


def run_demo(opts: dict, progress: bool = True, monitor: Callable[[int, Launch], None] | None = None) -> dict:
    """Run simulator + controller (+ recorder) for opts['steps'] steps; return the summary.

    ``monitor(steps_done, launch)`` is called at every poll (5 Hz) while the simulator runs.
    """
    run_id = opts["run_id"]
    run_dir = opts["run_dir"]
    ns = normalize_namespace(opts.get("namespace", ""))
    launch = Launch(run_dir, namespace=ns, sessions=opts.get("node_sessions", "shared"))
    sim_summary = os.path.join(run_dir, "sim_summary.json")
    ctl_summary = os.path.join(run_dir, "controller_summary.json")
    progress_path = os.path.join(run_dir, "progress")
    bag = None
    interrupted = False
    try:
        if opts.get("record", True):
            from .bags import unique_bag_dir

            bag = unique_bag_dir(opts["bags_dir"], run_id)
            launch.start("recorder", "slip_bringup", "slip_recorder",
                         {"bag_dir": bag, "run_id": run_id, "run_parameters": json.dumps(opts, sort_keys=True),
                          "models_dir": opts["models_dir"], "ready_path": os.path.join(run_dir, "recorder_ready"),
                          "topic_regex": recording_regex(ns), **opts.get("recorder_params", {})})
        launch.start("controller", "slip_controller_node", "slip_controller",
                     {"controller": opts["controller"], "model": opts["model"], "models_dir": opts["models_dir"],
                      "summary_path": ctl_summary, "autostart": False,
                      **opts.get("controller_params", {})})
        # a managed node: configure (load, verify, warm up) and activate it; no simulator until it is active
        drive_lifecycle(launch, "controller", f"{ns}/slip_controller", ("configure", "activate"),
                        opts.get("wait_for_controller", 30.0) + 60.0)
        if bag:
            wait_for_file(os.path.join(run_dir, "recorder_ready"), launch, opts.get("wait_for_controller", 30.0))
        sim = launch.start("sim", "slip_sim_node", "slip_sim",
                           {"model": opts["model"], "run_id": run_id, "steps": opts["steps"],
                            "initial_vx": opts["initial_vx"], "initial_z": opts["initial_z"],
                            "real_time_factor": opts.get("real_time_factor", 1.0),
                            "lockstep": opts.get("lockstep", False), "summary_path": sim_summary,
                            "progress_path": progress_path, "expected_subscribers": 2 if bag else 1,
                            "wait_for_controller": opts.get("wait_for_controller", 30.0),
                            **opts.get("sim_params", {})})
        # the controller must come up (or refuse) before the simulator gives up waiting for it
        t_end = time.monotonic() + opts.get("timeout", 600.0)
        last = -1
        from ..sweeps.progress import progress as progress_bar  # the demo's bar: not on the nodes' path

        with progress_bar(total=opts["steps"], desc=f"demo {opts['controller']}", unit="step",
                          enabled=progress) as bar:
            while sim.popen.poll() is None:
                for p in launch.procs:
                    if p.name != "sim" and p.popen.poll() not in (None, 0) and not opts.get("allow_exit"):
                        last_line = (launch.tail(p.name).strip().splitlines() or ["(no output)"])[-1]
                        raise RuntimeError(f"{p.name} exited with status {p.popen.returncode}: {last_line}")
                if time.monotonic() > t_end:
                    raise RuntimeError("demo timed out")
                n = read_progress(progress_path)
                if monitor is not None:
                    monitor(n, launch)
                if n > last:
                    bar.update(n - max(last, 0))
                    last = n
                time.sleep(0.2)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        launch.stop()
    s = read_json(sim_summary)
    c = read_json(ctl_summary)
    if not s:
        raise RuntimeError("the simulator wrote no summary; its log ends with:\n" + launch.tail("sim"))
    fl = lambda v: None if v in (None, "nan") else float(v)  # noqa: E731
    return {
        "run_id": run_id, "controller": opts["controller"], "model": opts["model"], "interrupted": interrupted,
        "steps": s.get("steps"), "falls": s.get("falls"), "deadline_misses": s.get("deadline_misses"),
        "fallbacks": s.get("fallbacks", 0) + int(c.get("fallbacks", 0) or 0),
        "sim_fallbacks": s.get("fallbacks"), "controller_fallbacks": int(c.get("fallbacks", 0) or 0),
        "rejected": s.get("rejected"), "late_commands": s.get("late_commands"),
        "solve_p50_ms": fl(c.get("solve_p50_ms")), "solve_p99_ms": fl(c.get("solve_p99_ms")),
        "latency_p50_ms": s.get("latency_p50_ms"), "latency_p99_ms": s.get("latency_p99_ms"),
        "latency_p99.9_ms": s.get("latency_p99.9_ms"), "latency_max_ms": s.get("latency_max_ms"),
        "controller_latency_p99_ms": fl(c.get("latency_p99_ms")),
        "machine_stall_misses": s.get("machine_stall_misses", 0),
        "timer_lateness_p99_ms": s.get("timer_lateness_p99_ms"),
        "timer_lateness_max_ms": s.get("timer_lateness_max_ms"),
        "transport_margin_ms": fl(c.get("transport_margin_ms")),
        "stages": s.get("stages", {}),
        "late_apex_causes": s.get("late_apex_causes", {}), "sim_callbacks_ms": s.get("callbacks_ms", {}),
        "controller_late_apex_causes": c.get("late_apex_causes", {}),
        "controller_callbacks_ms": c.get("callbacks_ms", {}),
        "sim_callbacks_off_cpu_ms": s.get("callbacks_off_cpu_ms", {}),
        "controller_callbacks_off_cpu_ms": c.get("callbacks_off_cpu_ms", {}),
        "sim_callbacks_preempted_ms": s.get("callbacks_preempted_ms", {}),
        "controller_callbacks_preempted_ms": c.get("callbacks_preempted_ms", {}),
        "sim_deferred_ticks": s.get("deferred_ticks", {}), "controller_deferred_ticks": c.get("deferred_ticks", {}),
        "overruns": {k[len("overruns_"):]: int(v) for k, v in c.items() if k.startswith("overruns_")},
        "controller_apexes_in_poll_window": c.get("apexes_in_poll_window"),
        "controller_poll_ms_per_apex": fl(c.get("poll_ms_per_apex")),
        "announced_apexes": int(c.get("announced_apexes", 0) or 0),
        "boost": {"sim": s.get("boost"), "controller": c.get("boost"), "sim_sections": s.get("boosted_sections"),
                  "controller_sections": int(c.get("boosted_sections", 0) or 0)},
        "final_state": s.get("final_state"), "bag": bag, "logs": run_dir,
    }


def process_usage(pid: int) -> tuple[float, float]:
    """Return (RSS MiB, CPU seconds user + system) of a live process, from /proc; NaN if it is gone."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as fh:
            f = fh.read().rsplit(")", 1)[1].split()
        cpu = (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            rss = next(int(ln.split()[1]) for ln in fh if ln.startswith("VmRSS:")) / 1024
        return rss, cpu
    except (OSError, StopIteration, ValueError, IndexError):
        return math.nan, math.nan

