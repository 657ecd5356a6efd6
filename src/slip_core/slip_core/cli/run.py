"""``slip demo``: run the simulator and a controller (and the recorder) as separate processes."""

from __future__ import annotations

import argparse
import math
import os
import time

import yaml

from ..runtime.parameters import CONTROLLER_PARAMETERS, SIM_PARAMETERS, check_overrides, controller_choices
from ..runtime.topics import normalize_namespace
from .common import CliError, add_json_option, add_plant_option, emit, plant_from


def cmd_demo(args: argparse.Namespace) -> None:
    """Run the demo and print its summary."""
    from ..artifacts.files import default_models_dir
    from ..io.launcher import run_demo

    _check_demo_args(args)
    sim_params, ctl_params = _kv(args.sim_param), _kv(args.controller_param)
    sim_params.update(plant_from(args).sim_parameters())
    bad = (check_overrides(SIM_PARAMETERS, sim_params, "slip_sim")
           + check_overrides(CONTROLLER_PARAMETERS, ctl_params, "slip_controller"))
    if bad:
        raise CliError("; ".join(bad))
    if args.check:
        emit(args, {"ok": True, "sim_params": sim_params, "controller_params": ctl_params},
             lambda d: "slip demo: every option is within the nodes' declared ranges (nothing started)")
        return
    root = os.environ.get("SLIP_ROOT", os.getcwd())
    run_id = args.run_id or time.strftime(f"{args.controller}-%Y%m%d-%H%M%S")
    z = args.initial_z if args.initial_z is not None else (1.075 if args.model == "2d" else 0.886)
    vx = args.initial_vx if args.initial_vx is not None else (2.5 if args.model == "2d" else 8.2215)
    opts = {"run_id": run_id, "controller": args.controller, "model": args.model, "steps": args.steps,
            "initial_vx": vx, "initial_z": z, "models_dir": args.models_dir or default_models_dir(),
            "record": not args.no_record, "bags_dir": args.bags_dir or os.path.join(root, "bags"),
            "run_dir": os.path.join(args.logs_dir or os.path.join(root, "out", "runs"), run_id),
            "real_time_factor": args.real_time_factor, "lockstep": args.lockstep,
            "sim_params": sim_params, "controller_params": ctl_params, "namespace": args.namespace}
    if args.push:
        opts["sim_params"]["perturb_schedule"] = ",".join(
            f"{p.split(':')[0]}:0:0:0:{p.split(':')[1]}:0" if args.model == "3d" else p for p in args.push)
    if args.lane_change:
        opts["controller_params"]["lane_change"] = ",".join(args.lane_change)
    try:
        s = run_demo(opts, progress=not args.json)
    except (RuntimeError, FileNotFoundError) as e:
        raise CliError(str(e)) from None

    def f(v, unit=" ms"):
        return "n/a" if v is None else f"{v:.3f}{unit}"

    emit(args, s, lambda s: (
        f"run {s['run_id']}: {s['controller']} ({s['model']}){'  [interrupted]' if s['interrupted'] else ''}\n"
        f"  steps {s['steps']}   falls {s['falls']}   deadline misses {s['deadline_misses']}   "
        f"fallbacks {s['fallbacks']} (sim {s['sim_fallbacks']}, controller {s['controller_fallbacks']})   "
        f"rejected {s['rejected']}\n"
        f"  solve time p50 {f(s['solve_p50_ms'])}  p99 {f(s['solve_p99_ms'])}\n"
        f"  end-to-end latency (apex physical time -> command received) p50 {f(s['latency_p50_ms'])}  "
        f"p99 {f(s['latency_p99_ms'])}  p99.9 {f(s.get('latency_p99.9_ms'))}  max {f(s['latency_max_ms'])}\n"
        + "".join(f"  overruns (answers after their budget) of {k}: {v}\n" for k, v in s.get("overruns", {}).items())
        + "".join(f"    {k:16s} p50 {f(v.get('p50'))}  p99 {f(v.get('p99'))}  p99.9 {f(v.get('p99.9'))}  "
                  f"max {f(v.get('max'))}\n" for k, v in s.get("stages", {}).items())
        + "".join(f"  late apexes behind {k}: {v['n']} (max {f(v['max'])})\n"
                  for k, v in s.get("late_apex_causes", {}).items())
        + "".join(f"  apexes the controller took up late, behind {k}: {v['n']} (max {f(v['max'])})\n"
                  for k, v in s.get("controller_late_apex_causes", {}).items())
        + "".join(f"  the controller's apex callback: p99 {f(v['p99'])}; of it off the CPU (steal, preemption, "
                  f"the GIL) p99 {f(off['p99'])}  max {f(off['max'])}; queued behind another thread "
                  f"p99 {f(q.get('p99'))}  max {f(q.get('max'))}\n" for v, off, q in _apex_callback(s))
        + "".join(f"  critical sections boosted: simulator {b['sim']} ({b['sim_sections']}), controller "
                  f"{b['controller']} ({b['controller_sections']})\n" for b in [s.get("boost", {})] if b.get("sim")) +
        f"  machine floor: simulator timer lateness p99 {f(s['timer_lateness_p99_ms'])}  "
        f"max {f(s['timer_lateness_max_ms'])}; misses during a machine stall {s['machine_stall_misses']}\n"
        f"  bag: {s['bag'] or '(not recorded)'}   logs: {s['logs']}"))


def _apex_callback(s: dict) -> list[tuple[dict, dict, dict]]:
    """Return [(the controller's apex callback's times, its time off the CPU, of that its time queued behind another
    thread)] (ms), or [] when not recorded (the last is {} where the run queue is not kept)."""
    v = s.get("controller_callbacks_ms", {}).get("apex")
    off = s.get("controller_callbacks_off_cpu_ms", {}).get("apex")
    q = s.get("controller_callbacks_preempted_ms", {}).get("apex", {})
    return [(v, off, q)] if v and off else []


_SIM = {p.name: p for p in SIM_PARAMETERS}
#: Bounds of the demo's own options, checked before any process starts: the simulator's declared ranges,
#: except that an explicit initial apex must be physical (the node reads a negative value as "default").
DEMO_BOUNDS = {"steps": (_SIM["steps"].lo, _SIM["steps"].hi),
               "initial_vx": (0.0, _SIM["initial_vx"].hi), "initial_z": (1e-3, _SIM["initial_z"].hi),
               "real_time_factor": (_SIM["real_time_factor"].lo, _SIM["real_time_factor"].hi)}


def _check_demo_args(args: argparse.Namespace) -> None:
    """Raise CliError naming every out-of-range or non-finite demo option (one line each), before launching."""
    bad = []
    try:
        normalize_namespace(args.namespace)
    except ValueError as e:
        bad.append(f"--namespace: {e}")
    names = controller_choices(args.model)
    if args.controller not in names:
        bad.append(f"--controller {args.controller!r}: expected one of {', '.join(names)} for --model {args.model}")
    for name, (lo, hi) in DEMO_BOUNDS.items():
        v = getattr(args, name)
        if v is None:
            continue
        if not (math.isfinite(v) and lo <= v <= hi):
            bad.append(f"--{name.replace('_', '-')} {v!r}: expected a number in [{lo:g}, {hi:g}]")
    if bad:
        raise CliError("; ".join(bad))


def _kv(items: list[str] | None) -> dict:
    out = {}
    for it in items or []:
        if "=" not in it:
            raise CliError(f"parameter {it!r} must be NAME=VALUE")
        k, v = it.split("=", 1)
        out[k] = yaml.safe_load(v)  # typed like a ROS parameter: 0.5 -> float, true -> bool
    return out


def register(sub: argparse._SubParsersAction) -> None:
    """Add the demo verb."""
    p = sub.add_parser("demo", help="run simulator + controller (+ recorder) as ROS 2 processes")
    p.add_argument("--steps", type=int, default=20,
                   help="apexes to run, then stop (default 20; 0 = run until Ctrl-C)")
    p.add_argument("--controller", default="nlqr-p2",
                   help="controller name (default nlqr-p2; slip eval lists them; 3D: deadbeat)")
    p.add_argument("--model", choices=("2d", "3d"), default="2d",
                   help="2d (Bhounsule et al., default) or 3d (Carver et al.'s sprinter)")
    p.add_argument("--initial-vx", type=float,
                   help="initial apex forward speed, m/s (default 2.5 in 2D, the sprinter gait's in 3D)")
    p.add_argument("--initial-z", type=float,
                   help="initial apex height, m (default 1.075 in 2D, the sprinter gait's in 3D)")
    p.add_argument("--no-record", action="store_true", help="do not record a bag (default: record one)")
    p.add_argument("--real-time-factor", type=float, default=1.0,
                   help="simulated seconds per wall second (default 1.0: real time)")
    p.add_argument("--lockstep", action="store_true",
                   help="step as fast as the controller answers (default: real time)")
    p.add_argument("--run-id", help="run identifier and the bag's name (default: CONTROLLER-date-time)")
    p.add_argument("--namespace", default="",
                   help="ROS namespace of every node and topic, e.g. hopper1 (default: the root)")
    p.add_argument("--models-dir", help="models directory (default: $SLIP_MODELS, else ./models)")
    p.add_argument("--bags-dir", help="directory that receives the bag (default: ./bags)")
    p.add_argument("--logs-dir", help="directory for the nodes' logs (default: ./out/runs)")
    p.add_argument("--push", action="append", metavar="STEP:DVY", help="3D: lateral push (m/s) at an apex")
    p.add_argument("--lane-change", action="append", metavar="STEP:Y", help="3D: move the reference lane to Y (m)")
    p.add_argument("--sim-param", action="append", metavar="NAME=VALUE", help="extra simulator parameter")
    add_plant_option(p)
    p.add_argument("--controller-param", action="append", metavar="NAME=VALUE", help="extra controller parameter")
    p.add_argument("--check", action="store_true", help="validate every option against the nodes' declared "
                                                         "parameters and exit, starting nothing")
    add_json_option(p)
    p.set_defaults(fn=cmd_demo)
