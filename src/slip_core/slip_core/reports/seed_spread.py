"""How much the paper-grid surrogates and their controllers move with the seed (split and fit).

Run: ``python -m slip_core.reports.seed_spread --seeds 10 [--json]``.  For each seed the P2, GP and
NN models are trained on the paper grid (the seed sets the 75/25 split and the estimators'
random_state), and the NLQRs on them are evaluated on the 90 initial conditions.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile

import numpy as np

from ..control.regulator import paper_regulator
from ..learning.training import DEFAULT_SPECS, train
from ..physics.params import PAPER_2D
from .evaluation import evaluate, summarise

KINDS = ("p2", "gp", "nn")


def seed_spread(seeds: range) -> dict:
    """Return per kind the test accuracies (%) and the NLQR stabilised shares (%) over the seeds, with min/max."""
    specs = tuple(s for s in DEFAULT_SPECS if s.design == "paper-grid")
    x_star = paper_regulator(PAPER_2D).x0
    rows = {k: {"vx_within_90": [], "z_within_90": [], "stabilized_pct": []} for k in KINDS}
    for seed in seeds:
        with tempfile.TemporaryDirectory() as d:
            entries = train(specs, d, PAPER_2D, seed=seed, progress=False)
            table = summarise(evaluate([f"nlqr-{k}" for k in KINDS], d, PAPER_2D, progress=False), x_star)
        for k in KINDS:
            m = entries[k]["metrics_test"]
            rows[k]["vx_within_90"].append(m["vx"]["within_90pct_accuracy"])
            rows[k]["z_within_90"].append(m["z"]["within_90pct_accuracy"])
            rows[k]["stabilized_pct"].append(table[f"nlqr-{k}"]["stabilized_pct"])
        print(f"seed {seed}: " + ", ".join(f"{k} {rows[k]['stabilized_pct'][-1]:.2f} %" for k in KINDS),
              file=sys.stderr)
    out = {}
    for k, r in rows.items():
        out[k] = {name: {"values": v, "min": float(np.min(v)), "median": float(np.median(v)), "max": float(np.max(v))}
                  for name, v in r.items()}
    return out


def main(argv: list[str] | None = None) -> int:
    """Print the spread table (or JSON); return 0."""
    ap = argparse.ArgumentParser(prog="python -m slip_core.reports.seed_spread")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    res = seed_spread(range(a.seeds))
    if a.json:
        print(json.dumps(res, indent=2))
        return 0
    print("| model | test ẋ within 90 % (min / median / max) | NLQR stabilised (min / median / max) |")
    print("| --- | --- | --- |")
    for k, r in res.items():
        v, s = r["vx_within_90"], r["stabilized_pct"]
        print(f"| {k} | {v['min']:.1f} / {v['median']:.1f} / {v['max']:.1f} % "
              f"| {s['min']:.2f} / {s['median']:.2f} / {s['max']:.2f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
