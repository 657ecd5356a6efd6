"""``slip eval``: the controllers on the paper's 90 initial conditions, next to the paper's table."""

from __future__ import annotations

import argparse
import math

from ..control.rollout import DEFAULT_BUDGET
from .common import CliError, add_engine_options, add_json_option, add_plant_option, emit, engine_from, plant_from


def cmd_eval(args: argparse.Namespace) -> None:
    """Run the evaluation and print (or --json) the table; --plot writes Fig. 5/6-style PNGs."""
    from ..artifacts.files import default_models_dir
    from ..artifacts.manifest import ModelFileError
    from ..control.factory import CONTROLLER_NAMES
    from ..control.oracle import ORACLE_NAMES
    from ..control.regulator import paper_regulator
    from ..physics.params import PAPER_2D
    from ..reports.evaluation import evaluate, summarise
    from ..reports.plots import plot_results

    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    bad = [n for n in names if n not in ORACLE_NAMES and n.partition("@")[0] not in CONTROLLER_NAMES]
    if any(n.endswith("@bags") for n in names) and not args.bag_models:
        raise CliError("NAME@bags controllers need --bag-models DIR (a models directory from slip train --from-bags)")
    if bad:
        raise CliError(f"unknown controller(s) {bad}; known: {', '.join(CONTROLLER_NAMES)}")
    models = args.models_dir or default_models_dir()
    try:
        results = evaluate(names, models, PAPER_2D, progress=not args.json, enforce_touchdown=not args.bounds_only,
                           presolve=args.presolve, engine=engine_from(args), plant=plant_from(args),
                           bag_models_dir=args.bag_models, budget=args.budget)
    except ModelFileError as e:
        raise CliError(str(e)) from None
    x_star = paper_regulator(PAPER_2D).x0
    summary = summarise(results, x_star)
    doc = dict(summary)
    if args.plot:
        doc_plots = plot_results(results, x_star, args.plot, PAPER_2D)
        if not args.json:
            print("wrote " + ", ".join(doc_plots))

    def text(d):
        lines = [f"{'controller':20s} {'stabilised':>10s} {'paper':>7s} {'converged':>9s} {'conv<=2':>7s} "
                 f"{'solve p50':>10s} {'solve p99':>10s} {'deadline':>9s} {'fallback':>8s}"]
        for n, s in d.items():
            paper = "" if s["paper_stabilized_pct"] is None else f"{s['paper_stabilized_pct']:.2f}"
            dl = s["deadline_p50_ms"]
            lines.append(f"{n:20s} {s['stabilized_pct']:9.2f}% {paper:>7s} {s['converged_pct']:8.2f}% "
                         f"{s['converged_within_2_steps_pct']:6.1f}% {s['solve_p50_ms']:8.3f}ms "
                         f"{s['solve_p99_ms']:8.3f}ms {dl if math.isfinite(dl) else float('nan'):7.1f}ms "
                         f"{s['fallback_pct']:7.1f}%")
        lines.append(f"(converged: within 1 % of x* = ({x_star[0]:.4f}, {x_star[1]:.4f}) after 5 steps; "
                     "deadline: median apex-to-touchdown time)")
        return "\n".join(lines)

    emit(args, doc, text)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the eval verb."""
    p = sub.add_parser("eval", help="evaluate controllers on the paper's 90 initial conditions")
    p.add_argument("--controllers", default="dlqr,nlqr-p2,nlqr-gp,nlqr-nn,nlqr-exact,deadbeat",
                   help="comma-separated controller names (default: the paper's table and deadbeat)")
    p.add_argument("--models-dir", help="models directory (default: $SLIP_MODELS or ./models)")
    p.add_argument("--plot", metavar="DIR", help="write Fig. 5 / Fig. 6 style PNGs into DIR")
    p.add_argument("--presolve", action="store_true",
                   help="pre-solve each next apex from the controller's own prediction (first-order correction "
                        "inside a trust region); the table gains presolved_pct")
    p.add_argument("--bounds-only", action="store_true",
                   help="the paper's constraint set: theta in [5, 60] deg only, no touchdown limit")
    p.add_argument("--budget", type=float, default=DEFAULT_BUDGET, metavar="S",
                   help="wall-clock limit of each solve, s (default: the paper's apex-to-touchdown time, "
                        f"{DEFAULT_BUDGET}); inf: only the solvers' iteration limits, the same answer under any load")
    add_plant_option(p)
    p.add_argument("--bag-models", metavar="DIR", help="models fitted to bags (slip train --from-bags): evaluate "
                                                       "them as NAME@bags, e.g. nlqr-p2@bags")
    add_engine_options(p)
    add_json_option(p)
    p.set_defaults(fn=cmd_eval)
