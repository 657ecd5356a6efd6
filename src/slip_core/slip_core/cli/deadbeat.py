"""``slip deadbeat``, ``deadbeat-push``, ``deadbeat-pushes`` and ``deadbeat-domain``: Carver et al.'s 3D two-step
deadbeat control."""

from __future__ import annotations

import argparse
import math
import os

import numpy as np

from .common import CliError, add_engine_options, add_json_option, emit, engine_from

NAMES = ("x", "vx", "y", "vy", "z")


#: The largest perturbation accepted per component (m for x, y, z; m/s for vx, vy): beyond it the
#: sprinter's apex is no longer a running gait and the Newton continuation would only search in vain.
PERTURBATION_BOUND = {"x": 1.0, "vx": 3.0, "y": 1.0, "vy": 3.0, "z": 0.5}


#: Grid points per axis of ``slip deadbeat-domain`` (each point is a Newton continuation of ~30 ms).
MAX_DOMAIN_POINTS = 201
#: Default wall-time bound of one ``slip deadbeat`` solve (s).
DEFAULT_TIME_LIMIT = 30.0


def parse_perturbations(items: list[str] | None) -> np.ndarray:
    """Return the 5-vector of 'name=value' perturbations (names x, vx, y, vy, z; m and m/s), each bounded."""
    d = np.zeros(5)
    for it in items or []:
        name, _, value = it.partition("=")
        if name not in NAMES or not value:
            raise CliError(f"perturbation {it!r}: expected NAME=VALUE with NAME one of {', '.join(NAMES)}")
        try:
            v = float(value)
        except ValueError:
            raise CliError(f"perturbation {it!r}: {value!r} is not a number") from None
        bound = PERTURBATION_BOUND[name]
        if not (math.isfinite(v) and abs(v) <= bound):
            raise CliError(f"perturbation {it!r}: |{name}| must be at most {bound:g} (a finite number)")
        d[NAMES.index(name)] += v
    return d


def cmd_deadbeat(args: argparse.Namespace) -> None:
    """Solve the N-step schedule for a perturbed apex and simulate it on the exact map."""
    from ..control.deadbeat3d import Deadbeat3D, rank_analysis

    if args.model != "3d":
        raise CliError("the two-step deadbeat framework is for --model 3d (the 2D law is `slip train --deadbeat`)")
    if not (math.isfinite(args.time_limit) and args.time_limit > 0):
        raise CliError(f"--time-limit {args.time_limit}: expected a positive number of seconds")
    d = parse_perturbations(args.perturb)
    db = Deadbeat3D(lane_y=args.lane_y)
    x0 = db.x_star.copy()
    x0[2] = 0.0
    x0 = x0 + d
    s = db.solve(x0, args.synergy, args.criteria, budget=args.time_limit)
    out = s.to_dict()
    out.update(synergy=args.synergy, criteria=args.criteria, initial_apex=dict(zip(NAMES, x0.tolist())),
               reference_apex=dict(zip(NAMES, db.x_star.tolist())), step_length=db.step_length)
    if args.rank:
        r = rank_analysis(db)
        out["rank_analysis"] = {k: v for k, v in r.items() if k != "jacobian_r1"}

    def text(o):
        if not o["ok"]:
            return f"no deadbeat schedule: {o['reason']} (outside the law's domain)"
        lines = [f"{o['synergy']} / {o['criteria']}: solved in {o['solve_time_ms']:.1f} ms "
                 f"({o['newton_iterations']} Newton iterations, {o['continuation_steps']} continuation steps)"]
        for r in o["steps"]:
            lines.append(f"  step {r['step']}: theta {np.degrees(r['touchdown_angle']):8.4f} deg  phi "
                         f"{np.degrees(r['azimuth']):8.4f} deg  k_c {r['stiffness_compression']:9.1f}  "
                         f"k_d {r['stiffness_decompression']:9.1f} N/m   apex error {r['apex_error']:.3e}")
        if "rank_analysis" in o:
            ra = o["rank_analysis"]
            lines.append(f"  rank d r1/du = {ra['rank_dr1_du']} (5 needed), rank d r2/du = {ra['rank_dr2_du']}")
        return "\n".join(lines)

    emit(args, out, text)
    if not s.ok:
        raise CliError(s.reason)


def cmd_domain(args: argparse.Namespace) -> None:
    """Sweep a slice of initial (x, y) perturbations, write the PNG and the data."""
    from ..reports.domain import domain_map
    from ..reports.plots import plot_domain

    if not 2 <= args.n <= MAX_DOMAIN_POINTS:
        raise CliError(f"--n {args.n}: expected 2 to {MAX_DOMAIN_POINTS} grid points per axis")
    for name, (lo, hi) in (("x", args.x_range), ("y", args.y_range)):
        bound = PERTURBATION_BOUND[name]
        if not (math.isfinite(lo) and math.isfinite(hi) and -bound <= lo < hi <= bound):
            raise CliError(f"--{name}-range {lo:g} {hi:g}: expected LO < HI within [-{bound:g}, {bound:g}] m")
    res = domain_map(args.synergy, args.criteria, args.x_range, args.y_range, args.n, progress=not args.json,
                     engine=engine_from(args))
    os.makedirs(args.out, exist_ok=True)
    npz = os.path.join(args.out, f"deadbeat_domain_{args.synergy}.npz")
    np.savez(npz, **{k: v for k, v in res.items() if isinstance(v, np.ndarray)})
    png = plot_domain(res, os.path.join(args.out, f"deadbeat_domain_{args.synergy}.png"))
    ok = np.isfinite(res["distance"])
    d = {"png": png, "data": npz, "points": int(ok.size), "in_domain": int(ok.sum()),
         "max_distance": float(np.nanmax(res["distance"])) if ok.any() else None}
    emit(args, d, lambda d: f"{d['in_domain']}/{d['points']} slice points admit a law; wrote {d['png']}, "
                             f"{d['data']}")


def cmd_push_table(args: argparse.Namespace) -> None:
    """Solve the two-step deadbeat for each lateral push on the exact map and run it on the plants; print the table."""
    from ..reports.push_recovery import DEFAULT_PLANTS, push_recovery

    try:
        pushes = tuple(float(v) for v in args.pushes.split(",") if v.strip())
        plants = (dict(p.split(":", 1) for p in args.plants.split(";") if p.strip()) if args.plants
                  else DEFAULT_PLANTS)
        doc = push_recovery(pushes, plants, args.synergy)
    except ValueError as e:
        raise CliError(f"{e} (--plants 'LABEL:NAME=VALUE,...;LABEL:...', --pushes V,V,...)") from None

    def text(d):
        labels = list(d["plants"])
        lines = [f"two-step deadbeat ({d['synergy']}, trajectory) after a lateral push: apex error after two steps "
                 f"(2-norm, m and m/s), corrected / uncorrected gait"]
        lines.append(f"{'push vy':>8s}  " + "  ".join(f"{lb:>28s}" for lb in labels))
        for r in d["rows"]:
            if not r["solved"]:
                lines.append(f"{r['push_vy']:8.3f}  no schedule: {r['reason']}")
                continue
            cells = []
            for lb in labels:
                c = r[lb]
                a = c["failure"] or f"{c['error']:.3g}"
                b = c["uncorrected_failure"] or f"{c['uncorrected_error']:.3g}"
                cells.append(f"{a + ' / ' + b:>28s}")
            lines.append(f"{r['push_vy']:8.3f}  " + "  ".join(cells))
        bias = d["unpushed_gait_error"]
        cells = [bias[lb]["failure"] or format(bias[lb]["error"], ".3g") for lb in labels]
        lines.append(f"{'no push':>8s}  " + "  ".join(f"{c:>28s}" for c in cells)
                     + "  (the plant's own bias: the gait, unpushed)")
        return "\n".join(lines)

    emit(args, doc, text)


def cmd_branch_pushes(args: argparse.Namespace) -> None:
    """Count the seeded pushes each 3D deadbeat controller corrects in two steps, local branch against all."""
    from ..artifacts.files import default_models_dir
    from ..artifacts.manifest import ModelFileError
    from ..reports.branch_pushes import branch_pushes

    if not 1 <= args.pushes <= 100_000:
        raise CliError(f"--pushes {args.pushes}: expected 1..100000")
    try:
        doc = branch_pushes(args.models_dir or default_models_dir(), args.pushes, args.seed)
    except ModelFileError as e:
        raise CliError(str(e)) from None
    if args.plot:
        from ..reports.plots import plot_branch_pushes

        os.makedirs(args.plot, exist_ok=True)
        doc["png"] = plot_branch_pushes(doc, os.path.join(args.plot, "deadbeat-pushes.png"))

    def text(d):
        lines = [f"{d['pushes']} pushes (seed {d['seed']}), uniform over vx, y, vy, z in {d['box']} around the "
                 f"sprinter's apex; corrected = apex after two steps within {d['corrected_tol']:g} of the reference"]
        for name, c in d["controllers"].items():
            paths = ", ".join(f"{p} {n}" for p, n in c["first_step_answered_by"].items())
            lines.append(f"  {name:26s} {c['corrected']:4d} corrected ({100 * c['share']:5.1f} %)   first step by: "
                         f"{paths}")
        if "only_with_all_branches" in d:
            lines.append(f"  corrected only with all branches: {d['only_with_all_branches']}; "
                         f"corrected locally but not with all branches: {d['lost_with_all_branches']}")
        if d.get("png"):
            lines.append(f"  wrote {d['png']}")
        return "\n".join(lines)

    emit(args, doc, text)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the deadbeat verbs."""
    p = sub.add_parser("deadbeat", help="solve a 3D two-step deadbeat schedule (Carver et al.)")
    p.add_argument("--model", choices=("2d", "3d"), default="3d", help="3d (default: the sprinter) or 2d")
    p.add_argument("--synergy", choices=("E1", "E2", "G", "E1s"), default="E1",
                   help="which controls the two steps use (Carver et al.'s synergies; default E1)")
    p.add_argument("--criteria", choices=("trajectory", "path", "compass"), default="trajectory",
                   help="what is corrected: the whole apex, the path or the heading (default trajectory)")
    p.add_argument("--perturb", action="append", metavar="NAME=VALUE", help="apex perturbation, e.g. vy=0.05")
    p.add_argument("--lane-y", type=float, default=0.0, help="reference lane y* (a lane change), m")
    p.add_argument("--rank", action="store_true", help="also report the rank argument (Appendix B)")
    p.add_argument("--time-limit", type=float, default=DEFAULT_TIME_LIMIT, metavar="S",
                   help=f"wall-time bound of the Newton continuation, s (default {DEFAULT_TIME_LIMIT:g})")
    add_json_option(p)
    p.set_defaults(fn=cmd_deadbeat)

    p = sub.add_parser("deadbeat-push", help="the 3D two-step push recovery on other plants (the MuJoCo hopper)")
    p.add_argument("--pushes", default="0.05,0.1,0.2,0.3", help="lateral pushes, m/s on vy (default 0.05,0.1,0.2,0.3)")
    p.add_argument("--plants", metavar="LABEL:OPTIONS;...",
                   help="plants beside the exact map, e.g. 'engine:engine=mujoco;stiff:engine=mujoco,mu=10' "
                        "(default: the engine hopper, without slip, and with a 1 %% foot)")
    p.add_argument("--synergy", choices=("E1", "E2", "G"), default="E1", help="the law's synergies (default E1)")
    add_json_option(p)
    p.set_defaults(fn=cmd_push_table)

    p = sub.add_parser("deadbeat-pushes", help="seeded random pushes of the 3D sprinter: how many each deadbeat "
                                               "controller corrects in two steps, local branch against all branches")
    p.add_argument("--pushes", type=int, default=200, help="how many pushes (default 200)")
    p.add_argument("--seed", type=int, default=1, help="seed of the pushes (default 1; the branch table used 0)")
    p.add_argument("--models-dir", help="models directory (default: $SLIP_MODELS or ./models)")
    p.add_argument("--plot", metavar="DIR", help="write deadbeat-pushes.png into DIR: who corrects each push")
    add_json_option(p)
    p.set_defaults(fn=cmd_branch_pushes)

    p = sub.add_parser("deadbeat-domain", help="domain map of a 3D deadbeat law over an (x, y) slice (Fig. 7/9)")
    p.add_argument("--synergy", choices=("E1", "E2", "G", "E1s"), default="E1",
                   help="which controls the two steps use (default E1)")
    p.add_argument("--criteria", choices=("trajectory", "path"), default="trajectory",
                   help="what is corrected (default trajectory)")
    p.add_argument("--x-range", type=float, nargs=2, default=(-1.0, 1.0), metavar=("LO", "HI"),
                   help="initial forward offset range, m (default -1 1)")
    p.add_argument("--y-range", type=float, nargs=2, default=(-0.6, 0.6), metavar=("LO", "HI"),
                   help="initial lateral offset range, m (default -0.6 0.6)")
    p.add_argument("--n", type=int, default=41, help="grid points per axis")
    p.add_argument("--out", default="out/deadbeat", help="directory for the PNG and data (default out/deadbeat)")
    add_engine_options(p)
    add_json_option(p)
    p.set_defaults(fn=cmd_domain)
