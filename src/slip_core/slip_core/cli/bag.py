"""``slip bag info|replay|analyze``: inspect, republish and analyse recorded runs."""

from __future__ import annotations

import argparse
import subprocess

from .common import CliError, add_json_option, emit


def cmd_info(args: argparse.Namespace) -> None:
    """Print a bag's topics, counts, duration and run parameters."""
    from ..io.bags import BagError, bag_info

    try:
        d = bag_info(args.bag, args.namespace)
    except BagError as e:
        raise CliError(str(e)) from None

    def text(d):
        lines = [f"bag {d['bag']} (run {d['run_id']}, namespace {d['namespace']}): {d['message_count']} messages "
                 f"over {d['duration_s']:.3f} s"]
        for t, v in d["topics"].items():
            lines.append(f"  {t:28s} {v['type']:38s} {v['count']:7d}")
        if d["run_parameters"]:
            lines.append("  run parameters: " + ", ".join(f"{k}={v}" for k, v in sorted(d["run_parameters"].items())
                                                            if not isinstance(v, dict)))
        lines += [f"  note: {p}" for p in d["problems"]]
        return "\n".join(lines)

    emit(args, d, text)


def cmd_analyze(args: argparse.Namespace) -> None:
    """Print the per-run report (or a comparison table for several bags); --plot writes PNGs."""
    import os

    from ..io.bags import BagError, read_bag
    from ..reports.plots import plot_report
    from ..reports.run_report import analyze

    reports = []
    for b in args.bags:
        try:
            reports.append(analyze(read_bag(b, namespace=args.namespace)))
        except BagError as e:
            raise CliError(str(e)) from None
    plots = []
    if args.plot:
        for r in reports:
            name = os.path.basename(os.path.normpath(r["bag"]))
            plots += plot_report(r, os.path.join(args.plot, name) if len(reports) > 1 else args.plot)
    for r in reports:
        if not args.full:
            r.pop("series")
    doc = reports[0] if len(reports) == 1 else {"runs": reports}
    if plots:
        doc["plots"] = plots

    def f(v):
        return "n/a" if v is None else f"{v:.3f}"

    def text(_):
        lines = [f"{'bag':40s} {'ctrl':12s} {'steps':>5s} {'falls':>5s} {'miss':>4s} {'fallb':>5s} "
                 f"{'solve p50':>9s} {'p99':>7s} {'lat p50':>8s} {'p99':>7s} {'max':>7s}"]
        for r in reports:
            name = os.path.basename(os.path.normpath(r["bag"]))[:40]
            lines.append(f"{name:40s} {','.join(r['controllers'])[:12]:12s} "
                         f"{r['steps']:5d} {r['falls']:5d} {r['deadline_misses']:4d} {r['fallbacks']:5d} "
                         f"{f(r['solve_p50_ms']):>9s} {f(r['solve_p99_ms']):>7s} {f(r['latency_p50_ms']):>8s} "
                         f"{f(r['latency_p99_ms']):>7s} {f(r['latency_max_ms']):>7s}")
            if r["missed_steps"]:
                lines.append(f"  deadline misses at steps {r['missed_steps']}")
            lines += [f"  note: {p}" for p in r["problems"]]
        lines += [f"wrote {p}" for p in plots]
        return "\n".join(lines)

    emit(args, doc, text)


def cmd_replay(args: argparse.Namespace) -> None:
    """Republish a bag over ROS 2, or re-run a controller offline against its apex stream."""
    from ..io.bags import BagError, read_bag
    from ..reports.run_report import rerun_controller

    if args.rerun_controller:
        from ..artifacts.files import default_models_dir
        from ..control.factory import make_controller
        from ..physics.params import PAPER_2D

        try:
            c = read_bag(args.bag, ["/slip/apex_state", "/slip/touchdown_command"])
            ctl = make_controller(args.rerun_controller, args.models_dir or default_models_dir(), PAPER_2D)
        except BagError as e:
            raise CliError(str(e)) from None
        d = rerun_controller(c, ctl)
        emit(args, d, lambda d: "\n".join(
            [f"re-ran {d['controller']} on {d['steps']} recorded apexes; max |d theta| = "
             f"{d['max_abs_d_touchdown_angle']} rad"]
            + [f"  step {r['step']:4d}  theta new {r['new_touchdown_angle']:.6f}"
               + (f"  recorded {r['recorded_touchdown_angle']:.6f} ({r['recorded_controller']})  "
                  f"d {r['d_touchdown_angle']:+.2e}" if "d_touchdown_angle" in r else "")
               for r in d["rows"]]))
        return
    from ..io.launcher import find_executable, ros_args

    try:
        read_bag(args.bag, ["/slip/apex_state"])  # fail here, with a clear message, on a bad bag
    except BagError as e:
        raise CliError(str(e)) from None
    cmd = [find_executable("slip_bringup", "slip_replay"),
           *ros_args({"bag": args.bag, "rate": args.rate, "topics": ",".join(args.topics)})]
    rc = subprocess.call(cmd)
    if rc:
        raise CliError(f"slip_replay exited with status {rc}")


NAMESPACE_HELP = ("the hopper to read in a bag that holds several (e.g. hopper1; default: the bag's only "
                  "namespace, else the first)")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the bag verb and its sub-verbs."""
    p = sub.add_parser("bag", help="inspect, replay and analyse recorded runs")
    bs = p.add_subparsers(dest="bag_verb", required=True, metavar="SUBVERB")
    q = bs.add_parser("info", help="topics, counts, duration, run parameters")
    q.add_argument("bag", help="a bag directory (metadata.yaml + .mcap) or an .mcap file")
    q.add_argument("--namespace", help=NAMESPACE_HELP)
    add_json_option(q)
    q.set_defaults(fn=cmd_info)
    q = bs.add_parser("analyze", help="per-run report; several bags give a comparison")
    q.add_argument("bags", nargs="+", help="one or more bag directories (several: a comparison table)")
    q.add_argument("--namespace", help=NAMESPACE_HELP)
    q.add_argument("--plot", metavar="DIR", help="write the report's PNGs into DIR (default: no plots)")
    q.add_argument("--full", action="store_true", help="include the per-step series in --json")
    add_json_option(q)
    q.set_defaults(fn=cmd_analyze)
    q = bs.add_parser("replay", help="republish with the original timing, or --rerun-controller offline")
    q.add_argument("bag", help="the bag directory to replay")
    q.add_argument("--rate", type=float, default=1.0, help="time scale; 0 = as fast as possible")
    q.add_argument("--topics", nargs="+", default=["/slip/apex_state"],
                   help="topics to republish (default /slip/apex_state)")
    q.add_argument("--rerun-controller", metavar="NAME",
                   help="re-run this controller offline on the recorded apexes instead of republishing")
    q.add_argument("--models-dir", help="models for --rerun-controller (default: $SLIP_MODELS, else ./models)")
    add_json_option(q)
    q.set_defaults(fn=cmd_replay)
