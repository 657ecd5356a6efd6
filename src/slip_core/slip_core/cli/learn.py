"""``slip learn``: run on a plant, record, fit surrogates to the bags, run again; print and plot the curve."""

from __future__ import annotations

import argparse
import os

from .common import CliError, add_engine_options, add_json_option, add_plant_option, emit, engine_from, plant_from


def cmd_learn(args: argparse.Namespace) -> None:
    """Run the learning loop in lockstep and print (or --json) its learning curve; write curve.png."""
    from ..artifacts.files import default_models_dir
    from ..reports.learning import LearnConfig, plot_learning_curve, run_learning

    try:
        cfg = LearnConfig(plant_from(args), controller=args.controller,
                          models=tuple(m.strip() for m in args.models.split(",") if m.strip()), rounds=args.rounds,
                          steps_per_round=args.steps_per_round, explore_sigma=args.explore_sigma,
                          explore_sigma_k=args.explore_sigma_k, seed=args.seed, oracle=args.oracle,
                          initial_vx=tuple(float(v) for v in args.initial_vx.split(",") if v.strip()))
    except ValueError as e:
        raise CliError(str(e)) from None
    curve = run_learning(cfg, args.models_dir or default_models_dir(), args.out, engine=engine_from(args),
                         progress=not args.json)
    curve["plot"] = plot_learning_curve(curve, os.path.join(args.out, "curve.png"))

    def text(c):
        lines = [f"learning on plant {c['plant'] or 'nominal'} with {c['controller']} (90 conditions, 5 steps)",
                 f"  {'':28s} {'stabilised':>10s} {'converged':>10s}",
                 f"  {'paper-fitted model':28s} {c['paper_models']['stabilized_pct']:9.1f}% "
                 f"{c['paper_models']['converged_pct']:9.1f}%"]
        for r in c["rounds"]:
            label = f"round {r['round']}, {r['recorded_steps']} recorded steps"
            lines.append(f"  {label:28s} "
                         f"{r['stabilized_pct']:9.1f}% {r['converged_pct']:9.1f}%")
        lines.append(f"  {'oracle ' + c['oracle']['name']:28s} {c['oracle']['stabilized_pct']:9.1f}% "
                     f"{c['oracle']['converged_pct']:9.1f}%")
        lines.append(f"wrote {c['plot']}")
        return "\n".join(lines)

    emit(args, curve, text)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the learn verb."""
    p = sub.add_parser("learn", help="learn the plant's map from its own bags, round by round (lockstep)")
    add_plant_option(p)
    p.add_argument("--controller", default="nlqr-p2-kd", help="the NLQR run and evaluated (default nlqr-p2-kd)")
    p.add_argument("--models", default="p2-kd", help="the surrogates fitted each round (default p2-kd)")
    p.add_argument("--oracle", default="nlqr-exact-kd@plant",
                   help="the ceiling evaluated once: nlqr-exact-kd@plant (default), nlqr-exact@plant or deadbeat@plant "
                        "(on an engine plant nlqr-exact@plant is ~5x cheaper)")
    p.add_argument("--rounds", type=int, default=4, help="record-fit-evaluate rounds (default 4)")
    p.add_argument("--steps-per-round", type=int, default=500, help="steps recorded per round (default 500)")
    p.add_argument("--explore-sigma", type=float, default=0.02, help="dither on the touchdown angle, rad")
    p.add_argument("--explore-sigma-k", type=float, default=0.05, help="relative dither on k_d")
    p.add_argument("--seed", type=int, default=0, help="seed of the exploration and the fits (default 0)")
    p.add_argument("--initial-vx", default="2.5", metavar="V[,V...]",
                   help="initial apex speed of each round, in turn (m/s): spread them to record the whole range")
    p.add_argument("--models-dir", help="the models of round 1 (default: $SLIP_MODELS or ./models)")
    p.add_argument("--out", default="out/learn", help="bags, per-round models, curve.json and curve.png")
    add_engine_options(p)
    add_json_option(p)
    p.set_defaults(fn=cmd_learn)
