"""The ``slip`` command line: verbs like ``ros2``; ``--json`` on every verb that reports numbers.

Errors are one line on stderr and exit status 2; never a traceback for bad input.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

from ..physics.params import PAPER_THETA0
from . import animate, bag, deadbeat, eval, learn, models, run, sweep
from .common import (
    CliError,
    OneLineParser,
    add_engine_options,
    add_json_option,
    add_params,
    add_plant_option,
    emit,
    engine_from,
    params_from,
    plant_from,
)


# ---------------------------------------------------------------------------------------------
def cmd_fixed_point(args: argparse.Namespace) -> None:
    """Print the 2D fixed point at a touchdown angle, or the fitted 3D reference gait."""
    from ..physics.gaits import fit_sprinter_gait, fixed_point_2d

    if args.model == "3d":
        g = fit_sprinter_gait()
        d = g.to_dict()
        d["paper"] = {"mass": 72.7, "leg_length": 0.97, "contact_time": 0.110, "flight_time": 0.141,
                      "velocity_during_contact": 8.1}
        emit(args, d, lambda d: (
            "3D neutral gait fitted to Carver et al.'s sprinter (m 72.7 kg, l 0.97 m)\n"
            f"  touchdown angle theta*  {d['touchdown_angle_deg']:.4f} deg ({d['touchdown_angle']:.6f} rad)\n"
            f"  stiffness k*            {d['stiffness']:.1f} N/m\n"
            f"  apex height z*          {d['apex_height']:.6f} m\n"
            f"  apex speed vx*          {d['apex_speed']:.6f} m/s\n"
            f"  contact / flight time   {d['contact_time']:.6f} s / {d['flight_time']:.6f} s  (paper 0.110 / 0.141)\n"
            f"  mean contact speed      {d['mean_contact_speed']:.6f} m/s (paper 8.1)\n"
            f"  step length             {d['step_length']:.6f} m"))
        return
    p = params_from(args)
    theta = math.radians(args.touchdown_angle_deg) if args.touchdown_angle is None else args.touchdown_angle
    z = None if args.vx is not None else (1.038 if args.z is None else args.z)
    try:
        fp = fixed_point_2d(p, theta, z=z, vx=args.vx)
    except ValueError as e:
        raise CliError(f"fixed point: {e}") from None
    d = fp.to_dict()
    d["touchdown_angle_deg"] = math.degrees(theta)
    d["paper"] = {"vx": 2.04, "z": 1.038, "touchdown_angle_deg": 20.0}
    emit(args, d, lambda d: (
        f"2D fixed point at theta = {d['touchdown_angle_deg']:.3f} deg (held: {d['fixed']}; energy is conserved, "
        "so fixed points form a one-parameter family)\n"
        f"  vx = {d['vx']:.6f} m/s   z = {d['z']:.6f} m   (paper: 2.04, 1.038)\n"
        f"  residual |F(x0)-x0| = {d['residual']:.2e}   apex-to-touchdown {d['time_to_touchdown'] * 1e3:.2f} ms"))


def cmd_linearize(args: argparse.Namespace) -> None:
    """Print A, B and eig(A) of the 2D map at the fixed point by central differences."""
    from ..physics.gaits import FD_STEP, fixed_point_2d, linearize_2d

    p = params_from(args)
    theta = math.radians(args.touchdown_angle_deg)
    if args.vx is not None and args.z is not None:
        x0 = np.array([args.vx, args.z])
    else:
        x0 = fixed_point_2d(p, theta, z=1.038 if args.z is None else args.z).state
    names = ("touchdown_angle",) + (("stiffness_decompression",) if args.with_stiffness else ())
    u0 = np.array([theta] + ([p.stiffness] if args.with_stiffness else []))
    try:
        lin = linearize_2d(p, x0, u0, names, h=args.step or FD_STEP)
    except ValueError as e:
        raise CliError(str(e)) from None
    d = lin.to_dict()
    d["paper"] = {"A": [[2.503, -2.568], [-0.312, 1.534]], "B": [[-11.663], [2.426]], "eigenvalues": [1.0, 3.03]}
    emit(args, d, lambda d: (
        f"linearisation at x0 = ({d['x0'][0]:.6f}, {d['x0'][1]:.6f}), u0 = {d['u0']} ({', '.join(d['controls'])})\n"
        f"  A = [[{d['A'][0][0]:.4f}, {d['A'][0][1]:.4f}], [{d['A'][1][0]:.4f}, {d['A'][1][1]:.4f}]]"
        "   paper [[2.503, -2.568], [-0.312, 1.534]]\n"
        f"  B = {np.array(d['B']).round(4).tolist()}   paper [-11.663, 2.426]\n"
        f"  eig(A) = {d['eigenvalues']}   paper 1.0, 3.03"))


def cmd_step(args: argparse.Namespace) -> None:
    """Print one exact step from an apex state and control (on the --plant's true hopper when given)."""
    p = params_from(args)
    plant = plant_from(args)
    kc = p.stiffness if args.stiffness_compression is None else args.stiffness_compression
    kd = p.stiffness if args.stiffness_decompression is None else args.stiffness_decompression
    state = (args.x, args.vx, args.y, args.vy, args.z)
    try:
        r = plant.step(state, (args.touchdown_angle, args.azimuth, kc, kd), p, 0)
    except ValueError as e:
        raise CliError(str(e)) from None
    d = r.to_dict()
    d["input"] = {"x": args.x, "vx": args.vx, "y": args.y, "vy": args.vy, "z": args.z,
                  "touchdown_angle": args.touchdown_angle, "azimuth": args.azimuth,
                  "stiffness_compression": kc, "stiffness_decompression": kd}
    d["plant"] = plant.options()

    def text(d):
        if not d["success"]:
            return f"failed: {d['failure']} ({d['failure_detail']})"
        a, e = d["next_apex"], d["events"]
        return (f"next apex: vx {a['vx']:.9f} m/s  z {a['z']:.9f} m  x {a['x']:.6f} m  y {a['y']:.6f} m  "
                f"vy {a['vy']:.6f} m/s\n"
                f"events (s): touchdown {e['touchdown']:.6f}  bottom {e['bottom']:.6f}  "
                f"lift-off {e['liftoff']:.6f}  apex {e['apex']:.6f}")
    emit(args, d, text)


def cmd_dataset(args: argparse.Namespace) -> None:
    """Simulate the paper's 1080-point grid and write an .npz."""
    from collections import Counter

    from ..learning.datasets import paper_dataset
    from ..physics.failures import Failure

    p = params_from(args)
    with engine_from(args) as engine:
        ds = paper_dataset(p, progress=not args.json, engine=engine)
    ds.save(args.out)
    counts = Counter(Failure(int(c)).name for c in ds.codes)
    d = {"path": args.out, "inputs": int(ds.codes.size), "successes": int(ds.success.sum()),
         "failures": {k: v for k, v in counts.items() if k != "NONE"}, "sha256": ds.sha256(),
         "paper": {"inputs": 1080, "successes": 164}}
    emit(args, d, lambda d: (f"wrote {d['path']}: {d['inputs']} inputs, {d['successes']} successful steps "
                              f"(paper: 1080, 164); failures {d['failures']}"))


def cmd_bench(args: argparse.Namespace) -> None:
    """Run benchmark sections and print percentiles and ratios."""
    from ..reports.bench import SECTIONS, BenchOptions, format_section, run_sections

    names = args.only.split(",") if args.only else [n for n, s in SECTIONS.items() if not s.starts_ros]
    if args.ros and "ros" not in names:
        names.append("ros")
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        raise CliError(f"unknown bench section(s) {unknown}; known: {sorted(SECTIONS)}")
    if args.ros_sched_trace:
        from ..reports.sched_trace import tracefs_refusal

        if why := tracefs_refusal():
            raise CliError(why)
    log = None if args.json else (lambda line: print(line, file=sys.stderr))
    res = run_sections(names, BenchOptions.from_args(args), log=log)
    emit(args, res, lambda d: "\n".join(format_section(k, v) for k, v in d.items()))


# ---------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """Return the argparse parser of all verbs."""
    ap = OneLineParser(prog="slip", description="slip-stack: SLIP hopper physics, models, control, bags.")
    sub = ap.add_subparsers(dest="verb", required=True, metavar="VERB")

    p = sub.add_parser("fixed-point", help="fixed point (2D) or reference gait (3D)")
    p.add_argument("--model", choices=("2d", "3d"), default="2d",
                   help="2d (the paper's hopper, default) or 3d (the sprinter gait of Carver et al.)")
    p.add_argument("--touchdown-angle-deg", type=float, default=math.degrees(PAPER_THETA0),
                   help="touchdown angle of the gait, degrees (default 20, the paper's)")
    p.add_argument("--touchdown-angle", type=float, help="rad (overrides --touchdown-angle-deg)")
    p.add_argument("--z", type=float, help="hold this apex height, m (default 1.038)")
    p.add_argument("--vx", type=float, help="hold this apex speed, m/s instead of the height")
    add_params(p)
    add_json_option(p)
    p.set_defaults(fn=cmd_fixed_point)

    p = sub.add_parser("linearize", help="A, B of the 2D map at the fixed point")
    p.add_argument("--touchdown-angle-deg", type=float, default=math.degrees(PAPER_THETA0),
                   help="touchdown angle, degrees (default 20, the paper's)")
    p.add_argument("--vx", type=float, help="apex speed to linearise at, m/s (default: the fixed point's)")
    p.add_argument("--z", type=float, help="apex height to linearise at, m (default: the fixed point's)")
    p.add_argument("--step", type=float, help="central-difference step (default 1e-4)")
    p.add_argument("--with-stiffness", action="store_true", help="also differentiate w.r.t. k_d")
    add_params(p)
    add_json_option(p)
    p.set_defaults(fn=cmd_linearize, model="2d")

    p = sub.add_parser("step", help="one exact apex-to-apex step")
    p.add_argument("--vx", type=float, required=True, help="apex forward speed, m/s")
    p.add_argument("--z", type=float, required=True, help="apex height, m")
    p.add_argument("--touchdown-angle", type=float, required=True, help="theta from downward vertical, rad")
    p.add_argument("--azimuth", type=float, default=0.0, help="phi, rad (3D)")
    p.add_argument("--x", type=float, default=0.0, help="apex forward position, m (default 0)")
    p.add_argument("--y", type=float, default=0.0, help="apex lateral position, m (3D; default 0)")
    p.add_argument("--vy", type=float, default=0.0, help="apex lateral speed, m/s (3D; default 0)")
    p.add_argument("--stiffness-compression", type=float,
                   help="leg stiffness in compression, N/m (default: the model's)")
    p.add_argument("--stiffness-decompression", type=float,
                   help="leg stiffness after the bottom, N/m (default: the compression stiffness)")
    p.add_argument("--model", choices=("2d", "3d"), default="2d", help="2d (default) or 3d")
    add_params(p)
    add_plant_option(p)
    add_json_option(p)
    p.set_defaults(fn=cmd_step)

    p = sub.add_parser("dataset", help="simulate the paper's 1080-point grid to an .npz")
    p.add_argument("--out", default="out/paper_grid.npz", help="the .npz to write (default out/paper_grid.npz)")
    add_params(p)
    add_json_option(p)
    add_engine_options(p)
    p.set_defaults(fn=cmd_dataset, model="2d")

    p = sub.add_parser("bench", help="benchmarks with percentiles and baselines")
    p.add_argument("--only", help="comma-separated sections: step, surrogate, controller, deadbeat3d, machine, "
                                  "sweep, ros, recording, startup, soak (default: all but the last four, which "
                                  "start ROS 2 processes)")
    p.add_argument("--ros", action="store_true", help="also run the ROS 2 section (real-time runs, minutes)")
    p.add_argument("--ros-steps", type=int, help="steps per real-time run in the ros section (default 1000)")
    p.add_argument("--soak-steps", type=int, help="soak section: lockstep steps (default 10000)")
    p.add_argument("--ros-runs", help="ros section: only these runs, in this order (keys such as "
                                      "nlqr-p2/blocking/record, or controller names; comma-separated; a key named "
                                      "again runs again, its results as key@2)")
    p.add_argument("--ros-real-time-factor", type=float, help="real_time_factor of those runs (default 1.0)")
    p.add_argument("--ros-sched-trace", action="store_true", default=None,
                   help="ros section: record the kernel's context switches beside each run (tracefs, root) and "
                        "give what ran on the cores in the slowest 5 %% of each stage's windows (sched_trace)")
    p.add_argument("--startup-runs", type=int, help="startup section: node starts per controller (default 5)")
    p.add_argument("--startup-baseline", metavar="TREE",
                   help="startup section: also time the controller node of this source tree (another commit's "
                        "checkout), alternating, and give the ratio")
    add_json_option(p)
    p.set_defaults(fn=cmd_bench)

    for module in VERB_MODULES:
        module.register(sub)
    return ap


#: The modules that add the other verbs (train, models, eval, demo, run, bag, deadbeat...), in help order.
VERB_MODULES = (models, eval, sweep, learn, run, bag, animate, deadbeat)


def main(argv: list[str] | None = None) -> int:
    """Run the slip command line; return the exit status."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    args = build_parser().parse_args(argv)
    try:
        args.fn(args)
    except CliError as e:
        print(f"slip {args.verb}: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, PermissionError, IsADirectoryError, ConnectionError) as e:
        print(f"slip {args.verb}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"slip {args.verb}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":  # delegate, so that CliError is one class whatever imported it
    from slip_core.cli.main import main as _main

    sys.exit(_main())
