"""The nodes' parameters as data: name, default, description, range or choices, and the check of a value.

The nodes declare them (with ROS descriptors built from this data) and the CLI checks ``--sim-param``
and ``--controller-param`` values against the same definitions before it starts any process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..artifacts.files import default_models_dir
from ..control.factory import CONTROLLER_NAMES, CONTROLLER_NAMES_3D
from .apex_clock import APEX_LEAD
from .realtime import BOOST_PRIORITY, BOOST_STEPS, MAIN_THREAD_AUTO, main_thread_cpu, parse_cpus
from .sim_loop import COMMAND_WINDOWS
from .simulation import FALLBACKS, ON_FALL
from .spin import SPIN_MODES


@dataclass(frozen=True, kw_only=True)
class Param:
    """One declared parameter: its default fixes the type; ``lo``/``hi`` bound numbers, ``choices`` strings."""

    name: str
    default: bool | int | float | str
    description: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    dynamic: bool = False  # may change while the node runs (applied at the next step boundary); else read-only

    @property
    def integer(self) -> bool:
        """Return True for an integer parameter (its default is an int)."""
        return isinstance(self.default, int) and not isinstance(self.default, bool)

    def check(self, value) -> str:
        """Return '' when value is admissible, else the reason (naming the expected type, range or choices)."""
        d = self.default
        if isinstance(d, bool):
            ok = isinstance(value, bool)
            want = "true or false"
        elif isinstance(d, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
            want = "an integer"
        elif isinstance(d, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            want = "a finite number"
        else:
            ok = isinstance(value, str)
            want = "a string"
        if not ok:
            return f"{self.name}={value!r}: expected {want}"
        if self.lo is not None and not (self.lo <= value <= self.hi):
            return f"{self.name}={value!r}: expected a value in [{self.lo:g}, {self.hi:g}]"
        if self.choices is not None and value not in self.choices:
            return f"{self.name}={value!r}: expected one of {', '.join(self.choices)}"
        return ""


def ros_descriptor(p: Param, msg):
    """Return the rcl_interfaces ParameterDescriptor of p (description, range, choices, read_only).

    ``msg`` is the ``rcl_interfaces.msg`` module, passed in by the node: slip_core never imports ROS.
    """
    text = p.description + (f" (one of: {', '.join(p.choices)})" if p.choices and "'" not in p.description else "")
    if not p.dynamic:
        text += " [start-up only: a running node refuses a new value]"
    # not ROS-read_only: a running node accepts its own current value back, so `ros2 param dump` then
    # `ros2 param load` round-trips; a different value is refused by ParameterChanges with the reason
    d = msg.ParameterDescriptor(description=text, read_only=False)
    if p.lo is not None:
        if p.integer:
            d.integer_range = [msg.IntegerRange(from_value=int(p.lo), to_value=int(p.hi), step=1)]
        else:
            d.floating_point_range = [msg.FloatingPointRange(from_value=float(p.lo), to_value=float(p.hi), step=0.0)]
    return d


def P(name: str, default, description: str, lo: float | None = None, hi: float | None = None, *,  # noqa: N802
      choices: tuple[str, ...] | None = None, dynamic: bool = False) -> Param:
    """Return a Param (the short spelling of the tables below: name, default, description, then the range)."""
    return Param(name=name, default=default, description=description, lo=lo, hi=hi, choices=choices, dynamic=dynamic)


def as_startup_value(p: Param, v):
    """Return v as the node takes it at start-up: an integer for a number is that number, a number for a text
    its text (``-p cpu_affinity:=1``: ROS reads a number where the table wants '1')."""
    if isinstance(p.default, float) and isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    if isinstance(p.default, str) and isinstance(v, (int, float)) and not isinstance(v, bool):
        return str(v)
    return v


def check_overrides(params: tuple[Param, ...], values: dict, node: str) -> list[str]:
    """Return one line per value that the node would refuse at start-up (unknown name, wrong type, out of range,
    or a rule across entries, e.g. a cpu_affinity that names no CPU)."""
    known = {p.name: p for p in params}
    out = []
    for k, v in values.items():
        p = known.get(k)
        if p is None:
            out.append(f"{node}: unknown parameter {k!r}")
        elif why := p.check(as_startup_value(p, v)):
            out.append(f"{node}: {why}")
    if not out:
        whole = {p.name: as_startup_value(p, values.get(p.name, p.default)) for p in params}
        out += [f"{node}: {why}" for rule in CROSS_CHECKS.get(node, ()) if (why := rule(whole))]
    return out


#: Both nodes' real-time scheduling (slip_core.runtime.realtime): the main thread's CPU on by default ('auto'), the
#: rest off; each refused in one line where the OS does not allow it.
SCHEDULING_PARAMETERS = (
    P("sched_priority", 0, "SCHED_FIFO priority of every thread of the node, 1-98 (0 = the normal scheduler)",
      0, 98),
    P("lock_memory", False, "lock the process's memory (mlockall): no page fault on the control path"),
    P("cpu_affinity", "", "CPUs the node may run on, e.g. '1' or '0,1' ('' = any)"),
    P("main_thread_cpu", "auto", "CPU for the node's main thread alone, the one that runs its callbacks; DDS's "
                                 "threads and the node's workers keep the node's CPUs: 'auto' (on two CPUs or more, "
                                 "the simulator's on the lowest, the controller's on the highest), 'any' (not "
                                 "pinned) or a CPU number"),
)

SIM_PARAMETERS = (
    P("markers", False, "publish visualization_msgs/MarkerArray on /slip/markers: body, leg, foot, ground track "
                        "and the commanded touchdown angle, from the exact trajectory (Foxglove, RViz)"),
    P("marker_rate", 60.0, "frames per simulated second on /slip/markers", 1.0, 1000.0),
    P("model", "2d", "'2d' (Bhounsule et al.) or '3d' (Carver et al. sprinter)", choices=("2d", "3d")),
    P("run_id", "", "run identifier stamped on every message (default: time-based)"),
    P("real_time_factor", 1.0, "sim seconds per wall second (1.0 = real time)", 0.01, 100.0, dynamic=True),
    P("lockstep", False, "run as fast as the controller answers (the deadline still applies)"),
    P("steps", 0, "stop after this many steps (0 = run until shut down)", 0, 10_000_000),
    P("initial_vx", -1.0, "initial apex forward speed, m/s (<0: 2.5 in 2D, the reference gait in 3D)",
                               -1.0, 20.0),
    P("initial_z", -1.0, "initial apex height, m (<0: 1.075 in 2D, the reference gait in 3D)", -1.0, 5.0),
    P("initial_y", 0.0, "initial lateral position, m (3D)", -10.0, 10.0),
    P("initial_vy", 0.0, "initial lateral speed, m/s (3D)", -5.0, 5.0),
    P("min_touchdown_angle", -1.0, "smallest admissible touchdown angle, rad: sets the deadline (earliest "
                                        "touchdown) and rejects smaller commands; <0: 5 deg (2D), 25 deg (3D)",
                                        -1.0, 1.5),
    P("actuation_margin", 0.010, "leg placement time subtracted from the fall time, s", 0.0, 0.5),
    P("min_budget", 0.020, "the controller always gets at least this long, s", 0.0, 1.0, dynamic=True),
    P("fallback", "lqr", "command applied on a miss: 'hold_last', 'nominal', or 'lqr' (2D: the "
                                    "one-step LQR for the current apex; 3D: the reference gait's control)",
      choices=FALLBACKS, dynamic=True),
    P("on_fall", "reset", "after a fall: 'reset' to the initial state or 'stop'", choices=ON_FALL, dynamic=True),
    P("perturb_every", 0, "random apex perturbation every N steps (0 = none)", 0, 1_000_000, dynamic=True),
    P("perturb_std_vx", 0.1, "std of random vx perturbations, m/s", 0.0, 5.0, dynamic=True),
    P("perturb_std_z", 0.01, "std of random z perturbations, m", 0.0, 1.0, dynamic=True),
    P("perturb_std_vy", 0.0, "std of random vy perturbations, m/s (3D)", 0.0, 5.0, dynamic=True),
    P("perturb_seed", 0, "seed of the random perturbations", 0, 2**31 - 1),
    P("perturb_schedule", "", "scheduled perturbations 'step:dvx:dz[,step:dvx:dz]' (2D) or "
                                   "'step:dx:dvx:dy:dvy:dz' (3D)"),
    P("wait_for_controller", 10.0, "wait this long for a controller before the first apex, s", 0.0, 600.0),
    P("expected_subscribers", 1, "wait until this many apex subscribers are matched (2 with a recorder)",
                                      1, 100),
    P("startup_settle", 0.5, "wait this long after the controller is discovered, s", 0.0, 60.0),
    P("stall_threshold", 0.020, "a miss whose deadline timer itself fired this late is counted as a machine "
                                     "stall (the simulator was not scheduled either), s", 0.001, 10.0, dynamic=True),
    P("summary_path", "", "write a JSON summary here at exit"),
    P("progress_path", "", "keep the number of completed steps in this file"),
    P("diagnostics_period", 1.0, "period of /diagnostics, s", 0.05, 60.0),
    P("spin", "busy_poll", "executor wait: 'blocking' (sleep until DDS wakes the node) or 'busy_poll' (keep "
                               "the core awake from just before an apex is due until it is out, and for its "
                               "command as command_window says)",
      choices=SPIN_MODES),
    P("apex_lead", APEX_LEAD, "leave the executor this long before an apex and wait for it on the clock (a busy wait: "
                          "the simulator knows the apex time exactly), s", 0.0, 0.05),
    P("command_window", "none", "busy_poll: when the wait for a command turns hot: 'none' (never: the wait "
                                "blocks until DDS delivers the command, so the controller's solve and the "
                                "recorder have the cores), 'earliest' (at the earliest of the last 16 answers' "
                                "delays) or 'apex' (as soon as the apex is out)",
      choices=COMMAND_WINDOWS),
    *SCHEDULING_PARAMETERS,
    P("boost_priority", BOOST_PRIORITY, "SCHED_FIFO priority of the main thread over the apex's critical "
                                        "section only: from the guard before an apex (apex_lead + 3 ms) to its "
                                        "publish, 1-98 (0 = off; where the OS refuses it, one warning and the "
                                        "normal scheduler)", 0, 98),
    P("boost_steps", "all", "the steps boost_priority covers: 'all', or 'even' (a same-run A/B: the odd steps are its "
                            "control; set it on both nodes)", choices=BOOST_STEPS),
    # a plant that is not the model (slip_core.physics.plant); every one off by default
    P("plant.c", 0.0, "viscous leg damping in stance, N s/m", 0.0, 1000.0),
    P("plant.mass", 1.0, "true mass / the model's", 0.5, 2.0),
    P("plant.leg", 1.0, "true leg length / the model's", 0.5, 2.0),
    P("plant.k", 1.0, "true spring / the commanded stiffness", 0.5, 2.0),
    P("plant.angle_noise", 0.0, "actuation noise: sigma of the applied touchdown angle, rad", 0.0, 0.2),
    P("plant.k_noise", 0.0, "actuation noise: relative sigma of the applied stiffnesses", 0.0, 0.5),
    P("plant.delay", 0.0, "actuation delay: a command counts only before the deadline minus this, s", 0.0, 0.1),
    P("plant.sense_x", 0.0, "apex sensing noise sigma, x, m", 0.0, 1.0),
    P("plant.sense_vx", 0.0, "apex sensing noise sigma, vx, m/s", 0.0, 1.0),
    P("plant.sense_y", 0.0, "apex sensing noise sigma, y, m", 0.0, 1.0),
    P("plant.sense_vy", 0.0, "apex sensing noise sigma, vy, m/s", 0.0, 1.0),
    P("plant.sense_z", 0.0, "apex sensing noise sigma, z, m", 0.0, 1.0),
    P("plant.ground", 0.0, "uneven ground: each step's ground height is uniform in +-this, m", 0.0, 0.1),
    P("plant.seed", 0, "seed of the plant's noise and ground (draws depend on the seed and the step only)",
      0, 2**31 - 1),
    # the hopper in a physics engine instead of the exact map (slip_core.physics.engine)
    P("plant.engine", "exact", "'exact' (the analytic map) or 'mujoco' (the hopper in MuJoCo: a foot with mass, "
                               "soft contact, friction)", choices=("exact", "mujoco")),
    P("plant.foot_mass", 0.05, "engine: share of the hopper's mass in the foot", 1e-5, 0.45),
    P("plant.mu", 0.8, "engine: friction coefficient, foot on ground", 1e-3, 10.0),
    P("plant.contact", 0.002, "engine: contact time constant, s (smaller is stiffer; at least 2 dt)", 1e-5, 0.1),
    P("plant.dt", 1e-4, "engine: time step, s", 1e-6, 1e-3),
)


CONTROLLER_PARAMETERS = (
    P("autostart", True, "configure and activate at start-up (false: a managed node that waits for `ros2 lifecycle "
                         "set` or a launch file to drive configure and activate)"),
    P("controller", "nlqr-p2", f"2D: {', '.join(CONTROLLER_NAMES)}; 3D: {', '.join(CONTROLLER_NAMES_3D)}",
      choices=tuple(dict.fromkeys(CONTROLLER_NAMES + CONTROLLER_NAMES_3D)), dynamic=True),
    P("model", "2d", "'2d' or '3d'", choices=("2d", "3d")),
    P("models_dir", default_models_dir(), "directory with manifest.json and the models "
                                               "(default: $SLIP_MODELS, else $SLIP_ROOT/models, else ./models)"),
    P("transport_margin", 0.005, "least time reserved for the answer to reach the simulator, s; the node "
                                      "reserves the p99 of the measured apex delivery delay when that is larger",
                                      0.0, 0.5, dynamic=True),
    P("warn_miss_ratio", 0.001, "WARN when the share of missed budgets reaches this", 0.0, 1.0, dynamic=True),
    P("error_miss_ratio", 0.05, "ERROR when the share of missed budgets reaches this", 0.0, 1.0, dynamic=True),
    P("warn_solve_p99", 0.050, "WARN when the solve time p99 reaches this, s", 0.0, 10.0, dynamic=True),
    P("error_solve_p99", 0.100, "ERROR when the solve time p99 reaches this, s", 0.0, 10.0, dynamic=True),
    P("diagnostics_period", 1.0, "period of /diagnostics, s", 0.05, 60.0),
    P("summary_path", "", "write a JSON summary here at exit"),
    P("slow_answer_log", 0.005, "log answers slower than this, with where the time went, s", 0.0, 10.0, dynamic=True),
    P("lane_change", "", "3D: scheduled reference-lane changes 'step:y[,step:y]' (also topic /slip/lane_change)"),
    P("answer", "auto", "where the solve runs: 'auto' (in the apex callback for a controller whose solve is "
                             "bounded, else on a worker with a watchdog), 'inline' or 'worker'",
      choices=("auto", "inline", "worker")),
    P("explore_sigma", 0.0, "exploration for identification: sigma of seeded zero-mean dither on the touchdown "
                             "angle of every command, rad (the simulator applies and records the dithered command)",
      0.0, 0.2),
    P("explore_sigma_k", 0.0, "exploration: relative sigma of the dither on the decompression stiffness", 0.0, 0.5),
    P("explore_seed", 0, "seed of the exploration dither (draws depend on the seed and the step only)",
      0, 2**31 - 1),
    P("presolve", False, "2D: after each command, solve for the apex it predicts and answer that apex by a "
                              "first-order correction inside a trust region (else solve again)"),
    P("warm_up", False, "busy_poll, inline answers: solve the last apex once more as the poll window opens "
                            "(keeps the solver's code and data in cache for the real apex; the answer is "
                            "discarded)"),
    P("keep_warm", True, "2D, busy_poll, inline answers: keep solving the last apex (2 ms budget, answers "
                         "discarded) while the poll window is open, so the solver is hot when the real apex "
                         "arrives (docs/bench has the in-node solve times with and without)"),
    P("announced_apex", True, "expect the next apex when the simulator's StepOutcome says it comes "
                              "(next_apex_time), not one estimated apex period after the last: the poll window, "
                              "the warming solves and the diagnostics are placed around it"),
    P("spin", "busy_poll", "executor wait: 'blocking' (sleep until DDS wakes the node) or 'busy_poll' (keep "
                               "the core awake from just before the next apex is due until it arrives)",
      choices=SPIN_MODES),
    P("solver_threads", 2, "threads over which the exact map's candidates are spread (nlqr-exact, nlqr-exact-kd "
                           "and the 2D deadbeat's exact fallback; the same answers, sooner: docs/bench has the "
                           "times); 1 = serial", 1, 64),
    *SCHEDULING_PARAMETERS,
    P("boost_priority", BOOST_PRIORITY, "SCHED_FIFO priority of the thread that answers an apex, over its "
                                        "solve and command only, 1-98 (0 = off; where the OS refuses it, one "
                                        "warning and the normal scheduler)", 0, 98),
    P("boost_steps", "all", "the steps boost_priority covers: 'all', or 'even' (a same-run A/B: the odd steps are its "
                            "control; set it on both nodes)", choices=BOOST_STEPS),
    P("test_stall", 0.0, "TEST ONLY: sleep this long in the apex callback (blocks the node), s", 0.0, 60.0),
    P("test_solve_delay", 0.0, "TEST ONLY: sleep this long inside every solve, s", 0.0, 60.0),
)


def controller_choices(model: str) -> tuple[str, ...]:
    """Return the controller names the given model ('2d' or '3d') accepts."""
    return CONTROLLER_NAMES_3D if model == "3d" else CONTROLLER_NAMES


def check_controller_for_model(values: dict) -> str:
    """Return why the controller does not fit the model ('' when it does): the one rule across two entries."""
    model, name = values.get("model", "2d"), values.get("controller", "nlqr-p2")
    if name not in controller_choices(model):
        return f"controller={name!r}: expected one of {', '.join(controller_choices(model))} (model {model})"
    return ""


def check_cpu_affinity(values: dict) -> str:
    """Return why cpu_affinity does not name CPUs ('' when it does, or is empty)."""
    try:
        parse_cpus(values.get("cpu_affinity", ""))
    except ValueError as e:
        return str(e)
    return ""


def check_main_thread_cpu(values: dict) -> str:
    """Return why main_thread_cpu is not 'auto', 'any' or a CPU number ('' when it is)."""
    try:
        main_thread_cpu(str(values.get("main_thread_cpu", MAIN_THREAD_AUTO)), "sim", {0, 1})
    except ValueError as e:
        return str(e)
    return ""


#: Rules beyond one entry's type, range and choices (each: values -> reason or '').
CROSS_CHECKS = {"slip_controller": (check_controller_for_model, check_cpu_affinity, check_main_thread_cpu),
                "slip_sim": (check_cpu_affinity, check_main_thread_cpu)}


class StartupRefused(ValueError):
    """A node's start-up parameters are not admissible; the message is one line per refused value."""


def startup_values(params: tuple[Param, ...], overrides: dict, node: str) -> dict:
    """Return the node's start-up values (defaults, then overrides), each checked against its table entry.

    Raises StartupRefused naming every refused value (wrong type, range or choice; unknown names are
    left to ROS, which ignores them as it does for any node). An integer given for a number (``-p x:=2``)
    is taken as that number, as ``ros2 param set`` cannot, so ``2`` and ``2.0`` mean the same at start-up;
    a number given for a text (``-p cpu_affinity:=1``) is taken as its text.
    """
    values, bad = {}, []
    for p in params:
        v = as_startup_value(p, overrides.get(p.name, p.default))
        if why := p.check(v):
            bad.append(why)
        values[p.name] = v
    if not bad:
        bad += [why for rule in CROSS_CHECKS.get(node, ()) if (why := rule(values))]
    if bad:
        raise StartupRefused("; ".join(bad))
    return values
