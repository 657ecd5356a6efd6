"""What every verb shares: the one-line error, JSON/text output, and the physical-parameter options."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable

import numpy as np

from ..physics.params import PAPER_2D, SPRINTER_3D, SlipParams


class CliError(Exception):
    """An error to be reported as one line, exit status 2."""



def emit(args: argparse.Namespace, data: dict, text: Callable[[dict], str]) -> None:
    """Print data as JSON (with --json; NaN becomes null) or as the text text(data) gives."""
    if getattr(args, "json", False):
        json.dump(jsonable(data), sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(text(data))



def jsonable(o):
    """Return o with numpy values and non-finite floats made JSON-able (NaN/inf -> None)."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    if isinstance(o, (np.floating, float)):
        f = float(o)
        return f if math.isfinite(f) else None
    if isinstance(o, np.integer):
        return int(o)
    return o



def params_from(args: argparse.Namespace) -> SlipParams:
    """Return the model's SlipParams with the --mass/--leg-length/--stiffness/--gravity overrides."""
    base = SPRINTER_3D if getattr(args, "model", "2d") == "3d" else PAPER_2D
    changes = {}
    for field in ("mass", "leg_length", "stiffness", "gravity"):
        v = getattr(args, field, None)
        if v is not None:
            changes[field] = v
    try:
        return base.with_(**changes)
    except ValueError as e:
        raise CliError(str(e)) from None



class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (exit 2), pointing at --help."""

    def error(self, message: str):  # noqa: D102 - argparse's hook
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def add_params(p: argparse.ArgumentParser) -> None:
    """Add the physical-parameter options to a verb's parser."""
    p.add_argument("--mass", type=float, help="body mass, kg (default: the model's)")
    p.add_argument("--leg-length", dest="leg_length", type=float, help="leg rest length l0, m")
    p.add_argument("--stiffness", type=float, help="nominal leg stiffness k, N/m")
    p.add_argument("--gravity", type=float, help="gravity, m/s^2")


def add_json_option(p: argparse.ArgumentParser) -> None:
    """Add --json: the verb's result as one JSON document on stdout (for scripts) instead of text."""
    p.add_argument("--json", action="store_true", help="print the result as JSON instead of text (default: text)")


def add_plant_option(p: argparse.ArgumentParser) -> None:
    """Add --plant NAME=VALUE[,...] (the true hopper's deviations from the model; slip_core.physics.plant)."""
    p.add_argument("--plant", action="append", metavar="NAME=VALUE",
                   help="a plant that is not the model, e.g. c=40,mass=1.1 or engine=mujoco,foot_mass=0.05,mu=0.8 "
                        "(names: c, mass, leg, k, angle_noise, k_noise, delay, sense_x, sense_vx, sense_y, sense_vy, "
                        "sense_z, ground, seed; engine=exact|mujoco with foot_mass, mu, contact (s), dt (s)); "
                        "default: none")


def plant_from(args: argparse.Namespace):
    """Return the Plant of the --plant options (CliError naming a bad one)."""
    from ..physics.plant import Plant

    try:
        return Plant.parse(getattr(args, "plant", None))
    except ValueError as e:
        raise CliError(str(e)) from None


def add_engine_options(p: argparse.ArgumentParser) -> None:
    """Add --scheduler and --workers (where the verb's parallel work runs: slip_core.sweeps.engine)."""
    p.add_argument("--scheduler", metavar="tcp://HOST:8786",
                   help="run on this existing Dask cluster (every worker needs the same slip_core installed); "
                        "default: a local cluster started and closed by the command")
    p.add_argument("--workers", type=int, help="local cluster: worker processes (default: one per core)")


def engine_from(args: argparse.Namespace):
    """Return the sweeps Engine the --scheduler/--workers options ask for."""
    from ..sweeps.engine import Engine

    if args.workers is not None and not 1 <= args.workers <= 256:
        raise CliError(f"--workers {args.workers}: expected 1..256")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://", "ws://", "wss://", "inproc://")):
        raise CliError(f"--scheduler {args.scheduler!r}: expected an address like tcp://HOST:8786")
    return Engine(scheduler=args.scheduler, workers=args.workers)
