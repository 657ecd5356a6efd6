"""``slip sweep``: basins of attraction and deadbeat domains on the Dask engine, into Zarr stores."""

from __future__ import annotations

import argparse
import math

from .common import CliError, add_engine_options, add_json_option, emit, engine_from

DEFAULT_BASIN_CONTROLLERS = "dlqr,nlqr-p2,nlqr-exact,deadbeat"


def cmd_basin(args: argparse.Namespace) -> None:
    """Run or resume a basin sweep; print the per-controller table (or --json); --plot writes PNGs."""
    from ..artifacts.files import default_models_dir
    from ..reports.basin import plot_basins
    from ..sweeps.basin import Axis, BasinSpec, run_basin
    from ..sweeps.store import SweepStore

    try:
        spec = BasinSpec(tuple(c.strip() for c in args.controllers.split(",") if c.strip()),
                         Axis.parse(args.vx, "vx"), Axis.parse(args.z, "z"), steps=args.steps, chunk=args.chunk,
                         enforce_touchdown=not args.bounds_only)
    except ValueError as e:
        raise CliError(str(e)) from None
    # an EngineError (no cluster, other code on the workers) is a ConnectionError: main() prints it in one line
    doc = run_basin(spec, args.models_dir or default_models_dir(), args.out, engine=engine_from(args),
                    resume=args.resume, progress=not args.json)
    if args.plot:
        doc["plots"] = plot_basins(SweepStore.read(args.out), args.plot)

    def text(d):
        r = d["run"]
        lines = [f"basin over {d['grid'][0]} x {d['grid'][1]} states, {d['steps']} steps "
                 f"({r['tasks_run']} tasks run, {r['tasks_skipped']} already in {r['store']}, {r['seconds']:.1f} s)",
                 f"{'controller':12s} {'stabilised':>10s} {'converged':>9s} {'area':>12s} {'steps to x*':>11s}"]
        for c, s in d["controllers"].items():
            ms = s["mean_steps_to_converge"]
            lines.append(f"{c:12s} {s['stabilized_pct']:9.2f}% {s['converged_pct']:8.2f}% "
                         f"{s['basin_area']:8.4f} m²/s {ms if math.isfinite(ms) else float('nan'):11.2f}")
        lines.append(f"(area: converged share x the box's {d['box_area']:.3f} m²/s; converged: within 1 % of x* "
                     "after the last step)")
        if d.get("plots"):
            lines.append("wrote " + ", ".join(d["plots"]))
        return "\n".join(lines)

    emit(args, doc, text)


def cmd_domain(args: argparse.Namespace) -> None:
    """Run or resume an N-D domain sweep of the 3D two-step deadbeat law; --plot writes the 2D slices."""
    from ..reports.domain import plot_branch_figures, plot_domain_slices
    from ..sweeps.domain import DEFAULT_RANGES, DomainSpec, run_domain
    from ..sweeps.store import SweepStore

    if args.model != "3d":
        raise CliError("--model 2d: the 2D law is a table over (vx, z); see `slip models` for its domain")
    axes = tuple(a.strip() for a in args.axes.split(",") if a.strip())
    ranges = dict(DEFAULT_RANGES)
    for item in args.range or []:
        name, _, val = item.partition("=")
        lo, _, hi = val.partition(":")
        try:
            ranges[name] = (float(lo), float(hi))
        except ValueError:
            raise CliError(f"--range {item!r}: expected NAME=LO:HI, e.g. x=-1:1") from None
        if name not in axes:
            raise CliError(f"--range {item!r}: {name!r} is not one of --axes {args.axes}")
    try:
        grid = tuple(int(g) for g in args.grid.lower().split("x"))
    except ValueError:
        raise CliError(f"--grid {args.grid!r}: expected sizes like 31x31x11") from None
    try:
        spec = DomainSpec(args.synergy, args.criteria, axes, tuple(ranges.get(a, (0.0, 0.0)) for a in axes), grid,
                          chunk=args.chunk, branches=args.branches)
    except ValueError as e:
        raise CliError(str(e)) from None
    doc = run_domain(spec, args.out, engine=engine_from(args), resume=args.resume, progress=not args.json)
    if args.plot:
        store = SweepStore.read(args.out)
        doc["plots"] = plot_domain_slices(store, args.plot) + plot_branch_figures(store, args.plot)

    def text(d):
        r = d["run"]
        lines = [f"domain of {d['synergy']} ({d['criteria']}) over {' x '.join(map(str, d['grid']))} points of "
                 f"({', '.join(d['axes'])}): {d['in_domain']} of {d['points']} admit a law",
                 f"  {d['from_reference']} by continuation from the reference, {d['from_neighbours']} more from solved "
                 f"neighbours in {d['waves']} waves ({r['edges_tried']} edges tried, {r['seconds']:.1f} s, "
                 f"{r['store']})"]
        if len(d["branches"]) > 1:
            for b in d["branches"]:
                lines.append(f"  branch {b['branch']}: {b['in_domain']} points, largest first-step distance "
                             f"{b['max_distance']}" + (f" (seeded at {b['seed']})" if b.get("seed") else ""))
            lines.append(f"  {d['in_any_branch']} points in some branch, {d['in_several_branches']} in several "
                         "(there the law is not unique)")
        if d.get("plots"):
            lines.append("wrote " + ", ".join(d["plots"]))
        return "\n".join(lines)

    emit(args, doc, text)


def cmd_branches(args: argparse.Namespace) -> None:
    """Find every two-step deadbeat solution at one apex by a seeded multi-start; print them and the evidence."""
    import numpy as np

    from ..control.deadbeat3d import STATE_NAMES, Deadbeat3D
    from ..sweeps.branches import BranchSearch, find_branches

    try:
        spec = BranchSearch(synergy=args.synergy, criteria=args.criteria, samples_log2=args.samples_log2,
                            starts=args.starts, seed=args.seed)
    except ValueError as e:
        raise CliError(str(e)) from None
    dx = np.zeros(5)
    for item in args.perturb or []:
        name, _, val = item.partition("=")
        if name not in STATE_NAMES:
            raise CliError(f"--perturb {item!r}: expected NAME=VALUE with NAME one of {', '.join(STATE_NAMES)}")
        try:
            dx[STATE_NAMES.index(name)] = float(val)
        except ValueError:
            raise CliError(f"--perturb {item!r}: expected a number after '='") from None
    doc = find_branches(spec, x0=Deadbeat3D().x_star + dx, engine=engine_from(args), progress=not args.json)

    def text(d):
        e = d["evidence"]
        lines = [f"{d['distinct_solutions']} distinct solution(s) of {args.synergy} ({args.criteria}) at the apex "
                 f"{np.round(d['search']['apex'], 4).tolist()}: {e['converged']} of {e['polished']} polished starts "
                 f"converged ({e['design_points']} design points, {100 * e['feasible_share']:.2f} % feasible, "
                 f"{d['seconds']:.0f} s)"]
        for b in d["branches"]:
            sch = np.asarray(b["schedule"])
            local = " (local)" if b["local"] else ""
            lines.append(f"  branch {b['branch']}{local}: {b['starts']} starts, 2-norm after "
                         f"step 1 {b['distance_after_first_step']:.4g}, residual {b['residual']:.1e}; theta "
                         f"{np.round(sch[:, 0], 4).tolist()} rad, phi {np.round(sch[:, 1], 4).tolist()} rad, "
                         f"k_d {np.round(sch[:, 3]).tolist()} N/m")
        lines.append(f"  best residuals of the starts that did not converge: "
                     f"{[round(r, 4) for r in e['best_unconverged_residuals']]}")
        return "\n".join(lines)

    emit(args, doc, text)


def cmd_engine(args: argparse.Namespace) -> None:
    """Step the paper's grid on the MuJoCo hopper and the exact map; print the agreement and the apex errors."""
    import os

    from ..physics.engine import EngineSettings
    from ..reports.engine_map import DEFAULT_SETTINGS, compare_on_grid
    from ..reports.plots import plot_engine_map

    try:
        settings = tuple(EngineSettings(**{k: float(v) for k, _, v in (kv.partition("=") for kv in item.split(","))})
                         for item in args.setting) if args.setting else DEFAULT_SETTINGS
    except (TypeError, ValueError) as e:
        raise CliError(f"--setting: {e} (expected NAME=VALUE,... with NAME one of foot_mass, mu, contact, dt, "
                       f"foot_radius, slip_limit)") from None
    doc = compare_on_grid(settings, engine=engine_from(args), progress=not args.json)
    if args.plot:
        os.makedirs(args.plot, exist_ok=True)
        doc["plot"] = plot_engine_map(doc, os.path.join(args.plot, "engine-vs-exact.png"))

    def text(d):
        lines = [f"the MuJoCo hopper against the exact map on the {d['grid']}: {d['exact_successes']} exact successes "
                 f"({d['seconds']:.0f} s)",
                 f"{'foot':>7s} {'mu':>5s} {'contact':>8s} {'dt':>7s} {'successes':>9s} {'same class':>10s} "
                 f"{'|dvx| med/max':>15s} {'|dz| med/max':>17s}  exact successes it fails"]
        for r in d["settings"]:
            s = r["settings"]
            lines.append(f"{s['foot_mass']:7.4g} {s['mu']:5.3g} {s['contact'] * 1e3:6.3g}ms {s['dt'] * 1e3:5.3g}ms "
                         f"{r['successes']:9d} {r['same_class']:10d} "
                         f"{r['dvx_ms']['median']:7.4f}/{r['dvx_ms']['max']:.4f} "
                         f"{r['dz_m']['median']:8.5f}/{r['dz_m']['max']:.5f}  {r['exact_successes_failed'] or '-'}")
        return "\n".join(lines)

    emit(args, doc, text)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the sweep verb and its basin and domain sub-verbs."""
    p = sub.add_parser("sweep", help="basins of attraction and deadbeat domains on Dask (Zarr results, --resume)")
    ss = p.add_subparsers(dest="sweep", metavar="SWEEP", required=True)
    b = ss.add_parser("basin", help="which initial apexes (vx, z) each 2D controller recovers from")
    b.add_argument("--controllers", default=DEFAULT_BASIN_CONTROLLERS,
                   help=f"comma-separated 2D controllers (default {DEFAULT_BASIN_CONTROLLERS})")
    b.add_argument("--vx", default="0.5:5:200", metavar="LO:HI:N", help="initial apex speeds, m/s")
    b.add_argument("--z", default="0.95:1.15:200", metavar="LO:HI:N", help="initial apex heights, m")
    b.add_argument("--steps", type=int, default=10, help="steps per initial state")
    b.add_argument("--chunk", type=int, default=400, help="states per task (one Zarr chunk each)")
    b.add_argument("--bounds-only", action="store_true", help="the paper's box-only constraint set")
    b.add_argument("--models-dir", help="models directory (default: $SLIP_MODELS or ./models)")
    b.add_argument("--out", default="out/basin.zarr", help="the Zarr store of the results")
    b.add_argument("--resume", action="store_true", help="compute only the tasks missing from --out")
    b.add_argument("--plot", metavar="DIR", help="write basin-<controller>.png into DIR")
    add_engine_options(b)
    add_json_option(b)
    b.set_defaults(fn=cmd_basin)

    d = ss.add_parser("domain", help="where the 3D two-step deadbeat law exists, in N dimensions (Figs. 7, 9)")
    d.add_argument("--model", choices=("2d", "3d"), default="3d", help="3d (default: the sprinter) or 2d")
    d.add_argument("--synergy", choices=("E1", "E2", "G", "E1s"), default="E1s",
                   help="which controls the two steps use (default E1s)")
    d.add_argument("--criteria", choices=("trajectory", "path", "compass"), default="trajectory",
                   help="what is corrected (default trajectory)")
    d.add_argument("--axes", default="x,y", help="perturbed apex components, comma-separated (x, vx, y, vy, z)")
    d.add_argument("--grid", default="31x31", help="points per axis, e.g. 31x31x11")
    d.add_argument("--range", action="append", metavar="NAME=LO:HI",
                   help="an axis's perturbation range (m or m/s); defaults x=-1:1 y=-0.6:0.6 vx=-0.5:0.5 "
                        "vy=-0.5:0.5 z=-0.03:0.1")
    d.add_argument("--chunk", type=int, default=64, help="points per task")
    d.add_argument("--branches", choices=("local", "all"), default="local",
                   help="local: the branch of the reference schedule (default); all: also every other branch a "
                        "multi-start finds at the reference or at a branch's boundary (the other sheet of a fold)")
    d.add_argument("--out", default="out/domain.zarr", help="the Zarr store of the results")
    d.add_argument("--resume", action="store_true", help="compute only what is missing from --out")
    d.add_argument("--plot", metavar="DIR", help="write one PNG per pair of axes into DIR")
    add_engine_options(d)
    add_json_option(d)
    d.set_defaults(fn=cmd_domain)

    m = ss.add_parser("branches", help="every two-step deadbeat solution at one apex (a seeded multi-start)")
    m.add_argument("--synergy", choices=("E1", "E2", "G", "E1s"), default="E1", help="the law's synergies (default E1)")
    m.add_argument("--criteria", choices=("trajectory", "path"), default="trajectory",
                   help="what is corrected (default trajectory)")
    m.add_argument("--perturb", action="append", metavar="NAME=VALUE",
                   help="perturb the reference apex, e.g. y=0.15 (m or m/s; default: the reference itself)")
    m.add_argument("--samples-log2", type=int, default=17, help="the Sobol design has 2**N schedules (default 17)")
    m.add_argument("--starts", type=int, default=512, help="lowest-residual feasible schedules polished (default 512)")
    m.add_argument("--seed", type=int, default=0, help="seed of the scrambled Sobol design (default 0)")
    add_engine_options(m)
    add_json_option(m)
    m.set_defaults(fn=cmd_branches)

    e = ss.add_parser("engine", help="the MuJoCo hopper's step map against the exact one on the paper's grid")
    e.add_argument("--setting", action="append", metavar="NAME=VALUE,...",
                   help="one engine setting per option, e.g. foot_mass=0.001,contact=0.0005,dt=5e-5 (foot_mass: share "
                        "of the mass; contact, dt: s); default: five from the default hopper to a 0.01 %% foot")
    e.add_argument("--plot", metavar="DIR", help="write engine-vs-exact.png into DIR")
    add_engine_options(e)
    add_json_option(e)
    e.set_defaults(fn=cmd_engine)
