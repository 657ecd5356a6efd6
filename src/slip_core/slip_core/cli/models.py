"""``slip train`` and ``slip models``: fit the surrogates (and deadbeat laws), list and verify them."""

from __future__ import annotations

import argparse
import sys

from ..artifacts.files import default_models_dir
from .common import CliError, add_engine_options, add_json_option, emit, engine_from


def cmd_train(args: argparse.Namespace) -> None:
    """Train models and write them with the manifest."""
    from ..artifacts.manifest import ModelFileError
    from ..learning.training import DEFAULT_SPECS, paper_accuracy_table, train
    from ..physics.params import PAPER_2D

    out = args.out or default_models_dir()
    result: dict = {"models_dir": out}
    if args.deadbeat_branches and (args.models or args.dataset or args.from_bags or args.deadbeat):
        raise CliError("--deadbeat-branches only tabulates the 3D law's other branches; "
                       "it does not combine with --models, --dataset, --from-bags or --deadbeat")
    args.deadbeat_only = args.deadbeat_only or args.deadbeat_branches
    if not args.deadbeat_only:
        names = args.models.split(",") if args.models else [s.name for s in DEFAULT_SPECS]
        known = {s.name: s for s in DEFAULT_SPECS}
        bad = [n for n in names if n not in known]
        if bad:
            raise CliError(f"unknown model(s) {bad}; known: {sorted(known)}")
    given, provenance = {}, None
    if args.from_bags:
        if args.deadbeat_only or args.dataset or args.model != "2d":
            raise CliError("--from-bags fits the 2D surrogates; it does not combine with --deadbeat-only, "
                           "--dataset or --model 3d")
        from ..io.step_records import BAG_DESIGN, BAG_DESIGN_KD, read_steps
        from ..learning.training import ModelSpec

        steps = read_steps(args.from_bags, mix_plants=args.mix_plants)
        given = {BAG_DESIGN: steps.dataset(kd=False), BAG_DESIGN_KD: steps.dataset(kd=True)}
        provenance = {"bags": list(steps.run_ids), "plant": steps.plant.options() if not args.mix_plants else "mixed",
                      "bag_steps": int(steps.codes.size)}
        known = {s.name: ModelSpec(s.name, s.kind, BAG_DESIGN_KD if s.design == "sobol-kd" else BAG_DESIGN)
                 for s in DEFAULT_SPECS if s.design != "sobol-3d"}
        names = args.models.split(",") if args.models else list(known)
        bad = [n for n in names if n not in known]
        if bad:
            raise CliError(f"--from-bags fits the 2D models {sorted(known)}, not {bad}")
        result["bags"] = provenance
        for note in steps.notes:
            print(f"slip train: {note}", file=sys.stderr)
    engine = engine_from(args)
    with engine.session():
        if not args.deadbeat_only:
            try:
                entries = train(tuple(known[n] for n in names), out, PAPER_2D, seed=args.seed,
                                progress=not args.json, dataset_path=args.dataset, engine=engine, datasets=given,
                                provenance=provenance, settings={"gp": {"basis": args.gp_basis}})
            except ModelFileError as e:
                raise CliError(str(e)) from None
            result["models"] = {n: {"file": e["file"], "sha256": e["sha256"], "metrics_test": e["metrics_test"],
                                    "n_train": e["n_train"], "fit_seconds": e["fit_seconds"]}
                                for n, e in entries.items()}
            result["paper_comparison"] = paper_accuracy_table(entries)
        if (args.deadbeat or args.deadbeat_only) and not args.deadbeat_branches:
            from ..learning.laws import train_deadbeat_law

            result["deadbeat"] = train_deadbeat_law(out, model=args.model, progress=not args.json, engine=engine)
        if args.deadbeat_branches:
            from ..learning.laws import train_branch_table_3d

            result["deadbeat_branches"] = train_branch_table_3d(out, progress=not args.json, engine=engine)

    def text(d):
        lines = [f"models written to {d['models_dir']}"]
        for n, e in d.get("models", {}).items():
            acc = ", ".join(f"{o} {m['within_90pct_accuracy']:.1f}% rmse {m['rmse']:.4f}"
                            for o, m in e["metrics_test"].items())
            lines.append(f"  {n:8s} n_train {e['n_train']:4d}  fit {e['fit_seconds']:7.2f} s  test: {acc}")
        if d.get("paper_comparison"):
            lines.append("  within 90 % accuracy (test set), ours vs paper:")
            for r in d["paper_comparison"]:
                lines.append(f"    {r['model']:3s} vx {r['vx_ours']:5.1f} % (paper {r['vx_paper']:.0f} %)   "
                             f"z {r['z_ours']:5.1f} % (paper {r['z_paper']:.0f} %)")
        if d.get("deadbeat_branches"):
            b = d["deadbeat_branches"]
            per = ", ".join(f"branch {r['branch']}: {r['stored']}" for r in b["branches"])
            lines.append(f"  3D law: {b['solutions_at_reference']} solutions at the reference; {b['n_stored']} "
                         f"solutions of the other branches stored over {b['n_samples']} apexes ({per}), "
                         f"file {b['file']}")
        if d.get("deadbeat"):
            db = d["deadbeat"]
            lines.append(f"  deadbeat law {db['name']}: {db['n_solved']}/{db['n_points']} points solved, "
                         f"file {db['file']}")
        return "\n".join(lines)

    emit(args, result, text)


def cmd_models(args: argparse.Namespace) -> None:
    """List and verify the artefacts of a models directory; exit 2 on any mismatch."""
    from ..artifacts.manifest import ModelFileError
    from ..artifacts.registry import verify_models

    d = args.dir or default_models_dir()
    try:
        rows = verify_models(d)
    except ModelFileError as e:
        raise CliError(str(e)) from None
    bad = [r for r in rows if not r["ok"]]

    def text(res):
        lines = [f"{len(res['models'])} artefacts in {res['dir']}"]
        wn = max([10] + [len(str(r["name"])) for r in res["models"]])
        wk = max([9] + [len(str(r["kind"])) for r in res["models"]])
        for r in res["models"]:
            status = "ok" if r["ok"] else f"REFUSED: {r['problem']}"
            acc = " ".join(f"{o}:{m['within_90pct_accuracy']:.1f}%" for o, m in r.get("metrics_test", {}).items()
                           if isinstance(m.get("within_90pct_accuracy"), (int, float)))
            lines.append(f"  {r['name']:{wn}s} {str(r['kind']):{wk}s} {str(r['bytes']):>7s} B  {acc:24s} {status}")
        return "\n".join(lines)

    emit(args, {"dir": d, "models": rows, "ok": not bad}, text)
    if bad:
        raise CliError(f"{len(bad)} artefact(s) failed verification: {', '.join(r['name'] for r in bad)}")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the train and models verbs."""
    p = sub.add_parser("train", help="fit surrogate models (and deadbeat laws) into models/")
    p.add_argument("--models", help="comma-separated names (default: all)")
    p.add_argument("--out", help="models directory (default: $SLIP_MODELS or ./models)")
    p.add_argument("--seed", type=int, default=0, help="seed of the GP restarts and the NN fit (default 0)")
    p.add_argument("--dataset", help="train the paper-grid models on this .npz from `slip dataset`")
    p.add_argument("--deadbeat", action="store_true", help="also tabulate the deadbeat law")
    p.add_argument("--deadbeat-only", action="store_true", help="only tabulate the deadbeat law")
    p.add_argument("--model", choices=("2d", "3d"), default="2d", help="deadbeat law for the 2D or 3D model")
    p.add_argument("--deadbeat-branches", action="store_true",
                   help="only find the 3D law's other branches at the reference (multi-start) "
                        "and store their solutions over a box wider than the law's (for `deadbeat-branches`)")
    p.add_argument("--from-bags", nargs="+", metavar="BAG",
                   help="fit the 2D surrogates (p2, gp, nn and the -kd variants) to the (apex, applied command, next "
                        "apex) records of these bags instead of simulated data")
    p.add_argument("--mix-plants", action="store_true", help="--from-bags: fit bags of different plants together")
    p.add_argument("--gp-basis", choices=("kernel", "gls"), default="kernel",
                   help="the GP's constant: a kernel term (default, the committed models) or an explicit basis "
                        "estimated by generalised least squares (MATLAB fitrgp's BasisFunction 'constant')")
    add_engine_options(p)
    add_json_option(p)
    p.set_defaults(fn=cmd_train)

    p = sub.add_parser("models", help="list and verify the artefacts in models/")
    p.add_argument("--dir", help="models directory (default: $SLIP_MODELS or ./models)")
    add_json_option(p)
    p.set_defaults(fn=cmd_models)
